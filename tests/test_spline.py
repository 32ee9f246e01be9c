"""Constrained periodic cubic spline, the tip trajectory and the Spline LeafSystem."""

import copy
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from scipy.interpolate import CubicSpline

from craniodrill.systems.spline import (
    ConstrainedPeriodicSpline,
    Spline,
    TipTrajectory,
    circle_angles,
    circle_points_xy,
    constrained_slopes,
    fit_tip_trajectory,
)

TWO_PI = 2.0 * math.pi
CENTER = (0.45, -0.12)  # m
DIAMETER = 0.008  # m
PERIOD_S = 16.0  # s


def _segment_samples(phi: np.ndarray, samples_per_segment: int = 41):
    """Dense phi samples of every segment, the wrap segment included, with the indices of
    each segment's two knots."""
    n = phi.size
    right = np.append(phi[1:], phi[0] + TWO_PI)
    u = np.linspace(0.0, 1.0, samples_per_segment)
    points = phi[:, None] + u[None, :] * (right - phi)[:, None]
    return points, np.arange(n), (np.arange(n) + 1) % n


# --- geometry -----------------------------------------------------------------------


def test_circle_angles_and_points():
    phi = circle_angles(4)
    np.testing.assert_allclose(phi, [-math.pi, -math.pi / 2, 0.0, math.pi / 2], atol=1e-15)
    xy = circle_points_xy((1.0, 2.0), 0.5, 4)
    np.testing.assert_allclose(xy, [[0.75, 2.0], [1.0, 1.75], [1.25, 2.0], [1.0, 2.25]], atol=1e-15)


# --- slopes by hand -----------------------------------------------------------------


def test_slopes_by_hand_on_four_even_points():
    h = math.pi / 2
    phi = circle_angles(4)
    z = np.array([0.0, 1.0, 3.0, 1.0])
    slopes = constrained_slopes(phi, z)
    # Point 0: local minimum (wrap neighbour z_3 = 1 on its left) -> 0.
    # Point 1: secants 1/h and 2/h -> harmonic mean 2 (1/h)(2/h) / (3/h) = 4 / (3h).
    # Point 2: local maximum -> 0.   Point 3: secants -2/h and -1/h -> -4 / (3h).
    np.testing.assert_allclose(slopes, [0.0, 4 / (3 * h), 0.0, -4 / (3 * h)], atol=1e-15)


def test_plateau_gives_zero_slope():
    phi = circle_angles(5)
    z = np.array([0.0, 1.0, 1.0, 2.0, 0.5])
    slopes = constrained_slopes(phi, z)
    assert slopes[1] == 0.0 and slopes[2] == 0.0


def test_first_point_uses_last_point_shifted_by_minus_two_pi():
    """Eq. sz1 on uneven spacing: the left neighbour of point 0 is point n-1 at
    phi_{n-1} - 2 pi."""
    phi = np.array([-math.pi, -1.0, 0.5, 2.0, 2.5])
    z = np.array([1.0, 2.0, 4.0, 3.0, 0.5])
    expected = 2.0 / ((-1.0 + math.pi) / (2.0 - 1.0) + (math.pi - 2.5) / (1.0 - 0.5))
    slopes = constrained_slopes(phi, z)
    assert slopes[0] == pytest.approx(expected, rel=1e-14)
    assert slopes[4] == 0.0  # 3 -> 0.5 -> 1 (wrap): local minimum


def test_last_point_uses_first_point_shifted_by_plus_two_pi():
    """Eq. szn (with p_{z,1} for the printed p_1): the right neighbour of point n-1 is
    point 0 at phi_0 + 2 pi."""
    phi = np.array([-math.pi, -1.0, 0.5, 2.0, 2.5])
    z = np.array([0.5, 3.0, 4.0, 2.0, 1.0])
    expected = 2.0 / ((math.pi - 2.5) / (0.5 - 1.0) + (2.5 - 2.0) / (1.0 - 2.0))
    slopes = constrained_slopes(phi, z)
    assert slopes[4] == pytest.approx(expected, rel=1e-14)
    assert slopes[4] < 0.0
    assert slopes[0] == 0.0  # 1 -> 0.5 -> 3: local minimum


