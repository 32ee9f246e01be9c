"""The supervisor: stop criterion, protective stops, retract, e-stop — the gate on q_cmd.

Modes (``status[0]``):

- ``DRILLING`` (0): ``q_cmd`` passes the IK's command through.
- ``RETRACTING`` (1): the trial is over (criterion met or protective stop); the command
  ramps from the posture at the stop to one with the tip ``retract_distance`` back along
  the tool axis, at ``retract_speed``.
- ``DONE`` (2): holds the retracted posture. A trial runner ends the simulation here.

Reasons (``status[1]``, ``REASONS``): why drilling ended. ``completed`` is the paper's
stop criterion (``stop_fraction`` of the n points have ``c_i >= stop_level``); every other
reason is a protective stop: force above ``force_limit``; the tip below the depth floor
(``depth_floor`` under the start height: a gross-error bound, since the planner's own
depth is governed by completion); a non-finite input; an input that stopped changing for
``stale_after`` (a live force sensor is never bit-for-bit constant, and neither is a
moving arm's encoder); the e-stop input (the lab's DRILL_STOP, or the simulated
observer) — and an IK that keeps failing.
"""

import dataclasses as dc

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import EventStatus, LeafSystem

DRILLING, RETRACTING, DONE = 0, 1, 2
REASONS = (
    "none",
    "completed",
    "force_limit",
    "depth_floor",
    "non_finite_input",
    "stale_force",
    "stale_arm",
    "e_stop",
    "ik_failure",
    # The hardware station's input monitor (craniodrill.hardware.monitor).
    "arm_status_invalid",
    "arm_time_backwards",
    "camera_lost",
)
REASON_INDEX = {name: index for index, name in enumerate(REASONS)}


@dc.dataclass
class SupervisorConfig:
    rate_hz: float = 30.0  # supervision rate, Hz
    retract_distance: float = 0.002  # retract along the tool axis at a stop, m
    retract_speed: float = 0.001  # retract speed, m/s
    force_limit: float = 3.0  # protective stop above this force magnitude, N
    depth_floor: float = 0.0035  # protective stop with the tip this far below its start, m
    stale_after: float = 0.5  # an input unchanged this long is stale, s
    ik_failures_allowed: int = 15  # consecutive failed IK solves before a protective stop


def stop_criterion_met(c: np.ndarray, stop_fraction: float, stop_level: float) -> bool:
    """The paper's stop criterion: at least ``stop_fraction`` of the points reach
    ``stop_level``."""
    return completion_progress(c, stop_level) >= stop_fraction


def completion_progress(c: np.ndarray, stop_level: float) -> float:
    """Fraction of points at or above ``stop_level`` (what the progress bar shows)."""
    return float(np.mean(np.asarray(c) >= stop_level))


def retract_command(q_start: np.ndarray, q_goal: np.ndarray, elapsed: float, duration: float):
    """Linear joint ramp from ``q_start`` to ``q_goal`` over ``duration`` (s)."""
    if duration <= 0.0:
        return np.array(q_goal, dtype=float)
    s = float(np.clip(elapsed / duration, 0.0, 1.0))
    return (1.0 - s) * np.asarray(q_start) + s * np.asarray(q_goal)


