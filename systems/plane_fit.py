"""Online plane fitting (paper Sec. "Plane fitting"): offsets o_z for the z planner.

The paper fits the least-squares plane through the trajectory points whose completion
level is not 0 and moves the other points onto it, so that on a tilted surface the
points that have not met the shell yet cross the empty space at once instead of at v_z.

The exact rule implemented here (``plane_offsets``):

1. touched = c_i > ``touch_level`` (the paper's c_i != 0, completion being never
   negative, is ``touch_level`` 0). The paper's rule assumes an estimate that reads
   exactly 0 on shell the burr has not touched, as the oracle does. The image network
   does not: on untouched shell its bar reads a floor of about 0.014 (measured on the
   egg ablation's logs, 2026-12-13: median 0.014, 99th percentile 0.016-0.07 on points
   whose truth is 0), so with ``touch_level`` 0 every point counted as touched within a
   second of the first contact, no point was left to move onto the plane, and plane
   fitting did nothing at all in the image modes (image + plane fitting gave the same
   run, bit for bit, as image only). The scenario's default is 0.05.
2. If fewer than ``min_points`` points are touched, or the touched points span an arc
   (``touched_arc``: 2*pi minus the largest angular gap between consecutive touched
   points) shorter than ``min_arc`` rad, there is no plane and o_z = 0 for every point:
   a plane through a short arc is poorly determined and its tilt would throw the far
   side of the circle around.
3. Otherwise fit z = alpha x + beta y + gamma (least squares over the touched points, x, y
   in F_R, z their present heights: the paper's rule) and set, for every UNTOUCHED point,
   o_z,i = min(0, alpha x_i + beta y_i + gamma + k s_i - z_i): an untouched point above
   the plane (plus its margin) moves down onto it, one below stays (moving up would give
   back descent already made). Touched points get o_z,i = 0: their own completion
   governs them.
4. The margin k s_i is the plane's prediction interval at point i: ``s_i = sigma
   sqrt(1 + x_i^T (A^T A)^-1 x_i)`` with A the fit's design matrix, ``sigma`` the fit's
   residual standard deviation (at least ``sigma_floor``) and k ``margin_sigmas``: the
   less the fit vouches for a point (far from the touched arc, scattered heights), the
   farther above the plane it stops.
5. If the residual standard deviation exceeds ``max_residual``, the touched points do
   not lie on a plane and there is none (o_z = 0, the plane output NaN).
6. Optionally (``reach``, rad; default no limit) only untouched points within that arc
   of a touched point move: the plane is trusted near where it was measured.

Alternative heights (``fit_heights=first_touch``): each point's height when it was first
seen touched, which ``PlaneFit`` records, an estimate of the surface rather than of the
groove. Measured here it sits above the surface where the 32-point progress bar's
interpolation marks points touched that are not, the plane then predicts the low side
too high, and drilling a tilted egg was no faster than without plane fitting; so the
default is the paper's rule.

What rules 4-6 guard against, measured here: on a tight mouse skull (curvature radius
6-7 mm) the ring is not planar (it rises and falls twice round the circle), and a plane
from the first radian or two of touched arc put untouched points up to 0.2 mm (present
heights) or 0.8 mm (first-touch heights) below the real surface, where the burr then
meets uncut bone at full feed and the force limit stops the trial.

Units: x, y, z and o_z in m (F_R); alpha, beta dimensionless slopes; gamma in m.
"""

import functools
from collections.abc import Sequence

import numpy as np
from pydrake.systems.framework import BasicVector, Context, LeafSystem

from craniodrill.systems.spline import circle_points_xy

TWO_PI = 2.0 * np.pi

Plane = tuple[float, float, float]  # (alpha, beta, gamma): z = alpha x + beta y + gamma


