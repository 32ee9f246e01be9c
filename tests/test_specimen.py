"""The simulated specimen: geometry, removal, force, membrane, truth, outcome, LeafSystem."""

import copy
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantValueSource

from craniodrill.systems.specimen import (
    MaterialConfig,
    Specimen,
    SpecimenConfig,
    SpecimenModel,
    initial_gap,
    longest_periodic_run,
    start_height,
)

APEX = (0.0, 0.0, 0.100)  # m
R0 = 0.004  # circle radius, m
A = 0.25e-3  # burr radius, m
THICKNESS = 0.3e-3  # m
DOWN = (0.0, 0.0, -1.0)  # tool axis: tip +z pointing down
POINT_AT_PHI0 = 160  # phi_i = -pi + 2 pi i / 320 = 0


def flat_config(**changes) -> SpecimenConfig:
    """A flat, untilted, uniform egg shell 0.3 mm thick with its surface at z = 0.1 m."""
    material = MaterialConfig(stiffness_variation=0.0)
    for name in list(changes):
        if hasattr(material, name):
            setattr(material, name, changes.pop(name))
    config = SpecimenConfig(
        tilt_deg=0.0,
        curvature_radius_mm=0.0,
        apex_offset_xy=0.0,
        apex_offset_z=0.0,
        thickness_mm=[THICKNESS * 1e3, THICKNESS * 1e3],
        aspect_range=[1.0, 1.0],
        egg=material,
    )
    for name, value in changes.items():
        setattr(config, name, value)
    return config


@pytest.fixture(scope="module")
def flat_model_factory():
    return lambda **changes: SpecimenModel(flat_config(**changes), APEX)


def hold(model: SpecimenModel, tip, steps: int, dt: float = 0.005, axis=DOWN):
    contact = None
    for _ in range(steps):
        contact = model.step(tip, axis, dt)
    return contact


def ball_bottom(model: SpecimenModel, ball_center) -> np.ndarray:
    rho2 = (model.grid_x - ball_center[0]) ** 2 + (model.grid_y - ball_center[1]) ** 2
    return np.where(rho2 < A * A, ball_center[2] - np.sqrt(np.maximum(A * A - rho2, 0)), np.inf)


# -- geometry ------------------------------------------------------------------------------


def test_flat_untilted_surface_heights_are_exact(flat_model_factory):
    model = flat_model_factory()
    assert np.all(model.top0 == 0.1)
    np.testing.assert_allclose(model.bottom, 0.1 - THICKNESS, rtol=0, atol=1e-15)
    np.testing.assert_allclose(model.point_thickness(), THICKNESS, rtol=0, atol=1e-15)
    assert start_height(model) == 0.1
    assert model.grid_x.shape == (41, 1280)
    np.testing.assert_allclose(model.radii[model.middle_row], R0, rtol=0, atol=1e-15)
    # The middle row's every 4th cell is a circle point.
    xy = np.stack([model.grid_x[20, ::4], model.grid_y[20, ::4]], -1)
    np.testing.assert_allclose(xy, model.circle_points(), rtol=0, atol=1e-15)


def test_tilted_plane_varies_round_the_circle():
    model = SpecimenModel(flat_config(tilt_deg=10.0), APEX)
    ring = model.top0[model.middle_row]
    span = ring.max() - ring.min()
    assert span == pytest.approx(2 * R0 * math.tan(math.radians(10.0)), rel=1e-4)
    # Vertical thickness is the normal thickness over cos(tilt).
    np.testing.assert_allclose(
        model.vertical_thickness, THICKNESS / math.cos(math.radians(10.0)), rtol=1e-9
    )


def test_spherical_cap_heights():
    config = flat_config(curvature_radius_mm=25.0)
    model = SpecimenModel(config, APEX)
    radius = 0.025
    r = np.hypot(model.grid_x, model.grid_y)
    np.testing.assert_allclose(
        model.top0, 0.1 - (radius - np.sqrt(radius**2 - r**2)), rtol=0, atol=1e-12
    )
    assert start_height(model) == pytest.approx(0.1 - (radius - math.sqrt(radius**2 - R0**2)))


