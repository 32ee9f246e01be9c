"""Wall-clock timing of the hardware loop, for the summary and ``craniodrill benchmark``.

- Command period jitter: how far apart (wall clock) consecutive ``ARM8_COMMAND`` publish
  events are, against the command period.
- Camera-to-command latency: from a frame's arrival at the station to the first command
  published after the IK solve that first plans from it: the image update reads the
  latest frame to have arrived, and its estimate then passes the controller's periodic
  chain (fusion, z_planner, spline, ik), each stage at its first tick that sees the one
  before's update. In one step Drake applies the unrestricted updates (image_completion,
  spline) first, and the discrete ones (fusion, z_planner, ik) then see them; discrete
  updates of one step all read the state from before the step. So a stage sees an update
  at its own tick at the same time only when the update was unrestricted and the stage is
  discrete. The probe follows the chain by the stages' periods, offsets and kinds
  (``Controller.chain``) on the simulated clock, and takes the wall time of the IK tick
  it reaches.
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
    """Records the wall times of frame arrivals, image updates, IK ticks and command
    publishes.

    .. pydrake_system::

        name: timing_probe
        input_ports:
        - frame_time

    ``image_updates`` is a callable returning how many network updates the image block has
    made so far (its ``update_seconds`` list's length). ``chain``: the controller's
    periodic stages from the image estimate to the IK, (name, period s, offset s, kind) in
    order, the IK last (``chain_tick``). ``command_times``: the list a
    ``CommandStreamer`` appends its publish times to, where one sends the commands.
    """

    def __init__(self, command_period: float, image_updates,
                 chain: Sequence[tuple[str, float, float, str]],
                 command_times: list[float] | None = None):
        super().__init__()
        self._frame_time = self.DeclareVectorInputPort("frame_time", 1)
        self._image_updates = image_updates
        self.chain = tuple(chain)
        _, self._ik_period, self._ik_offset, _ = self.chain[-1]
        self.command_period = command_period
        self.arrivals: list[float] = []  # wall time of each new frame
        # (wall, arrival of the frame read, simulated time of the update)
        self.image_done: list[tuple[float, float, float]] = []
        self.ik_ticks: dict[int, float] = {}  # IK tick index -> wall time after its update
        # Publish times of the commands: the streamer's own (real time), or this
        # system's periodic event, which falls in the same step as the diagram's publisher.
        self.commands: list[float] = command_times if command_times is not None else []
        self._own_commands = command_times is None
        self._last_frame = np.nan
        self._last_updates = 0
        self._step_time: float | None = None  # the context time at the previous call
        self.DeclarePerStepPublishEvent(self._watch)
        if self._own_commands:
            self.DeclarePeriodicPublishEvent(command_period, 0.0, self._command)

    def ik_tick_index(self, t: float) -> int | None:
        """k when ``t`` is the IK's k-th tick (offset + k * period), else None."""
        k = round((t - self._ik_offset) / self._ik_period)
        on_tick = abs(self._ik_offset + k * self._ik_period - t) < 1e-9 * self._ik_period
        return k if on_tick and k >= 0 else None

    def _watch(self, context) -> EventStatus:
        # A per-step publish ends each step (and Initialize): its context is at the step's
        # end time, and the updates it sees were made at the step's start, the previous
        # call's time, in real time just before this call.
        now = time.perf_counter()
        t, self._step_time = self._step_time, context.get_time()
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
        k = self.ik_tick_index(t)
        if k is not None:
            self.ik_ticks.setdefault(k, now)
        return EventStatus.Succeeded()

    def _command(self, context) -> EventStatus:
        self.commands.append(time.perf_counter())
        return EventStatus.Succeeded()


def loop_events(probe: TimingProbe) -> dict:
    """The probe's raw wall times (``time.perf_counter``, s), for ``timing.json``: frame
    arrivals; image updates as [wall, arrival of the frame read, simulated time]; the
    IK ticks the chain reaches from each image update, as [image update's wall, IK tick's
    wall or null]; command publishes."""
    reached = []
    for done, _, t_update in probe.image_done:
        k = probe.ik_tick_index(chain_tick(t_update, probe.chain))
        reached.append([done, probe.ik_ticks.get(k)])
    return {"arrivals": list(probe.arrivals), "image_updates": [list(e) for e in probe.image_done],
            "chain": [list(stage) for stage in probe.chain], "ik_reached": reached,
            "commands": list(probe.commands)}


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
        k = probe.ik_tick_index(chain_tick(t_update, probe.chain))
        if k not in probe.ik_ticks:
            break
        sent = commands[commands >= probe.ik_ticks[k]]
        if not len(sent):
            break
        latencies.append((sent[0] - arrival) * 1e3)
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
