"""The progress bar's calibration against the specimen's continuous truth.

``perception.bar_calibration`` fits a monotone table from the image network's bar
readings to completion. ``craniodrill train image`` fits it on the dataset's validation
frames against the masks' completion, which is quantised to quarters (the paper's 6-class
annotation): a point at true completion 0.5-0.7 is "50 %" there, and the network, trained
on the smoothed quarters, reads such a groove at 0.73 (egg seed 2, under oracle control).
Here the same table is fitted on closed-loop trials instead, against the continuous
ground truth at the bar points (``specimen.completion_true``), which is what the planner's
damper and the stop rule act on.

The trials run under oracle control with the camera on (``perception.camera_in_oracle``)
so that the progression does not depend on the table being fitted; every
``frame_period_s`` the recorder takes the camera's frame, the network's raw readings
(``ImageCompletion.raw_reading``) and the truth at the m bar points; points the network
marks as drill, or within ``perception.image_occlusion_radius`` of the tip, are left out
as the block leaves them out. Seeds 3000+ (no dataset, sweep or evaluation uses them).

The oracle stops at 80 % of the points at 0.85, so few points go through: the table's top
then rests on few pairs (measured on egg: it ends at 0.94), and ``overrides`` (e.g. a
later stop) let the trials go further.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

FIRST_SEED = 3000


def record_calibration_pairs(
    kind: str, seed: int, weights: str, frame_period_s: float, max_time_s: float,
    overrides: tuple[str, ...] = (),
) -> dict:
    """One oracle trial of specimen ``seed``: {"reading", "truth"} (equal 1-D arrays) and
    the trial's outcome (a picklable entry point for process pools)."""
    from craniodrill.diagrams.controller import make_image_completion
    from craniodrill.diagrams.scenario import load_scenario
    from craniodrill.diagrams.sweep import seeded_overrides
    from craniodrill.diagrams.trial import run_trial
    from craniodrill.systems.oracle_completion import occluded, progress_bar_indices

    base = [*seeded_overrides(kind, seed), f"simulation.max_time_s={max_time_s}",
            "simulation.progress=false", "simulation.log_lcm=false",
            "perception.image_threads=1", f"perception.image_weights={weights}", *overrides]
    scenario = load_scenario(overrides=[*base, "perception.mode=oracle",
                                        "perception.camera_in_oracle=true"])
    reader = make_image_completion(load_scenario(overrides=[*base, "perception.mode=image"]),
                                   worker=False)
    planner = scenario.planner
    bar_index = progress_bar_indices(planner.n, planner.m)
    bar_xy = reader.bar_xy
    radius = scenario.perception.image_occlusion_radius
    readings, truths = [], []
    next_frame = [frame_period_s]

    def take(trial, root) -> None:
        now = root.get_time()
        if now + 1e-9 < next_frame[0]:
            return
        next_frame[0] += frame_period_s
        camera, specimen = trial.world.camera, trial.world.specimen
        frame = camera.GetOutputPort("rgb_image").Eval(camera.GetMyContextFromRoot(root))
        if not frame.any():
            return
        truth = specimen.GetOutputPort("completion_true").Eval(
            specimen.GetMyContextFromRoot(root))[bar_index]
        tip = trial.station.GetOutputPort("arm.tool_pose").Eval(
            trial.station.GetMyContextFromRoot(root)).translation()
        reading, covered = reader.raw_reading(frame)
        visible = ~covered & ~occluded(bar_xy, tip[:2], radius)
        readings.append(reading[visible])
        truths.append(truth[visible])

    summary = run_trial(scenario, on_chunk=take)
    return {"seed": seed, "outcome": summary["outcome"],
            "reading": np.concatenate(readings) if readings else np.zeros(0),
            "truth": np.concatenate(truths) if truths else np.zeros(0)}


def calibrate_on_trials(
    weights: Path, kind: str, trials: int = 4, first_seed: int = FIRST_SEED,
    frame_period_s: float = 2.0, max_time_s: float = 600.0, workers: int = 2,
    progress: bool = True, overrides: tuple[str, ...] = (),
) -> dict:
    """Fits the bar calibration of the image checkpoint ``weights`` on ``trials`` oracle
    trials against the continuous truth (module docstring) and stores it in the
    checkpoint (``bar_calibration``, with ``"truth": "continuous"``); returns the table."""
    from craniodrill.diagrams.dataset import run_trial_jobs
    from craniodrill.perception.bar_calibration import apply_bar_calibration, fit_bar_calibration
    from craniodrill.perception.image_training import store_bar_calibration

    if kind not in ("egg", "mouse"):
        raise ValueError(f"calibrate: --kind must be egg or mouse, got {kind!r}")
    if trials < 1:
        raise ValueError(f"calibrate: --trials must be at least 1, got {trials}")
    if not frame_period_s > 0:
        raise ValueError(f"calibrate: --frame-period must be positive, got {frame_period_s}")
    jobs = [(kind, first_seed + t, str(weights), frame_period_s, max_time_s, tuple(overrides))
            for t in range(trials)]
    results = run_trial_jobs(record_calibration_pairs, jobs, workers,
                             f"calibration trials {kind}", progress)
    readings = np.concatenate([r["reading"] for r in results])
    truths = np.concatenate([r["truth"] for r in results])
    if readings.size == 0:
        raise ValueError(f"calibrate: no visible bar point in {trials} trial(s)")
    table = fit_bar_calibration(readings, truths)
    calibrated = apply_bar_calibration(readings, table)
    table.update({
        "truth": "continuous",
        "trials": [{"seed": r["seed"], "outcome": r["outcome"]} for r in results],
        "frame_period_s": frame_period_s,
        "overrides": list(overrides),
        "n_pairs": int(readings.size),
        "mae_before": float(np.mean(np.abs(readings - truths))),
        "mae_after": float(np.mean(np.abs(calibrated - truths))),
    })
    store_bar_calibration(weights, table)
    return table
