"""Continuous trajectory: Kruger's constrained cubic spline in (phi, z), periodic.

Paper Sec. "Continuous trajectory generation: constrained cubic spline interpolation"
(eqs. cylindrical, ti, szi, sz1, szn, abcd). The n trajectory points sit on a circle of
diameter d about (x0, y0) in F_R at the angles phi_i = -pi + 2*pi*i/n, i = 0..n-1 (the
paper counts from 1; here from 0). Their heights z_i come from the z planner. The curve
s(phi) joins them with one cubic per segment whose end slopes are fixed by Kruger's rule,
so it never overshoots between two neighbouring points (a standard cubic spline does,
and an overshoot below the lower knot drives the burr into the membrane).

Slopes (eqs. ti, szi, sz1, szn). For point i with left neighbour i-1 and right neighbour
i+1, taken cyclically (the circle closes: the left neighbour of point 0 is point n-1 at
phi_{n-1} - 2*pi, the right neighbour of point n-1 is point 0 at phi_0 + 2*pi)::

    t_i      = (z_{i+1} - z_i) (z_i - z_{i-1})
    dz/dphi_i = 2 / ((phi_{i+1} - phi_i)/(z_{i+1} - z_i) + (phi_i - phi_{i-1})/(z_i - z_{i-1}))
               if t_i > 0, else 0,

i.e. the harmonic mean of the two secant slopes when they have the same sign, and zero
at a local extremum or next to a plateau. Eq. szn as printed has ``p_1`` where
``p_{z,1}`` is meant; the cyclic rule above is its evident intent. The harmonic mean is
at most twice the smaller secant, so each cubic Hermite segment satisfies the
Fritsch-Carlson monotonicity condition and stays within the range of its two end values.

Segments (eq. abcd). The paper solves a 4x4 system in global phi for each segment. Here
each segment is the same cubic Hermite polynomial written in the local coordinate
u = phi - phi_i (``hermite_coefficients``): identical curve, but the global-phi
Vandermonde matrix (entries up to pi^3, near-equal rows for short segments) is badly
conditioned at n = 320 while the local form is not.

Evaluation. The four coefficient rows (one value per segment each) are stored and
evaluated directly: the segment by a binary search of the segment starts, then
((d + c u) + b u^2) + a u^3 in that order. Order and half-open segments are those of
scipy's ``PPoly``, which this replaces with the very same numbers: building two ``PPoly``
objects at every 30 Hz refit cost more than the whole fit.

Units: phi in rad, z in m, dz/dphi in m/rad, time in s, positions in m, velocities in
m/s, all in F_R.
"""

import bisect
import functools
import math
from collections.abc import Sequence

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import BasicVector, Context, LeafSystem, State

TWO_PI = 2.0 * math.pi


def circle_angles(n: int) -> np.ndarray:
    """The n angles phi_i = -pi + 2*pi*i/n, i = 0..n-1, evenly in [-pi, pi), rad."""
    if n < 1:
        raise ValueError(f"circle_angles: n must be positive, got {n}")
    return -math.pi + TWO_PI * np.arange(n) / n


def circle_points_xy(center: Sequence[float], diameter: float, n: int) -> np.ndarray:
    """The (n, 2) x-y positions (m, F_R) of the trajectory points on the circle."""
    x0, y0 = (float(value) for value in center)
    phi = circle_angles(n)
    radius = 0.5 * diameter
    return np.column_stack([x0 + radius * np.cos(phi), y0 + radius * np.sin(phi)])


