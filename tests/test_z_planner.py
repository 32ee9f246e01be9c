"""The multimodal velocity damper (eqs. vp, zp) and its LeafSystem."""

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from craniodrill.systems.z_planner import ZPlanner, damper_step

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