def test_too_steep_a_cap_is_a_one_line_error():
    config = SpecimenConfig(kind="mouse", curvature_radius_mm=6.0, tilt_deg=15.0)
    with pytest.raises(ValueError, match="curvature_radius_mm=6.0 with tilt_deg=15.0"):
        SpecimenModel(config, APEX)


def test_egg_thickness_spans_its_range_smoothly():
    model = SpecimenModel(SpecimenConfig(), APEX)
    assert model.thickness.min() == pytest.approx(0.30e-3, abs=1e-12)
    assert model.thickness.max() == pytest.approx(0.38e-3, abs=1e-12)
    step_along_ring = np.abs(np.diff(model.thickness, axis=1)).max()
    assert step_along_ring < 1e-6  # < 1 um per (at most 20 um) cell: smooth


def test_mouse_has_thicker_softer_sutures():
    config = SpecimenConfig(
        kind="mouse", seed=3, thickness_mm=[0.15, 0.45], curvature_radius_mm=10.0, tilt_deg=3.0
    )
    model = SpecimenModel(config, APEX)
    on_suture = model.suture_ridge > 0.9
    off_suture = model.suture_ridge < 0.01
    assert on_suture.any() and off_suture.any()
    assert model.thickness[on_suture].mean() > model.thickness[off_suture].mean() + 0.1e-3
    assert model.stiffness[on_suture].mean() < 0.8 * model.stiffness[off_suture].mean()
    assert model.thickness.min() >= 0.15e-3 - 1e-12 and model.thickness.max() <= 0.45e-3 + 1e-12


def test_seeded_reproducibility():
    first, again = (
        SpecimenModel(SpecimenConfig(seed=4), APEX),
        SpecimenModel(SpecimenConfig(seed=4), APEX),
    )
    other = SpecimenModel(SpecimenConfig(seed=5), APEX)
    assert np.array_equal(first.top0, again.top0)
    assert np.array_equal(first.thickness, again.thickness)
    assert not np.allclose(first.thickness, other.thickness)
    assert not np.allclose(first.top0, other.top0)
    z = start_height(first) - 50e-6
    forces = []
    for model in (first, again):
        forces.append(
            [
                model.step((R0 * math.cos(p), R0 * math.sin(p), z), DOWN, 0.005).force
                for p in np.linspace(0, 0.5, 60)
            ]
        )
    assert np.array_equal(np.array(forces[0]), np.array(forces[1]))
    gap = initial_gap(SpecimenConfig(seed=4))
    assert 0.1e-3 <= gap <= 0.5e-3
    assert gap == initial_gap(SpecimenConfig(seed=4)) != initial_gap(SpecimenConfig(seed=5))


# -- removal ---------------------------------------------------------------------------------


def test_burr_at_known_depth_removes_its_footprint_down_to_the_ball(flat_model_factory):
    model = flat_model_factory()
    depth = 100e-6
    tip = (R0, 0.0, 0.1 - depth)
    hold(model, tip, steps=2000)  # 10 s
    center = (R0, 0.0, 0.1 - depth + A)
    expected_top = np.minimum(model.top0, ball_bottom(model, center))
    np.testing.assert_allclose(model.top_height_map(), expected_top, rtol=0, atol=1e-12)
    touched = expected_top < model.top0
    # The footprint: a disc of radius sqrt(2 a d - d^2) = 0.2 mm, ~168 cells of 7.5e-10 m^2.
    assert 150 < np.count_nonzero(touched) < 190
    # Completion at the circle points: exact on this hand-made case.
    completion = model.completion_at_points()
    assert completion[POINT_AT_PHI0] == pytest.approx(depth / THICKNESS, abs=1e-9)
    spacing = 2 * math.pi * R0 / 320
    for k in (1, 2):
        rise = A - math.sqrt(A * A - (2 * R0 * math.sin(k * spacing / (2 * R0))) ** 2)
        for index in (POINT_AT_PHI0 - k, POINT_AT_PHI0 + k):
            assert completion[index] == pytest.approx((depth - rise) / THICKNESS, abs=1e-9)
    assert np.count_nonzero(completion) == 5  # +-2 points lie in the 0.2 mm footprint
    cut_through = model.completion_map()
    assert cut_through.max() == pytest.approx(depth / THICKNESS, abs=1e-9)


