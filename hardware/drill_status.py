"""Monitoring and stop: ``DRILL_STATUS`` out, ``DRILL_STOP`` in.

``DRILL_STATUS`` (``lcmt_drake_signal``, 10 Hz): ``coord`` names each value —
``state`` (0 drilling, 1 retracting, 2 done), ``reason`` (index into the supervisor's
``REASONS``; ``reason_name`` decodes it), ``progress`` (fraction of the points at the stop
level), ``drilling_ended_s`` (NaN while drilling), ``skew_force_s`` and ``skew_camera_s``
(the input monitor's timestamp skews), then ``c_000`` … ``c_319`` (the completion
estimate). ``timestamp`` is the controller's time in us.

``DRILL_STOP``: any message, of any type, is a stop: the supervisor makes a protective
stop with the reason ``e_stop``.
"""

from __future__ import annotations

import numpy as np
from drake import lcmt_drake_signal
from pydrake.common.value import AbstractValue
from pydrake.lcm import DrakeLcmInterface
from pydrake.systems.framework import LeafSystem

from craniodrill.systems.supervisor import REASONS

DRILL_STATUS_CHANNEL = "DRILL_STATUS"
DRILL_STOP_CHANNEL = "DRILL_STOP"
STATUS_HEADER = ("state", "reason", "progress", "drilling_ended_s", "skew_force_s",
                 "skew_camera_s")
STATES = ("drilling", "retracting", "done")


def status_message(time_s: float, status, c, skew=(np.nan, np.nan)) -> lcmt_drake_signal:
    """The DRILL_STATUS message for supervisor ``status`` (4), completion ``c`` (n) and the
    input monitor's ``skew`` (2)."""
    values = [float(v) for v in np.r_[np.asarray(status)[:4], np.asarray(skew)[:2], c]]
    message = lcmt_drake_signal()
    message.timestamp = int(round(time_s * 1e6))
    message.dim = len(values)
    message.val = values
    message.coord = list(STATUS_HEADER) + [f"c_{i:03d}" for i in range(len(c))]
    return message


def read_status(message: lcmt_drake_signal) -> dict:
    """A DRILL_STATUS message as {name: value}, with ``state_name`` and ``reason_name``."""
    values = dict(zip(message.coord, message.val, strict=True))
    state, reason = int(values["state"]), int(values["reason"])
    values["state_name"] = STATES[state] if 0 <= state < len(STATES) else f"unknown {state}"
    values["reason_name"] = REASONS[reason] if 0 <= reason < len(REASONS) else f"unknown {reason}"
    return values


class DrillStatusSender(LeafSystem):
    """Packs the controller's state into DRILL_STATUS.

    .. pydrake_system::

        name: drill_status
        input_ports:
        - status
        - c
        - skew
        output_ports:
        - lcmt_drake_signal

    ``status``: 4, the supervisor's. ``c``: n, completion. ``skew``: 2, s (optional).
    """

    def __init__(self, n: int):
        super().__init__()
        self._status = self.DeclareVectorInputPort("status", 4)
        self._c = self.DeclareVectorInputPort("c", n)
        self._skew = self.DeclareVectorInputPort("skew", 2)
        self.DeclareAbstractOutputPort(
            "lcmt_drake_signal", lambda: AbstractValue.Make(lcmt_drake_signal()), self._calc
        )

    def _calc(self, context, output) -> None:
        skew = self._skew.Eval(context) if self._skew.HasValue(context) else (np.nan, np.nan)
        output.set_value(status_message(context.get_time(), self._status.Eval(context),
                                        self._c.Eval(context), skew))


class DrillStopListener(LeafSystem):
    """Latches a stop once any message arrives on ``DRILL_STOP``.

    .. pydrake_system::

        name: drill_stop
        output_ports:
        - e_stop

    ``e_stop``: 1, 1.0 once a message has arrived (0 before). The subscription is on
    ``lcm`` directly (any message type is a stop, so no LCM type applies); the diagram's
    ``LcmInterfaceSystem`` on the same ``lcm`` delivers it, and a per-step update moves
    the count into state.
    """

    def __init__(self, lcm: DrakeLcmInterface, channel: str = DRILL_STOP_CHANNEL):
        super().__init__()
        self.messages = 0
        lcm.Subscribe(channel, self._on_message)
        self._stop = self.DeclareDiscreteState([0.0])
        self.DeclarePerStepDiscreteUpdateEvent(self._update)
        self.DeclareStateOutputPort("e_stop", self._stop)

    def _on_message(self, data: bytes) -> None:
        self.messages += 1

    def _update(self, context, discrete_state) -> None:
        if self.messages and context.get_discrete_state(self._stop).value()[0] == 0.0:
            discrete_state.get_mutable_vector(self._stop).SetFromVector([1.0])
