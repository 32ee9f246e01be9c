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
u = phi - phi_i (``hermite_coefficients``, evaluated by scipy's ``PPoly``): identical
curve, but the global-phi Vandermonde matrix (entries up to pi^3, near-equal rows for
short segments) is badly conditioned at n = 320 while the local form is not.

Units: phi in rad, z in m, dz/dphi in m/rad, time in s, positions in m, velocities in
m/s, all in F_R.
"""

import math
from collections.abc import Sequence

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import BasicVector, Context, LeafSystem, State
from scipy.interpolate import PPoly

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
    phi_right = np.append(phi[1:], phi[0] + TWO_PI)
    phi_left = np.insert(phi[:-1], 0, phi[-1] - TWO_PI)
    dz_right = np.roll(z, -1) - z
    dz_left = z - np.roll(z, 1)
    secant_right = dz_right / (phi_right - phi)
    secant_left = dz_left / (phi - phi_left)
    # t_i > 0 tested by signs, not by the product, so tiny differences cannot underflow.
    same_sign = np.sign(dz_right) * np.sign(dz_left) > 0
    slopes = np.zeros_like(z)
    # 2 / (1/s_r + 1/s_l) = 2 s_r s_l / (s_r + s_l); the sum is nonzero where same_sign.
    product = secant_right[same_sign] * secant_left[same_sign]
    slopes[same_sign] = 2.0 * product / (secant_right[same_sign] + secant_left[same_sign])
    return slopes


def _check_knots(phi: np.ndarray, z: np.ndarray) -> None:
    if phi.ndim != 1 or z.shape != phi.shape:
        raise ValueError(f"spline knots: phi {phi.shape} and z {z.shape} must be equal 1-D")
    if phi.size < 2:
        raise ValueError("spline knots: need at least 2 points")
    if np.any(np.diff(phi) <= 0.0) or phi[-1] - phi[0] >= TWO_PI:
        raise ValueError("spline knots: phi must increase strictly within one turn")
    if not np.all(np.isfinite(z)):
        raise ValueError("spline knots: z must be finite")


def hermite_coefficients(x: np.ndarray, y: np.ndarray, slopes: np.ndarray) -> np.ndarray:
    """Eq. abcd per segment, in local coordinates u = phi - phi_i (same polynomial, better
    conditioned than the paper's 4x4 inverse in global phi): (4, n-1) coefficients of
    u^3, u^2, u, 1 of the cubic through (x_i, y_i), (x_i+1, y_i+1) with end slopes."""
    h = np.diff(x)
    secant = np.diff(y) / h
    left, right = slopes[:-1], slopes[1:]
    return np.vstack([
        (left + right - 2.0 * secant) / h**2,
        (3.0 * secant - 2.0 * left - right) / h,
        left,
        y[:-1],
    ])


class ConstrainedPeriodicSpline:
    """The periodic constrained cubic spline s(phi) through the knots (phi_i, z_i).

    Evaluates at any phi (rad; periodic with 2*pi), vectorised; returns m and m/rad.
    """

    def __init__(self, phi: np.ndarray, z: np.ndarray):
        phi = np.asarray(phi, dtype=float)
        z = np.asarray(z, dtype=float)
        slopes = constrained_slopes(phi, z)
        # Close the curve: the segment from phi_{n-1} to phi_0 + 2*pi ends at knot 0.
        breaks = np.append(phi, phi[0] + TWO_PI)
        self._curve = PPoly(
            hermite_coefficients(breaks, np.append(z, z[0]), np.append(slopes, slopes[0])),
            breaks, extrapolate="periodic",
        )
        self._slope_curve = self._curve.derivative()
        self.knots_phi = _read_only(phi)
        self.knots_z = _read_only(z)
        self.knot_slopes = _read_only(slopes)

    def __call__(self, phi: float | np.ndarray) -> float | np.ndarray:
        """s(phi), m."""
        return _scalar_or_array(self._curve(phi))

    def derivative(self, phi: float | np.ndarray) -> float | np.ndarray:
        """ds/dphi, m/rad."""
        return _scalar_or_array(self._slope_curve(phi))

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
        x0, y0 = self.center
        return np.column_stack(
            [
                x0 + self.radius * np.cos(phi),
                y0 + self.radius * np.sin(phi),
                np.atleast_1d(self.spline(phi)),
            ]
        )

    def velocities(self, times: np.ndarray) -> np.ndarray:
        """Tip velocities (k, 3), m/s, at the times (k,), s."""
        phi = np.atleast_1d(self.phase(times))
        omega = self.angular_velocity
        return omega * np.column_stack(
            [
                -self.radius * np.sin(phi),
                self.radius * np.cos(phi),
                np.atleast_1d(self.spline.derivative(phi)),
            ]
        )

    def position(self, t: float) -> np.ndarray:
        """Tip position (3,), m, at time t, s."""
        return self.positions(np.array([t]))[0]

    def velocity(self, t: float) -> np.ndarray:
        """Tip velocity (3,), m/s, at time t, s."""
        return self.velocities(np.array([t]))[0]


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

    The spline is refitted every 1/rate_hz s in a periodic unrestricted update, and once
    at initialization so that it is valid at t = 0. Set the initial heights before
    ``Simulator.Initialize``. A periodic refit reads ``z_points`` as it stands before the
    simultaneous z planner update, so the trajectory lags the points by one period.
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
    ):
        super().__init__()
        self._center = tuple(float(value) for value in center)
        self._diameter = float(diameter)
        self._period_s = float(period_s)
        self._phi_start = float(phi_start)
        self._t_start = float(t_start)
        self._z_points = self.DeclareVectorInputPort("z_points", n)
        initial = fit_tip_trajectory(
            self._center, self._diameter, np.zeros(n), self._period_s, phi_start, t_start
        )
        self._trajectory_index = self.DeclareAbstractState(AbstractValue.Make(initial))
        self.DeclarePeriodicUnrestrictedUpdateEvent(1.0 / rate_hz, 0.0, self._refit)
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
        trajectory = fit_tip_trajectory(
            self._center,
            self._diameter,
            self._z_points.Eval(context),
            self._period_s,
            self._phi_start,
            self._t_start,
        )
        state.get_mutable_abstract_state(self._trajectory_index).set_value(trajectory)

    def _calc_tip_target(self, context: Context, output: BasicVector) -> None:
        trajectory: TipTrajectory = context.get_abstract_state(self._trajectory_index).get_value()
        t = context.get_time()
        output.SetFromVector(np.concatenate([trajectory.position(t), trajectory.velocity(t)]))
