"""A trial, read top-down like the paper's block figure:

    load_scenario -> make_station -> add_world -> add_controller -> run_trial

``build_trial`` assembles the diagram (``craniodrill inspect`` draws it); ``run_trial``
simulates it until the supervisor has finished (stop criterion or protective stop, then
the retract) or ``simulation.max_time_s`` passes, and writes ``summary.json`` plus an LCM
log of the run's signals (``signals.lcm``, flushed as it goes).
"""

from __future__ import annotations

import dataclasses as dc
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from pydrake.geometry import Meshcat
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import Context, Diagram, DiagramBuilder, OutputPort, System
from tqdm import tqdm

from craniodrill.diagrams.controller import Controller, TrialStart, add_controller
from craniodrill.diagrams.scenario import Scenario
from craniodrill.diagrams.station import home_posture, make_station
from craniodrill.diagrams.workcell import make_arm_plant, solve_tool_posture
from craniodrill.diagrams.world import World, add_world, make_specimen_model
from craniodrill.hardware.lcm_log import LcmLogWriter
from craniodrill.systems.meshcat_overlay import MeshcatOverlay
from craniodrill.systems.signal_logger import PoseToVector, SignalLogger
from craniodrill.systems.specimen import SpecimenModel, initial_gap, start_height
from craniodrill.systems.supervisor import DONE, REASONS

SIGNAL_LOG = "signals.lcm"
FAST_LOG_HZ = 30.0  # joint, tip, force and status signals (every IK step)
SLOW_LOG_HZ = 2.0  # the 320-point profiles


@dc.dataclass
class TrialDiagram:
    diagram: Diagram
    station: Diagram
    controller: Controller | None
    world: World | None
    start: TrialStart
    log: LcmLogWriter | None = None


def trial_start(scenario: Scenario, model: SpecimenModel) -> TrialStart:
    """As the operator sets it (DESIGN.md): the tip ``initial_gap`` (seeded, 0.1-0.5 mm)
    above the highest surface point of the circle, tool axis vertical, on the circle at
    the first trajectory point; every trajectory point starts at that height."""
    planner = scenario.planner
    z_start = start_height(model) + initial_gap(scenario.specimen)
    phi_start = -np.pi
    radius = 0.5 * planner.diameter
    tip = np.array([
        planner.center[0] + radius * np.cos(phi_start),
        planner.center[1] + radius * np.sin(phi_start),
        z_start,
    ])
    kinematics = make_arm_plant()
    q = solve_tool_posture(kinematics, tip, joint_margin=0.10,
                           q_seed=home_posture(scenario, kinematics))
    return TrialStart(q=q, z_start=float(z_start), phi_start=phi_start)


def build_trial(
    scenario: Scenario,
    hardware: bool = False,
    meshcat: Meshcat | None = None,
    replace: dict[str, System] | None = None,
    log_path: Path | None = None,
    tap: Callable[[DiagramBuilder, dict[str, OutputPort]], dict[str, OutputPort]] | None = None,
) -> TrialDiagram:
    """The full diagram of one trial. ``replace`` swaps controller blocks by name;
    ``tap(builder, sources)`` may insert systems between the world/station signals and
    the controller (fault injection, filters) and returns the sources to use."""
    builder = DiagramBuilder()
    if hardware:
        # The lab's diagram, drawn or composed without the lab: on memq://, started from
        # the posture the emulator's operator would have jogged to.
        from pydrake.lcm import DrakeLcm

        from craniodrill.diagrams.hardware_trial import build_hardware_trial

        if scenario.perception.mode == "oracle":  # the lab has no ground truth
            scenario = dc.replace(scenario, perception=dc.replace(scenario.perception,
                                                                  mode="image_force"))
        start = trial_start(scenario, make_specimen_model(scenario))
        return build_hardware_trial(scenario, DrakeLcm("memq://"), start.q).trial

    model = make_specimen_model(scenario)
    start = trial_start(scenario, model)
    station = builder.AddSystem(make_station(scenario, meshcat=meshcat, q_initial=start.q))
    world = add_world(builder, scenario, station, model)
    sources = {
        "arm.position_measured": station.GetOutputPort("arm.position_measured"),
        "arm.tool_pose": station.GetOutputPort("arm.tool_pose"),
        **world.sources(),
    }
    if tap is not None:
        sources = tap(builder, sources)
    controller = add_controller(builder, scenario, sources, start, replace)
    builder.Connect(controller.q_cmd, station.GetInputPort("arm.position_commanded"))
    if meshcat is not None:
        add_meshcat_overlay(builder, scenario, meshcat, controller, world, model)
    log = add_signal_logs(builder, scenario, station, controller, log_path, world)
    diagram = builder.Build()
    diagram.set_name("craniodrill")
    return TrialDiagram(diagram, station, controller, world, start, log)


