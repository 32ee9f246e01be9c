"""Online plane fitting: least squares, touched arc, offsets rule, LeafSystem."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from craniodrill.systems.plane_fit import (
    PlaneFit,
    angular_distance_to,
    fit_plane,
    plane_offsets,
    prediction_spread,
    touched_arc,
)
from craniodrill.systems.spline import circle_angles, circle_points_xy
from craniodrill.systems.z_planner import ZPlanner

CENTER = (0.45, -0.12)  # m, far from the origin as on the real workcell
DIAMETER = 0.008  # m
N = 320
ALPHA, BETA, GAMMA = 0.12, -0.05, 0.031  # a tilted plane in F_R
XY = circle_points_xy(CENTER, DIAMETER, N)
PHI = circle_angles(N)


def _on_plane(xy: np.ndarray) -> np.ndarray:
    return ALPHA * xy[:, 0] + BETA * xy[:, 1] + GAMMA


def test_points_on_a_plane_give_its_exact_coefficients():
    touched = np.zeros(N, dtype=bool)
    touched[10:90] = True  # a quarter of the circle
    plane = fit_plane(XY, _on_plane(XY), touched)
    assert plane == pytest.approx((ALPHA, BETA, GAMMA), rel=1e-9, abs=1e-12)


def test_fit_needs_three_points():
    touched = np.zeros(N, dtype=bool)
    touched[:2] = True
    assert fit_plane(XY, _on_plane(XY), touched) is None


def test_touched_arc_by_hand():
    phi = np.array([-math.pi, -math.pi / 2, 0.0, math.pi / 2])
    assert touched_arc(phi, np.array([True, True, False, False])) == pytest.approx(math.pi / 2)
    # Largest gap is the one across the wrap-free side: touched at -pi/2 and pi/2 only.
    assert touched_arc(phi, np.array([False, True, False, True])) == pytest.approx(math.pi)
    # Wrap: -pi and pi/2 are pi/2 apart across +-pi.
    assert touched_arc(phi, np.array([True, False, False, True])) == pytest.approx(math.pi / 2)
    assert touched_arc(phi, np.array([True, True, True, True])) == pytest.approx(1.5 * math.pi)
    assert touched_arc(phi, np.array([True, False, False, False])) == 0.0
    assert touched_arc(phi, np.zeros(4, dtype=bool)) == 0.0


def test_untouched_points_above_move_down_below_stay_touched_get_zero():
    z = _on_plane(XY)
    c = np.zeros(N)
    c[0:100] = 0.3  # touched, on the plane
    above, below = 150, 250
    z[above] += 2e-4
    z[below] -= 1e-4
    z[40] += 5e-5  # a touched point off the plane: still zero offset
    offsets, plane = plane_offsets(XY, z, c, min_points=8, min_arc=1.0)
    assert plane is not None
    on_plane_fit = plane[0] * XY[:, 0] + plane[1] * XY[:, 1] + plane[2]
    assert offsets[above] == pytest.approx(on_plane_fit[above] - z[above], abs=1e-15)
    assert offsets[above] < -1.9e-4
    assert offsets[below] == 0.0
    assert np.all(offsets[c > 0] == 0.0)
    # Every untouched point follows min(0, fitted plane - z), never upwards.
    untouched = c == 0
    np.testing.assert_array_equal(offsets[untouched], np.minimum(0.0, on_plane_fit - z)[untouched])
    assert np.all(offsets <= 0.0)


def test_exact_offsets_for_points_on_the_plane_and_lifted():
    z = _on_plane(XY) + 1e-3  # all points 1 mm above the plane ...
    c = np.zeros(N)
    c[::4] = 0.5  # ... except the touched ones, spread all round, which lie on it
    z[c > 0] -= 1e-3
    offsets, plane = plane_offsets(XY, z, c, min_points=8, min_arc=1.0)
    assert plane == pytest.approx((ALPHA, BETA, GAMMA), rel=1e-9, abs=1e-12)
    np.testing.assert_allclose(offsets[c == 0], -1e-3, rtol=0, atol=1e-12)
    assert np.all(offsets[c > 0] == 0.0)


@pytest.mark.parametrize(
    "touched_slice, min_points, min_arc",
    [
        (slice(0, 5), 8, 0.1),  # too few points
        (slice(0, 20), 8, 1.0),  # 20 points span 19 * 2pi/320 = 0.37 rad < 1 rad
    ],
)
def test_no_plane_gives_zero_offsets(touched_slice, min_points, min_arc):
    z = _on_plane(XY) + 1e-3
    c = np.zeros(N)
    c[touched_slice] = 0.5
    offsets, plane = plane_offsets(XY, z, c, min_points, min_arc)
    assert plane is None
    np.testing.assert_array_equal(offsets, np.zeros(N))


def test_arc_threshold_counts_spread_not_number():
    z = _on_plane(XY) + 1e-3
    c = np.zeros(N)
    c[[0, 100, 200]] = 0.5  # three points spread out: arc 200 * 2pi/320 = 3.9 rad
    z[c > 0] -= 1e-3
    offsets, plane = plane_offsets(XY, z, c, min_points=3, min_arc=1.0)
    assert plane is not None
    np.testing.assert_allclose(offsets[c == 0], -1e-3, rtol=0, atol=1e-12)
    assert touched_arc(PHI, c > 0) == pytest.approx(200 * 2 * math.pi / N)


def _plane_fit_diagram(enabled: bool, fit_heights: str = "first_touch"):
    builder = DiagramBuilder()
    fit = builder.AddSystem(
        PlaneFit(CENTER, DIAMETER, N, 8, 1.0, enabled=enabled, margin_sigmas=0.0,
                 fit_heights=fit_heights)
    )
    builder.ExportInput(fit.GetInputPort("c"), "c")
    builder.ExportInput(fit.GetInputPort("z_points"), "z_points")
    builder.ExportOutput(fit.GetOutputPort("o_z"), "o_z")
    builder.ExportOutput(fit.GetOutputPort("plane"), "plane")
    return builder.Build()


def _lifted_case():
    z = _on_plane(XY) + 1e-3
    c = np.zeros(N)
    c[::4] = 0.5
    z[c > 0] -= 1e-3
    return z, c


def test_leaf_system_outputs_offsets_and_plane():
    diagram = _plane_fit_diagram(enabled=True)
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    z, c = _lifted_case()
    diagram.GetInputPort("c").FixValue(context, c)
    diagram.GetInputPort("z_points").FixValue(context, z)
    simulator.AdvanceTo(0.1)
    plane = diagram.GetOutputPort("plane").Eval(context)
    np.testing.assert_allclose(plane, [ALPHA, BETA, GAMMA], rtol=1e-9, atol=1e-12)
    offsets = diagram.GetOutputPort("o_z").Eval(context)
    np.testing.assert_allclose(offsets[c == 0], -1e-3, rtol=0, atol=1e-12)
    # The touched points have descended 0.2 mm since: the plane stays where they were
    # first touched (the surface), and untouched points are still moved onto it.
    descended = np.where(c > 0, z - 0.2e-3, z)
    diagram.GetInputPort("z_points").FixValue(context, descended)
    simulator.AdvanceTo(0.2)
    plane = diagram.GetOutputPort("plane").Eval(context)
    np.testing.assert_allclose(plane, [ALPHA, BETA, GAMMA], rtol=1e-9, atol=1e-12)
    # Touched stays touched: a completion that drops back to 0 keeps its first touch.
    diagram.GetInputPort("c").FixValue(context, np.zeros(N))
    np.testing.assert_allclose(diagram.GetOutputPort("plane").Eval(context), plane, atol=1e-15)
    # A fresh context with no touched points: no plane, zero offsets.
    fresh = diagram.CreateDefaultContext()
    diagram.GetInputPort("c").FixValue(fresh, np.zeros(N))
    diagram.GetInputPort("z_points").FixValue(fresh, z)
    assert np.all(np.isnan(diagram.GetOutputPort("plane").Eval(fresh)))
    np.testing.assert_array_equal(diagram.GetOutputPort("o_z").Eval(fresh), np.zeros(N))


def test_current_heights_rule_follows_the_touched_points_down():
    """The paper's rule (fit_heights=current): the plane goes through the touched points'
    present heights, so when they descend 0.2 mm the plane does too."""
    diagram = _plane_fit_diagram(enabled=True, fit_heights="current")
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    z, c = _lifted_case()
    diagram.GetInputPort("c").FixValue(context, c)
    diagram.GetInputPort("z_points").FixValue(context, np.where(c > 0, z - 0.2e-3, z))
    simulator.AdvanceTo(0.1)
    plane = diagram.GetOutputPort("plane").Eval(context)
    np.testing.assert_allclose(plane, [ALPHA, BETA, GAMMA - 0.2e-3], rtol=1e-9, atol=1e-12)
    with pytest.raises(ValueError, match="fit_heights must be current or first_touch"):
        PlaneFit(CENTER, DIAMETER, N, 8, 1.0, fit_heights="lowest")


def test_disabled_leaf_system_outputs_zeros_and_nan():
    diagram = _plane_fit_diagram(enabled=False)
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    z, c = _lifted_case()
    diagram.GetInputPort("c").FixValue(context, c)
    diagram.GetInputPort("z_points").FixValue(context, z)
    simulator.AdvanceTo(0.1)
    np.testing.assert_array_equal(diagram.GetOutputPort("o_z").Eval(context), np.zeros(N))
    assert np.all(np.isnan(diagram.GetOutputPort("plane").Eval(context)))


def test_closed_loop_with_z_planner_lands_untouched_points_on_the_plane_once():
    """z_planner + plane_fit: untouched points jump onto the plane in one step, then
    descend at v_z; a stale (double-applied) offset would overshoot below the plane."""
    v_z, rate_hz = -6e-6, 30.0
    T = 1.0 / rate_hz
    z0, c = _lifted_case()
    builder = DiagramBuilder()
    planner = builder.AddSystem(ZPlanner(N, v_z, rate_hz, z0))
    fit = builder.AddSystem(PlaneFit(CENTER, DIAMETER, N, 8, 1.0, margin_sigmas=0.0))
    builder.ExportInput(planner.GetInputPort("c"), "c_planner")
    builder.ExportInput(fit.GetInputPort("c"), "c_fit")
    builder.Connect(planner.GetOutputPort("z_points"), fit.GetInputPort("z_points"))
    builder.Connect(fit.GetOutputPort("o_z"), planner.GetInputPort("o_z"))
    builder.ExportOutput(planner.GetOutputPort("z_points"), "z_points")
    diagram = builder.Build()
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    diagram.GetInputPort("c_planner").FixValue(context, c)
    diagram.GetInputPort("c_fit").FixValue(context, c)
    simulator.Initialize()
    periods = 6
    simulator.AdvanceTo((periods - 0.5) * T)
    z = diagram.GetOutputPort("z_points").Eval(context)
    # Touched points descend at (1 - c) v_z, the plane with them; untouched points land
    # on the (moving) plane at the first step and then descend at v_z.
    touched = c > 0
    np.testing.assert_allclose(
        z[touched], z0[touched] + periods * 0.5 * v_z * T, rtol=0, atol=1e-15
    )
    plane_z = _on_plane(XY)
    expected_untouched = plane_z[~touched] + periods * v_z * T
    np.testing.assert_allclose(z[~touched], expected_untouched, rtol=0, atol=1e-12)


def test_margin_is_the_prediction_interval_by_hand():
    """Four touched points at (+-r, 0), (0, +-r) with heights off the plane z = 0 by
    +e, +e, -e, -e: the fit is z = 0 (the residuals cancel), sigma^2 = 4 e^2 / (4 - 3),
    and (A^T A)^-1 = diag(1 / (2 r^2), 1 / (2 r^2), 1 / 4), so at the centre the spread is
    sigma sqrt(1 + 1/4) and at a circle point sigma sqrt(1 + 1/2 + 1/4)."""
    r, e = 4e-3, 10e-6
    xy = np.array([[r, 0.0], [-r, 0.0], [0.0, r], [0.0, -r], [0.0, 0.0], [r, 0.0]])
    z = np.array([e, e, -e, -e, 1e-3, 1e-3])
    touched = np.array([True, True, True, True, False, False])
    plane = fit_plane(xy, z, touched, center=(0.0, 0.0))
    np.testing.assert_allclose(plane, [0.0, 0.0, 0.0], atol=1e-15)
    spread = prediction_spread(xy, z, touched, plane, (0.0, 0.0), sigma_floor=0.0)
    sigma = 2.0 * e
    assert spread[4] == pytest.approx(sigma * math.sqrt(1.25), rel=1e-12)
    assert spread[5] == pytest.approx(sigma * math.sqrt(1.75), rel=1e-12)
    # The floor replaces a residual spread below it.
    floored = prediction_spread(xy, z, touched, plane, (0.0, 0.0), sigma_floor=1e-3)
    assert floored[4] == pytest.approx(1e-3 * math.sqrt(1.25), rel=1e-12)
    offsets, _ = plane_offsets(xy, z, np.where(touched, 0.5, 0.0), 4, 0.5, (0.0, 0.0),
                               margin_sigmas=2.0)
    assert offsets[4] == pytest.approx(2.0 * spread[4] - 1e-3, rel=1e-12)


@settings(max_examples=40, deadline=None)
@given(arc_points=st.integers(min_value=20, max_value=200), extra=st.integers(10, 120),
       k=st.floats(0.5, 3.0))
def test_margin_grows_as_the_touched_arc_shrinks(arc_points, extra, k):
    """A plane extrapolated from a shorter arc vouches for less: its spread at every
    untouched point is larger; untouched points land on the plane plus the margin, or
    stay where they are if that is lower."""
    z = _on_plane(XY)
    short = np.arange(N) < arc_points
    longer = np.arange(N) < arc_points + extra
    plane = (ALPHA, BETA, GAMMA)
    spread_short = prediction_spread(XY, z, short, plane, CENTER, sigma_floor=5e-6)
    spread_long = prediction_spread(XY, z, longer, plane, CENTER, sigma_floor=5e-6)
    assert np.all(spread_short[~longer] > spread_long[~longer])
    lifted = z + 1e-3
    offsets, fitted = plane_offsets(XY, lifted, np.where(short, 0.5, 0.0), 8, 0.1, CENTER,
                                    surface_z=z, margin_sigmas=k, sigma_floor=5e-6)
    landed = lifted + offsets
    expected = np.minimum(lifted, z + k * spread_short)
    np.testing.assert_allclose(landed[~short], expected[~short], rtol=0, atol=1e-12)


def test_scattered_touched_points_give_no_plane():
    """Rule 5: touched heights 30 um RMS off any plane (a rough, non-planar ring) -> no
    plane and zero offsets; the same points within 1 um -> a plane."""
    rng = np.random.default_rng(3)
    c = np.where(np.arange(N) < 160, 0.5, 0.0)
    lifted = _on_plane(XY) + 1e-3
    rough = _on_plane(XY) + rng.normal(0.0, 30e-6, N)
    offsets, plane = plane_offsets(XY, lifted, c, 8, 1.0, CENTER, surface_z=rough,
                                   max_residual=10e-6)
    assert plane is None
    np.testing.assert_array_equal(offsets, np.zeros(N))
    smooth = _on_plane(XY) + rng.normal(0.0, 1e-6, N)
    offsets, plane = plane_offsets(XY, lifted, c, 8, 1.0, CENTER, surface_z=smooth,
                                   max_residual=10e-6)
    assert plane is not None
    assert np.all(offsets[c == 0] < -0.9e-3)


def test_angular_distance_and_reach_by_hand():
    phi = circle_angles(N)
    touched = np.zeros(N, dtype=bool)
    touched[[0, 160]] = True  # at -pi and 0
    step = 2.0 * math.pi / N
    distance = angular_distance_to(phi, touched)
    np.testing.assert_allclose(distance[[0, 1, 80, 159, 300]],
                               [0.0, step, 80 * step, step, 20 * step], atol=1e-12)
    c = np.zeros(N)
    c[:100] = 0.5  # touched arc [-pi, -pi + 99 step]
    lifted = _on_plane(XY) + 1e-3
    offsets, _ = plane_offsets(XY, lifted, c, 8, 1.0, CENTER, surface_z=_on_plane(XY),
                               reach=10 * step + 1e-9)
    moved = np.flatnonzero(offsets < 0)
    np.testing.assert_array_equal(moved, [*range(100, 110), *range(310, 320)])


def test_an_estimate_floor_below_the_touch_level_leaves_points_untouched():
    # The image network reads ~0.014 on shell it has not seen cut: with the paper's
    # c != 0 every point is touched and none moves; above a touch level of 0.05 the
    # floor is untouched shell again, and those points move onto the plane.
    z = _on_plane(XY) + 1e-3
    c = np.full(N, 0.014)
    c[:100] = 0.3
    z[:100] = _on_plane(XY[:100])
    paper, _ = plane_offsets(XY, z, c, min_points=8, min_arc=1.0)
    assert np.all(paper == 0.0)  # everything "touched": nothing to move
    offsets, plane = plane_offsets(XY, z, c, min_points=8, min_arc=1.0, touch_level=0.05)
    np.testing.assert_allclose(plane, [ALPHA, BETA, GAMMA], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(offsets[100:], -1e-3, atol=1e-12)
    assert np.all(offsets[:100] == 0.0)
    # The block applies the same level, in its sticky first-touch record too.
    builder = DiagramBuilder()
    fit = builder.AddSystem(PlaneFit(CENTER, DIAMETER, N, 8, 1.0, margin_sigmas=0.0,
                                     touch_level=0.05))
    diagram = builder.Build()
    simulator = Simulator(diagram)
    context = fit.GetMyContextFromRoot(simulator.get_mutable_context())
    fit.GetInputPort("c").FixValue(context, c)
    fit.GetInputPort("z_points").FixValue(context, z)
    simulator.AdvanceTo(0.1)
    np.testing.assert_allclose(fit.GetOutputPort("o_z").Eval(context)[100:], -1e-3,
                               atol=1e-12)
    assert np.isnan(context.get_discrete_state(0).value()[100:]).all()  # never touched
