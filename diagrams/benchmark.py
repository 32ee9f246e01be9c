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
  network's call per 20 Hz tick in that trial; ``full_trial_*`` its outcome. With
  ``perception.image_worker`` (the default) the image network runs in its worker process,
  and the peer is the same trial with it in process: ``realtime_factor_full_trial_in_
  process``, ``full_trial_worker_speedup`` (the ratio) and ``full_trial_same_with_worker``
  (outcome and mean completion equal). Skipped, with the reason under
  ``full_trial_skipped``, without both checkpoints in ``models/``.
- ``ik_*`` / ``drake_diffik_*``: see ``craniodrill.diagrams.ik_benchmark``.
- ``hw_*``: the hardware diagram against the LCM emulator, as two processes for
  ``HARDWARE_BENCH_S`` over UDP multicast in a network namespace
  (``craniodrill.hardware.loopback``): ``hw_command_period_jitter_ms_p99`` (|interval -
  5 ms| of the ARM8_COMMAND stream), ``hw_camera_to_command_latency_ms_p95`` (a frame's
  arrival to the first ARM8_COMMAND that carries the IK's plan from it, through the
  controller's chain and the command gate; ``hw_frame_to_estimate_ms_p95``: to the end
  of the image update that reads it; ``hw_frame_lock``: whether the controller's clock
  was locked to the frames; see ``craniodrill.hardware.timing``). Both processes share
  this machine's cores. Measured with the default ``hardware.command_stream: process``
  and again (``hw_diagram_stream_*``) with ``diagram``.
- ``parallel_*``: the sweep executor's speed-up: the same ``PARALLEL_TRIALS`` seeded
  oracle egg trials of ``PARALLEL_TRIAL_S`` simulated seconds through
  ``ablation.run_trials``' process pool of 1 worker, then of 2
  (``parallel_speedup_2_workers`` = wall time with 1 / with 2; ``parallel_same_results``:
  both gave the same outcomes and completions).
- ``figures``: every figure the issues set a number for, one row each (``figure``,
  ``value``, ``target``, ``met``, ``issue``, ``source``: this run, or the shipped model
  card the value was read from, with the command that made it); also written as the
  markdown table ``benchmark.md`` (``figures_table``), which the README shows.
- ``machine``: what it ran on.
"""

from __future__ import annotations

import json
import os
import platform
import tempfile
import time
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
    import copy

    from craniodrill.diagrams.metrics import trial_log_metrics
    from craniodrill.diagrams.trial import SIGNAL_LOG, run_trial

    scenario = copy.deepcopy(scenario)
    scenario.perception.mode = "oracle"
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
    results = {
        "realtime_factor_full_trial": summary["realtime_factor"],
        **_percentiles_ms(seen["force_completion"].update_seconds, "lstm_ms"),
        "full_trial_outcome": summary["outcome"],
        "full_trial_simulated_s": summary["simulated_time_s"],
        "full_trial_wall_s": summary["wall_time_s"],
        "full_trial_image_worker": scenario.perception.image_worker,
    }
    if scenario.perception.image_worker:
        # The peer: the same trial with the image network in this process.
        scenario.perception.image_worker = False
        with tempfile.TemporaryDirectory() as folder:
            peer = run_trial(scenario, out_dir=Path(folder))
        results.update({
            "realtime_factor_full_trial_in_process": peer["realtime_factor"],
            "full_trial_worker_speedup": summary["realtime_factor"] / peer["realtime_factor"],
            "full_trial_same_with_worker": (peer["outcome"], peer["completion_mean"])
            == (summary["outcome"], summary["completion_mean"]),
        })
    return results


HARDWARE_BENCH_S = 20.0  # controller run time of the hardware benchmark, s


def benchmark_hardware(scenario: Scenario) -> dict:
    """The hardware loop between two processes: ``craniodrill sim-driver`` and
    ``craniodrill hardware`` (full system) over UDP multicast in a network namespace."""
    import tempfile

    from craniodrill.hardware.loopback import (
        NAMESPACE_UNAVAILABLE,
        namespace_available,
        namespace_command,
        run_controller_and_emulator,
    )

    if not namespace_available():
        return {"hw_skipped": NAMESPACE_UNAVAILABLE}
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
            f"{prefix}frame_to_estimate_ms_p95": summary.get("frame_to_estimate_ms_p95"),
            f"{prefix}frame_lock": summary.get("frame_lock"),
            f"{prefix}skew_force_s_median": summary.get("skew_force_s_median"),
            f"{prefix}realtime_factor": summary.get("realtime_factor"),
            f"{prefix}command_stream_realtime_priority":
                summary.get("command_stream_realtime_priority"),
        })
    results["hw_setup"] = (f"controller and emulator processes on this machine, "
                           f"{HARDWARE_BENCH_S:.0f} s each, UDP multicast in a network "
                           f"namespace (`{' '.join(namespace_command())}`); hw_*: the "
                           "default command stream (process), "
                           "hw_diagram_stream_*: hardware.command_stream=diagram")
    return results


PARALLEL_TRIALS = 4  # trials of the executor speed-up figure
PARALLEL_TRIAL_S = 120.0  # simulated seconds each (a third of them cutting the shell)


def benchmark_parallel(scenario: Scenario) -> dict:
    """The process pool's speed-up from 1 to 2 workers on the same seeded trials."""
    from craniodrill.diagrams.ablation import run_trials

    tasks = [(scenario.specimen.kind, seed,
              ["perception.mode=oracle", f"simulation.max_time_s={PARALLEL_TRIAL_S}"], None)
             for seed in range(PARALLEL_TRIALS)]
    walls, answers = {}, {}
    for workers in (1, 2):
        start = time.perf_counter()
        results = run_trials(tasks, workers, in_process=False)
        walls[workers] = time.perf_counter() - start
        answers[workers] = [(r["outcome"], r.get("completion_mean"),
                             r.get("max_membrane_depth_um")) for r in results]
    return {
        "parallel_speedup_2_workers": walls[1] / walls[2],
        "parallel_wall_s_1_worker": walls[1],
        "parallel_wall_s_2_workers": walls[2],
        "parallel_same_results": answers[1] == answers[2],
        "parallel_setup": (f"{PARALLEL_TRIALS} oracle {scenario.specimen.kind} trials "
                           f"(seeds 0-{PARALLEL_TRIALS - 1}), {PARALLEL_TRIAL_S:.0f} simulated "
                           "s each, ablation.run_trials' process pool of 1 then 2 workers"),
    }


