"""``craniodrill replay``: the controller re-run on a recorded hardware run's LCM log.

The log is what the controller heard (``lcm_all.lcm``, plus the thinned ``camera.lcm``
where ``hardware.log_camera_every`` > 1): arm status, force samples, camera frames and
DRILL_STOP, each stamped with the wall clock it arrived at. The replay builds the same
hardware diagram on a private ``memq://`` bus and steps it in simulated time, publishing
each logged message when the controller's clock reaches its arrival, so the perception,
fusion, planner and supervisor see the inputs in the order and at the times they did.
The controller's clock is the log's wall clock less the offset read from its own
DRILL_STATUS messages (their ``timestamp`` is the controller's time; their log stamp the
wall clock). The arm does not follow the replay's commands: the arm status is the
recorded one, so the replay is open loop from the first point where its commands would
have differed.

What it reports: the replayed completion estimate ``c`` against the one the controller
published (DRILL_STATUS), and, for an emulated run with its ``truth.lcm``, both against
the emulator's ground truth. Where CAMERA frames were thinned the image branch sees one
frame in ``log_camera_every``; the camera-lost check is then switched off (documented
in ``summary.json``) and ``c_image`` differs from the original by design.
"""

from __future__ import annotations

import dataclasses as dc
import heapq
import json
from pathlib import Path

import lcm
import numpy as np
from drake import lcmt_drake_signal
from pydrake.lcm import DrakeLcm

from craniodrill.diagrams.scenario import Scenario
from craniodrill.hardware.channel_log import ALL_CHANNELS_LOG, CAMERA_LOG, SCENARIO_FILE
from craniodrill.hardware.drill_status import DRILL_STATUS_CHANNEL
from craniodrill.hardware.station import ARM_COMMAND_CHANNEL, ARM_STATUS_CHANNEL

__all__ = ["SCENARIO_FILE", "ReplayError", "RecordedRun", "read_recorded_run", "replay_run",
           "compare_status", "bias_against_truth"]


STAMP_RESOLUTION_S = 1e-6  # the logs' unit


class ReplayError(ValueError):
    """A log the replay cannot use; the message names the file and what is missing."""


@dc.dataclass
class RecordedRun:
    """A hardware run's inputs and outputs as logged: ``inputs`` the messages the
    controller received, (controller time s, channel, bytes), in arrival order;
    ``status_times`` (k,) s and ``status_c`` (k, n) the DRILL_STATUS it published."""

    inputs: list[tuple[float, str, bytes]]
    status_times: np.ndarray
    status_c: np.ndarray
    clock_offset_s: float  # wall clock = controller time + this
    camera_thinned: bool  # CAMERA frames in the thinned camera.lcm, not every one


def read_recorded_run(run_dir: Path, suffix: str = "") -> RecordedRun:
    """The inputs and DRILL_STATUS of the hardware run in ``run_dir`` (``lcm_all.lcm``,
    and ``camera.lcm`` when present)."""
    all_log = run_dir / ALL_CHANNELS_LOG
    if not all_log.is_file():
        raise ReplayError(f"{all_log}: no such log (a `craniodrill hardware --out DIR` "
                          f"writes it)")
    own = {ARM_COMMAND_CHANNEL + suffix, DRILL_STATUS_CHANNEL + suffix}
    streams: list[list[tuple[int, str, bytes]]] = []
    status_wall, status_t, status_c = [], [], []
    for path in (all_log, run_dir / CAMERA_LOG):
        if not path.is_file():
            continue
        events: list[tuple[int, str, bytes]] = []
        streams.append(events)
        log = lcm.EventLog(str(path), "r")
        try:
            for event in iter(log.read_next_event, None):
                if event.channel == DRILL_STATUS_CHANNEL + suffix:
                    message = lcmt_drake_signal.decode(event.data)
                    first = list(message.coord).index("c_000")
                    status_wall.append(event.timestamp)
                    status_t.append(message.timestamp)
                    status_c.append(message.val[first:])
                elif event.channel not in own:
                    events.append((event.timestamp, event.channel, bytes(event.data)))
        finally:
            log.close()
    if not status_wall:
        raise ReplayError(f"{all_log}: no {DRILL_STATUS_CHANNEL + suffix} messages, so the "
                          f"controller's clock cannot be recovered")
    # Publication waits for the controller's step, never the other way: the smallest
    # wall - controller time is the offset (the median would sit a step late). In whole
    # microseconds, the logs' unit, so a message stamped at a tick stays at that tick.
    offset_us = min(wall - t for wall, t in zip(status_wall, status_t, strict=True))
    # Each log in its own order (lcm-logger's stamps are not strictly monotonic; the
    # order in the file is the order of arrival), the thinned camera log merged in.
    inputs = [((wall - offset_us) * 1e-6, channel, data)
              for wall, channel, data in heapq.merge(*streams, key=lambda event: event[0])]
    if not any(channel == ARM_STATUS_CHANNEL + suffix for _, channel, _ in inputs):
        raise ReplayError(f"{all_log}: no {ARM_STATUS_CHANNEL + suffix} messages")
    offset = offset_us * 1e-6
    status_t = [t * 1e-6 for t in status_t]
    return RecordedRun(inputs, np.array(status_t), np.array(status_c), offset,
                       (run_dir / CAMERA_LOG).is_file())


def replay_scenario(scenario: Scenario, thinned_camera: bool) -> Scenario:
    """The scenario the replay runs: no progress bar, and where CAMERA frames were
    thinned no camera-lost fault (the gaps are the log's, not the camera's)."""
    hardware = scenario.hardware
    if thinned_camera:
        hardware = dc.replace(hardware, camera_lost_after_s=np.inf)
    return dc.replace(scenario, hardware=hardware,
                      simulation=dc.replace(scenario.simulation, progress=False))


def replay_run(scenario: Scenario, run_dir: Path, out_dir: Path,
               truth_log: Path | None = None) -> dict:
    """Replays the hardware run in ``run_dir`` into ``out_dir`` (the replay's own
    ``lcm_all.lcm``, ``signals.lcm``, ``summary.json``); returns the summary, with the
    replay's estimates against the original's (and the truth's, given ``truth_log``)."""
    from craniodrill.diagrams.hardware_trial import HardwareRun
    from craniodrill.hardware.log_reader import estimates_against_truth

    suffix = scenario.lcm.channel_suffix
    recorded = read_recorded_run(run_dir, suffix)
    thinned = recorded.camera_thinned
    scenario = replay_scenario(scenario, thinned)
    bus = DrakeLcm("memq://craniodrill_replay")
    inputs = recorded.inputs
    status_channel = ARM_STATUS_CHANNEL + suffix
    first_status = next(k for k, (_, channel, _) in enumerate(inputs)
                        if channel == status_channel)

    def pump() -> None:  # the start-up wait hears the first recorded status
        bus.Publish(status_channel, inputs[first_status][2])

    # The replay's own log is stamped on the original's wall clock, so the emulator's
    # truth maps onto it as onto the original.
    running: list[HardwareRun] = []
    run = HardwareRun(scenario, bus, out_dir=out_dir, pump=pump, log_clock=lambda: (
        running[0].root.get_time() if running else 0.0) + recorded.clock_offset_s)
    running.append(run)
    end = min(scenario.simulation.max_time_s, inputs[-1][0])
    # The controller takes in messages at the start of its steps, and its steps follow its
    # own events (the command tick, 200 Hz, is the finest): the replay steps on that
    # grid and hands over, before each step, every message stamped up to its start.
    period = 1.0 / scenario.hardware.command_rate_hz
    steps = int(np.ceil(end / period - 1e-9))
    next_input = 0
    while next_input < len(inputs) and inputs[next_input][0] <= 0.0:
        next_input += 1  # arrived before the controller's diagram existed
    try:
        for k in range(steps):
            start = k * period
            while (next_input < len(inputs)
                   and inputs[next_input][0] <= start + STAMP_RESOLUTION_S):
                _, channel, data = inputs[next_input]
                bus.Publish(channel, data)
                next_input += 1
            run.step_to(min(end, (k + 1) * period))
            if run.finished:
                break
    finally:
        run.close()
    replayed_status = read_recorded_run(out_dir, suffix)
    summary = {"replay_of": str(run_dir), **run.summary(),
               "clock_offset_s": recorded.clock_offset_s,
               "camera_thinned": thinned,
               "camera_lost_check": "off (thinned CAMERA log)" if thinned else "on",
               "against_original": compare_status(recorded, replayed_status)}
    if truth_log is not None:
        summary["against_truth"] = {
            "truth_log": str(truth_log),
            "replay": bias_against_truth(estimates_against_truth(
                out_dir / ALL_CHANNELS_LOG, truth_log)),
            "original": bias_against_truth(estimates_against_truth(
                run_dir / ALL_CHANNELS_LOG, truth_log))}
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def compare_status(original: RecordedRun, replayed: RecordedRun) -> dict:
    """The replayed DRILL_STATUS ``c`` against the original's at the same controller
    times (both publish on one period, so their stamps coincide): mean and max of
    |c_replay - c_original| over all points, and the time they first differ by 0.05."""
    original_ms = {round(t * 1e3): k for k, t in enumerate(original.status_times)}
    pairs = [(original_ms[round(t * 1e3)], j) for j, t in enumerate(replayed.status_times)
             if round(t * 1e3) in original_ms]
    if not pairs:
        return {"matched": 0}
    rows_original, rows_replayed = map(list, zip(*pairs, strict=True))
    difference = np.abs(replayed.status_c[rows_replayed] - original.status_c[rows_original])
    apart = np.flatnonzero(difference.max(axis=1) > 0.05)
    return {"matched": len(pairs),
            "mean_abs_difference": float(difference.mean()),
            "max_abs_difference": float(difference.max()),
            "first_apart_s": (float(replayed.status_times[rows_replayed[apart[0]]])
                              if apart.size else None)}


def bias_against_truth(estimates: dict, window_s: float = 40.0) -> dict:
    """Mean signed error (bias) and mean absolute error of ``c`` against ``c_true``,
    overall and per ``window_s`` of the emulator's clock."""
    time, error = estimates["time"], estimates["c"] - estimates["c_true"]
    windows = []
    for start in np.arange(0.0, time[-1] + 1e-9, window_s):
        inside = (time >= start) & (time < start + window_s)
        if inside.any():
            windows.append({"from_s": float(start), "bias": float(error[inside].mean()),
                            "mae": float(np.abs(error[inside]).mean())})
    return {"bias": float(error.mean()), "mae": float(np.abs(error).mean()),
            "windows": windows}
