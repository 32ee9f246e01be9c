"""Validation of the lab's inputs: arm status, force samples, camera frames.

Each receiver checks every message it gets (``validate_arm_status``,
``validate_force_sample``) and passes on only good ones; the ``input_monitor`` block
watches that fresh, good data keeps coming (``monitor_step``), on the controller's own
clock, and latches the first fault as a reason index into the supervisor's ``REASONS``.
The supervisor then makes a protective stop with that reason, and DRILL_STATUS shows it.

Faults (``hardware.*`` limits):

- ``arm_status_invalid``: a status with the wrong joint count.
- ``non_finite_input``: a status or force sample with a NaN or infinity.
- ``arm_time_backwards``: a status whose ``utime`` is older than the last one.
- ``stale_arm``: no new status for ``arm_stale_after_s`` (0.1 s).
- ``stale_force``: no new force sample for ``force_stale_after_s`` (0.1 s); a force
  sample with time going backwards counts as not new.
- ``camera_lost``: no new frame for ``camera_lost_after_s`` (0.5 s).

Before an input's first message it is allowed ``startup_grace_s`` (2 s).
Skew: the force sample's and the frame's own timestamps against the arm status's
(``skew``, s); sources that stamp their data on one clock (the lab's NTP-synchronised
machines, the emulator's simulated time) give a skew of a few sample periods.
"""

from __future__ import annotations

import dataclasses as dc

import numpy as np
from pydrake.systems.framework import EventStatus, LeafSystem

from craniodrill.systems.supervisor import REASON_INDEX


def validate_arm_status(num_joints: int, positions, velocities, utime: int,
                        last_utime: int | None, expected_joints: int) -> str:
    """``"none"`` or the fault reason of one arm status message."""
    if num_joints != expected_joints or len(positions) != expected_joints:
        return "arm_status_invalid"
    if not (np.all(np.isfinite(positions)) and np.all(np.isfinite(velocities))):
        return "non_finite_input"
    if last_utime is not None and utime < last_utime:
        return "arm_time_backwards"
    return "none"


def validate_force_sample(force) -> str:
    """``"none"`` or the fault reason of one force sample."""
    return "none" if np.all(np.isfinite(force)) else "non_finite_input"


@dc.dataclass(frozen=True)
class MonitorLimits:
    arm_stale_after: float = 0.1
    force_stale_after: float = 0.1
    camera_lost_after: float = 0.5
    startup_grace: float = 2.0


@dc.dataclass
class Freshness:
    """When an input's timestamp last changed (controller clock, s) and what it was."""

    stamp: float = np.nan  # the source's own timestamp, s (NaN: nothing yet)
    seen_at: float = np.nan  # controller time it changed, s


def refresh(memory: Freshness, stamp: float, t: float) -> Freshness:
    """Notes a new timestamp (a changed, finite one) seen at time ``t``."""
    if np.isfinite(stamp) and stamp != memory.stamp:
        return Freshness(stamp=stamp, seen_at=t)
    return memory


def stale(memory: Freshness, t: float, after: float, grace: float) -> bool:
    """No data within ``grace`` of the start, or none new for ``after``."""
    if not np.isfinite(memory.seen_at):
        return t > grace
    return t - memory.seen_at > after


def monitor_step(t: float, arm: Freshness, force: Freshness, camera: Freshness | None,
                 limits: MonitorLimits) -> str:
    """``"none"`` or the staleness fault at time ``t`` (arm first, then force, camera)."""
    if stale(arm, t, limits.arm_stale_after, limits.startup_grace):
        return "stale_arm"
    if stale(force, t, limits.force_stale_after, limits.startup_grace):
        return "stale_force"
    if camera is not None and stale(camera, t, limits.camera_lost_after, limits.startup_grace):
        return "camera_lost"
    return "none"


class InputMonitor(LeafSystem):
    """Latches the first input fault.

    .. pydrake_system::

        name: input_monitor
        input_ports:
        - arm_time
        - arm_fault
        - force_time
        - force_fault
        - frame_time
        output_ports:
        - fault
        - skew

    Inputs (1 each): ``arm_time``, ``force_time``, ``frame_time``: the source timestamps
    (s) of the latest good message (NaN: none yet); ``arm_fault``, ``force_fault``: a
    receiver's rejected-message reason index (0: none). ``frame_time`` is optional
    (unconnected: no camera check). Outputs: ``fault`` (1: reason index into the
    supervisor's ``REASONS``, 0 = none, latched); ``skew`` (2, s: force − arm and
    frame − arm timestamps of the latest messages).
    """

    def __init__(self, limits: MonitorLimits, rate_hz: float):
        super().__init__()
        self._limits = limits
        self._arm_time = self.DeclareVectorInputPort("arm_time", 1)
        self._arm_fault = self.DeclareVectorInputPort("arm_fault", 1)
        self._force_time = self.DeclareVectorInputPort("force_time", 1)
        self._force_fault = self.DeclareVectorInputPort("force_fault", 1)
        self._frame_time = self.DeclareVectorInputPort("frame_time", 1)
        # [fault, arm stamp, arm seen, force stamp, force seen, frame stamp, frame seen]
        self._state = self.DeclareDiscreteState(np.r_[0.0, np.full(6, np.nan)])
        self.DeclarePeriodicDiscreteUpdateEvent(1.0 / rate_hz, 0.0, self._update)
        self.DeclareVectorOutputPort(
            "fault", 1, lambda context, output: output.SetFromVector(
                context.get_discrete_state(self._state).value()[:1]),
            prerequisites_of_calc={self.xd_ticket()},
        )
        self.DeclareVectorOutputPort("skew", 2, self._calc_skew,
                                     prerequisites_of_calc={self.xd_ticket()})

    def _update(self, context, discrete_state) -> EventStatus:
        t = context.get_time()
        x = np.array(context.get_discrete_state(self._state).value())
        arm = refresh(Freshness(x[1], x[2]), self._arm_time.Eval(context)[0], t)
        force = refresh(Freshness(x[3], x[4]), self._force_time.Eval(context)[0], t)
        camera = None
        if self._frame_time.HasValue(context):
            camera = refresh(Freshness(x[5], x[6]), self._frame_time.Eval(context)[0], t)
        if x[0] == 0:
            for rejected in (self._arm_fault.Eval(context)[0], self._force_fault.Eval(context)[0]):
                if rejected > 0:
                    x[0] = rejected
                    break
            else:
                x[0] = REASON_INDEX[monitor_step(t, arm, force, camera, self._limits)]
        frame = camera if camera is not None else Freshness()
        x[1:] = [arm.stamp, arm.seen_at, force.stamp, force.seen_at, frame.stamp, frame.seen_at]
        discrete_state.get_mutable_vector(self._state).SetFromVector(x)
        return EventStatus.Succeeded()

    def _calc_skew(self, context, output) -> None:
        x = context.get_discrete_state(self._state).value()
        output.SetFromVector([x[3] - x[1], x[5] - x[1]])
