"""Wall-clock timing of the hardware loop, for the summary and ``craniodrill benchmark``.

- Command period jitter: how far apart (wall clock) consecutive ``ARM8_COMMAND`` publish
  events are, against the command period.
- Camera-to-command latency: from a frame's arrival at the station to the first command
  published after the first IK solve that follows the image update that read it (the
  frame the image block reads is the latest one to have arrived).
"""

from __future__ import annotations

import time

import numpy as np
from pydrake.systems.framework import EventStatus, LeafSystem


class TimingProbe(LeafSystem):
    """Records the wall times of frame arrivals, image updates, IK solves and command
    publishes.

    .. pydrake_system::

        name: timing_probe
        input_ports:
        - frame_time
        - q_cmd_ik

    ``image_updates`` is a callable returning how many network updates the image block has
    made so far (its ``update_seconds`` list's length). ``command_times``: the list a
    ``CommandStreamer`` appends its publish times to, where one sends the commands.
    """

    def __init__(self, num_joints: int, command_period: float, image_updates,
                 command_times: list[float] | None = None):
        super().__init__()
        self._frame_time = self.DeclareVectorInputPort("frame_time", 1)
        self._q_cmd = self.DeclareVectorInputPort("q_cmd_ik", num_joints)
        self._image_updates = image_updates
        self.command_period = command_period
        self.arrivals: list[float] = []  # wall time of each new frame
        self.image_done: list[tuple[float, float]] = []  # (wall, arrival of the frame read)
        self.ik_done: list[float] = []
        # Publish times of the commands: the streamer's own (real time), or this
        # system's periodic event, which falls in the same step as the diagram's publisher.
        self.commands: list[float] = command_times if command_times is not None else []
        self._own_commands = command_times is None
        self._last_frame = np.nan
        self._last_updates = 0
        self._last_q: np.ndarray | None = None
        self.DeclarePerStepPublishEvent(self._watch)
        if self._own_commands:
            self.DeclarePeriodicPublishEvent(command_period, 0.0, self._command)

    def _watch(self, context) -> EventStatus:
        now = time.perf_counter()
        frame = self._frame_time.Eval(context)[0]
        if np.isfinite(frame) and frame != self._last_frame:
            self._last_frame = frame
            self.arrivals.append(now)
        updates = self._image_updates()
        if updates > self._last_updates and self.arrivals:
            self.image_done.append((now, self.arrivals[-1]))
        self._last_updates = updates
        q = self._q_cmd.Eval(context)
        if self._last_q is None or not np.array_equal(q, self._last_q):
            self.ik_done.append(now)
            self._last_q = q.copy()
        return EventStatus.Succeeded()

    def _command(self, context) -> EventStatus:
        self.commands.append(time.perf_counter())
        return EventStatus.Succeeded()


def loop_timing(probe: TimingProbe, skip_s: float = 2.0) -> dict:
    """The summary's timing figures (ms), leaving out the first ``skip_s`` (start-up)."""
    commands = np.asarray(list(probe.commands))
    if len(commands) < 3:
        return {}
    start = commands[0] + skip_s
    steady = commands[commands >= start]
    result = {}
    if len(steady) > 2:
        jitter = np.abs(np.diff(steady) - probe.command_period) * 1e3
        result["command_period_jitter_ms_p99"] = float(np.percentile(jitter, 99))
        result["command_period_jitter_ms_max"] = float(jitter.max())
    ik = np.asarray(probe.ik_done)
    latencies = []
    for done, arrival in probe.image_done:
        if arrival < start:
            continue
        after = ik[ik > done]
        if not len(after):
            break
        sent = commands[commands >= after[0]]
        if not len(sent):
            break
        latencies.append((sent[0] - arrival) * 1e3)
    if latencies:
        result["camera_to_command_latency_ms_p50"] = float(np.percentile(latencies, 50))
        result["camera_to_command_latency_ms_p95"] = float(np.percentile(latencies, 95))
        result["camera_to_command_samples"] = len(latencies)
    return result
