"""Records named vector signals of a run as ``lcmt_drake_signal`` messages in an LCM log.

One channel per signal (``CRANIODRILL_<NAME>``), published periodically at ``rate_hz``
in a periodic publish event (it never changes the state of the run); the log is flushed
after every sample, so a crash keeps what happened.
"""

import struct

import numpy as np
from drake import lcmt_drake_signal
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem

from craniodrill.hardware.lcm_log import LcmLogWriter

CHANNEL_PREFIX = "CRANIODRILL_"


def signal_channel(name: str) -> str:
    return CHANNEL_PREFIX + name.upper()


def encode_signal(values: np.ndarray, utime: int, coords: list[str]) -> bytes:
    """``lcmt_drake_signal`` wire bytes (the generated ``encode()``, about 20x faster for
    a 320-vector, which matters at 30 Hz: the log must not slow the trial down)."""
    return _SignalEncoder(coords).encode(values, utime)


class _SignalEncoder:
    """Pre-packs the fingerprint, dim and coordinate names of one signal."""

    _fingerprint = lcmt_drake_signal._get_packed_fingerprint()

    def __init__(self, coords: list[str]):
        self._dim = len(coords)
        names = b"".join(
            struct.pack(">I", len(name) + 1) + name.encode() + b"\0" for name in coords
        )
        self._head = self._fingerprint + struct.pack(">i", self._dim)
        self._names = names

    def encode(self, values: np.ndarray, utime: int) -> bytes:
        doubles = np.asarray(values, dtype=">f8").tobytes()
        return self.wrap(doubles, struct.pack(">q", utime))

    def wrap(self, doubles: bytes, stamp: bytes) -> bytes:
        """The message around its values packed as big-endian ``doubles`` and its packed
        timestamp ``stamp``."""
        return b"".join((self._head, doubles, self._names, stamp))


class SignalLogger(LeafSystem):
    """Logs each input port to an LCM log.

    .. pydrake_system::

        name: signal_logger
        input_ports:
        - <one vector port per named signal>

    Each input's size is given at construction; units are those of the signal.
    """

    def __init__(self, writer: LcmLogWriter, signals: dict[str, int], rate_hz: float):
        super().__init__()
        self._writer = writer
        self._ports = {}
        # Made once, so that a sample only evaluates, converts and writes: per signal its
        # channel, encoder and byte range in the sample's packed doubles.
        self._signals: list[tuple[str, _SignalEncoder, int, int]] = []
        offset = 0
        for name, size in signals.items():
            self._ports[name] = self.DeclareVectorInputPort(name, size)
            encoder = _SignalEncoder([str(i) for i in range(size)])
            self._signals.append((signal_channel(name), encoder, 8 * offset, 8 * (offset + size)))
            offset += size
        self._inputs = list(self._ports.values())
        self.DeclarePeriodicPublishEvent(1.0 / rate_hz, 0.0, self._publish)

    def _publish(self, context) -> None:
        if self._writer.closed or not self._inputs:
            return
        utime = int(round(context.get_time() * 1e6))
        stamp = struct.pack(">q", utime)
        # One big-endian conversion for all signals of the sample.
        values = np.concatenate([port.Eval(context) for port in self._inputs])
        doubles = values.astype(">f8").tobytes()
        write = self._writer.write
        for channel, encoder, begin, end in self._signals:
            write(utime, channel, encoder.wrap(doubles[begin:end], stamp))
        self._writer.flush()


class PoseToVector(LeafSystem):
    """A tool pose as a loggable vector.

    .. pydrake_system::

        name: tip_vector
        input_ports:
        - tip_pose
        output_ports:
        - tip

    ``tip_pose``: abstract RigidTransform X_R_tip. ``tip``: 4 = tip position in F_R (m)
    and the angle between the tool axis and the drilling axis -z_R (rad).
    """

    def __init__(self):
        super().__init__()
        self._pose = self.DeclareAbstractInputPort(
            "tip_pose", AbstractValue.Make(RigidTransform())
        )
        self.DeclareVectorOutputPort(
            "tip", 4, self._calc,
            prerequisites_of_calc={self.input_port_ticket(self._pose.get_index())},
        )

    def _calc(self, context, output) -> None:
        # One matrix as floats: column 3 is the position, (2, 2) the tool axis' z.
        (_, _, _, x), (_, _, _, y), (_, _, axis_z, z) = (
            self._pose.Eval(context).GetAsMatrix34().tolist()
        )
        # numpy's arccos (not math.acos, which can differ in the last bit): same log as ever.
        angle = float(np.arccos(min(max(-axis_z, -1.0), 1.0)))
        output.SetFromVector([x, y, z, angle])