def test_one_short_step_removes_at_most_rate_times_dt(flat_model_factory):
    model = flat_model_factory(max_removal_speed=2.0e-3)
    dt = 0.005
    model.step((R0, 0.0, 0.1 - 200e-6), DOWN, dt)  # plunge 200 um at once
    removed = model.removed_depth_map()
    assert removed.max() == pytest.approx(2.0e-3 * dt, rel=1e-12)
    assert np.all(removed <= 2.0e-3 * dt * (1 + 1e-12))


def test_first_order_removal_on_the_tool_axis(flat_model_factory):
    model = flat_model_factory(cut_rate=200.0, min_cutting_speed=0.1)
    dt = 1e-3
    depth = 20e-6
    model.step((R0, 0.0, 0.1 - depth), DOWN, dt)
    removed = model.removed_depth_map()[20]
    # The cell under the axis cuts at the floor speed 0.1: delta (1 - exp(-200 0.1 dt)).
    assert removed[640] == pytest.approx(depth * (1 - math.exp(-200.0 * 0.1 * dt)), rel=1e-9)
    # Two cells along, the contact is rho = 39 um off the axis: speed rho / a > 0.1.
    rho = 2 * R0 * math.sin(model.angle_step)
    delta = depth - (A - math.sqrt(A * A - rho * rho))
    expected = delta * (1 - math.exp(-200.0 * (rho / A) * dt))
    assert removed[642] == pytest.approx(expected, rel=1e-9)
    assert removed[642] / delta > removed[640] / depth


def _one_cell_table(top: float, bottom: float, through: float) -> np.ndarray:
    """The padded constants table of ``_window_contact`` for a window of 1 x 2 cells: cell
    0 at the origin, cell 1 at x = 1 mm (outside a 0.25 mm ball centred over cell 0)."""
    table = np.zeros((9, 1, 2))
    table[0, 0, 1] = 1e-3  # x, m (y = 0)
    table[3] = top
    table[4] = bottom
    table[5] = 2.0e11  # stiffness, N/m^3
    table[6] = 1e-9  # area, m^2
    table[7] = through
    table[8] = top - bottom
    return table


KERNEL_CONSTANTS = dict(  # cut_exponent ... membrane_stiffness of _window_contact
    cut_exponent=-3.0, min_radial=0.1 * A, max_cut=1e-3, wear_step=2e-8,
    rupture_depth=4e-5, torn_factor=0.1, membrane_stiffness=1e9,
)


def test_window_contact_on_a_hand_made_cell():
    """The compiled window loop against its equations, worked by hand on one cell under
    the ball's lowest point (dx = dy = 0, so h = a) and one cell outside its footprint."""
    from craniodrill.systems.specimen import _NO_BLEEDING, _window_contact

    k = KERNEL_CONSTANTS
    top, bottom = 1e-4, 0.0
    cz = top + A - 2e-6  # the ball's lowest point 2 um into the shell
    table = _one_cell_table(top, bottom, through=top)
    fields = np.zeros((3, 1, 2))
    result = _window_contact(
        table, 0, 0, fields, _NO_BLEEDING, (0.0, 0.0, cz), A, (0.0, 0.0, -1.0), True,
        *k.values(),
    )
    (cutting, pressing, removed_volume, sx, sy, sz, mx, my, mz, membrane_area,
     penetration, interference, shell_area, depth_max, _, bleed_count) = result
    delta = top - (cz - A)  # 2 um of interference
    # Vertical tool, on its axis: the cutting radius is the floor min_radial.
    cut = math.expm1(k["min_radial"] * k["cut_exponent"]) * delta  # negative, m
    assert cutting and not pressing
    assert fields[0, 0, 0] == pytest.approx(-cut, rel=1e-12)
    assert np.all(fields[:, 0, 1] == 0.0) and np.all(fields[1:, 0, 0] == 0.0)
    assert removed_volume == pytest.approx(-cut * 1e-9, rel=1e-12)
    load = delta * 1e-9  # min(delta, 2 h) * area
    assert interference == pytest.approx(load, rel=1e-12)
    assert shell_area == 1e-9
    assert (sx, sy) == (0.0, 0.0)
    assert sz == pytest.approx(A * 2.0e11 * load, rel=1e-12)  # h * stiffness * load
    assert (mx, my, mz, membrane_area, penetration, depth_max, bleed_count) == (0,) * 7


