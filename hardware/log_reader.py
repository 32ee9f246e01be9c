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
