"""Online plane fitting: least squares, touched arc, offsets rule, LeafSystem."""

import math

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from craniodrill.systems.plane_fit import PlaneFit, fit_plane, plane_offsets, touched_arc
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


def _plane_fit_diagram(enabled: bool):
    builder = DiagramBuilder()
    fit = builder.AddSystem(PlaneFit(CENTER, DIAMETER, N, 8, 1.0, enabled=enabled))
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
    # No touched points: no plane.
    diagram.GetInputPort("c").FixValue(context, np.zeros(N))
    assert np.all(np.isnan(diagram.GetOutputPort("plane").Eval(context)))
    np.testing.assert_array_equal(diagram.GetOutputPort("o_z").Eval(context), np.zeros(N))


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
    fit = builder.AddSystem(PlaneFit(CENTER, DIAMETER, N, 8, 1.0))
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