def add_meshcat_overlay(builder, scenario, meshcat, controller, world=None, model=None):
    """The controller's groove, spline and plane in Meshcat (``meshcat_overlay``), with
    the ground truth and the specimen's surface where there is a ``world``."""
    planner = scenario.planner
    overlay = builder.AddNamedSystem("meshcat_overlay", MeshcatOverlay(
        meshcat, planner.n, planner.center, planner.diameter, scenario.specimen.burr_radius,
        show_truth=world is not None,
        surface_height=model.surface_height if model is not None else None))
    builder.Connect(controller["fusion"].GetOutputPort("c"), overlay.GetInputPort("c"))
    builder.Connect(controller["z_planner"].GetOutputPort("z_points"),
                    overlay.GetInputPort("z_points"))
    builder.Connect(controller["plane_fit"].GetOutputPort("plane"), overlay.GetInputPort("plane"))
    builder.Connect(controller["spline"].GetOutputPort("tip_trajectory"),
                    overlay.GetInputPort("tip_trajectory"))
    if world is not None:
        builder.Connect(world.specimen.GetOutputPort("completion_true"),
                        overlay.GetInputPort("completion_true"))
    return overlay


def add_signal_logs(builder, scenario, station, controller, log_path, world=None,
                    force=None):
    """The run's signal log (``SIGNAL_LOG``): the controller's signals, and the world's
    ground truth where there is a ``world`` (simulation). ``force``: the force port (the
    world's sensor, or the hardware station's)."""
    if log_path is None or not scenario.simulation.log_lcm:
        return None
    writer = LcmLogWriter(log_path)
    tip = builder.AddNamedSystem("tip_vector", PoseToVector())
    builder.Connect(station.GetOutputPort("arm.tool_pose"), tip.get_input_port())
    fast = {
        "q": station.GetOutputPort("arm.position_measured"),
        "q_cmd": controller.q_cmd,
        "tip": tip.get_output_port(),
        "tip_target": controller["spline"].GetOutputPort("tip_target"),
        "force": force if force is not None else world.force_sensor.GetOutputPort("force"),
        "status": controller["supervisor"].GetOutputPort("status"),
        "ik_status": controller["ik"].GetOutputPort("ik_status"),
    }
    slow = {
        "c": controller["fusion"].GetOutputPort("c"),
        "z_points": controller["z_planner"].GetOutputPort("z_points"),
        # What fusion was given: the image's m points, and the LSTM's K points ahead
        # of the drill index that predicted them (image_force mode).
        "c_image": controller["image_completion"].GetOutputPort("c_image"),
    }
    if world is not None:
        fast["membrane_depth"] = world.specimen.GetOutputPort("membrane_depth")
        slow["c_true"] = world.specimen.GetOutputPort("completion_true")
    if "force_completion" in controller.systems:
        for port in ("c_force", "c_force_valid", "drill_index"):
            slow[port] = controller["force_completion"].GetOutputPort(port)
    if "breakthrough" in controller.systems:  # the points the force showed through
        slow["through"] = controller["breakthrough"].GetOutputPort("through")
    for name, signals, rate in (("signal_logger", fast, FAST_LOG_HZ),
                                ("profile_logger", slow, SLOW_LOG_HZ)):
        logger = builder.AddNamedSystem(
            name, SignalLogger(writer, {k: p.size() for k, p in signals.items()}, rate)
        )
        for key, port in signals.items():
            builder.Connect(port, logger.GetInputPort(key))
    return writer


