"""The z planner: the multimodal velocity damper (paper eqs. vp and zp).

Each trajectory point i descends at a velocity damped by its completion level c_i::

    v_z,i = (1 - c_i) v_z                               (eq. vp)
    z_i(t + T) = z_i(t) + v_z,i T + o_z,i(t)            (eq. zp)

with v_z < 0 the nominal descent velocity (m/s, F_R z up), T = 1/rate_hz the sampling
time (s) and o_z,i the plane-fitting offset (m, from ``plane_fit``). The paper's symbols
(c_i, v_z, o_z) are kept.

Robustness beyond the paper: c is clipped to [0, 1]; a non-finite c_i counts as 1 (the
point holds still: not knowing is no reason to descend) and a non-finite o_z,i as 0, so a
NaN from upstream can never reach the arm command.

A neighbour slope limit, also beyond the paper: after each step no point may lie deeper
than a neighbour by more than ``max_slope`` times their distance along the circle
(``limit_neighbour_slope``). Where the estimate of one stretch lags its neighbours' the
damper leaves a step between them (287 um between neighbours 79 um apart in a two-process
trial), and the spline carries the tip down it at the slope times its speed along the
circle (7.6 mm/s there): a plunge into the wall ahead. The limit only ever raises the
deeper point, so it never cuts deeper than the damper asked.
"""

from collections.abc import Sequence

import numpy as np
from pydrake.systems.framework import Context, DiscreteValues, LeafSystem


def damper_step(z: np.ndarray, c: np.ndarray, o_z: np.ndarray, v_z: float, T: float) -> np.ndarray:
    """One step of eq. zp: z + (1 - clip(c, 0, 1)) v_z T + o_z, m.

    ``z`` (n, m), ``c`` (n, completion in [0, 1]), ``o_z`` (n, m), ``v_z`` m/s, ``T`` s.
    """
    # clip(nan_to_num(c, nan=1), 0, 1) in two ufuncs: maximum keeps a NaN, fmin then
    # replaces it by 1 (fmin ignores NaN), and +-inf end at 1 and 0.
    completion = np.fmin(np.maximum(np.asarray(c, dtype=float), 0.0), 1.0)
    o_z = np.asarray(o_z, dtype=float)
    offsets = np.where(np.isfinite(o_z), o_z, 0.0)
    return np.asarray(z, dtype=float) + (1.0 - completion) * v_z * T + offsets


def hold_points(z: np.ndarray, z_new: np.ndarray, hold: np.ndarray) -> np.ndarray:
    """``z_new`` where ``hold`` < 0.5, else no lower than ``z`` (a held point may still
    rise, e.g. for the slope limit or a plane offset upwards), m."""
    held = np.asarray(hold, dtype=float) >= 0.5
    return np.where(held, np.maximum(z_new, z), z_new)


def limit_neighbour_slope(z: np.ndarray, max_step: float) -> np.ndarray:
    """The lowest heights >= ``z`` whose neighbours differ by at most ``max_step``, m.

    ``z`` (n, m) around a closed circle. Point i ends at ``max_j (z_j - max_step d_ij)``
    with d_ij the steps between i and j along the circle: raising a point for one
    neighbour never breaks the limit elsewhere. Computed as running maxima of
    ``z_j + max_step j`` over three turns (each way), so O(n) rather than O(n^2).
    """
    z = np.asarray(z, dtype=float)
    n = z.size
    ramp = max_step * np.arange(3 * n)
    turns = np.tile(z, 3)
    from_before = np.maximum.accumulate(turns + ramp) - ramp
    from_after = (np.maximum.accumulate((turns - ramp)[::-1]))[::-1] + ramp
    # z itself too: adding and removing the ramp may round a point a hair below it.
    return np.maximum(np.maximum(from_before, from_after)[n : 2 * n], z)


class ZPlanner(LeafSystem):
    """The multimodal velocity damper: completion and offsets -> trajectory-point heights.

    .. pydrake_system::

        name: z_planner
        input_ports:
        - c
        - o_z
        - hold (only with_hold)
        output_ports:
        - z_points

    - ``c`` (n, dimensionless in [0, 1]): drilling completion level per point.
    - ``o_z`` (n, m): plane-fitting offsets (zeros when plane fitting is off).
    - ``hold`` (n, 0 or 1; declared when ``with_hold``): points at 0.5 or more are never
      lowered (``breakthrough``'s ``through``: the force shows them cut through).
    - ``z_points`` (n, m): heights of the trajectory points in F_R (the discrete state).

    Every 1/rate_hz s (first at ``offset_s``) a periodic discrete update applies
    ``damper_step``, then (when ``max_slope`` > 0 and ``spacing`` is given)
    ``limit_neighbour_slope`` with the points ``spacing`` m apart along the circle,
    dimensionless slope. The output only
    depends on the state, so ``plane_fit`` may compute ``o_z`` from ``z_points`` without
    an algebraic loop.
    """

    def __init__(
        self,
        n: int,
        v_z: float,
        rate_hz: float,
        z_initial: float | Sequence[float],
        max_slope: float = 0.0,
        spacing: float = 0.0,
        offset_s: float = 0.0,
        with_hold: bool = False,
    ):
        super().__init__()
        self._n = int(n)
        self._max_step = float(max_slope) * float(spacing)
        self._v_z = float(v_z)
        self._period_s = 1.0 / float(rate_hz)
        self._c = self.DeclareVectorInputPort("c", self._n)
        self._o_z = self.DeclareVectorInputPort("o_z", self._n)
        self._hold = self.DeclareVectorInputPort("hold", self._n) if with_hold else None
        self._z_index = self.DeclareDiscreteState(self._heights(z_initial))
        self.DeclarePeriodicDiscreteUpdateEvent(self._period_s, offset_s, self._update)
        self.DeclareStateOutputPort("z_points", self._z_index)

    def _heights(self, z: float | Sequence[float]) -> np.ndarray:
        heights = np.broadcast_to(np.asarray(z, dtype=float), (self._n,)).copy()
        if not np.all(np.isfinite(heights)):
            raise ValueError("ZPlanner: initial heights must be finite")
        return heights

    def set_initial_heights(self, context: Context, z: float | Sequence[float]) -> None:
        """Sets the heights (m; scalar or (n,)) in this system's own context (from a
        diagram's: ``GetMyMutableContextFromRoot``).

        Call it before ``Simulator.Initialize`` so the spline's initial fit sees them.
        """
        self.ValidateContext(context)
        context.SetDiscreteState(self._z_index, self._heights(z))

    def _update(self, context: Context, discrete_state: DiscreteValues) -> None:
        z = context.get_discrete_state(self._z_index).value()
        z_new = damper_step(
            z, self._c.Eval(context), self._o_z.Eval(context), self._v_z, self._period_s
        )
        if self._hold is not None:
            z_new = hold_points(z, z_new, self._hold.Eval(context))
        if self._max_step > 0:
            z_new = limit_neighbour_slope(z_new, self._max_step)
        discrete_state.set_value(self._z_index, z_new)
