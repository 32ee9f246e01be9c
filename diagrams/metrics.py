"""Figures computed from a run's signal log (``signals.lcm``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from craniodrill.diagrams.workcell import arm_joint_limits, make_arm_plant
from craniodrill.hardware.log_reader import read_signal_log
from craniodrill.systems.supervisor import DRILLING

SETTLE_SAMPLES = 15  # the first half second at 30 Hz: the servo settles onto the path


def target_at_sample_times(
    times: np.ndarray, target: np.ndarray, time_step: float | None
) -> np.ndarray:
    """The target at the times the measurements logged at ``times`` stand for.

    A discrete plant's update at t_n stores its state at t_n + h, which then holds until
    the next step: a measurement logged at t is the plant's sample at t_s = ceil(t/h) h.
    Tracking compares it with the target at t_s, linearly interpolated between the log's
    samples (the circle bends by < 0.1 um over one 33 ms log interval). ``time_step``
    None or 0 (hardware: measurements are stamped when taken) keeps the log times."""
    if not time_step:
        return target
    # The nudge keeps a log time that falls on a step (rounded to the log's us) on it.
    sample_times = np.ceil(times / time_step - 1e-6) * time_step
    return np.column_stack(
        [np.interp(sample_times, times, target[:, j]) for j in range(target.shape[1])]
    )


def trial_log_metrics(path: str | Path, time_step: float | None = None) -> dict:
    """Tip tracking (measured tip vs the spline's target while drilling, on the plant's
    samples when ``time_step`` is the simulated plant's, see ``target_at_sample_times``),
    the largest tool-axis angle, and whether joints stayed within their limits at every
    sample."""
    log = read_signal_log(path)
    _, tip = log["tip"]
    target_times, target = log["tip_target"]
    target = target_at_sample_times(np.asarray(target_times), target[:, :3], time_step)
    _, status = log["status"]
    drilling = status[:, 0] == DRILLING
    drilling[:SETTLE_SAMPLES] = False
    error = np.linalg.norm(tip[drilling, :3] - target[drilling], axis=1)
    limits = arm_joint_limits(make_arm_plant())
    _, q = log["q"]
    within = bool(np.all(q >= limits.lower) and np.all(q <= limits.upper))
    return {
        "tip_tracking_rms_um": float(np.sqrt(np.mean(error**2)) * 1e6) if error.size else None,
        "tip_tracking_max_um": float(error.max() * 1e6) if error.size else None,
        "max_axis_angle_deg": float(np.degrees(tip[:, 3].max())),
        "joints_within_limits": within,
    }