def fit_plane(
    xy: np.ndarray,
    z: np.ndarray,
    touched: np.ndarray,
    center: Sequence[float] | None = None,
) -> Plane | None:
    """Least-squares plane (alpha, beta, gamma) through the touched points, or None.

    ``xy`` (n, 2) m, ``z`` (n,) m, ``touched`` (n,) bool. The fit runs on coordinates
    relative to ``center`` (default: the mean of all ``xy``, the circle centre for the
    evenly spaced points) scaled by their spread, for conditioning; the coefficients are
    reported in F_R. None when fewer than 3 touched points or they are collinear.
    """
    touched = np.asarray(touched, dtype=bool)
    points = _TouchedPoints(_Circle(xy, center), touched)
    return points.fit(np.asarray(z, dtype=float)[touched])


def touched_arc(phi: np.ndarray, touched: np.ndarray) -> float:
    """The arc (rad) the touched points span: 2*pi minus the largest angular gap between
    consecutive touched points (the wrap gap included); 0 if fewer than 2 are touched."""
    angles = np.sort(np.mod(np.asarray(phi, dtype=float)[np.asarray(touched, dtype=bool)], TWO_PI))
    if angles.size < 2:
        return 0.0
    gaps = np.append(np.diff(angles), angles[0] + TWO_PI - angles[-1])
    return float(TWO_PI - np.max(gaps))


def plane_offsets(
    xy: np.ndarray,
    z: np.ndarray,
    c: np.ndarray,
    min_points: int,
    min_arc: float,
    center: Sequence[float] | None = None,
    surface_z: np.ndarray | None = None,
    margin_sigmas: float = 0.0,
    sigma_floor: float = 0.0,
    reach: float = np.inf,
    max_residual: float = np.inf,
    touch_level: float = 0.0,
) -> tuple[np.ndarray, Plane | None]:
    """The offsets o_z (n,) m and the plane (or None) by the rule in the module docstring.
    ``xy`` (n, 2) m, ``z`` (n,) m, ``c`` (n,) completion; ``center`` (m) defaults to the
    mean of ``xy``; ``surface_z`` (n,) m, the heights the plane is fitted through at the
    touched points (default ``z``: their present heights); ``margin_sigmas`` (k, 1) and
    ``sigma_floor`` (m) set the margin of rule 4 (default 0: onto the plane itself);
    ``max_residual`` (m) is rule 5's bound; ``reach`` (rad) limits rule 6 (default: every
    untouched point moves); ``touch_level`` is rule 1's (default 0, the paper's).
    Non-finite c_i count as untouched.
    """
    rule = _OffsetRule(
        _Circle(xy, center), min_points, min_arc, margin_sigmas, sigma_floor, reach,
        max_residual,
    )
    touched = np.asarray(c, dtype=float) > touch_level  # NaN compares False: untouched
    heights = None if surface_z is None else np.asarray(surface_z, dtype=float)
    return rule.offsets(np.asarray(z, dtype=float), touched, heights)


def angular_distance_to(phi: np.ndarray, touched: np.ndarray) -> np.ndarray:
    """(n,) rad: each angle's distance along the circle to the nearest touched angle."""
    marks = np.sort(np.mod(phi[touched], TWO_PI))
    angles = np.mod(phi, TWO_PI)
    after = np.searchsorted(marks, angles) % marks.size
    gap_after = np.mod(marks[after] - angles, TWO_PI)
    gap_before = np.mod(angles - marks[after - 1], TWO_PI)
    return np.minimum(gap_after, gap_before)


def residual_sigma(xy: np.ndarray, z: np.ndarray, touched: np.ndarray, plane: Plane) -> float:
    """The fit's residual standard deviation over the touched points (n - 3 degrees of
    freedom), m."""
    return _residual_sigma(z[touched], xy[touched, 0], xy[touched, 1], plane)


def _residual_sigma(z: np.ndarray, x: np.ndarray, y: np.ndarray, plane: Plane) -> float:
    alpha, beta, gamma = plane
    residual = z - (alpha * x + beta * y + gamma)
    dof = max(z.size - 3, 1)
    return float(np.sqrt(np.sum(residual**2) / dof))


