"""Time alignment: each sensor sample is paired with the tip pose at *its own* timestamp,
not with whatever arm status arrived last (the paper used ROS message synchronisation).

The station keeps the last ``history_s`` of (arm status ``utime``, tip pose) pairs; a
camera frame or a force sample stamped t gets the tip pose interpolated at t (translation
linearly between the two statuses around t, rotation from the nearer one: at 200 Hz the
tool turns by microradians between statuses). A stamp outside the history gets the
nearest pose, and ``alignment_gap`` says by how much it lay outside (s).
"""

from __future__ import annotations

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import LeafSystem, ValueProducer

ROW = 13  # stamp, translation (3), rotation matrix (9, row-major)


def pose_at(rows: np.ndarray, stamp: float) -> tuple[RigidTransform | None, float]:
    """The tip pose at ``stamp`` from history ``rows`` (k x ROW, oldest first), and how far
    ``stamp`` lies outside the history (s; 0 inside, NaN without data)."""
    if len(rows) == 0:
        return None, np.nan

    def pose(row) -> RigidTransform:
        return RigidTransform(RotationMatrix(row[4:13].reshape(3, 3)), row[1:4])

    if not np.isfinite(stamp):
        return pose(rows[-1]), np.nan
    stamps = rows[:, 0]
    if stamp <= stamps[0]:
        return pose(rows[0]), stamps[0] - stamp
    if stamp >= stamps[-1]:
        return pose(rows[-1]), stamp - stamps[-1]
    after = int(np.searchsorted(stamps, stamp, side="right"))
    before = after - 1
    s = (stamp - stamps[before]) / (stamps[after] - stamps[before])
    translation = (1.0 - s) * rows[before, 1:4] + s * rows[after, 1:4]
    nearer = rows[before] if s < 0.5 else rows[after]
    return RigidTransform(RotationMatrix(nearer[4:13].reshape(3, 3)), translation), 0.0


def pose_row(stamp: float, pose: RigidTransform) -> np.ndarray:
    return np.r_[stamp, pose.translation(), pose.rotation().matrix().ravel()]


class TimeAlignment(LeafSystem):
    """Tip poses at the camera frame's and the force sample's own timestamps.

    .. pydrake_system::

        name: time_alignment
        input_ports:
        - arm_time
        - tool_pose
        - frame_time
        - force_time
        output_ports:
        - tool_pose_at_frame
        - tool_pose_at_force
        - pose_time_at_force
        - alignment_gap

    ``arm_time``, ``frame_time``, ``force_time``: 1, s, the sources' timestamps of their
    latest good messages. ``tool_pose``: abstract RigidTransform X_R_tip from the latest
    status. Outputs: the tip pose at the frame's / the force sample's stamp (abstract
    RigidTransform); ``pose_time_at_force`` (1, s): the time that pose is for, the force
    stamp clamped into the history (a sample newer than every status gets the newest
    pose, and this says so: a descent speed over these times stays true);
    ``alignment_gap`` (2, s: how far each stamp lay outside the history; 0 inside it, NaN
    before any data). The history is a ring buffer in discrete state
    (``history_s`` of statuses at ``status_rate_hz``).
    """

    def __init__(self, history_s: float = 2.0, status_rate_hz: float = 200.0):
        super().__init__()
        self._capacity = max(4, int(np.ceil(history_s * status_rate_hz)))
        self._arm_time = self.DeclareVectorInputPort("arm_time", 1)
        self._tool_pose = self.DeclareAbstractInputPort(
            "tool_pose", AbstractValue.Make(RigidTransform()))
        self._frame_time = self.DeclareVectorInputPort("frame_time", 1)
        self._force_time = self.DeclareVectorInputPort("force_time", 1)
        # [rows stored, next row] + capacity rows; empty rows have a NaN stamp.
        initial = np.full(2 + self._capacity * ROW, np.nan)
        initial[:2] = 0.0
        self._history = self.DeclareDiscreteState(initial)
        # The history oldest first, computed once per state for all four outputs.
        self._ordered = self.DeclareCacheEntry(
            "history_oldest_first", ValueProducer(
                allocate=lambda: AbstractValue.Make(np.zeros((0, ROW))),
                calc=lambda context, value: value.set_value(self._ordered_rows(context))),
            {self.xd_ticket()})
        self.DeclarePerStepDiscreteUpdateEvent(self._record)
        for name, port in (("tool_pose_at_frame", self._frame_time),
                           ("tool_pose_at_force", self._force_time)):
            self.DeclareAbstractOutputPort(
                name, lambda: AbstractValue.Make(RigidTransform()),
                lambda context, output, port=port: output.set_value(
                    self._pose_at(context, port)[0]),
                prerequisites_of_calc={
                    self.xd_ticket(), self.input_port_ticket(port.get_index()),
                    self.input_port_ticket(self._tool_pose.get_index())},
            )
        self.DeclareVectorOutputPort(
            "pose_time_at_force", 1, self._calc_pose_time,
            prerequisites_of_calc={
                self.xd_ticket(), self.input_port_ticket(self._force_time.get_index())},
        )
        self.DeclareVectorOutputPort(
            "alignment_gap", 2, lambda context, output: output.SetFromVector(
                [self._pose_at(context, self._frame_time)[1],
                 self._pose_at(context, self._force_time)[1]]),
            prerequisites_of_calc={
                self.xd_ticket(), self.input_port_ticket(self._frame_time.get_index()),
                self.input_port_ticket(self._force_time.get_index())},
        )

    def rows(self, context) -> np.ndarray:
        """The history, oldest first (k x ROW)."""
        return self._ordered.Eval(context)

    def _ordered_rows(self, context) -> np.ndarray:
        x = context.get_discrete_state(self._history).value()
        stored, head = int(x[0]), int(x[1])
        table = x[2:].reshape(self._capacity, ROW)
        if stored < self._capacity:
            return table[:stored].copy()
        return np.roll(table, -head, axis=0)

    def _record(self, context, discrete_state) -> None:
        stamp = self._arm_time.Eval(context)[0]
        x = context.get_discrete_state(self._history).value()
        stored, head = int(x[0]), int(x[1])
        if not np.isfinite(stamp):
            return
        if stored and stamp <= x[2 + ((head - 1) % self._capacity) * ROW]:
            return  # nothing newer
        vector = discrete_state.get_mutable_vector(self._history)
        start = 2 + head * ROW
        row = pose_row(stamp, self._tool_pose.Eval(context))
        for offset, value in enumerate(row):
            vector.SetAtIndex(start + offset, value)
        vector.SetAtIndex(0, min(stored + 1, self._capacity))
        vector.SetAtIndex(1, (head + 1) % self._capacity)

    def _calc_pose_time(self, context, output) -> None:
        rows = self.rows(context)
        stamp = self._force_time.Eval(context)[0]
        if len(rows) == 0 or not np.isfinite(stamp):
            output.SetFromVector([np.nan])
            return
        output.SetFromVector([float(np.clip(stamp, rows[0, 0], rows[-1, 0]))])

    def _pose_at(self, context, port) -> tuple[RigidTransform, float]:
        pose, gap = pose_at(self.rows(context), port.Eval(context)[0])
        return (pose if pose is not None else self._tool_pose.Eval(context)), gap