def test_slopes_match_an_index_by_index_reference():
    rng = np.random.default_rng(3)
    n = 17
    phi = np.sort(rng.uniform(-math.pi, math.pi, n))
    z = rng.uniform(-1e-3, 1e-3, n)
    reference = np.zeros(n)
    for i in range(n):
        phi_left = phi[i - 1] - (TWO_PI if i == 0 else 0.0)
        phi_right = phi[(i + 1) % n] + (TWO_PI if i == n - 1 else 0.0)
        dz_left, dz_right = z[i] - z[i - 1], z[(i + 1) % n] - z[i]
        if dz_left * dz_right > 0:
            reference[i] = 2.0 / ((phi_right - phi[i]) / dz_right + (phi[i] - phi_left) / dz_left)
    np.testing.assert_allclose(constrained_slopes(phi, z), reference, rtol=1e-12, atol=0.0)


def test_bad_knots_are_refused():
    with pytest.raises(ValueError):
        constrained_slopes(np.array([0.0, 0.0, 1.0]), np.zeros(3))
    with pytest.raises(ValueError):
        constrained_slopes(np.array([-math.pi, math.pi]), np.zeros(2))
    with pytest.raises(ValueError):
        constrained_slopes(circle_angles(3), np.array([0.0, np.nan, 0.0]))


# --- the curve ----------------------------------------------------------------------


def _random_case(seed: int, n: int = 24):
    rng = np.random.default_rng(seed)
    phi = circle_angles(n)
    z = rng.uniform(-1e-3, 1e-3, n)
    z[5:8] = z[5]  # a plateau
    return phi, z, ConstrainedPeriodicSpline(phi, z)


def test_curve_interpolates_the_knots_and_their_slopes():
    phi, z, spline = _random_case(0)
    np.testing.assert_allclose(spline(phi), z, rtol=0, atol=1e-15)
    np.testing.assert_allclose(spline(phi + TWO_PI), z, rtol=0, atol=1e-15)
    np.testing.assert_allclose(spline(phi - TWO_PI), z, rtol=0, atol=1e-15)
    np.testing.assert_allclose(
        spline.derivative(phi), constrained_slopes(phi, z), rtol=0, atol=1e-15
    )
    assert spline(math.pi) == pytest.approx(z[0], abs=1e-15)  # the wrap closes
    assert isinstance(spline(0.1), float)


def test_value_and_slope_are_continuous_at_every_knot_including_the_wrap():
    phi, z, spline = _random_case(1)
    eps = 1e-9
    knots = np.append(phi, math.pi)  # pi is the wrap knot (= phi_0 + 2 pi)
    slope_scale = np.max(np.abs(spline.derivative(np.linspace(-4, 4, 2001))))
    # The two sides differ by about 2 eps times the slope; a jump would be far larger.
    np.testing.assert_allclose(
        spline(knots - eps), spline(knots + eps), rtol=0, atol=3 * eps * slope_scale
    )
    np.testing.assert_allclose(
        spline.derivative(knots - eps),
        spline.derivative(knots + eps),
        rtol=0,
        atol=1e-6 * slope_scale,
    )


z_values = st.one_of(
    st.floats(min_value=-1e-3, max_value=1e-3, allow_nan=False),
    st.sampled_from([-1e-3, -2.5e-4, 0.0, 3e-4, 1e-3]),  # repeats give plateaus
)


@settings(max_examples=200, deadline=None)
@given(
    st.integers(min_value=4, max_value=64).flatmap(
        lambda n: st.lists(z_values, min_size=n, max_size=n)
    )
)
def test_curve_never_leaves_the_range_of_its_two_knots(z_list):
    z = np.array(z_list)
    phi = circle_angles(z.size)
    spline = ConstrainedPeriodicSpline(phi, z)
    samples, left, right = _segment_samples(phi)
    values = spline(samples)
    low = np.minimum(z[left], z[right])[:, None]
    high = np.maximum(z[left], z[right])[:, None]
    assert np.all(values >= low - 1e-12)
    assert np.all(values <= high + 1e-12)