def prediction_spread(
    xy: np.ndarray,
    z: np.ndarray,
    touched: np.ndarray,
    plane: Plane,
    center: Sequence[float],
    sigma_floor: float,
) -> np.ndarray:
    """(n,) m: the standard deviation of the plane's prediction of a new height at each
    point, ``sigma sqrt(1 + x_i^T (A^T A)^-1 x_i)`` (rule 4 of the module docstring)."""
    sigma = max(residual_sigma(xy, z, touched, plane), float(sigma_floor))
    design = _Circle(xy, center).design
    return sigma * _relative_spread(design, touched)


def _relative_spread(design: np.ndarray, touched: np.ndarray) -> np.ndarray:
    """(n,): ``sqrt(1 + x_i^T (A^T A)^-1 x_i)``, the prediction spread per unit sigma, with
    A the rows of ``design`` (n, 3) at the touched points."""
    normal_inverse = np.linalg.pinv(design[touched].T @ design[touched])
    leverage = np.einsum("ij,jk,ik->i", design, normal_inverse, design)
    return np.sqrt(1.0 + np.maximum(leverage, 0.0))


class _Circle:
    """The fixed geometry of the trajectory points: ``xy`` (n, 2) m and the fit's reference
    point ``center`` (m; default the mean of ``xy``), with what is derived from them."""

    def __init__(self, xy: np.ndarray, center: Sequence[float] | None):
        self.xy = np.asarray(xy, dtype=float)
        self.reference = (
            np.mean(self.xy, axis=0) if center is None else np.asarray(center, dtype=float)
        )
        self.x = self.xy[:, 0].copy()  # m
        self.y = self.xy[:, 1].copy()  # m
        self.relative = self.xy - self.reference  # m
        self.squared_distance = np.sum(self.relative**2, axis=1)  # to the reference, m^2
        self.phi = np.arctan2(
            self.xy[:, 1] - self.reference[1], self.xy[:, 0] - self.reference[0]
        )  # about the reference, rad
        self.design = np.column_stack([self.relative, np.ones(len(self.xy))])  # for rule 4


class _TouchedPoints:
    """What the rule derives from WHICH points are touched, not from their heights.

    The touched set changes a few hundred times in a trial of thousands of updates, so
    ``_OffsetRule`` keeps these for the last set seen: the fit's design matrix, the
    touched arc, the prediction spread per unit sigma and the angular distances. Each
    is computed on first use.
    """

    def __init__(self, circle: _Circle, touched: np.ndarray):
        self.circle = circle
        self.touched = touched
        self.count = int(np.count_nonzero(touched))

    @functools.cached_property
    def arc(self) -> float:
        """``touched_arc``, rad."""
        return touched_arc(self.circle.phi, self.touched)

    @functools.cached_property
    def scaled_design(self) -> tuple[np.ndarray, float]:
        """The least-squares design matrix (count, 3) on coordinates relative to the
        reference scaled by their RMS distance, and that scale (m; 0 if degenerate)."""
        relative = self.circle.relative[self.touched]
        scale = float(np.sqrt(np.mean(self.circle.squared_distance[self.touched])))
        if scale == 0.0:
            return np.empty((0, 3)), scale
        return np.column_stack([relative / scale, np.ones(len(relative))]), scale

    @functools.cached_property
    def xy(self) -> tuple[np.ndarray, np.ndarray]:
        """x and y (m) of the touched points."""
        return self.circle.x[self.touched], self.circle.y[self.touched]

    @functools.cached_property
    def relative_spread(self) -> np.ndarray:
        """(n,) ``_relative_spread`` of the touched set."""
        return _relative_spread(self.circle.design, self.touched)

    @functools.cached_property
    def angular_distance(self) -> np.ndarray:
        """(n,) rad, ``angular_distance_to`` the touched points."""
        return angular_distance_to(self.circle.phi, self.touched)

    def fit(self, touched_z: np.ndarray) -> Plane | None:
        """``fit_plane`` through the heights ``touched_z`` (count,) m of the touched points."""
        if self.count < 3:
            return None
        design, scale = self.scaled_design
        if scale == 0.0:
            return None
        solution, _, rank, _ = np.linalg.lstsq(design, touched_z, rcond=None)
        if rank < 3:
            return None
        alpha, beta = solution[:2] / scale
        reference = self.circle.reference
        gamma = solution[2] - alpha * reference[0] - beta * reference[1]
        return float(alpha), float(beta), float(gamma)


