"""Reads a run's LCM signal log (``lcmt_drake_signal`` per channel) back into arrays."""

from __future__ import annotations

from pathlib import Path

import lcm
import numpy as np
from drake import lcmt_drake_signal

from craniodrill.systems.signal_logger import CHANNEL_PREFIX


def read_signal_log(path: str | Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{signal name (lower case): (times (k,) s, values (k, dim))} for every
    ``CRANIODRILL_*`` channel in the log."""
    samples: dict[str, tuple[list[float], list[tuple[float, ...]]]] = {}
    log = lcm.EventLog(str(path), "r")
    try:
        for event in iter(log.read_next_event, None):
            if not event.channel.startswith(CHANNEL_PREFIX):
                continue
            message = lcmt_drake_signal.decode(event.data)
            times, values = samples.setdefault(event.channel[len(CHANNEL_PREFIX):].lower(),
                                               ([], []))
            times.append(message.timestamp * 1e-6)
            values.append(message.val)
    finally:
        log.close()
    return {name: (np.array(t), np.array(v)) for name, (t, v) in samples.items()}


def estimates_against_truth(controller_log: str | Path, truth_log: str | Path) -> dict:
    """A hardware run's completion estimate held against the emulator's ground truth.

    ``controller_log``: the controller's all-channel log (``lcm_all.lcm``: DRILL_STATUS's
    ``c_*`` and ARM8_STATUS, stamped with the wall clock as they arrived);
    ``truth_log``: the emulator's ``truth.lcm`` (``c_true`` on the emulator's clock).
    ARM8_STATUS carries the emulator's clock (``utime``) and its arrival stamp the wall
    clock, which maps one onto the other. Returns ``time`` (k,) on the emulator's clock,
    s, and at each truth sample ``c_true`` (k, n) and the nearest-in-time DRILL_STATUS
    ``c`` (k, n)."""
    from drake import lcmt_iiwa_status

    offsets, status_wall, status_c = [], [], []
    log = lcm.EventLog(str(controller_log), "r")
    try:
        for event in iter(log.read_next_event, None):
            if event.channel.startswith("ARM8_STATUS"):
                utime = lcmt_iiwa_status.decode(event.data).utime
                offsets.append((event.timestamp - utime) * 1e-6)
            elif event.channel.startswith("DRILL_STATUS"):
                message = lcmt_drake_signal.decode(event.data)
                first = message.coord.index("c_000")
                status_wall.append(event.timestamp * 1e-6)
                status_c.append(message.val[first:])
    finally:
        log.close()
    if not offsets or not status_wall:
        raise ValueError(f"{controller_log}: needs ARM8_STATUS and DRILL_STATUS messages")
    times, c_true = read_signal_log(truth_log)["c_true"]
    on_emulator_clock = np.array(status_wall) - float(np.median(offsets))
    nearest = np.abs(on_emulator_clock[None, :] - times[:, None]).argmin(axis=1)
    return {"time": times, "c_true": c_true, "c": np.array(status_c)[nearest]}
