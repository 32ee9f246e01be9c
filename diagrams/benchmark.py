"""``craniodrill benchmark``: speed and accuracy figures, as JSON, with peers measured in
the same run (Drake's own DoDifferentialInverseKinematics for the IK).

Figures (keys of ``benchmark.json``):
- ``realtime_factor_oracle_trial``: simulated / wall time of a full oracle-mode egg trial
  on the default scenario (the whole diagram, logging included); ``oracle_trial_*``: its
  outcome, tip tracking of the servoed arm and largest tool-axis angle, from its log.
- ``realtime_factor_station_alone``: the peer of the trial figure, measured in the same
  run: the simulated station alone (plant, servo, tool pose; the home command held) for
  ``STATION_PEER_S`` simulated seconds. This machine's speed for Drake's plant step
  varies by up to 2x from hour to hour; ``oracle_trial_cost_in_station_steps`` (station
  alone / trial real-time factors: how many times the station's own cost the whole
  trial costs) does not.
- ``realtime_factor_image_trial``: the same trial with ``perception.mode: image`` (the
  camera renders 640×480 frames at 10 Hz and the shipped network reads every one);
  ``camera_ms_per_frame_median`` / ``_p99``: the simulated microscope's render time per
  frame in that trial; ``image_completion_ms_median`` / ``_p99``: the network's update
  (inference, paste-back, progress bar) per frame; ``image_net_fps``: frames per second
  of the deployed network alone on 2 torch threads (``perception.image_net.measure_fps``
  on that trial's last frames); ``image_trial_*`` its outcome. Skipped, with the reason
  under ``image_trial_skipped``, when the egg weights are not in ``models/``.
- ``realtime_factor_full_trial``: the same trial with ``perception.mode: image_force``
  (camera, image network, force LSTM, fusion); ``lstm_ms_median`` / ``_p99``: the force
  network's call per 20 Hz tick in that trial; ``full_trial_*`` its outcome. Skipped,
  with the reason under ``full_trial_skipped``, without both checkpoints in ``models/``.
- ``ik_*`` / ``drake_diffik_*``: see ``craniodrill.diagrams.ik_benchmark``.
- ``hw_*``: the hardware diagram against the LCM emulator, as two processes for
  ``HARDWARE_BENCH_S`` over UDP multicast in a network namespace
  (``craniodrill.hardware.loopback``): ``hw_command_period_jitter_ms_p99`` (|interval -
  5 ms| of the ARM8_COMMAND stream), ``hw_camera_to_command_latency_ms_p95`` (a frame's
  arrival to the first command after the IK solve that follows its image update; see
  ``craniodrill.hardware.timing``). Both processes share this machine's cores. Measured
  with the default ``hardware.command_stream: process`` and again
  (``hw_diagram_stream_*``) with ``diagram``.
- ``machine``: what it ran on.
"""

from __future__ import annotations

import json
import os
import platform
import tempfile
from pathlib import Path

from craniodrill.diagrams.scenario import Scenario


def machine() -> dict:
    return {
        "cpu_count": os.cpu_count(),
        "affinity_cpus": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "processor": platform.processor() or platform.machine(),
        "python": platform.python_version(),
    }


STATION_PEER_S = 30.0  # simulated seconds of the station-alone peer


def benchmark_station_alone(scenario: Scenario) -> float:
    """Real-time factor of the simulated station alone, home command held."""
    import time

    from pydrake.systems.analysis import Simulator

    from craniodrill.diagrams.station import home_posture, make_station

    station = make_station(scenario)
    simulator = Simulator(station)
    context = simulator.get_mutable_context()
    station.GetInputPort("arm.position_commanded").FixValue(context, home_posture(scenario))
    # The tool pose is evaluated every step in a trial (the specimen reads it).
    tool_pose = station.GetOutputPort("arm.tool_pose")
    simulator.Initialize()
    start = time.perf_counter()
    step = scenario.simulation.time_step
    for k in range(1, round(STATION_PEER_S / step) + 1):
        simulator.AdvanceTo(k * step)
        tool_pose.Eval(context)
    return STATION_PEER_S / (time.perf_counter() - start)


def benchmark_oracle_trial(scenario: Scenario) -> dict:
    from craniodrill.diagrams.metrics import trial_log_metrics
    from craniodrill.diagrams.trial import SIGNAL_LOG, run_trial

    scenario.simulation.progress = False
    with tempfile.TemporaryDirectory() as folder:
        summary = run_trial(scenario, out_dir=Path(folder))
        metrics = trial_log_metrics(
            Path(folder) / SIGNAL_LOG, time_step=scenario.simulation.time_step
        )
    station_alone = benchmark_station_alone(scenario)
    return {
        "realtime_factor_oracle_trial": summary["realtime_factor"],
        "realtime_factor_station_alone": station_alone,
        "oracle_trial_cost_in_station_steps": station_alone / summary["realtime_factor"],
        **{f"oracle_trial_{key}": value for key, value in metrics.items()},
        "oracle_trial_outcome": summary["outcome"],
        "oracle_trial_simulated_s": summary["simulated_time_s"],
        "oracle_trial_wall_s": summary["wall_time_s"],
    }


def _percentiles_ms(seconds: list[float], prefix: str) -> dict:
    import numpy as np

    if not seconds:
        return {f"{prefix}_median": None, f"{prefix}_p99": None}
    values = 1e3 * np.asarray(seconds)
    return {
        f"{prefix}_median": float(np.median(values)),
        f"{prefix}_p99": float(np.percentile(values, 99)),
    }