class _OffsetRule:
    """``plane_offsets`` for fixed points and thresholds (its arguments), reused across
    updates: it keeps the ``_TouchedPoints`` of the last touched set, a cache of a pure
    function of the inputs (no state: the results are the same without it)."""

    def __init__(
        self,
        circle: _Circle,
        min_points: int,
        min_arc: float,
        margin_sigmas: float,
        sigma_floor: float,
        reach: float,
        max_residual: float,
    ):
        self._circle = circle
        self._min_points = max(int(min_points), 1)
        self._min_arc = min_arc
        self._margin_sigmas = margin_sigmas
        self._sigma_floor = float(sigma_floor)
        self._reach = reach
        self._max_residual = max_residual
        self._last_key: bytes | None = None
        self._last_points: _TouchedPoints | None = None

    def _touched_points(self, touched: np.ndarray) -> _TouchedPoints:
        key = touched.tobytes()
        if key != self._last_key:
            self._last_key = key
            self._last_points = _TouchedPoints(self._circle, touched.copy())
        return self._last_points

    def offsets(
        self, z: np.ndarray, touched: np.ndarray, surface_z: np.ndarray | None = None
    ) -> tuple[np.ndarray, Plane | None]:
        """o_z (n,) m and the plane (or None) for the present heights ``z`` (n,) m, the
        ``touched`` mask (n,) bool and the heights to fit through (default ``z``)."""
        offsets = np.zeros(len(z))
        points = self._touched_points(touched)
        if points.count < self._min_points or points.arc < self._min_arc:
            return offsets, None
        heights = (z if surface_z is None else surface_z)[points.touched]
        plane = points.fit(heights)
        if plane is None:
            return offsets, None
        sigma = _residual_sigma(heights, *points.xy, plane)
        if sigma > self._max_residual:
            return offsets, None
        alpha, beta, gamma = plane
        on_plane = alpha * self._circle.x + beta * self._circle.y + gamma
        # margin_sigmas * prediction_spread(...), from the sigma computed above.
        margin = self._margin_sigmas * (
            max(sigma, self._sigma_floor) * points.relative_spread
        )
        moving = ~points.touched & (points.angular_distance <= self._reach)
        offsets[moving] = np.minimum(0.0, (on_plane + margin - z)[moving])
        return offsets, plane