class Supervisor(LeafSystem):
    """Watches everything and gates the joint command.

    .. pydrake_system::

        name: supervisor
        input_ports:
        - c
        - q_cmd_ik
        - q
        - tip_pose
        - force
        - e_stop
        - ik_status
        - fault
        output_ports:
        - q_cmd
        - status
        - ik_enable

    Inputs: ``c`` (n, completion in [0, 1]); ``q_cmd_ik`` (8, rad | m, the IK's
    command); ``q`` (8, measured); ``tip_pose`` (abstract RigidTransform X_R_tip);
    ``force`` (3, N, on the specimen in F_R); ``e_stop`` (1, > 0.5 = stop);
    ``ik_status`` (first element 1 = solved); ``fault`` (1, optional: a reason index into
    ``REASONS`` from the hardware station's input monitor, 0 = none). Outputs:
    ``q_cmd`` (8, the gated command); ``status`` (4: mode, reason index into
    ``REASONS``, progress = fraction of points at ``stop_level``, time drilling ended or
    NaN); ``ik_enable`` (1: 1 while drilling).

    ``retract_posture(q, distance)`` (a callable) gives the joint posture that backs the
    tip ``distance`` along its tool axis from posture ``q``; it runs once per trial.
    """

    def __init__(
        self,
        config: SupervisorConfig,
        n: int,
        stop_fraction: float,
        stop_level: float,
        start_height: float,
        q_initial: np.ndarray,
        retract_posture,
        ik_status_size: int = 1,
    ):
        super().__init__()
        self._config = config
        self._stop_fraction = stop_fraction
        self._stop_level = stop_level
        self._floor = start_height - config.depth_floor
        self._retract_posture = retract_posture
        num_joints = len(q_initial)
        self._c = self.DeclareVectorInputPort("c", n)
        self._q_cmd_ik = self.DeclareVectorInputPort("q_cmd_ik", num_joints)
        self._q = self.DeclareVectorInputPort("q", num_joints)
        self._tip_pose = self.DeclareAbstractInputPort(
            "tip_pose", AbstractValue.Make(RigidTransform())
        )
        self._force = self.DeclareVectorInputPort("force", 3)
        self._e_stop = self.DeclareVectorInputPort("e_stop", 1)
        self._ik_status = self.DeclareVectorInputPort("ik_status", ik_status_size)
        self._fault = self.DeclareVectorInputPort("fault", 1)
        # Discrete state: [mode, reason, progress, stop_time, ik_failures,
        #                  force_changed_at, q_changed_at, spare]
        #                 + q_stop (8) + q_goal (8) + last force (3) + last q (8).
        self._joints = num_joints
        q0 = np.asarray(q_initial, dtype=float)
        header = np.array([DRILLING, 0, 0.0, np.nan, 0, 0.0, 0.0, 0.0])
        initial = np.concatenate([header, q0, q0, np.full(3, np.nan), q0])
        self._state = self.DeclareDiscreteState(initial)
        self.DeclarePeriodicDiscreteUpdateEvent(1.0 / config.rate_hz, 0.0, self._update)
        # Evaluated at every plant step: depend only on what it reads, so unrelated state
        # changes elsewhere in the diagram do not force a recomputation.
        self.DeclareVectorOutputPort(
            "q_cmd", num_joints, self._calc_q_cmd,
            prerequisites_of_calc={
                self.time_ticket(), self.xd_ticket(),
                self.input_port_ticket(self._q_cmd_ik.get_index()),
            },
        )
        self.DeclareVectorOutputPort(
            "status", 4, self._calc_status, prerequisites_of_calc={self.xd_ticket()}
        )
        self.DeclareVectorOutputPort(
            "ik_enable", 1, self._calc_ik_enable, prerequisites_of_calc={self.xd_ticket()}
        )

    # State layout helpers.
    def _split(self, x: np.ndarray):
        j = self._joints
        header = x[:8]
        q_stop = x[8 : 8 + j]
        q_goal = x[8 + j : 8 + 2 * j]
        last_force = x[8 + 2 * j : 11 + 2 * j]
        last_q = x[11 + 2 * j : 11 + 3 * j]
        return header, q_stop, q_goal, last_force, last_q

    def _retract_duration(self) -> float:
        return self._config.retract_distance / self._config.retract_speed

    def _update(self, context, discrete_state) -> EventStatus:
        t = context.get_time()
        x = np.array(context.get_discrete_state_vector().value())
        header, q_stop, q_goal, last_force, last_q = self._split(x)
        mode = int(header[0])
        c = self._c.Eval(context)
        header[2] = completion_progress(c, self._stop_level)
        if mode == DRILLING:
            q = self._q.Eval(context)
            force = self._force.Eval(context)
            if not np.array_equal(force, last_force):
                header[5] = t
            if not np.array_equal(q, last_q):
                header[6] = t
            ik_solved = self._ik_status.Eval(context)[0] > 0.5
            header[4] = 0 if ik_solved else header[4] + 1
            reason = self._check(context, c, q, force, header)
            if reason != "none":
                q_stop = self._q_cmd_ik.Eval(context).copy()
                if not np.all(np.isfinite(q_stop)):
                    q_stop = last_q.copy() if np.all(np.isfinite(last_q)) else q_stop
                header[0], header[1], header[3] = RETRACTING, REASON_INDEX[reason], t
                q_goal = np.asarray(self._retract_posture(q_stop, self._config.retract_distance))
            last_force, last_q = force.copy(), q.copy()
        elif mode == RETRACTING and t - header[3] >= self._retract_duration():
            header[0] = DONE
        x = np.concatenate([header, q_stop, q_goal, last_force, last_q])
        discrete_state.get_mutable_vector().SetFromVector(x)
        return EventStatus.Succeeded()

    def _check(self, context, c, q, force, header) -> str:
        config = self._config
        t = context.get_time()
        if self._e_stop.Eval(context)[0] > 0.5:
            return "e_stop"
        if self._fault.HasValue(context):
            fault = int(round(self._fault.Eval(context)[0]))
            if 0 < fault < len(REASONS):
                return REASONS[fault]
        if not (np.all(np.isfinite(c)) and np.all(np.isfinite(q)) and np.all(np.isfinite(force))):
            return "non_finite_input"
        if np.linalg.norm(force) > config.force_limit:
            return "force_limit"
        if self._tip_pose.Eval(context).translation()[2] < self._floor:
            return "depth_floor"
        if t - header[5] > config.stale_after:
            return "stale_force"
        if t - header[6] > config.stale_after:
            return "stale_arm"
        if header[4] > config.ik_failures_allowed:
            return "ik_failure"
        if header[2] >= self._stop_fraction:  # header[2]: this step's completion_progress
            return "completed"
        return "none"

    def _calc_q_cmd(self, context, output) -> None:
        # Runs at every plant step: the drilling case (a pass-through) reads one number.
        state = context.get_discrete_state(self._state)
        if state.GetAtIndex(0) == DRILLING:
            output.SetFromVector(self._q_cmd_ik.Eval(context))
            return
        header, q_stop, q_goal, *_ = self._split(state.value())
        elapsed = context.get_time() - header[3]
        output.SetFromVector(retract_command(q_stop, q_goal, elapsed, self._retract_duration()))

    def _calc_status(self, context, output) -> None:
        header = context.get_discrete_state_vector().value()[:4]
        output.SetFromVector(header)

    def _calc_ik_enable(self, context, output) -> None:
        mode = int(context.get_discrete_state_vector().value()[0])
        output.SetFromVector([1.0 if mode == DRILLING else 0.0])
