"""The hardware run's log of every LCM channel, written as messages arrive.

On a UDP multicast URL (the lab, or the emulator in another process) the log is
``lcm-logger``'s, the lcm package's own logger: every channel, flushed every 100 ms, so a
crash keeps what happened (``lcm_all.lcm``). CAMERA frames are the bulk (30 JPEGs a
second): with ``log_camera_every`` > 1 lcm-logger leaves CAMERA out and one frame in that
many goes to ``camera.lcm`` from this process instead.

In-process (``memq://``: tests, the emulator in the same process) no other process can
listen, so this process writes ``lcm_all.lcm`` itself, one subscription per channel of the
lab's diagram. pydrake keeps one message per subscription between two handles, so there
a burst of one channel can thin out; lcm-logger has no such limit.
"""

from __future__ import annotations

import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

from pydrake.lcm import DrakeLcmInterface

from craniodrill.hardware.lcm_log import LcmLogWriter

ALL_CHANNELS_LOG = "lcm_all.lcm"
CAMERA_LOG = "camera.lcm"
SCENARIO_FILE = "scenario.yaml"  # the scenario a hardware run ran (for `replay`)


def _interrupt_when_parent_dies() -> None:
    """In the logger's process before exec: SIGINT (lcm-logger's clean stop, log flushed)
    when the controller dies however it dies, so that no logger outlives its run (one did
    once, writing on into a deleted folder). Linux's PR_SET_PDEATHSIG, which fires when
    the thread that started the logger ends: runs build their log on the main thread.
    SIGINT back to its default first: a process started in the background of a
    non-interactive shell inherits it ignored. Elsewhere nothing."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    if sys.platform.startswith("linux"):
        import ctypes

        pr_set_pdeathsig = 1
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(pr_set_pdeathsig, int(signal.SIGINT))


def lcm_logger_executable() -> str | None:
    """The lcm package's own ``lcm-logger`` binary; only where that package has none,
    the one beside this Python or on PATH. The console script beside this Python is a
    Python wrapper that runs the binary as its child, so a signal to it (our stop, or
    the parent-death signal) would not reach the logger itself cleanly (the wrapper
    answers SIGINT by killing it)."""
    try:
        import lcm

        binary = Path(lcm.LCM_BIN_DIR) / "lcm-logger"
        if binary.is_file():
            return str(binary)
    except (ImportError, AttributeError):
        pass
    beside = Path(sys.executable).with_name("lcm-logger")
    return str(beside) if beside.is_file() else shutil.which("lcm-logger")


class ChannelLog:
    """``clock``: the stamp (s) a message gets when this process records it; the wall
    clock by default (a replay passes its simulated clock on the original's wall
    clock)."""

    def __init__(self, lcm: DrakeLcmInterface, out_dir: Path, channels: tuple[str, ...],
                 camera_channel: str, camera_every: int,
                 clock: Callable[[], float] = time.time):
        self._clock = clock
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        self.path = out_dir / ALL_CHANNELS_LOG
        self.camera_path: Path | None = None
        self._logger: subprocess.Popen | None = None
        self._writers: list[LcmLogWriter] = []
        camera_every = max(1, int(camera_every))
        url = lcm.get_lcm_url()
        executable = lcm_logger_executable()
        if url.startswith("udpm://") and executable is not None:
            # LCM anchors the pattern; the look-ahead leaves out exactly the camera channel.
            pattern = ".*" if camera_every == 1 else f"(?!{camera_channel}$).*"
            self._logger = subprocess.Popen(
                [executable, "--quiet", "--force", "--flush-interval=100",
                 f"--lcm-url={url}", f"--channel={pattern}", str(self.path)],
                stdin=subprocess.DEVNULL, preexec_fn=_interrupt_when_parent_dies,
            )
            if camera_every > 1:
                self.camera_path = out_dir / CAMERA_LOG
                self._subscribe(lcm, (camera_channel,), camera_channel, camera_every,
                                LcmLogWriter(self.camera_path))
        else:
            self._subscribe(lcm, channels, camera_channel, camera_every,
                            LcmLogWriter(self.path))

    def _subscribe(self, lcm, channels, camera_channel, camera_every, writer) -> None:
        self._writers.append(writer)
        camera_frames = [0]

        def recorder(channel: str):
            def record(data: bytes) -> None:
                if writer.closed:
                    return
                if channel == camera_channel:
                    camera_frames[0] += 1
                    if (camera_frames[0] - 1) % camera_every:
                        return
                writer.write(int(round(self._clock() * 1e6)), channel, data)

            return record

        for channel in channels:
            lcm.Subscribe(channel, recorder(channel))

    def flush(self) -> None:
        for writer in self._writers:
            writer.flush()

    def close(self) -> None:
        for writer in self._writers:
            writer.close()
        if self._logger is not None and self._logger.poll() is None:
            time.sleep(0.2)  # let lcm-logger take the last messages
            self._logger.send_signal(signal.SIGINT)
            try:
                self._logger.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self._logger.kill()
