"""Figures computed from a run's signal log (``signals.lcm``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from craniodrill.diagrams.workcell import arm_joint_limits, make_arm_plant
from craniodrill.hardware.log_reader import read_signal_log
from craniodrill.systems.supervisor import DRILLING

SETTLE_SAMPLES = 15  # the first half second at 30 Hz: the servo settles onto the path


def trial_log_metrics(path: str | Path) -> dict:
    """Tip tracking (measured tip vs the spline's target while drilling), the largest
    tool-axis angle, and whether joints stayed within their limits at every sample."""
    log = read_signal_log(path)
    _, tip = log["tip"]
    _, target = log["tip_target"]
    _, status = log["status"]
    drilling = status[:, 0] == DRILLING
    drilling[:SETTLE_SAMPLES] = False
    error = np.linalg.norm(tip[drilling, :3] - target[drilling, :3], axis=1)
    limits = arm_joint_limits(make_arm_plant())
    _, q = log["q"]
    within = bool(np.all(q >= limits.lower) and np.all(q <= limits.upper))
    return {
        "tip_tracking_rms_um": float(np.sqrt(np.mean(error**2)) * 1e6) if error.size else None,
        "tip_tracking_max_um": float(error.max() * 1e6) if error.size else None,
        "max_axis_angle_deg": float(np.degrees(tip[:, 3].max())),
        "joints_within_limits": within,
    }