def run_trial(
    scenario: Scenario,
    out_dir: Path | None = None,
    meshcat: Meshcat | None = None,
    replace: dict[str, System] | None = None,
    tap: Callable[[DiagramBuilder, dict[str, OutputPort]], dict[str, OutputPort]] | None = None,
    on_chunk: Callable[[TrialDiagram, Context], None] | None = None,
) -> dict:
    """Simulates one trial; returns (and writes to ``out_dir/summary.json``) its summary.
    ``replace`` and ``tap`` as in ``build_trial``; ``on_chunk(trial, root_context)`` is
    called after every half second of simulated time (recorders, datasets)."""
    log_path = out_dir / SIGNAL_LOG if out_dir is not None else None
    trial = build_trial(scenario, meshcat=meshcat, replace=replace, log_path=log_path, tap=tap)
    try:
        summary = _simulate(trial, scenario, meshcat is not None, on_chunk)
    finally:
        if trial.log is not None:
            trial.log.close()
        systems = trial.controller.systems if trial.controller is not None else {}
        close = getattr(systems.get("image_completion"), "close", None)
        if close is not None:  # its network's worker process, if it has one
            close()
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def _simulate(
    trial: TrialDiagram, scenario: Scenario, realtime: bool,
    on_chunk: Callable[[TrialDiagram, Context], None] | None = None,
) -> dict:
    simulator = Simulator(trial.diagram)
    if realtime:
        simulator.set_target_realtime_rate(1.0)
    root = simulator.get_context()
    supervisor = trial.controller["supervisor"]
    specimen = trial.world.specimen
    supervisor_context = supervisor.GetMyContextFromRoot(root)
    specimen_context = specimen.GetMyContextFromRoot(root)
    status_port = supervisor.GetOutputPort("status")
    end_time = scenario.simulation.max_time_s
    chunk = 0.5
    start = time.perf_counter()
    simulator.Initialize()
    with tqdm(
        total=end_time, unit="s", disable=not scenario.simulation.progress, file=sys.stderr,
        bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} sim s [{elapsed}<{remaining}{postfix}]",
    ) as bar:
        while root.get_time() < end_time - 1e-9:
            simulator.AdvanceTo(min(end_time, root.get_time() + chunk))
            if on_chunk is not None:
                on_chunk(trial, root)
            status = status_port.Eval(supervisor_context)
            numbers = specimen.summary(specimen_context)
            bar.set_postfix_str(
                f"c>=stop {status[2]:.0%}  cut {numbers['cut_through_fraction']:.0%}  "
                f"membrane {numbers['max_membrane_depth'] * 1e6:.0f} um", refresh=False,
            )
            bar.update(root.get_time() - bar.n)
            if int(status[0]) == DONE:
                break
    wall = time.perf_counter() - start
    status = status_port.Eval(supervisor_context)
    reason = REASONS[int(status[1])]
    stopped_by = {"none": "timeout", "completed": "criterion", "e_stop": "observer"}.get(
        reason, "supervisor"
    )
    drilling_time = float(status[3]) if np.isfinite(status[3]) else float(root.get_time())
    return {
        **ground_truth_summary(scenario, specimen, specimen_context, stopped_by, drilling_time,
                               float(root.get_time()), wall),
        "stop_reason": reason,
        "progress_at_stop": float(status[2]),
        **_perception_timings(trial),
    }


def ground_truth_summary(
    scenario: Scenario, specimen, specimen_context: Context, stopped_by: str,
    drilling_time: float, simulated_time: float, wall_time: float,
) -> dict:
    """The summary's ground-truth part (DESIGN.md keys): the outcome judged from the
    specimen's state as the trial was stopped (``stopped_by``, see ``judge_outcome``)."""
    outcome = specimen.judge_outcome(specimen_context, stopped_by)
    truth = specimen.summary(specimen_context)
    return {
        "outcome": outcome,
        "success": outcome == "success",
        "drilling_time_s": float(drilling_time),
        "wall_time_s": wall_time,
        "realtime_factor": simulated_time / wall_time if wall_time > 0 else float("inf"),
        "cut_through_fraction": truth["cut_through_fraction"],
        "max_membrane_depth_um": truth["max_membrane_depth"] * 1e6,
        "specimen": scenario.specimen.kind,
        "perception_mode": scenario.perception.mode,
        "plane_fit": scenario.planner.plane_fit,
        "seed": scenario.specimen.seed,
        "tilt_deg": scenario.specimen.tilt_deg,
        "simulated_time_s": float(simulated_time),
        "completion_mean": truth["completion_mean"],
        "completion_min": truth["completion_min"],
        "membrane_ruptured": bool(truth["membrane_ruptured"]),
        "note": "simulated: measures the software against its own specimen model",
    }


def _perception_timings(trial: TrialDiagram) -> dict:
    """Median wall time of the networks' updates in this run (``image_completion_ms``,
    ``force_completion_ms``), for the blocks that time themselves."""
    timings = {}
    for name in ("image_completion", "force_completion"):
        seconds = getattr(trial.controller.systems.get(name), "update_seconds", None)
        if seconds:
            timings[f"{name}_ms"] = 1e3 * float(np.median(seconds))
    return timings
