"""Per-point breakthrough from the force: a point whose thrust per unit of descent falls
below a fraction of its own peak is through, and is not lowered further.

Why: the image lags at cut-through (a point that is through reads 0.84-0.95 for several
passes on tilted eggs), so the damper (eq. vp) goes on lowering it at 5-15 % of v_z and
the burr presses the membrane: the model over-drills of the full-system egg sweeps
(seeds 14 and 37, README *A breakthrough hold*). The LSTM cannot tell (the force is
"blind" above completion 0.7 in absolute terms, ``perception.force_lstm``), but each
point's own history can: while a point is being cut, the thrust at a pass grows with the
depth the planner lowered it since the previous pass (the chip), so the *specific
thrust* ``|F_z| / Δz`` (N/m) stays about constant; once the groove opens onto the
membrane it falls to the membrane's few mN at the same descent. Replayed on the 40
egg full-system trials' logs, a fall below half the point's own peak flags 1837 points
at completion 0.7 or more (a point at most once), 32 of them below true completion 0.8
and 3 below 0.7; the ratio against the whole ring's median, or a fixed force
threshold, confuses a slowed feed with a cut-through (13-15 % of passes at truth 0.6-0.9
read below 40 mN).

The rule, at each pass of the drill over point i (the first tick of a visit at least
half a turn after the previous one, and within one and a half turns of it, so a skipped
pass does not double Δz):

- Δz = z_i(previous pass) - z_i(now), the planned descent between the passes (m);
- where Δz > ``min_descent``: s = |F_z| / Δz. The point is *through* when its peak
  specific thrust so far (over passes with |F_z| >= ``reference_force``) is set and
  s < ``ratio`` x peak, and its completion estimate is at least ``min_completion`` (a
  cut-through needs most of the shell gone; this keeps the rule off a point the
  estimate reads barely cut).

A point once through stays through. So does a gap of up to ``fill_gap`` points between
two through points: the burr there (0.5 mm across) presses the membrane its neighbours
opened, and on egg seed 37 of the sweeps two such unflagged points, still lowered at
14 % of v_z, pressed it under their held neighbours. ``through`` (0 or 1 per point)
goes to ``z_planner``, which never lowers those points (its ``hold`` input). The
estimate is left alone: the stop criterion still reads perception's c.
"""

from __future__ import annotations

import dataclasses as dc

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import Context, DiscreteValues, LeafSystem

from craniodrill.systems.fusion import drill_index_of


@dc.dataclass(frozen=True)
class BreakthroughRule:
    """The thresholds of the rule (module docstring)."""

    ratio: float = 0.5  # through below this fraction of the point's peak |F_z| / Δz, 1
    min_descent: float = 4e-6  # Δz below this says nothing (no chip), m
    min_completion: float = 0.7  # the estimate must read at least this, 1
    reference_force: float = 0.05  # passes this strong set the peak, N
    period_s: float = 16.0  # one turn, s
    # Up to this many points between two through points are held too: the burr (0.5 mm
    # across, 6 point spacings) at such a point presses the membrane its neighbours
    # opened, points
    fill_gap: int = 3

    def __post_init__(self):
        if not 0.0 < self.ratio < 1.0:
            raise ValueError(f"planner.breakthrough_ratio: must be in (0, 1), got {self.ratio}")
        if self.min_descent <= 0:
            raise ValueError("planner.breakthrough_min_descent: must be > 0, got "
                             f"{self.min_descent}")
        if self.period_s <= 0:
            raise ValueError(f"planner.period_s: must be > 0, got {self.period_s}")
        if self.fill_gap < 0:
            raise ValueError(f"planner.breakthrough_fill_gap: must be >= 0, got {self.fill_gap}")


def fill_gaps(flags: np.ndarray, gap: int) -> np.ndarray:
    """``flags`` (n, 0 or 1, a closed circle) with every run of at most ``gap`` zeros
    between two ones set to one (a morphological closing along the circle)."""
    flags = np.asarray(flags, dtype=float)
    held = flags >= 0.5
    if gap <= 0 or held.all() or not held.any():
        return held.astype(float)
    n = len(flags)
    ones = np.flatnonzero(held)
    # Each run of zeros lies between consecutive ones (cyclically).
    following = np.roll(ones, -1)
    gaps = (following - ones - 1) % n
    out = held.copy()
    for start, length in zip(ones, gaps, strict=True):
        if 0 < length <= gap:
            out[(start + 1 + np.arange(length)) % n] = True
    return out.astype(float)


