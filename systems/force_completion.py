"""Force-based completion in the loop: force + tip motion -> LSTM -> ``c_force`` (paper
Sec. III-B).

Resampling: the force sensor publishes a sample every 1/128 s and holds it in between (its
output is a zero-order hold of its discrete state), so reading the ``force`` input at the
block's 20 Hz ticks t_j = j / 20 picks the latest sensor sample at or before t_j (at a tick
that coincides with a sensor sample, Drake's update semantics give the previous one): a
decimation without an anti-alias filter, exactly as the dataset recorder reads it
(``diagrams.force_dataset`` uses this module's ``ForceFeatureWindow`` at the same ticks).

Features (``feature_row``; the columns of ``perception.force_lstm``): Fx, Fy, Fz (N, the
sample as read), x - x0, y - y0 (the tip relative to the circle centre, m), z (the tip
height in F_R, m) and v_z = (z_j - z_{j-1}) * 20 (m/s; the backward difference of the
tip height over one tick, 0 at the first tick). The backward difference of the measured
pose needs nothing the deployed controller lacks (no commanded velocity), and is what
the paper's "descent speed" reads on the real arm.

The window holds the last L = 320 rows (16 s, one turn); until L rows exist the block
reports ``c_force_valid = 0`` and runs no network: fusion must not use ``c_force`` then.
"""

import copy
import time

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import Context, EventStatus, LeafSystem, State

from craniodrill.systems.fusion import drill_index_of

N_FEATURES = 7


def feature_row(
    force: np.ndarray, tip_position: np.ndarray, previous_z: float | None, rate_hz: float,
    center: np.ndarray,
) -> np.ndarray:
    """(7,) Fx, Fy, Fz, x - x0, y - y0, z, v_z from one force sample (3, N), the tip
    position (3, m, F_R) and the previous tick's tip height (None at the first tick)."""
    force = np.asarray(force, dtype=float)
    tip = np.asarray(tip_position, dtype=float)
    v_z = 0.0 if previous_z is None else (tip[2] - previous_z) * rate_hz
    return np.array([force[0], force[1], force[2], tip[0] - center[0], tip[1] - center[1],
                     tip[2], v_z])


class ForceFeatureWindow:
    """The last ``window`` feature rows, pushed one per tick at ``rate_hz`` (a ring
    buffer); ``ready`` once ``window`` rows were pushed."""

    def __init__(self, window: int = 320, rate_hz: float = 20.0,
                 center: tuple[float, float] | np.ndarray = (0.0, 0.0)):
        if window < 1 or rate_hz <= 0:
            raise ValueError(f"window must be >= 1 and rate_hz > 0, got {window}, {rate_hz}")
        self.window_size = int(window)
        self.rate_hz = float(rate_hz)
        self.center = np.asarray(center, dtype=float)[:2]
        self._rows = np.zeros((self.window_size, N_FEATURES))
        self._next = 0  # ring slot the next row goes to
        self.count = 0  # rows pushed so far
        self._previous_z: float | None = None
        self._previous_time: float | None = None

    def push(self, force: np.ndarray, tip_position: np.ndarray,
             sample_time: float | None = None) -> np.ndarray:
        """Adds one tick's row; returns it (7,). ``sample_time`` (s): the force sample's own
        timestamp, where the tip position is the pose at that stamp (the hardware
        station's alignment); v_z is then the height change over the stamps' interval
        (the last v_z again when no new sample came), not over one tick."""
        row = feature_row(force, tip_position, self._previous_z, self.rate_hz, self.center)
        if sample_time is not None and np.isfinite(sample_time):
            if self._previous_time is not None and self.count:
                interval = sample_time - self._previous_time
                previous_v_z = self._rows[(self._next - 1) % self.window_size, 6]
                row[6] = (row[5] - self._previous_z) / interval if interval > 0 else previous_v_z
            self._previous_time = float(sample_time)
        self._previous_z = float(row[5])
        self._rows[self._next] = row
        self._next = (self._next + 1) % self.window_size
        self.count += 1
        return row

    @property
    def ready(self) -> bool:
        return self.count >= self.window_size

    def rows(self) -> np.ndarray:
        """The rows held, oldest first ((min(count, L), 7)); (L, 7) once ready."""
        if not self.ready:
            return self._rows[: self.count].copy()
        return np.concatenate([self._rows[self._next :], self._rows[: self._next]])

    def __deepcopy__(self, memo: dict) -> "ForceFeatureWindow":
        twin = copy.copy(self)
        twin._rows = self._rows.copy()
        twin.center = self.center.copy()
        return twin