def test_window_contact_presses_the_membrane_of_a_cut_through_cell():
    from craniodrill.systems.specimen import _NO_BLEEDING, _window_contact

    k = KERNEL_CONSTANTS
    top, bottom = 1e-4, 0.0
    table = _one_cell_table(top, bottom, through=top)
    fields = np.zeros((3, 1, 2))
    fields[0, 0, 0] = top  # cut through: the shell is gone over cell 0
    e = 3e-6
    cz = bottom + A - e  # the ball 3 um below the shell's bottom
    result = _window_contact(
        table, 0, 0, fields, _NO_BLEEDING, (0.0, 0.0, cz), A, (0.0, 0.0, -1.0), True,
        *k.values(),
    )
    (cutting, pressing, _, _, _, _, _, _, mz, membrane_area, penetration, _, _,
     depth_max, _, _) = result
    assert pressing and not cutting  # no shell left above the ball's bottom
    assert penetration == pytest.approx(e, rel=1e-9)
    assert fields[1, 0, 0] == pytest.approx(e, rel=1e-9)
    assert fields[2, 0, 0] == k["wear_step"]
    assert depth_max == pytest.approx(e + k["wear_step"], rel=1e-9)
    assert membrane_area == 1e-9
    assert mz == pytest.approx(A * k["membrane_stiffness"] * e * 1e-9, rel=1e-9)
    # Past the rupture depth the membrane pushes back with the torn factor.
    fields[1, 0, 0] = 2 * k["rupture_depth"]
    torn = _window_contact(
        table, 0, 0, fields, _NO_BLEEDING, (0.0, 0.0, cz), A, (0.0, 0.0, -1.0), True,
        *k.values(),
    )
    assert torn[8] == pytest.approx(k["torn_factor"] * mz, rel=1e-9)


def test_fast_plunge_builds_interference_and_force(flat_model_factory):
    results = []
    for speed, duration in ((50e-6, 1.0), (5e-6, 10.0)):
        model = flat_model_factory()
        steps = int(round(duration / 0.005))
        for k in range(1, steps + 1):
            contact = model.step((R0, 0.0, 0.1 - speed * k * 0.005), DOWN, 0.005)
        results.append(contact)
    fast, slow = results
    assert fast.interference_volume > 3 * slow.interference_volume
    assert -fast.force[2] > 3 * -slow.force[2]


def test_removal_never_goes_below_the_shell(flat_model_factory):
    model = flat_model_factory()
    hold(model, (R0, 0.0, 0.1 - 0.5e-3), steps=3000)
    np.testing.assert_allclose(model.removed_depth_map().max(), THICKNESS, rtol=0, atol=1e-15)
    assert model.completion_at_points().max() == 1.0


@settings(max_examples=25, deadline=None)
@given(
    moves=st.lists(
        st.tuples(
            st.floats(-0.05, 0.05),  # angle along the ring, rad
            st.floats(-0.3e-3, 0.3e-3),  # radial offset, m
            st.floats(-0.45e-3, 0.05e-3),  # tip height relative to the surface, m
        ),
        min_size=1,
        max_size=8,
    )
)
def test_removal_stays_under_the_ball_and_within_the_shell(moves):
    model = _shared_flat_model()
    model.state = model.initial_state()
    for angle, radial, height in moves:
        tip = ((R0 + radial) * math.cos(angle), (R0 + radial) * math.sin(angle), 0.1 + height)
        before = model.top_height_map()
        model.step(tip, DOWN, 0.005)
        after = model.top_height_map()
        center = (tip[0], tip[1], tip[2] + A)
        floor = np.maximum(np.minimum(before, ball_bottom(model, center)), model.bottom)
        assert np.all(after >= floor - 1e-12)  # never below the ball or the shell bottom
        assert np.all(after <= before)  # material never grows back
    completion = model.completion_at_points()
    assert np.all((completion >= 0) & (completion <= 1))


_FLAT = []


def _shared_flat_model() -> SpecimenModel:
    if not _FLAT:
        _FLAT.append(SpecimenModel(flat_config(), APEX))
    return _FLAT[0]


# -- force and membrane ----------------------------------------------------------------------


