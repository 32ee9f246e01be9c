"""The command gate: the last check before ``ARM8_COMMAND``.

Whatever the controller asks, the command that leaves is within the joint position
limits and moves no joint faster than its velocity limit (``gate_command``); a
non-finite request holds the last command. In a dry run the gate holds the posture
measured at start-up, so nothing the controller computes moves the arm.
"""

from __future__ import annotations

import numpy as np
from pydrake.systems.framework import EventStatus, LeafSystem


def gate_command(q_request, q_last, lower, upper, velocity_limit, dt: float) -> np.ndarray:
    """``q_request`` clipped into [lower, upper] and to at most ``velocity_limit * dt`` from
    ``q_last`` per joint; the last command where the request is not finite."""
    q_request = np.asarray(q_request, dtype=float)
    q_last = np.asarray(q_last, dtype=float)
    if not np.all(np.isfinite(q_request)):
        return q_last.copy()
    step = np.asarray(velocity_limit, dtype=float) * dt
    target = np.clip(q_request, lower, upper)
    return np.clip(np.clip(target, q_last - step, q_last + step), lower, upper)


class CommandGate(LeafSystem):
    """Rate- and range-limits the joint command at the command rate.

    .. pydrake_system::

        name: command_gate
        input_ports:
        - q_request
        output_ports:
        - q_cmd

    ``q_request``: 8, rad | m, the controller's command. ``q_cmd``: 8, the gated command
    sent to the arm; starts at ``q_initial``. ``dry_run``: hold ``q_initial`` throughout.
    """

    def __init__(self, q_initial, lower, upper, velocity_limit, rate_hz: float,
                 dry_run: bool = False):
        super().__init__()
        self._lower, self._upper = np.asarray(lower, float), np.asarray(upper, float)
        self._velocity = np.asarray(velocity_limit, float)
        self._dt = 1.0 / rate_hz
        self._dry_run = dry_run
        q_initial = np.clip(np.asarray(q_initial, float), self._lower, self._upper)
        self._request = self.DeclareVectorInputPort("q_request", len(q_initial))
        self._state = self.DeclareDiscreteState(q_initial)
        self.DeclarePeriodicDiscreteUpdateEvent(self._dt, 0.0, self._update)
        self.DeclareStateOutputPort("q_cmd", self._state)

    def _update(self, context, discrete_state) -> EventStatus:
        if self._dry_run:
            return EventStatus.DidNothing()
        q_last = context.get_discrete_state(self._state).value()
        gated = gate_command(self._request.Eval(context), q_last, self._lower, self._upper,
                             self._velocity, self._dt)
        discrete_state.get_mutable_vector(self._state).SetFromVector(gated)
        return EventStatus.Succeeded()