def constrained_slopes(phi: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Kruger's knot slopes dz/dphi (m/rad) of the periodic curve (eqs. ti, szi, sz1, szn).

    ``phi`` (n,) must be strictly increasing and span less than one turn; neighbours are
    taken cyclically with the 2*pi shift on the wrap.
    """
    phi = np.asarray(phi, dtype=float)
    z = np.asarray(z, dtype=float)
    _check_knots(phi, z)
    return _KnotSpacing(phi).slopes_and_secants(z)[0]


def _check_knots(phi: np.ndarray, z: np.ndarray) -> None:
    if phi.ndim != 1 or z.shape != phi.shape:
        raise ValueError(f"spline knots: phi {phi.shape} and z {z.shape} must be equal 1-D")
    if phi.size < 2:
        raise ValueError("spline knots: need at least 2 points")
    if (phi[1:] - phi[:-1] <= 0.0).any() or phi[-1] - phi[0] >= TWO_PI:
        raise ValueError("spline knots: phi must increase strictly within one turn")
    _check_heights(z)


def _check_heights(z: np.ndarray) -> None:
    # count_nonzero: a C call, where ndarray.all goes through a Python wrapper (refit path).
    if np.count_nonzero(np.isfinite(z)) != z.size:
        raise ValueError("spline knots: z must be finite")


class _KnotSpacing:
    """What the fit needs from the knot angles alone, computed once per set of angles:
    the Spline block refits on the same angles at every update.

    ``phi`` (n,) rad, checked by the caller (``_check_knots``).
    """

    def __init__(self, phi: np.ndarray):
        self.phi = _read_only(phi)
        first, last = float(phi[0]), float(phi[-1])
        self.start = first  # rad
        # The closed curve's last segment, from phi_{n-1}, ends at phi_0 + 2*pi.
        end = first + TWO_PI
        self.period = end - first  # rad (2*pi up to rounding)
        # phi_{i+1} - phi_i, wrap included, rad.
        self.width = np.concatenate((phi[1:], [end])) - phi
        self.width_squared = self.width**2  # rad^2
        # phi_i - phi_{i-1}, with phi_{n-1} - 2*pi left of phi_0, rad.
        self.left_width = phi - np.concatenate(([last - TWO_PI], phi[:-1]))

    @functools.cached_property
    def starts(self) -> list[float]:
        """The segment starts phi_i as floats, for a scalar binary search, rad."""
        return self.phi.tolist()

    def slopes_and_secants(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The knot slopes (n,) m/rad and the secant slopes (z_{i+1} - z_i)/(phi_{i+1} -
        phi_i) (n,) m/rad of the heights ``z`` (n,) m, both taken cyclically."""
        z_closed = np.concatenate((z, z[:1]))
        dz_right = z_closed[1:] - z_closed[:-1]  # z_{i+1} - z_i
        dz_left = np.concatenate((dz_right[-1:], dz_right[:-1]))  # z_i - z_{i-1}
        secant_right = dz_right / self.width
        secant_left = dz_left / self.left_width
        # t_i > 0 tested by signs, not by the product, so tiny differences cannot underflow.
        same_sign = np.sign(dz_right) * np.sign(dz_left) > 0
        slopes = np.zeros(len(z))
        # 2 / (1/s_r + 1/s_l) = 2 s_r s_l / (s_r + s_l), written only where same_sign (the
        # sum is nonzero there); elsewhere the slope stays 0.
        np.divide(2.0 * (secant_right * secant_left), secant_right + secant_left,
                  out=slopes, where=same_sign)
        return slopes, secant_right


def hermite_coefficients(x: np.ndarray, y: np.ndarray, slopes: np.ndarray) -> np.ndarray:
    """Eq. abcd per segment, in local coordinates u = phi - phi_i (same polynomial, better
    conditioned than the paper's 4x4 inverse in global phi): (4, n-1) coefficients of
    u^3, u^2, u, 1 of the cubic through (x_i, y_i), (x_i+1, y_i+1) with end slopes."""
    h = np.diff(x)
    return np.vstack(_hermite_rows(h, h**2, np.diff(y) / h, slopes[:-1], slopes[1:], y[:-1]))


def _hermite_rows(
    h: np.ndarray,
    h_squared: np.ndarray,
    secant: np.ndarray,
    left: np.ndarray,
    right: np.ndarray,
    y_left: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The four rows of ``hermite_coefficients`` from the segment widths ``h`` (and their
    squares), secant slopes, end slopes and left heights, one per segment."""
    return (
        (left + right - 2.0 * secant) / h_squared,
        (3.0 * secant - 2.0 * left - right) / h,
        left,
        y_left,
    )


class ConstrainedPeriodicSpline:
    """The periodic constrained cubic spline s(phi) through the knots (phi_i, z_i).

    Evaluates at any phi (rad; periodic with 2*pi), vectorised; returns m and m/rad.
    """

    def __init__(self, phi: np.ndarray, z: np.ndarray):
        phi = np.asarray(phi, dtype=float)
        z = np.asarray(z, dtype=float)
        _check_knots(phi, z)
        self._fit(_KnotSpacing(phi), z)

    @classmethod
    def _on_knots(cls, knots: _KnotSpacing, z: np.ndarray) -> "ConstrainedPeriodicSpline":
        """The spline on angles already checked and spaced (``knots``) through the finite
        heights ``z`` (n,) m: the refit path, which checks the angles only once."""
        spline = cls.__new__(cls)
        spline._fit(knots, z)
        return spline

    def _fit(self, knots: _KnotSpacing, z: np.ndarray) -> None:
        slopes, secant = knots.slopes_and_secants(z)
        slopes_right = np.concatenate((slopes[1:], slopes[:1]))  # the wrap ends at knot 0
        self._knots = knots
        # The u^3, u^2, u, 1 coefficients (n,) each, one per segment: the rows of
        # ``hermite_coefficients``, kept apart so that evaluation indexes each directly.
        self._a, self._b, self._c, self._d = _hermite_rows(
            knots.width, knots.width_squared, secant, slopes, slopes_right, z
        )
        self.knots_phi = knots.phi
        self.knots_z = _read_only(z)
        slopes.flags.writeable = False
        self.knot_slopes = slopes

    def __call__(self, phi: float | np.ndarray) -> float | np.ndarray:
        """s(phi), m."""
        segment, u = self._locate(phi)
        u_squared = u * u
        value = ((self._d[segment] + self._c[segment] * u) + self._b[segment] * u_squared
                 + self._a[segment] * (u_squared * u))
        return _scalar_or_array(value)

    def derivative(self, phi: float | np.ndarray) -> float | np.ndarray:
        """ds/dphi, m/rad."""
        segment, u = self._locate(phi)
        slope = (self._c[segment] + (2.0 * self._b[segment]) * u
                 + (3.0 * self._a[segment]) * (u * u))
        return _scalar_or_array(slope)

    def _locate(self, phi: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The segment index holding each phi (wrapped into the first turn), and the local
        coordinate u (rad) there."""
        knots = self._knots
        wrapped = knots.start + (np.asarray(phi, dtype=float) - knots.start) % knots.period
        # Searching the segment starts only: segments are half-open [phi_i, phi_i+1) and
        # the last one closed (an angle wrapped onto its end stays in it), as in PPoly.
        segment = knots.phi.searchsorted(wrapped, side="right") - 1
        return segment, wrapped - knots.phi[segment]

    def value_and_slope(self, phi: float) -> tuple[float, float]:
        """(s(phi) m, ds/dphi m/rad) at one angle (rad), in plain floats: the same numbers
        as ``__call__`` and ``derivative`` without their array overhead."""
        knots = self._knots
        wrapped = knots.start + (float(phi) - knots.start) % knots.period
        segment = bisect.bisect_right(knots.starts, wrapped) - 1  # as in _locate
        u = wrapped - knots.starts[segment]
        a, b = float(self._a[segment]), float(self._b[segment])
        c, d = float(self._c[segment]), float(self._d[segment])
        u_squared = u * u
        value = ((d + c * u) + b * u_squared) + a * (u_squared * u)
        return value, (c + (2.0 * b) * u) + (3.0 * a) * u_squared

    def __deepcopy__(self, memo: dict) -> "ConstrainedPeriodicSpline":
        return self  # immutable


def _read_only(array: np.ndarray) -> np.ndarray:
    array = np.array(array, dtype=float)
    array.flags.writeable = False
    return array


def _scalar_or_array(values: np.ndarray) -> float | np.ndarray:
    return float(values) if np.ndim(values) == 0 else values


class TipTrajectory:
    """An immutable snapshot of the drill-tip trajectory in F_R.

    The tip goes round the circle counter-clockwise (seen from +z) at a constant rate::

        phi(t) = phi_start + angular_velocity (t - t_start)        rad
        p(t)   = (x0 + r cos phi, y0 + r sin phi, s(phi))          m
        v(t)   = angular_velocity (-r sin phi, r cos phi, s'(phi))  m/s

    with r = diameter/2 and s the constrained spline. Copying returns the same object
    (it is immutable), so Drake's abstract-value clones cost nothing.
    """

    __slots__ = ("center", "radius", "phi_start", "angular_velocity", "t_start", "spline")

    def __init__(
        self,
        center: Sequence[float],
        diameter: float,
        phi_start: float,
        angular_velocity: float,
        t_start: float,
        spline: ConstrainedPeriodicSpline,
    ):
        setter = super().__setattr__
        setter("center", tuple(float(value) for value in center))  # (x0, y0), m
        setter("radius", 0.5 * float(diameter))  # m
        setter("phi_start", float(phi_start))  # rad
        setter("angular_velocity", float(angular_velocity))  # rad/s
        setter("t_start", float(t_start))  # s
        setter("spline", spline)

    def __setattr__(self, name: str, value: object) -> None:
        raise AttributeError("TipTrajectory is immutable")

    def __deepcopy__(self, memo: dict) -> "TipTrajectory":
        return self

    def __copy__(self) -> "TipTrajectory":
        return self

    def phase(self, t: float | np.ndarray) -> float | np.ndarray:
        """phi(t), rad (not wrapped)."""
        return self.phi_start + self.angular_velocity * (np.asarray(t, dtype=float) - self.t_start)

    def positions(self, times: np.ndarray) -> np.ndarray:
        """Tip positions (k, 3), m, at the times (k,), s."""
        phi = np.atleast_1d(self.phase(times))
        positions = np.empty((phi.size, 3))
        positions[:, 0] = self.center[0] + self.radius * np.cos(phi)
        positions[:, 1] = self.center[1] + self.radius * np.sin(phi)
        positions[:, 2] = self.spline(phi)
        return positions

    def velocities(self, times: np.ndarray) -> np.ndarray:
        """Tip velocities (k, 3), m/s, at the times (k,), s."""
        phi = np.atleast_1d(self.phase(times))
        omega = self.angular_velocity
        velocities = np.empty((phi.size, 3))
        velocities[:, 0] = omega * (-self.radius * np.sin(phi))
        velocities[:, 1] = omega * (self.radius * np.cos(phi))
        velocities[:, 2] = omega * self.spline.derivative(phi)
        return velocities

    def position(self, t: float) -> np.ndarray:
        """Tip position (3,), m, at time t, s."""
        return np.array(self.position_and_velocity(t)[:3])

    def velocity(self, t: float) -> np.ndarray:
        """Tip velocity (3,), m/s, at time t, s."""
        return np.array(self.position_and_velocity(t)[3:])

    def position_and_velocity(self, t: float) -> tuple[float, ...]:
        """(x, y, z) m then (vx, vy, vz) m/s at one time t (s): the formulas of
        ``positions`` and ``velocities`` in plain floats, for per-step output calcs."""
        phi = self.phase_at(t)
        cos_phi, sin_phi = math.cos(phi), math.sin(phi)
        height, slope = self.spline.value_and_slope(phi)
        omega, radius = self.angular_velocity, self.radius
        return (
            self.center[0] + radius * cos_phi,
            self.center[1] + radius * sin_phi,
            height,
            omega * (-radius * sin_phi),
            omega * (radius * cos_phi),
            omega * slope,
        )

    def phase_at(self, t: float) -> float:
        """phi(t) at one time t (s), rad (not wrapped), as a float."""
        return self.phi_start + self.angular_velocity * (float(t) - self.t_start)


def fit_tip_trajectory(
    center: Sequence[float],
    diameter: float,
    z_points: np.ndarray,
    period_s: float,
    phi_start: float = -math.pi,
    t_start: float = 0.0,
) -> TipTrajectory:
    """The tip trajectory through the n points at heights ``z_points`` (m)."""
    z_points = np.asarray(z_points, dtype=float)
    spline = ConstrainedPeriodicSpline(circle_angles(z_points.size), z_points)
    return TipTrajectory(center, diameter, phi_start, TWO_PI / period_s, t_start, spline)


class Spline(LeafSystem):
    """The constrained-spline block: trajectory points -> drill-tip trajectory and target.

    .. pydrake_system::

        name: spline
        input_ports:
        - z_points
        output_ports:
        - tip_trajectory
        - tip_target

    - ``z_points`` (n, m): heights of the trajectory points in F_R, at the angles
      ``circle_angles(n)``.
    - ``tip_trajectory`` (abstract ``TipTrajectory``): the latest fitted trajectory (for
      an IK that looks ahead over a horizon).
    - ``tip_target`` (6): tip position (m) then velocity (m/s) in F_R at the context time,
      evaluated from the stored trajectory.

    The spline is refitted every 1/rate_hz s (first at ``offset_s``) in a periodic
    unrestricted update, and once at initialization so that it is valid at t = 0. Set the
    initial heights before ``Simulator.Initialize``. A periodic refit reads ``z_points`` as
    it stands before a simultaneous z planner update, so the trajectory lags the points by
    one period unless the z planner ticks earlier (the hardware diagram's stage offsets).
    """

    def __init__(
        self,
        center: Sequence[float],
        diameter: float,
        n: int,
        period_s: float,
        rate_hz: float,
        phi_start: float = -math.pi,
        t_start: float = 0.0,
        offset_s: float = 0.0,
    ):
        super().__init__()
        self._center = tuple(float(value) for value in center)
        self._diameter = float(diameter)
        self._period_s = float(period_s)
        self._phi_start = float(phi_start)
        self._t_start = float(t_start)
        self._angular_velocity = TWO_PI / self._period_s  # rad/s, as fit_tip_trajectory
        # The knot angles never change: check and space them once, not at every refit.
        self._knots = _KnotSpacing(circle_angles(n))
        self._z_points = self.DeclareVectorInputPort("z_points", n)
        initial = fit_tip_trajectory(
            self._center, self._diameter, np.zeros(n), self._period_s, phi_start, t_start
        )
        self._trajectory_index = self.DeclareAbstractState(AbstractValue.Make(initial))
        self.DeclarePeriodicUnrestrictedUpdateEvent(1.0 / rate_hz, offset_s, self._refit)
        self.DeclareInitializationUnrestrictedUpdateEvent(self._refit)
        self.DeclareStateOutputPort("tip_trajectory", self._trajectory_index)
        self.DeclareVectorOutputPort(
            "tip_target",
            6,
            self._calc_tip_target,
            prerequisites_of_calc={
                self.time_ticket(),
                self.abstract_state_ticket(self._trajectory_index),
            },
        )

    def _refit(self, context: Context, state: State) -> None:
        # fit_tip_trajectory on the precomputed knot spacing; only the heights, which come
        # from another block, are checked here.
        z = self._z_points.Eval(context)
        _check_heights(z)
        trajectory = TipTrajectory(
            self._center,
            self._diameter,
            self._phi_start,
            self._angular_velocity,
            self._t_start,
            ConstrainedPeriodicSpline._on_knots(self._knots, z),
        )
        state.get_mutable_abstract_state(self._trajectory_index).set_value(trajectory)

    def _calc_tip_target(self, context: Context, output: BasicVector) -> None:
        trajectory: TipTrajectory = context.get_abstract_state(self._trajectory_index).get_value()
        output.SetFromVector(trajectory.position_and_velocity(context.get_time()))