def test_force_is_zero_in_air_and_presses_with_interference(flat_model_factory):
    model = flat_model_factory(cut_rate=1e-9, min_cutting_speed=1.0)  # (almost) no removal
    air = model.step((R0, 0.0, 0.1 + 1e-6), DOWN, 0.005)
    assert np.array_equal(air.force, np.zeros(3)) and air.interference_volume == 0.0
    depth = 20e-6
    contact = model.step((R0, 0.0, 0.1 - depth), DOWN, 0.005)
    # Winkler contact of a ball in a flat face: F_z = -k pi a d^2 (d << a), downward.
    assert contact.force[2] == pytest.approx(-6.0e11 * math.pi * A * depth**2, rel=0.05)
    assert np.hypot(*contact.force[:2]) < 0.02 * abs(contact.force[2])  # standing still
    assert contact.interference_volume == pytest.approx(math.pi * A * depth**2, rel=0.05)


def test_moving_burr_gets_friction_along_its_motion(flat_model_factory):
    model = flat_model_factory()
    z = 0.1 - 30e-6
    for k in range(40):  # along +y at phi ~ 0, 1.57 mm/s
        contact = model.step((R0, -0.5e-3 + 1.57e-3 * 0.005 * k, z), DOWN, 0.005)
    assert contact.force[1] > 0.2 * abs(contact.force[2])  # pulled along the motion (+y)
    assert contact.force[2] < 0.0


def test_membrane_is_much_softer_than_the_shell(flat_model_factory):
    through = flat_model_factory(membrane_abrasion_rate=0.0)
    penetration = 20e-6
    tip = (R0, 0.0, 0.1 - THICKNESS - penetration)
    contact = hold(through, tip, steps=2000)
    assert contact.membrane_penetration == pytest.approx(penetration, rel=1e-9)
    assert contact.interference_volume == pytest.approx(0.0, abs=1e-20)  # shell all cut
    assert through.max_membrane_depth() == pytest.approx(penetration, rel=1e-9)
    shell = flat_model_factory(cut_rate=1e-9, min_cutting_speed=1.0)
    in_shell = shell.step((R0, 0.0, 0.1 - penetration), DOWN, 0.005)
    assert 0.0 < -contact.force[2] < -in_shell.force[2] / 10.0


def test_membrane_wears_while_the_spinning_burr_touches_it(flat_model_factory):
    model = flat_model_factory(membrane_abrasion_rate=1.0e-6, membrane_rupture_depth=30e-6)
    tip = (R0, 0.0, 0.1 - THICKNESS - 10e-6)
    hold(model, tip, steps=2000)  # 10 s, the centre touching from the first cut through
    depth = model.max_membrane_depth()
    assert 10e-6 + 5e-6 < depth < 10e-6 + 10e-6  # penetration + ~1 um/s x contact time
    np.testing.assert_allclose(model.membrane_depth_map().max(), depth, rtol=1e-12)
    assert not model.membrane_ruptured()
    hold(model, tip, steps=3000)  # 15 s more: wear passes the rupture depth
    assert model.membrane_ruptured()


# -- outcome ---------------------------------------------------------------------------------


def _with_completion(model: SpecimenModel, completion, membrane_depth=0.0) -> SpecimenModel:
    model.state = model.initial_state()
    model.state.point_completion = np.asarray(completion, dtype=float)
    model.state.max_membrane_depth = membrane_depth
    return model


def test_outcomes_on_constructed_states(flat_model_factory):
    model = flat_model_factory()
    n = model.n
    _with_completion(model, np.full(n, 0.9))
    assert model.cut_through_fraction() == 1.0 and model.longest_bridge_arc() == 0.0
    assert model.judge_outcome("criterion") == "success"
    assert model.judge_outcome("supervisor") == "success"
    assert model.judge_outcome("observer") == "over_drill_intervened"
    assert model.judge_outcome("timeout") == "timeout"

    _with_completion(model, np.full(n, 0.5))
    assert model.judge_outcome("criterion") == "under_drill"

    bridged = np.full(n, 0.95)
    bridged[np.arange(-10, 10) % n] = 0.3  # a 1.57 mm bridge across phi = -pi
    _with_completion(model, bridged)
    assert model.cut_through_fraction() == pytest.approx(300 / 320)
    assert model.longest_bridge_arc() == pytest.approx(20 * 2 * math.pi * R0 / n)
    assert model.judge_outcome("criterion") == "under_drill"

    short_bridges = np.full(n, 0.95)
    short_bridges[::40] = 0.3  # 8 single-point bridges: breaks by hand
    _with_completion(model, short_bridges)
    assert model.judge_outcome("criterion") == "success"

    _with_completion(model, np.ones(n), membrane_depth=40e-6)
    assert model.membrane_ruptured()
    assert model.judge_outcome("criterion") == "over_drill_model"
    assert model.judge_outcome("observer") == "over_drill_intervened"
    summary = model.summary()
    assert summary["max_membrane_depth"] == 40e-6 and summary["membrane_ruptured"]
    with pytest.raises(ValueError, match="unknown stop"):
        model.judge_outcome("bored")