def benchmark_image_trial(scenario: Scenario) -> dict:
    import copy

    from craniodrill.diagrams.controller import image_weights_path
    from craniodrill.diagrams.trial import run_trial

    scenario = copy.deepcopy(scenario)
    scenario.perception.mode = "image"
    scenario.simulation.progress = False
    weights = image_weights_path(scenario)
    if not weights.is_file():
        return {"image_trial_skipped": f"no checkpoint at {weights}"}
    seen: dict = {}

    def keep_systems(trial, root) -> None:
        seen["camera"] = trial.world.camera
        seen["image_completion"] = trial.controller["image_completion"]
        seen["frame"] = trial.world.camera.frame(trial.world.camera.GetMyContextFromRoot(root))

    with tempfile.TemporaryDirectory() as folder:  # logging included, as for the oracle
        summary = run_trial(scenario, out_dir=Path(folder), on_chunk=keep_systems)
    camera, image_completion = seen["camera"], seen["image_completion"]
    from craniodrill.perception.image_net import measure_fps
    from craniodrill.perception.image_training import load_image_net

    model = load_image_net(weights, fuse=True)
    fps = measure_fps(model, [seen["frame"].rgb], threads=2, repeats=100, warmup=10)
    return {
        "realtime_factor_image_trial": summary["realtime_factor"],
        **_percentiles_ms(camera.render_seconds, "camera_ms_per_frame"),
        "camera_frames": len(camera.render_seconds),
        "camera_frame_size": [camera.model.width, camera.model.height],
        **_percentiles_ms(image_completion.update_seconds, "image_completion_ms"),
        "image_net_fps": fps["fps"],
        "image_trial_outcome": summary["outcome"],
        "image_trial_simulated_s": summary["simulated_time_s"],
        "image_trial_wall_s": summary["wall_time_s"],
        "image_trial_weights": str(weights),
    }


def benchmark_full_trial(scenario: Scenario) -> dict:
    import copy

    from craniodrill.diagrams.controller import force_weights_path, image_weights_path
    from craniodrill.diagrams.trial import run_trial

    scenario = copy.deepcopy(scenario)
    scenario.perception.mode = "image_force"
    scenario.simulation.progress = False
    for weights in (image_weights_path(scenario), force_weights_path(scenario)):
        if not weights.is_file():
            return {"full_trial_skipped": f"no checkpoint at {weights}"}
    seen: dict = {}

    def keep_systems(trial, root) -> None:
        seen["force_completion"] = trial.controller["force_completion"]

    with tempfile.TemporaryDirectory() as folder:
        summary = run_trial(scenario, out_dir=Path(folder), on_chunk=keep_systems)
    return {
        "realtime_factor_full_trial": summary["realtime_factor"],
        **_percentiles_ms(seen["force_completion"].update_seconds, "lstm_ms"),
        "full_trial_outcome": summary["outcome"],
        "full_trial_simulated_s": summary["simulated_time_s"],
        "full_trial_wall_s": summary["wall_time_s"],
    }


HARDWARE_BENCH_S = 20.0  # controller run time of the hardware benchmark, s


def benchmark_hardware(scenario: Scenario) -> dict:
    """The hardware loop between two processes: ``craniodrill sim-driver`` and
    ``craniodrill hardware`` (full system) over UDP multicast in a network namespace."""
    import tempfile

    from craniodrill.hardware.loopback import namespace_available, run_controller_and_emulator

    if not namespace_available():
        return {"hw_skipped": "cannot make a network namespace here (`unshare -rn` failed)"}
    results = {}
    for stream, prefix in (("process", "hw_"), ("diagram", "hw_diagram_stream_")):
        with tempfile.TemporaryDirectory() as folder:
            run = run_controller_and_emulator(
                Path(folder), HARDWARE_BENCH_S,
                [f"specimen.kind={scenario.specimen.kind}", "perception.mode=image_force",
                 f"hardware.command_stream={stream}"])
            if run.controller is None:
                results[f"{prefix}skipped"] = ("the hardware run wrote no summary: "
                                               + run.logs()[-300:])
                continue
        summary = run.controller
        results.update({
            f"{prefix}command_period_jitter_ms_p99": summary.get("command_period_jitter_ms_p99"),
            f"{prefix}command_period_jitter_ms_max": summary.get("command_period_jitter_ms_max"),
            f"{prefix}camera_to_command_latency_ms_p50":
                summary.get("camera_to_command_latency_ms_p50"),
            f"{prefix}camera_to_command_latency_ms_p95":
                summary.get("camera_to_command_latency_ms_p95"),
            f"{prefix}camera_to_command_samples": summary.get("camera_to_command_samples"),
            f"{prefix}skew_force_s_median": summary.get("skew_force_s_median"),
            f"{prefix}realtime_factor": summary.get("realtime_factor"),
        })
    results["hw_setup"] = (f"controller and emulator processes on this machine, "
                           f"{HARDWARE_BENCH_S:.0f} s each, UDP multicast in a network "
                           "namespace; hw_*: the default command stream (process), "
                           "hw_diagram_stream_*: hardware.command_stream=diagram")
    return results


def run_benchmark(scenario: Scenario, out_dir: Path, only: str | None = None) -> dict:
    from craniodrill.diagrams.ik_benchmark import benchmark_ik

    results: dict = {"machine": machine()}
    if only in (None, "trial"):
        results.update(benchmark_oracle_trial(scenario))
    if only in (None, "image"):
        results.update(benchmark_image_trial(scenario))
    if only in (None, "full"):
        results.update(benchmark_full_trial(scenario))
    if only in (None, "ik"):
        results.update(benchmark_ik())
    if only in (None, "hardware"):
        results.update(benchmark_hardware(scenario))
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "benchmark.json").write_text(json.dumps(results, indent=2) + "\n")
    return results