BENCHMARK = "craniodrill benchmark"
# figure key, target (text), test of the value, issue
TARGETS: tuple[tuple[str, str, object, int], ...] = (
    ("realtime_factor_oracle_trial", ">= 10", lambda v: v >= 10, 3),
    ("ik_solve_ms_median_n1", "<= 0.2", lambda v: v <= 0.2, 3),
    ("ik_solve_ms_median_n5", "<= 1 (default horizon N = 5)", lambda v: v <= 1.0, 3),
    ("oracle_trial_tip_tracking_rms_um", "<= 5", lambda v: v <= 5.0, 3),
    ("oracle_trial_max_axis_angle_deg", "<= 1 (theta_max)", lambda v: v <= 1.0, 3),
    ("oracle_trial_joints_within_limits", "true", lambda v: v is True, 3),
    ("image_net_fps", ">= 100", lambda v: v >= 100, 4),
    ("realtime_factor_full_trial", ">= 5 (10 the goal)", lambda v: v >= 5, 5),
    ("lstm_ms_median", "<= 2", lambda v: v <= 2.0, 5),
    ("hw_command_period_jitter_ms_p99", "<= 2", lambda v: v <= 2.0, 6),
    ("hw_camera_to_command_latency_ms_p95", "<= 40", lambda v: v <= 40.0, 6),
    ("parallel_speedup_2_workers", ">= 1.8", lambda v: v >= 1.8, 7),
)


def _model_card_figures(models_dir: Path) -> list[dict]:
    """The shipped networks' figures, read from their model cards."""
    rows = []
    for kind, bar in (("egg", 70.0), ("mouse", 70.0)):
        path = models_dir / f"force_lstm_{kind}.json"
        if path.is_file():
            card = json.loads(path.read_text())
            value = card.get("force_eval", {}).get("acc_at_0")
            if value is not None:
                rows.append({"figure": f"force_lstm_{kind}_test_acc0_percent", "value": value,
                             "target": f">= {bar:.0f}", "met": value >= bar, "issue": 5,
                             "source": f"{path.name}: " + " && ".join(card.get("reproduce", []))})
    for kind, mape in (("egg", 15.0), ("mouse", 24.0)):
        path = models_dir / f"image_net_{kind}.json"
        if path.is_file():
            card = json.loads(path.read_text())
            # The test split's figures (`evaluate image` writes them) when the card has them,
            # else the validation split's from training.
            split = "test" if card.get("image_eval") else "val"
            metrics = card.get("image_eval") or card.get("val_metrics") or {}
            source = f"{path.name} ({split} split): " + " && ".join(card.get("reproduce", []))
            target_note = "" if split == "test" else " (on the test set)"
            if metrics.get("map") is not None:
                rows.append({"figure": f"image_net_{kind}_{split}_map", "value": metrics["map"],
                             "target": f">= 78{target_note}", "met": metrics["map"] >= 78,
                             "issue": 4, "source": source})
            original = metrics.get("mape", {}).get("original")
            if original is not None:
                rows.append({"figure": f"image_net_{kind}_{split}_mape_percent",
                             "value": original, "target": f"<= {mape:.0f}{target_note}",
                             "met": original <= mape, "issue": 4, "source": source})
    return rows


def gather_figures(results: dict, models_dir: Path | None = None) -> list[dict]:
    """One row per figure with a target: those this run measured (a figure it did not
    measure, ``--only``, is left out) and the model cards'."""
    rows = []
    for key, target, test, issue in TARGETS:
        value = results.get(key)
        if value is None:
            continue
        rows.append({"figure": key, "value": value, "target": target, "met": bool(test(value)),
                     "issue": issue, "source": f"{BENCHMARK} (this run)"})
    if models_dir is None:
        from craniodrill.models import MODELS_DIR

        models_dir = MODELS_DIR
    return rows + _model_card_figures(Path(models_dir))


def figures_table(figures: list[dict], machine_info: dict) -> str:
    """The figures as a markdown table, with the machine."""
    def shown(value) -> str:
        return f"{value:.3g}" if isinstance(value, float) else str(value).lower()

    lines = ["| figure | value | target | met | issue | made by |", "|---|---|---|---|---|---|"]
    lines += [f"| `{row['figure']}` | {shown(row['value'])} | {row['target']} | "
              f"{'yes' if row['met'] else '**no**'} | {row['issue']} | {row['source']} |"
              for row in figures]
    machine_line = ", ".join(f"{key} {value}" for key, value in machine_info.items())
    return "\n".join(lines) + f"\n\nMachine: {machine_line}.\n"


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
    if only in (None, "parallel"):
        results.update(benchmark_parallel(scenario))
    results["figures"] = gather_figures(results)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "benchmark.json").write_text(json.dumps(results, indent=2) + "\n")
    (out_dir / "benchmark.md").write_text(figures_table(results["figures"], results["machine"]))
    return results