class ForceCompletion(LeafSystem):
    """The force network in the loop: a 20 Hz window of force and tip motion -> the
    completion at the drill over the next K samples.

    .. pydrake_system::

        name: force_completion
        input_ports:
        - force
        - tip_pose
        - sample_time
        output_ports:
        - c_force
        - c_force_valid
        - drill_index

    - ``force`` (3, N): the force sensor's latest sample (force on the specimen, F_R).
    - ``tip_pose`` (abstract ``RigidTransform`` X_R_tip): the drill tip in F_R.
    - ``sample_time`` (1, s, optional): the time ``tip_pose`` was measured at (hardware:
      the pose aligned to the force sample's stamp); v_z then uses these times'
      interval (``ForceFeatureWindow.push``).
    - ``c_force`` (K, 1): predicted completion in [0, 1]; element k is the completion at
      the drill at t + (k+1)/f, i.e. at the trajectory point k+1 ahead of the drill's
      (one point per tick: 320 points per 16 s turn at 20 Hz). Zeros until valid.
    - ``c_force_valid`` (1): 1 once a full window (L rows) has been seen, else 0.
    - ``drill_index`` (1): the trajectory point nearest the tip (``fusion.drill_index_of``
      over ``n`` points) at the tick of the last prediction: what ``c_force`` is ahead
      of. Fusion places the K values from there, so a prediction and its place never
      come from different ticks.

    ``predict(window (L, 7) raw SI units) -> (K,)`` is the deployed network
    (``perception.force_lstm.predict`` bound to a loaded model). A periodic unrestricted
    update at ``rate_hz`` (first at ``offset_s``) pushes the tick's features and, once the
    window is full, runs ``predict``; the outputs copy from the state. ``center`` is the
    circle centre (2, m).
    """

    def __init__(
        self,
        predict,
        window: int = 320,
        horizon: int = 80,
        rate_hz: float = 20.0,
        center: tuple[float, float] | np.ndarray = (0.0, 0.0),
        n: int = 320,
        offset_s: float = 0.0,
    ):
        super().__init__()
        self._predict = predict
        self._center = np.asarray(center, dtype=float)[:2]
        self._n = int(n)
        self._horizon = int(horizon)
        self.update_seconds: list[float] = []  # wall time of each network call (benchmark)
        self._force = self.DeclareVectorInputPort("force", 3)
        self._tip_pose = self.DeclareAbstractInputPort(
            "tip_pose", AbstractValue.Make(RigidTransform())
        )
        self._sample_time = self.DeclareVectorInputPort("sample_time", 1)
        self._window = self.DeclareAbstractState(
            AbstractValue.Make(ForceFeatureWindow(window, rate_hz, center))
        )
        # c_force (K), the valid flag (1), the drill index of the prediction (1).
        self._output = self.DeclareDiscreteState(self._horizon + 2)
        self.DeclarePeriodicUnrestrictedUpdateEvent(1.0 / rate_hz, offset_s, self._update)
        from_state = {self.discrete_state_ticket(self._output)}
        self.DeclareVectorOutputPort("c_force", self._horizon, self._calc_c_force, from_state)
        self.DeclareVectorOutputPort("c_force_valid", 1, self._calc_valid, from_state)
        self.DeclareVectorOutputPort("drill_index", 1, self._calc_drill_index, from_state)

    def _stored(self, context: Context) -> np.ndarray:
        return context.get_discrete_state(self._output).value()

    def _calc_c_force(self, context: Context, output) -> None:
        output.SetFromVector(self._stored(context)[: self._horizon])

    def _calc_valid(self, context: Context, output) -> None:
        output.SetFromVector(self._stored(context)[self._horizon : self._horizon + 1])

    def _calc_drill_index(self, context: Context, output) -> None:
        output.SetFromVector(self._stored(context)[self._horizon + 1 :])

    def _update(self, context: Context, state: State) -> EventStatus:
        window: ForceFeatureWindow = (
            state.get_mutable_abstract_state(self._window).get_mutable_value()
        )
        tip = self._tip_pose.Eval(context).translation()
        stamp = (self._sample_time.Eval(context)[0] if self._sample_time.HasValue(context)
                 else None)
        window.push(self._force.Eval(context), tip, stamp)
        if not window.ready:
            return EventStatus.Succeeded()
        start = time.perf_counter()
        c_force = np.clip(np.asarray(self._predict(window.rows()), dtype=float), 0.0, 1.0)
        self.update_seconds.append(time.perf_counter() - start)
        if c_force.shape != (self._horizon,):
            raise ValueError(
                f"force_completion: predict returned shape {c_force.shape}, "
                f"expected ({self._horizon},)"
            )
        drill_index = drill_index_of(tip[:2], self._center, self._n)
        state.get_mutable_discrete_state(self._output).set_value(
            np.concatenate([c_force, [1.0, float(drill_index)]])
        )
        return EventStatus.Succeeded()
