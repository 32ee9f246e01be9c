"""The multimodal velocity damper (eqs. vp, zp) and its LeafSystem."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from craniodrill.systems.z_planner import (
    ZPlanner,
    damper_step,
    limit_neighbour_slope,
)

V_Z = -6.0e-6  # m/s
T = 1.0 / 30.0  # s


def test_untouched_point_moves_at_nominal_velocity():
    z = damper_step(np.array([1e-3]), np.array([0.0]), np.array([0.0]), V_Z, T)
    assert z == pytest.approx([1e-3 + V_Z * T], abs=1e-18)


def test_complete_point_stays():
    z = damper_step(np.array([1e-3]), np.array([1.0]), np.array([0.0]), V_Z, T)
    assert z[0] == 1e-3


def test_half_complete_point_moves_half():
    z = damper_step(np.array([0.0]), np.array([0.5]), np.array([0.0]), V_Z, T)
    assert z == pytest.approx([0.5 * V_Z * T], abs=1e-18)


def test_offsets_are_added():
    z0 = np.array([0.0, 1e-3, 2e-3])
    c = np.array([0.0, 1.0, 0.25])
    o_z = np.array([-1e-4, -2e-4, 0.0])
    expected = np.array([V_Z * T - 1e-4, 1e-3 - 2e-4, 2e-3 + 0.75 * V_Z * T])
    np.testing.assert_allclose(damper_step(z0, c, o_z, V_Z, T), expected, rtol=0, atol=1e-18)


def test_completion_is_clipped_and_nan_holds():
    z0 = np.zeros(4)
    c = np.array([-0.5, 1.5, np.nan, 0.0])
    o_z = np.array([0.0, 0.0, 0.0, np.nan])
    expected = np.array([V_Z * T, 0.0, 0.0, V_Z * T])
    np.testing.assert_allclose(damper_step(z0, c, o_z, V_Z, T), expected, rtol=0, atol=1e-18)


def _stepped_planner(z_initial, c, o_z, periods: int):
    n = len(c)
    builder = DiagramBuilder()
    planner = builder.AddSystem(ZPlanner(n, V_Z, 1.0 / T, z_initial))
    builder.ExportInput(planner.get_input_port(0), "c")
    builder.ExportInput(planner.get_input_port(1), "o_z")
    builder.ExportOutput(planner.GetOutputPort("z_points"), "z_points")
    diagram = builder.Build()
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    diagram.get_input_port(0).FixValue(context, c)
    diagram.get_input_port(1).FixValue(context, o_z)
    simulator.Initialize()
    # Updates fire at 0, T, ..., (periods - 1) T; stop half a period after the last one
    # so no update sits at the final time.
    simulator.AdvanceTo((periods - 0.5) * T)
    return diagram.get_output_port(0).Eval(context)


def test_stepped_planner_matches_closed_form():
    c = np.array([0.0, 0.5, 1.0, 0.2])
    o_z = np.array([0.0, 0.0, 0.0, -1e-6])
    z_initial = 3e-4
    periods = 12
    z = _stepped_planner(z_initial, c, o_z, periods)
    expected = z_initial + periods * ((1.0 - c) * V_Z * T + o_z)
    np.testing.assert_allclose(z, expected, rtol=0, atol=1e-15)


def test_set_initial_heights_resets_state():
    n = 3
    planner = ZPlanner(n, V_Z, 30.0, 0.0)
    context = planner.CreateDefaultContext()
    planner.set_initial_heights(context, [1e-3, 2e-3, 3e-3])
    np.testing.assert_array_equal(
        planner.GetOutputPort("z_points").Eval(context), [1e-3, 2e-3, 3e-3]
    )
    planner.set_initial_heights(context, 5e-4)
    np.testing.assert_array_equal(planner.GetOutputPort("z_points").Eval(context), [5e-4] * n)
    with pytest.raises(ValueError):
        planner.set_initial_heights(context, [np.nan, 0.0, 0.0])


def test_output_has_no_direct_feedthrough():
    planner = ZPlanner(2, V_Z, 30.0, 0.0)
    assert not planner.HasAnyDirectFeedthrough()


def _closed_form(z: np.ndarray, max_step: float) -> np.ndarray:
    """max_j (z_j - max_step d_ij) over the circle, the O(n^2) way."""
    steps = np.abs(np.subtract.outer(np.arange(z.size), np.arange(z.size)))
    distances = np.minimum(steps, z.size - steps)
    return np.max(z[np.newaxis, :] - max_step * distances, axis=1)


def test_slope_limit_raises_the_deep_point_of_a_step():
    # Six points 1 m apart, rise at most 0.1 m per step: one point 0.5 m deep between
    # points at 0 rises to -0.1; the rest stay.
    z = np.array([0.0, 0.0, -0.5, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(limit_neighbour_slope(z, 0.1), [0, 0, -0.1, 0, 0, 0])


def test_slope_limit_bounds_a_deep_stretch_across_the_wrap():
    # Points 4, 5, 0 at -1 m with point 3 at 0 (and 1, 2 at 0): the stretch becomes a
    # ramp down from each side, meeting in the middle, across the index wrap.
    z = np.array([-1.0, 0.0, 0.0, 0.0, -1.0, -1.0])
    np.testing.assert_allclose(
        limit_neighbour_slope(z, 0.25), [-0.25, 0, 0, 0, -0.25, -0.5]
    )


heights = st.lists(
    st.floats(-3e-4, 3e-4, allow_nan=False), min_size=3, max_size=40
).map(np.array)


@settings(max_examples=200, deadline=None)
@given(z=heights, rise=st.floats(1e-6, 1e-4))
def test_slope_limit_properties(z, rise):
    limited = limit_neighbour_slope(z, rise)
    np.testing.assert_allclose(limited, _closed_form(z, rise), rtol=0, atol=1e-15)
    # Never deeper than asked, ...
    assert np.all(limited >= z)
    # ... neighbours (across the wrap too) within the limit, ...
    assert np.all(np.abs(limited - np.roll(limited, 1)) <= rise * (1 + 1e-9) + 1e-15)
    # ... a point moves only when a neighbour's limit holds it (the lowest such heights),
    raised = limited > z + 1e-12
    held = np.minimum(
        np.abs(limited - np.roll(limited, 1) + rise), np.abs(limited - np.roll(limited, -1) + rise)
    )
    assert np.all(held[raised] <= 1e-12)
    # ... and heights already within the limit are left as they are.
    again = limit_neighbour_slope(limited, rise)
    np.testing.assert_allclose(again, limited, rtol=0, atol=1e-15)


def test_stepped_planner_limits_the_slope():
    # Every point complete but one, which descends alone: the limit stops it half a
    # spacing below its neighbours.
    n = 8
    spacing = 1e-4  # m
    c = np.ones(n)
    c[3] = 0.0
    periods = 600  # 20 s at 30 Hz: an unlimited point would be 120 um deeper
    unlimited = _stepped_planner(0.0, c, np.zeros(n), periods)
    assert unlimited[3] == pytest.approx(periods * V_Z * T)
    planner = ZPlanner(n, V_Z, 1.0 / T, 0.0, max_slope=0.5, spacing=spacing)
    context = planner.CreateDefaultContext()
    planner.get_input_port(0).FixValue(context, c)
    planner.get_input_port(1).FixValue(context, np.zeros(n))
    simulator = Simulator(planner, context)
    simulator.AdvanceTo((periods - 0.5) * T)
    z = planner.GetOutputPort("z_points").Eval(context)
    expected = np.zeros(n)
    expected[3] = -0.5 * spacing
    np.testing.assert_allclose(z, expected, rtol=0, atol=1e-15)
