"""Wall-clock timing of the hardware loop, for the summary and ``craniodrill benchmark``.

- Command period jitter: how far apart (wall clock) consecutive ``ARM8_COMMAND`` publish
  events are, against the command period.
- Camera-to-command latency: from a frame's arrival at the station to the first
  ``ARM8_COMMAND`` that carries the IK's plan from it. The image update reads the latest
  frame to have arrived; its estimate then passes the controller's periodic chain
  (fusion, z_planner, spline, ik; ``Controller.chain``), the station's command gate, and
  the command publish (the diagram's, or the hand-off to the stream process and that
  process's next message). Each stage takes it at its first tick that sees the one
  before's update: in one step Drake applies the unrestricted updates (image_completion,
  spline) first, and the discrete ones (fusion, z_planner, ik, the gate) then see them;
  the discrete updates of one step all read the state from before it; a publish at t sees
  the updates made before t. The probe follows the chain on the simulated clock by the
  stages' periods, offsets and kinds, and takes the wall time at which the publish it
  reaches ran.
- Frame to estimate: from a frame's arrival to the end of the image update that reads it.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence

import numpy as np
from pydrake.systems.framework import EventStatus, LeafSystem


def next_tick(t: float, period: float, offset: float, at_t: bool = False) -> float:
    """The first time offset + k * period (k >= 0) after ``t`` (or at it, with
    ``at_t``), s; a tick within 1e-9 periods of ``t`` counts as at ``t``."""
    k = math.floor((t - offset) / period + 1e-9)
    if not (at_t and abs(offset + k * period - t) <= 1e-9 * period):
        k += 1
    return offset + max(k, 0) * period


def chain_tick(t: float, chain: Sequence[tuple[str, float, float, str]],
               source_kind: str = "unrestricted") -> float:
    """The time of the last stage's tick that first sees an update made at ``t`` (of
    ``source_kind``) through ``chain`` ((name, period s, offset s, "discrete" or
    "unrestricted") in order), s."""
    kind = source_kind
    for _, period, offset, stage_kind in chain:
        t = next_tick(t, period, offset,
                      at_t=kind == "unrestricted" and stage_kind == "discrete")
        kind = stage_kind
    return t


class TimingProbe(LeafSystem):
    """Records the wall times of frame arrivals, image updates and the command publishes
    (the diagram's steps at each command period, and, with a stream process, its own).

    .. pydrake_system::

        name: timing_probe
        input_ports:
        - frame_time

    ``image_updates`` is a callable returning how many network updates the image block has
    made so far (its ``update_seconds`` list's length). ``chain``: the periodic stages
    from the image estimate to the command, (name, period s, offset s, kind) in order: the
    controller's (the IK among them), then the station's command gate (``chain_tick``);
    the command publishes (or hand-offs) every ``command_period`` from t = 0.
    ``command_times``: the list a ``CommandStreamer`` appends its publish times to, where
    one sends the commands.
    """

    def __init__(self, command_period: float, image_updates,
                 chain: Sequence[tuple[str, float, float, str]],
                 command_times: list[float] | None = None):
        super().__init__()
        self._frame_time = self.DeclareVectorInputPort("frame_time", 1)
        self._image_updates = image_updates
        self.chain = tuple(chain)
        self.command_period = command_period
        self.arrivals: list[float] = []  # wall time of each new frame
        # (wall, arrival of the frame read, simulated time of the update)
        self.image_done: list[tuple[float, float, float]] = []
        # Command publish k (at k * command_period) -> the wall time it ran (the end of
        # the step that reached it, with this system's per-step publish).
        self.publish_steps: dict[int, float] = {}
        # Publish times of the commands: the streamer's own (real time), or this
        # system's periodic event, which falls in the same step as the diagram's publisher.
        self.commands: list[float] = command_times if command_times is not None else []
        self.own_commands = command_times is None
        self._last_frame = np.nan
        self._last_updates = 0
        self._step_time: float | None = None  # the context time at the previous call
        self.DeclarePerStepPublishEvent(self._watch)
        if self.own_commands:
            self.DeclarePeriodicPublishEvent(command_period, 0.0, self._command)

    def publish_index(self, t_update: float) -> int:
        """k of the first command publish that carries what an image update at
        ``t_update`` led to."""
        t = chain_tick(t_update, self.chain)
        return round(next_tick(t, self.command_period, 0.0) / self.command_period)

    def _watch(self, context) -> EventStatus:
        # A per-step publish ends each step (and Initialize): its context is at the step's
        # end time, and the updates it sees were made at the step's start, the previous
        # call's time, in real time just before this call.
        now = time.perf_counter()
        t, self._step_time = self._step_time, context.get_time()
        k = round(self._step_time / self.command_period)
        if abs(k * self.command_period - self._step_time) < 1e-9 * self.command_period:
            self.publish_steps.setdefault(k, now)
        if t is None:
            return EventStatus.Succeeded()
        # An image update in this step read the frame held before it: count it first.
        updates = self._image_updates()
        if updates > self._last_updates and self.arrivals:
            self.image_done.append((now, self.arrivals[-1], t))
        self._last_updates = updates
        frame = self._frame_time.Eval(context)[0]
        if np.isfinite(frame) and frame != self._last_frame:
            self._last_frame = frame
            self.arrivals.append(now)
        return EventStatus.Succeeded()

    def _command(self, context) -> EventStatus:
        self.commands.append(time.perf_counter())
        return EventStatus.Succeeded()


def _command_sent(probe: TimingProbe, t_update: float, commands: np.ndarray) -> float | None:
    """The wall time the first command carrying an image update's result left, or None
    (the run ended first)."""
    handed = probe.publish_steps.get(probe.publish_index(t_update))
    if handed is None or probe.own_commands:  # the diagram's publish is the message
        return handed
    sent = commands[commands >= handed]  # the stream process's next message
    return float(sent[0]) if len(sent) else None


def loop_events(probe: TimingProbe) -> dict:
    """The probe's raw wall times (``time.perf_counter``, s), for ``timing.json``: frame
    arrivals; image updates as [wall, arrival of the frame read, simulated time, the wall
    time the first command carrying it left or null]; the chain; command publishes."""
    commands = np.asarray(list(probe.commands))
    updates = [[done, arrival, t, _command_sent(probe, t, commands)]
               for done, arrival, t in probe.image_done]
    return {"arrivals": list(probe.arrivals), "image_updates": updates,
            "chain": [list(stage) for stage in probe.chain],
            "command_period": probe.command_period, "commands": commands.tolist()}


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
    latencies, to_estimate = [], []
    for done, arrival, t_update in probe.image_done:
        if arrival < start:
            continue
        to_estimate.append((done - arrival) * 1e3)
        sent = _command_sent(probe, t_update, commands)
        if sent is None:
            break
        latencies.append((sent - arrival) * 1e3)
    if to_estimate:
        result["frame_to_estimate_ms_p50"] = float(np.percentile(to_estimate, 50))
        result["frame_to_estimate_ms_p95"] = float(np.percentile(to_estimate, 95))
    if latencies:
        result["camera_to_command_latency_ms_p50"] = float(np.percentile(latencies, 50))
        result["camera_to_command_latency_ms_p95"] = float(np.percentile(latencies, 95))
        result["camera_to_command_samples"] = len(latencies)
    return result


def frame_phase(arrivals: Sequence[float], period: float) -> tuple[float, float]:
    """The arrivals' common phase modulo ``period`` (their circular mean), s in
    [0, period), and their circular spread about it (RMS of the wrapped deviations), s."""
    angles = 2.0 * np.pi * np.mod(np.asarray(arrivals, dtype=float), period) / period
    mean = math.atan2(float(np.mean(np.sin(angles))), float(np.mean(np.cos(angles))))
    deviation = np.angle(np.exp(1j * (angles - mean)))
    spread = float(np.sqrt(np.mean(deviation**2))) * period / (2.0 * np.pi)
    return (mean * period / (2.0 * np.pi)) % period, spread


def collect_arrivals(lcm, channel: str, duration_s: float) -> list[float]:
    """Wall times (``time.perf_counter``) at which messages on ``channel`` arrive over
    ``duration_s``. Other channels' messages are handled too (their subscribers keep the
    latest, as between simulator steps)."""
    arrivals: list[float] = []
    listening = [True]  # pydrake subscriptions cannot be cancelled: the handler goes quiet

    def on_message(_data: bytes) -> None:
        if listening[0]:
            arrivals.append(time.perf_counter())

    lcm.Subscribe(channel, on_message)
    deadline = time.perf_counter() + duration_s
    try:
        while time.perf_counter() < deadline:
            lcm.HandleSubscriptions(1)
    finally:
        listening[0] = False
    return arrivals


def wait_until(wall: float) -> None:
    """Sleeps until ``time.perf_counter()`` reaches ``wall`` (the last ms spinning)."""
    remaining = wall - time.perf_counter()
    if remaining > 2e-3:
        time.sleep(remaining - 1e-3)
    while time.perf_counter() < wall:
        pass
