"""A trial, read top-down like the paper's block figure:

    load_scenario -> make_station -> add_world -> add_controller -> run_trial

(The world and the controller arrive with the closed-loop issue; until then a trial holds
the arm at home for ``simulation.max_time_s``.)
"""

from __future__ import annotations

import dataclasses as dc
import json
import time
from pathlib import Path

import numpy as np
from pydrake.geometry import Meshcat
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import Diagram, DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource
from tqdm import tqdm

from craniodrill.diagrams.scenario import Scenario
from craniodrill.diagrams.station import home_posture, make_station


@dc.dataclass
class TrialDiagram:
    diagram: Diagram
    station: Diagram


def build_trial(
    scenario: Scenario, hardware: bool = False, meshcat: Meshcat | None = None
) -> TrialDiagram:
    builder = DiagramBuilder()
    station = builder.AddSystem(make_station(scenario, hardware=hardware, meshcat=meshcat))
    command = builder.AddNamedSystem("home_command", ConstantVectorSource(home_posture(scenario)))
    builder.Connect(command.get_output_port(), station.GetInputPort("arm.position_commanded"))
    diagram = builder.Build()
    diagram.set_name("craniodrill")
    return TrialDiagram(diagram=diagram, station=station)


def run_trial(
    scenario: Scenario, out_dir: Path | None = None, meshcat: Meshcat | None = None
) -> dict:
    """Simulates one trial and returns (and writes to ``out_dir/summary.json``) its summary."""
    trial = build_trial(scenario, meshcat=meshcat)
    simulator = Simulator(trial.diagram)
    if meshcat is not None:
        simulator.set_target_realtime_rate(1.0)
    simulator.Initialize()
    context = simulator.get_context()
    end_time = scenario.simulation.max_time_s
    chunk = 1.0
    start = time.perf_counter()
    with tqdm(
        total=end_time, unit="sim s", disable=not scenario.simulation.progress,
        bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} sim s [{elapsed}<{remaining}]",
    ) as bar:
        while context.get_time() < end_time - 1e-9:
            target = min(end_time, context.get_time() + chunk)
            simulator.AdvanceTo(target)
            bar.update(target - bar.n)
    wall = time.perf_counter() - start
    q = trial.station.GetOutputPort("arm.position_measured").Eval(
        trial.station.GetMyContextFromRoot(context)
    )
    summary = {
        "outcome": "idle",
        "success": False,
        "drilling_time_s": 0.0,
        "wall_time_s": wall,
        "realtime_factor": context.get_time() / wall if wall > 0 else float("inf"),
        "cut_through_fraction": 0.0,
        "max_membrane_depth_um": 0.0,
        "specimen": scenario.specimen.kind,
        "perception_mode": scenario.perception.mode,
        "simulated_time_s": context.get_time(),
        "final_home_error_rad": float(np.max(np.abs(q - home_posture(scenario)))),
    }
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary
