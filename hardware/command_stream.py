"""A steady ``ARM8_COMMAND`` stream for the real-time run.

In the diagram, the command leaves at the simulator's publish events, and those wait for
whatever else falls due in the same step: an image-network update holds the next
command up by its own duration (tens of ms). A robot driver wants a steady stream. In
real time the station therefore hands each gated command to ``CommandStreamer``, whose
own process publishes the latest one at the command rate on the wall clock (the driver
keeps position control; a held command is a repeat of the last one, as any driver
treats a late command). The message is Drake's ``lcmt_iiwa_command``, filled as Drake's
``IiwaCommandSender`` fills it in position mode (which the stepped, deterministic diagram
uses instead). ``utime`` is the wall clock, us.
"""

from __future__ import annotations

import multiprocessing
import os
import time

import lcm
import numpy as np
from drake import lcmt_iiwa_command
from pydrake.systems.framework import EventStatus, LeafSystem


def command_message(utime: int, q: np.ndarray) -> lcmt_iiwa_command:
    message = lcmt_iiwa_command()
    message.utime = int(utime)
    message.num_joints = len(q)
    message.joint_position = [float(v) for v in q]
    message.num_torques = 0
    message.joint_torque = []
    return message


def _stream(url: str, channel: str, period: float, command, stop, report) -> None:
    """The stream process: publish ``command`` (a shared array) every ``period``."""
    realtime = False
    try:  # a real-time priority where the lab's machine allows it
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(20))
        realtime = True
    except (AttributeError, OSError):
        pass
    lc = lcm.LCM(url)
    times: list[float] = []
    next_time = time.perf_counter()
    while not stop.is_set():
        next_time += period
        delay = next_time - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        elif delay < -period:
            next_time = time.perf_counter()  # fell a period behind: restart the clock
        with command.get_lock():
            q = np.array(command[:])
        lc.publish(channel, command_message(int(time.time() * 1e6), q).encode())
        times.append(time.perf_counter())
    report.send((times, realtime))


class CommandStreamer:
    """Publishes the latest command on ``channel`` every ``1 / rate_hz`` s of wall clock,
    from a process of its own (so neither the GIL nor the controller's work delays it);
    ``publish_times`` (``time.perf_counter``, the same clock in every process) arrive
    when it stops."""

    def __init__(self, url: str, channel: str, rate_hz: float, q_initial: np.ndarray):
        context = multiprocessing.get_context("spawn")
        self.period = 1.0 / rate_hz
        self._command = context.Array("d", [float(v) for v in q_initial])
        self._stop = context.Event()
        self._report, child_end = context.Pipe(duplex=False)
        self._process = context.Process(
            target=_stream, name="arm8_command", daemon=True,
            args=(url, channel, self.period, self._command, self._stop, child_end))
        self.publish_times: list[float] = []
        self.realtime_priority: bool | None = None

    def set(self, q: np.ndarray) -> None:
        with self._command.get_lock():
            self._command[:] = [float(v) for v in q]

    def start(self) -> None:
        self._process.start()

    def stop(self) -> None:
        if not self._process.is_alive():
            return
        self._stop.set()
        if self._report.poll(5.0):
            times, self.realtime_priority = self._report.recv()
            self.publish_times.extend(times)
        self._process.join(timeout=2.0)


class CommandHandoff(LeafSystem):
    """Hands the gated command to a ``CommandStreamer`` at the command rate.

    .. pydrake_system::

        name: arm.command_handoff
        input_ports:
        - q_cmd
    """

    def __init__(self, streamer: CommandStreamer, num_joints: int):
        super().__init__()
        self._streamer = streamer
        self._q = self.DeclareVectorInputPort("q_cmd", num_joints)
        self.DeclarePeriodicPublishEvent(streamer.period, 0.0, self._handoff)

    def _handoff(self, context) -> EventStatus:
        self._streamer.set(self._q.Eval(context))
        return EventStatus.Succeeded()