def test_longest_periodic_run():
    assert longest_periodic_run(np.array([1, 1, 0, 0, 1, 0, 1, 1], bool)) == 4  # wraps
    assert longest_periodic_run(np.zeros(5, bool)) == 0
    assert longest_periodic_run(np.ones(5, bool)) == 5
    assert longest_periodic_run(np.array([0, 1, 1, 1, 0], bool)) == 3


# -- off the grid, bleeding, copies ------------------------------------------------------------


def test_off_grid_contact_pushes_but_does_not_cut(flat_model_factory):
    model = flat_model_factory()
    contact = model.step((0.0, 0.0, 0.1 - 10e-6), DOWN, 0.005)  # at the circle centre
    assert contact.off_grid and contact.force[2] < 0.0
    assert model.state.off_grid_contact_time == 0.005
    assert model.removed_depth_map().max() == 0.0


def test_mouse_bleeding_starts_at_its_onset_and_softens():
    for seed in range(20):  # the first seeded mouse with a bleeding site (mean 1 per mouse)
        config = SpecimenConfig(
            kind="mouse", seed=seed, thickness_mm=[0.15, 0.45], curvature_radius_mm=0.0, tilt_deg=0
        )
        model = SpecimenModel(config, APEX)
        if len(model.bleeding_points) == 1:
            break
    assert len(model.bleeding_points) == 1
    site = int(model.bleeding_points[0])
    phi = -math.pi + 2 * math.pi * site / 320
    tip_xy = (R0 * math.cos(phi), R0 * math.sin(phi))
    top = float(model.surface_height(np.array(tip_xy[0]), np.array(tip_xy[1])))
    onset = float(model.bleeding_onset[0])
    depth = 0.5 * onset * model.point_thickness()[site]
    hold(model, (*tip_xy, top - depth), steps=400)
    assert not model.state.bleeding_active[0]
    hold(model, (*tip_xy, top - 1.2 * onset * model.point_thickness()[site]), steps=400)
    assert model.state.bleeding_active[0] and model.state.bleeding_start[0] > 2.0
    # The same contact is softer with the bleed than without it.
    tip = (*tip_xy, top - 1.2 * onset * model.point_thickness()[site] - 20e-6)
    dry = copy.deepcopy(model.state)
    dry.bleeding_active[:] = False
    dry.any_bleeding = False
    wet_force = model.step(tip, DOWN, 1e-5, copy.deepcopy(model.state)).force
    dry_force = model.step(tip, DOWN, 1e-5, dry).force
    assert -wet_force[2] < 0.8 * -dry_force[2]


def test_state_copies_are_independent(flat_model_factory):
    model = flat_model_factory()
    hold(model, (R0, 0.0, 0.1 - 50e-6), steps=100)
    snapshot = copy.deepcopy(model.state)
    before = model.removed_depth_map(snapshot).copy()
    hold(model, (R0, 0.0, 0.1 - 150e-6), steps=100)  # the original cuts on
    np.testing.assert_array_equal(model.removed_depth_map(snapshot), before)
    hold(model, (-R0, 0.0, 0.1 - 80e-6), steps=100, axis=DOWN)  # elsewhere too
    model.step((0.0, R0, 0.1 - 80e-6), DOWN, 0.005, snapshot)  # and the copy cuts elsewhere
    assert model.removed_depth_map()[20, 960] == 0.0  # phi = pi/2 is the copy's cut only
    assert model.removed_depth_map(snapshot)[20, 960] > 0.0
    assert model.removed_depth_map(snapshot)[20, 0] == 0.0  # phi = -pi is the original's


# -- the LeafSystem ----------------------------------------------------------------------------