@settings(max_examples=100, deadline=None)
@given(
    st.integers(min_value=4, max_value=32).flatmap(
        lambda n: st.tuples(
            st.lists(st.floats(min_value=0.05, max_value=1.0), min_size=n, max_size=n),
            st.lists(z_values, min_size=n, max_size=n),
        )
    )
)
def test_curve_stays_in_range_on_uneven_knots(gaps_and_z):
    gaps, z_list = gaps_and_z
    gaps = np.array(gaps) / np.sum(gaps) * TWO_PI  # n positive gaps that close the circle
    phi = -math.pi + np.concatenate([[0.0], np.cumsum(gaps[:-1])])
    z = np.array(z_list)
    spline = ConstrainedPeriodicSpline(phi, z)
    samples, left, right = _segment_samples(phi)
    values = spline(samples)
    assert np.all(values >= np.minimum(z[left], z[right])[:, None] - 1e-12)
    assert np.all(values <= np.maximum(z[left], z[right])[:, None] + 1e-12)


def test_standard_periodic_cubic_spline_overshoots_where_the_constrained_one_does_not():
    """The property above is not vacuous: a standard periodic spline through a step dips
    below the flat knots (into the membrane) and rises above the high ones."""
    phi = circle_angles(8)
    z = np.array([0.0, 0.0, 0.0, 0.0, 1e-3, 1e-3, 1e-3, 1e-3])
    standard = CubicSpline(np.append(phi, math.pi), np.append(z, z[0]), bc_type="periodic")
    constrained = ConstrainedPeriodicSpline(phi, z)
    samples, left, right = _segment_samples(phi, 201)
    low = np.minimum(z[left], z[right])[:, None]
    high = np.maximum(z[left], z[right])[:, None]
    standard_excess = np.maximum(low - standard(samples), standard(samples) - high)
    constrained_excess = np.maximum(low - constrained(samples), constrained(samples) - high)
    assert np.max(standard_excess) > 5e-5  # tens of microns
    assert np.max(constrained_excess) <= 1e-15


def test_spline_copies_are_the_same_object():
    _, _, spline = _random_case(2)
    assert copy.deepcopy(spline) is spline
    with pytest.raises(ValueError):
        spline.knots_z[0] = 1.0


# --- the tip trajectory ---------------------------------------------------------------


def _trajectory(phi_start: float = 0.3, t_start: float = 2.0) -> TipTrajectory:
    _, _, spline = _random_case(4)
    return TipTrajectory(CENTER, DIAMETER, phi_start, TWO_PI / PERIOD_S, t_start, spline)


def test_tip_stays_on_the_circle_at_the_spline_height():
    trajectory = _trajectory()
    times = np.linspace(0.0, 40.0, 997)
    positions = trajectory.positions(times)
    radii = np.hypot(positions[:, 0] - CENTER[0], positions[:, 1] - CENTER[1])
    np.testing.assert_allclose(radii, DIAMETER / 2, rtol=1e-12)
    np.testing.assert_allclose(
        positions[:, 2], trajectory.spline(trajectory.phase(times)), rtol=0, atol=1e-18
    )


def test_one_turn_per_period_counter_clockwise():
    trajectory = _trajectory(phi_start=0.3, t_start=2.0)
    assert trajectory.phase(2.0) == pytest.approx(0.3)
    assert trajectory.phase(2.0 + PERIOD_S) == pytest.approx(0.3 + TWO_PI)
    np.testing.assert_allclose(
        trajectory.position(5.0), trajectory.position(5.0 + PERIOD_S), rtol=0, atol=1e-15
    )
    p, v = trajectory.position(7.0), trajectory.velocity(7.0)
    angular_momentum_z = (p[0] - CENTER[0]) * v[1] - (p[1] - CENTER[1]) * v[0]
    assert angular_momentum_z > 0.0
    speed_xy = math.hypot(v[0], v[1])
    assert speed_xy == pytest.approx(DIAMETER / 2 * TWO_PI / PERIOD_S, rel=1e-12)