class PlaneFit(LeafSystem):
    """Online plane fitting: completion and point heights -> offsets o_z and the plane.

    .. pydrake_system::

        name: plane_fit
        input_ports:
        - c
        - z_points
        output_ports:
        - o_z
        - plane

    - ``c`` (n, dimensionless in [0, 1]): drilling completion level per point.
    - ``z_points`` (n, m): heights of the trajectory points in F_R (from ``z_planner``).
    - ``o_z`` (n, m): offsets for eq. zp (``plane_offsets``).
    - ``plane`` (3): alpha, beta (dimensionless slopes), gamma (m) of
      z = alpha x + beta y + gamma in F_R; NaN when there is no plane.

    The discrete state ``first_touch_z`` (n, m; NaN until then) holds each point's height
    at the first periodic update (``rate_hz``, first at ``offset_s``) that saw it touched;
    the plane is fitted through those heights, and a point once touched stays touched for the fit.

    Direct feedthrough on purpose: both outputs are computed from the current inputs in
    the output calc (a 3-parameter least squares over n points, cheap), not kept in
    periodic state. ``z_planner``'s periodic update pulls ``o_z`` computed from the very
    ``z_points`` it is about to update. A periodic copy would hand it the offset computed
    from the previous step's heights; that offset has already been applied once, so it
    would be applied twice and the untouched points would overshoot below the plane and
    oscillate. ``z_planner``'s output depends on its state only, so there is no loop.

    With ``enabled=False`` (the ablation switch) ``o_z`` is all zeros and ``plane`` all
    NaN; the ports stay the same so the diagram does not change.
    """

    def __init__(
        self,
        center: Sequence[float],
        diameter: float,
        n: int,
        min_points: int,
        min_arc: float,
        enabled: bool = True,
        rate_hz: float = 30.0,
        margin_sigmas: float = 2.0,
        sigma_floor: float = 5e-6,
        reach: float = np.inf,
        max_residual: float = 10e-6,
        fit_heights: str = "current",
        touch_level: float = 0.0,
        offset_s: float = 0.0,
    ):
        super().__init__()
        self._center = np.asarray(center, dtype=float)
        self._xy = circle_points_xy(center, diameter, n)
        self._min_points = int(min_points)
        self._min_arc = float(min_arc)
        self._enabled = bool(enabled)
        self._margin_sigmas = float(margin_sigmas)
        self._sigma_floor = float(sigma_floor)
        self._reach = float(reach)
        self._max_residual = float(max_residual)
        self._touch_level = float(touch_level)
        if fit_heights not in ("current", "first_touch"):
            raise ValueError(f"plane_fit: fit_heights must be current or first_touch, "
                             f"got {fit_heights!r}")
        self._first_touch_fit = fit_heights == "first_touch"
        self._rule = _OffsetRule(
            _Circle(self._xy, self._center), self._min_points, self._min_arc,
            self._margin_sigmas, self._sigma_floor, self._reach, self._max_residual,
        )
        self._zeros = np.zeros(n)
        self._c = self.DeclareVectorInputPort("c", n)
        self._z_points = self.DeclareVectorInputPort("z_points", n)
        self._first_touch = self.DeclareDiscreteState(np.full(n, np.nan))
        self.DeclarePeriodicDiscreteUpdateEvent(1.0 / rate_hz, offset_s,
                                               self._record_first_touch)
        self.DeclareVectorOutputPort("o_z", n, self._calc_offsets)
        self.DeclareVectorOutputPort("plane", 3, self._calc_plane)

    def _record_first_touch(self, context: Context, discrete_state) -> None:
        first = context.get_discrete_state(self._first_touch).value()
        touched = self._c.Eval(context) > self._touch_level  # NaN compares False
        new = touched & np.isnan(first)
        if np.count_nonzero(new):  # a C call; ndarray.any goes through a Python wrapper
            first = first.copy()
            first[new] = self._z_points.Eval(context)[new]
            discrete_state.set_value(self._first_touch, first)

    def _fit(self, context: Context) -> tuple[np.ndarray, Plane | None]:
        first = context.get_discrete_state(self._first_touch).value()
        z = self._z_points.Eval(context)
        seen = ~np.isnan(first)
        # Touched: seen touched at an update (sticky), or touched right now (its first
        # touch is recorded at the next update; until then its present height stands in).
        touched = seen | (self._c.Eval(context) > self._touch_level)  # NaN: untouched
        surface_z = np.where(seen, first, z) if self._first_touch_fit else None
        return self._rule.offsets(z, touched, surface_z)

    def _calc_offsets(self, context: Context, output: BasicVector) -> None:
        if not self._enabled:
            output.SetFromVector(self._zeros)
            return
        output.SetFromVector(self._fit(context)[0])

    def _calc_plane(self, context: Context, output: BasicVector) -> None:
        plane = self._fit(context)[1] if self._enabled else None
        output.SetFromVector(np.full(3, np.nan) if plane is None else np.asarray(plane))