class BreakthroughMemory:
    """Per-point pass memory and the through flags of ``BreakthroughRule`` (n points)."""

    def __init__(self, n: int, rule: BreakthroughRule):
        self.rule = rule
        self.last_time = np.full(n, -np.inf)  # time of the last pass, s
        self.last_z = np.zeros(n)  # planned height at the last pass, m
        self.peak = np.zeros(n)  # peak specific thrust, N/m (0: none yet)
        self.through = np.zeros(n)  # points the rule flagged, 0 or 1

    @classmethod
    def from_vector(cls, vector: np.ndarray, rule: BreakthroughRule) -> BreakthroughMemory:
        n = len(vector) // 4
        memory = cls(n, rule)
        memory.last_time, memory.last_z, memory.peak, memory.through = (
            np.array(vector[k * n:(k + 1) * n], dtype=float) for k in range(4))
        return memory

    def to_vector(self) -> np.ndarray:
        return np.concatenate([self.last_time, self.last_z, self.peak, self.through])

    def held(self) -> np.ndarray:
        """(n, 0 or 1) the points not to lower: the flagged ones and the gaps of up to
        ``fill_gap`` points between them."""
        return fill_gaps(self.through, self.rule.fill_gap)

    def observe(self, time_s: float, index: int, force_z: float, z_points: np.ndarray,
                completion: np.ndarray) -> bool:
        """One tick with the drill over point ``index``; True when it makes that point
        through. Ticks within half a turn of the point's last pass belong to that pass."""
        rule, i = self.rule, int(index)
        since = time_s - self.last_time[i]
        if since < 0.5 * rule.period_s:
            return False
        z_now = float(z_points[i])
        made_through = False
        if since <= 1.5 * rule.period_s:
            descent = self.last_z[i] - z_now
            if descent > rule.min_descent:
                specific = abs(force_z) / descent
                if (self.peak[i] > 0 and specific < rule.ratio * self.peak[i]
                        and completion[i] >= rule.min_completion and not self.through[i]):
                    self.through[i] = 1.0
                    made_through = True
                if abs(force_z) >= rule.reference_force:
                    self.peak[i] = max(self.peak[i], specific)
        self.last_time[i], self.last_z[i] = time_s, z_now
        return made_through


class Breakthrough(LeafSystem):
    """Flags the trajectory points the force shows are through (module docstring).

    .. pydrake_system::

        name: breakthrough
        input_ports:
        - force
        - tip_pose
        - z_points
        - c
        output_ports:
        - through

    - ``force`` (3, N, F_R): the force sensor's latest sample; |F_z| is read.
    - ``tip_pose`` (abstract ``RigidTransform`` X_R_tip): which point the drill is over
      (``fusion.drill_index_of``).
    - ``z_points`` (n, m): ``z_planner``'s heights; ``c`` (n, 1): the completion estimate.
    - ``through`` (n, 0 or 1): the points not to lower, never reset: those found through
      and gaps of up to ``fill_gap`` points between them (``BreakthroughMemory.held``).

    Periodic discrete update at ``rate_hz`` (the planner's), first at ``offset_s``.
    """

    def __init__(self, n: int, center: np.ndarray, rate_hz: float,
                 rule: BreakthroughRule | None = None, offset_s: float = 0.0):
        super().__init__()
        self._n = int(n)
        self._center = np.asarray(center, dtype=float)[:2]
        self._rule = rule or BreakthroughRule()
        self._force = self.DeclareVectorInputPort("force", 3)
        self._tip_pose = self.DeclareAbstractInputPort(
            "tip_pose", AbstractValue.Make(RigidTransform()))
        self._z_points = self.DeclareVectorInputPort("z_points", self._n)
        self._c = self.DeclareVectorInputPort("c", self._n)
        self._memory = self.DeclareDiscreteState(BreakthroughMemory(self._n, self._rule)
                                                 .to_vector())
        self._held = self.DeclareDiscreteState(self._n)
        self.DeclarePeriodicDiscreteUpdateEvent(1.0 / rate_hz, offset_s, self._update)
        self.DeclareStateOutputPort("through", self._held)

    @property
    def rule(self) -> BreakthroughRule:
        return self._rule

    def _update(self, context: Context, discrete_state: DiscreteValues) -> None:
        memory = BreakthroughMemory.from_vector(
            context.get_discrete_state(self._memory).value(), self._rule)
        index = drill_index_of(self._tip_pose.Eval(context).translation()[:2], self._center,
                               self._n)
        if memory.observe(context.get_time(), index, float(self._force.Eval(context)[2]),
                          self._z_points.Eval(context), self._c.Eval(context)):
            discrete_state.set_value(self._held, memory.held())
        discrete_state.set_value(self._memory, memory.to_vector())