def test_velocity_matches_a_finite_difference():
    trajectory = _trajectory()
    times = np.linspace(0.1, 30.0, 301)
    h = 1e-4
    finite_difference = (trajectory.positions(times + h) - trajectory.positions(times - h)) / (
        2 * h
    )
    velocities = trajectory.velocities(times)
    scale = np.max(np.abs(velocities))
    np.testing.assert_allclose(velocities, finite_difference, rtol=0, atol=1e-6 * scale)


def test_tip_trajectory_is_immutable():
    trajectory = _trajectory()
    with pytest.raises(AttributeError):
        trajectory.radius = 1.0
    assert copy.deepcopy(trajectory) is trajectory
    assert copy.copy(trajectory) is trajectory


# --- the LeafSystem -------------------------------------------------------------------


def _spline_diagram(n: int, rate_hz: float = 30.0):
    builder = DiagramBuilder()
    spline = builder.AddSystem(Spline(CENTER, DIAMETER, n, PERIOD_S, rate_hz))
    builder.ExportInput(spline.GetInputPort("z_points"), "z_points")
    builder.ExportOutput(spline.GetOutputPort("tip_trajectory"), "tip_trajectory")
    builder.ExportOutput(spline.GetOutputPort("tip_target"), "tip_target")
    return builder.Build()


def test_leaf_system_fits_at_initialization_and_tracks_time():
    n = 40
    z_points = np.random.default_rng(5).uniform(-1e-3, 1e-3, n)
    expected = fit_tip_trajectory(CENTER, DIAMETER, z_points, PERIOD_S)
    diagram = _spline_diagram(n)
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    diagram.GetInputPort("z_points").FixValue(context, z_points)
    simulator.Initialize()
    # Valid at t = 0 thanks to the initialization event: the tip starts at phi = -pi.
    target = diagram.GetOutputPort("tip_target").Eval(context)
    np.testing.assert_allclose(
        target[:3], [CENTER[0] - DIAMETER / 2, CENTER[1], z_points[0]], rtol=0, atol=1e-15
    )
    for t in (0.51, 3.3, 17.0):
        simulator.AdvanceTo(t)
        target = diagram.GetOutputPort("tip_target").Eval(context)
        np.testing.assert_allclose(target[:3], expected.position(t), rtol=0, atol=1e-15)
        np.testing.assert_allclose(target[3:], expected.velocity(t), rtol=0, atol=1e-15)
        trajectory = diagram.GetOutputPort("tip_trajectory").Eval(context)
        assert isinstance(trajectory, TipTrajectory)
        np.testing.assert_array_equal(trajectory.spline.knots_z, z_points)


def test_leaf_system_refits_when_the_points_change():
    n = 16
    diagram = _spline_diagram(n, rate_hz=10.0)
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    diagram.GetInputPort("z_points").FixValue(context, np.zeros(n))
    simulator.AdvanceTo(0.25)
    assert diagram.GetOutputPort("tip_target").Eval(context)[2] == 0.0
    lowered = np.full(n, -2e-4)
    diagram.GetInputPort("z_points").FixValue(context, lowered)
    simulator.AdvanceTo(0.35)  # the refit at 0.3 s sees the new points
    target = diagram.GetOutputPort("tip_target").Eval(context)
    assert target[2] == pytest.approx(-2e-4, abs=1e-15)
    assert target[5] == pytest.approx(0.0, abs=1e-15)


def test_tip_target_does_not_feed_through_from_z_points():
    spline = Spline(CENTER, DIAMETER, 8, PERIOD_S, 30.0)
    assert not spline.HasAnyDirectFeedthrough()
