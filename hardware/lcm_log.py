"""An LCM log file writer that flushes as it goes.

Writes the standard LCM event-log format (what ``lcm-logger`` writes and
``lcm-logplayer`` / ``lcm-spy`` / ``lcm.EventLog`` read). Written here rather than with
``lcm.EventLog`` because that one buffers until it is closed, and a run's log must
survive a crash: every ``flush()`` reaches the disk.
"""

from __future__ import annotations

import struct
from pathlib import Path

LCM_SYNC_WORD = 0xEDA1DA01
_HEADER = struct.Struct(">IqqII")  # sync, event number, utime, channel length, data length


class LcmLogWriter:
    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")  # noqa: SIM115 (lives as long as the writer)
        self._event_number = 0

    def write(self, utime: int, channel: str, data: bytes) -> None:
        name = channel.encode()
        self._file.write(_HEADER.pack(LCM_SYNC_WORD, self._event_number, utime, len(name),
                                      len(data)))
        self._file.write(name)
        self._file.write(data)
        self._event_number += 1

    def flush(self) -> None:
        self._file.flush()

    def close(self) -> None:
        if not self._file.closed:
            self._file.close()

    @property
    def closed(self) -> bool:
        return self._file.closed

    def __enter__(self) -> LcmLogWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