def _diagram_with_tip_at(model: SpecimenModel, tip_position):
    builder = DiagramBuilder()
    pose = RigidTransform(RotationMatrix.MakeXRotation(math.pi), tip_position)  # +z down
    source = builder.AddSystem(ConstantValueSource(AbstractValue.Make(pose)))
    specimen = builder.AddNamedSystem("specimen", Specimen(model, update_hz=200.0))
    builder.Connect(source.get_output_port(0), specimen.GetInputPort("tip_pose"))
    return builder.Build(), specimen


def test_leaf_system_cuts_and_reports_force(flat_model_factory):
    model = flat_model_factory()
    diagram, specimen = _diagram_with_tip_at(model, [R0, 0.0, 0.1 - 50e-6])
    simulator = Simulator(diagram)
    simulator.Initialize()
    simulator.AdvanceTo(0.5)
    context = specimen.GetMyContextFromRoot(simulator.get_context())
    for port in range(specimen.num_output_ports()):  # outputs come from the state only
        assert not specimen.HasDirectFeedthrough(0, port)
    force = specimen.GetOutputPort("reaction_force").Eval(context)
    completion = specimen.GetOutputPort("completion_true").Eval(context)
    assert force[2] < 0.0
    assert completion.shape == (320,)
    assert 0.0 < completion[POINT_AT_PHI0] <= 50e-6 / THICKNESS + 1e-12
    assert specimen.GetOutputPort("membrane_depth").Eval(context)[0] == 0.0
    summary_port = specimen.GetOutputPort("contact_summary").Eval(context)
    assert summary_port[0] > 0.0 and summary_port[1] > 0.0 and summary_port[2] == 0.0
    completion_map = specimen.GetOutputPort("completion_map").Eval(context)
    assert completion_map.shape == (41, 1280)
    assert completion_map[20, 640] == completion[POINT_AT_PHI0]
    # The model's own state is untouched: the Context holds the specimen.
    assert model.completion_at_points().max() == 0.0
    # A cloned context keeps its state while the simulation goes on.
    frozen_root = simulator.get_context().Clone()
    simulator.AdvanceTo(3.0)
    later = specimen.GetOutputPort("completion_true").Eval(context)[POINT_AT_PHI0]
    assert later > completion[POINT_AT_PHI0]
    frozen = specimen.GetMyContextFromRoot(frozen_root)
    assert (
        specimen.GetOutputPort("completion_true").Eval(frozen)[POINT_AT_PHI0]
        == (completion[POINT_AT_PHI0])
    )
    assert specimen.summary(context)["cut_through_fraction"] == 0.0
    assert specimen.judge_outcome(context, "criterion") == "under_drill"


def test_leaf_system_in_air_reports_nothing(flat_model_factory):
    diagram, specimen = _diagram_with_tip_at(flat_model_factory(), [R0, 0.0, 0.1 + 1e-4])
    simulator = Simulator(diagram)
    simulator.AdvanceTo(0.2)
    context = specimen.GetMyContextFromRoot(simulator.get_context())
    assert np.array_equal(specimen.GetOutputPort("reaction_force").Eval(context), np.zeros(3))
    assert specimen.GetOutputPort("completion_true").Eval(context).max() == 0.0


def test_point_completion_is_the_largest_across_the_groove():
    """On a tilted flat shell the groove's walls differ: the truth at each circle point is
    the largest cell completion within groove_truth_half_width of the centre line (and
    the centre line alone is below it where the uphill wall is deeper through)."""
    model = SpecimenModel(flat_config(tilt_deg=25.0), APEX)
    top = float(model.surface_height(np.array(R0), np.array(0.0)))
    hold(model, (R0, 0.0, top - 150e-6), steps=2000)
    completion = model.completion_map()
    band = model._groove_rows
    assert band == round(model.config.groove_truth_half_width / model.radial_step)
    columns = np.arange(model.n) * model.config.grid_cells_per_point
    rows = slice(model.middle_row - band, model.middle_row + band + 1)
    expected = completion[rows][:, columns].max(axis=0)
    np.testing.assert_allclose(model.completion_at_points(), expected, rtol=0, atol=1e-12)
    centre = completion[model.middle_row, columns]
    assert np.max(model.completion_at_points() - centre) > 0.01
