"""The simulated microscope: projection, ground truth, drill, nuisances, the LeafSystem."""

import copy
import dataclasses as dc

import cv2
import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from craniodrill.perception.annotation import CLASS_COLOURS
from craniodrill.systems.camera import (
    Camera,
    CameraConfig,
    CameraModel,
    annotation_from,
    completion_quarter,
    default_camera_pose,
)
from craniodrill.systems.specimen import SpecimenConfig, SpecimenModel

FOCAL_PX = 640 * 0.200 / 0.012  # contract: fx = fy = width * working distance / field width
CENTRE_PX = np.array([319.5, 239.5])
QUIET = dict(read_noise=0.0, shot_noise=0.0, exposure_flicker=0.0)  # no sensor noise


def tip_pose(model: SpecimenModel, phi: float, depth_fraction: float, lift: float = 0.0):
    """Vertical tool (+z down) over circle point phi: the tip ``depth_fraction`` of the
    shell below its top (negative: above), plus ``lift`` (m) up."""
    x, y = model.center + model.circle_radius * np.array([np.cos(phi), np.sin(phi)])
    column = int(round((phi + np.pi) / model.angle_step)) % model.n_angular
    top = model.top0[model.middle_row, column]
    z = top - depth_fraction * model.vertical_thickness[model.middle_row, column] + lift
    return RigidTransform(RollPitchYaw(np.pi, 0.0, 0.0), [x, y, z])


def cut(model, phis, depth_fraction, steps=4, dt=0.05, state=None):
    """Drills along the circle through ``phis`` (ball moved in small hops)."""
    state = model.initial_state() if state is None else state
    for phi in phis:
        pose = tip_pose(
            model, phi, depth_fraction(phi) if callable(depth_fraction) else depth_fraction
        )
        for _ in range(steps):
            model.step(pose.translation(), pose.rotation().matrix()[:, 2], dt, state)
    return state


def graded(model):
    """A groove round the circle whose depth grows from 0 to through."""
    phis = np.linspace(-np.pi, np.pi, 500, endpoint=False)
    return cut(model, phis, lambda phi: min(1.1 * (phi + np.pi) / (2 * np.pi), 1.0))


AWAY = RigidTransform(RollPitchYaw(np.pi, 0.0, 0.0), [0.05, 0.05, 0.11])  # out of view


@pytest.fixture(scope="module")
def egg():
    model = SpecimenModel(SpecimenConfig(kind="egg", seed=0))
    return model, CameraModel(model)


@pytest.fixture(scope="module")
def mouse():
    model = SpecimenModel(
        SpecimenConfig(kind="mouse", seed=0, curvature_radius_mm=8.0, thickness_mm=[0.15, 0.45])
    )
    assert model.moisture > 0.5 and len(model.bleeding_xy) > 0  # wet, with bleeding sites
    return model, CameraModel(model)


@pytest.fixture(scope="module")
def egg_sector(egg):
    model, _ = egg
    return cut(model, np.arange(-0.3, 0.3, 0.004), 0.97, steps=3)


def test_projection_is_the_pinhole_of_the_contract(egg):
    model, camera = egg
    assert camera.focal_px == pytest.approx(FOCAL_PX)
    np.testing.assert_allclose(camera.project_points([[0.0, 0.0, 0.1]]), [CENTRE_PX], atol=1e-9)
    # +x of F_R is image right, +y of F_R image up (camera +y is image bottom, rolled by pi).
    point = [0.002, 0.001, 0.1]
    expected = CENTRE_PX + FOCAL_PX * np.array([0.002, -0.001]) / 0.2
    np.testing.assert_allclose(camera.project_points([point]), [expected], atol=1e-9)
    # The pose may be a RigidTransform; rays through a pixel pass through its point.
    same = CameraModel(model, RigidTransform(default_camera_pose()), CameraConfig(**QUIET))
    np.testing.assert_allclose(same.project_points([point]), [expected], atol=1e-9)
    ray = camera.pixel_rays(np.array(expected[0]), np.array(expected[1]))
    direction = np.subtract(point, [0.0, 0.0, 0.3])
    np.testing.assert_allclose(ray, direction / np.linalg.norm(direction), atol=1e-12)


def test_each_pixel_sees_its_surface_point(egg):
    model, camera = egg
    v, u = np.mgrid[0:480:37, 0:640:41]
    seen = camera.surface_xyz[v, u]
    np.testing.assert_allclose(
        camera.project_points(seen.reshape(-1, 3)),
        np.column_stack([u.ravel(), v.ravel()]),
        atol=0.05,
    )
    np.testing.assert_allclose(
        seen[..., 2], model.surface_height(seen[..., 0], seen[..., 1]), atol=1e-12
    )
    cx, cy, r = camera.circle_px()
    assert abs(cx - CENTRE_PX[0]) < 3 and abs(cy - CENTRE_PX[1]) < 3
    assert r == pytest.approx(FOCAL_PX * 0.004 / 0.2, rel=0.01)
    assert camera.ring_half_width_px() == pytest.approx(FOCAL_PX * 2 * 0.25e-3 / 0.2, rel=0.01)


def test_completion_rounds_to_the_nearest_quarter():
    completion = np.array([[0.0, 0.124, 0.125, 0.374, 0.375, 0.624, 0.625, 0.874, 0.875, 1.0]])
    np.testing.assert_array_equal(completion_quarter(completion), [[0, 0, 1, 1, 2, 2, 3, 3, 4, 4]])
    drill = np.zeros(completion.shape, bool)
    drill[0, -1] = True
    annotation = annotation_from(completion, drill)
    names = [
        "drilled_0",
        "drilled_0",
        "drilled_25",
        "drilled_25",
        "drilled_50",
        "drilled_50",
        "drilled_75",
        "drilled_75",
        "drilled_100",
        "drill",
    ]
    np.testing.assert_array_equal(annotation[0], [CLASS_COLOURS[name] for name in names])


def test_annotation_follows_the_true_completion(egg, egg_sector):
    model, camera = egg
    frame = camera.render(egg_sector, AWAY, 1.0)
    assert not frame.drill_mask.any()
    np.testing.assert_array_equal(
        frame.annotation, annotation_from(frame.completion, frame.drill_mask)
    )
    truth = model.completion_map(egg_sector)
    assert frame.completion.max() == pytest.approx(truth.max(), abs=1e-6)
    # The cut point at phi = 0 is 100 %; untouched ring (phi = pi / 2) is 0 %.
    cut_point = model.completion_at_points(egg_sector)[model.n // 2]
    assert cut_point > 0.875
    for phi, value, name in ((0.0, cut_point, "drilled_100"), (np.pi / 2, 0.0, "drilled_0")):
        x, y = model.center + model.circle_radius * np.array([np.cos(phi), np.sin(phi)])
        u, v = np.rint(camera.project_points([[x, y, float(model.surface_height(x, y))]])[0])
        u, v = int(u), int(v)
        assert frame.completion[v, u] == pytest.approx(value, abs=0.05)  # a pixel off
        np.testing.assert_array_equal(frame.annotation[v, u], CLASS_COLOURS[name])
    # Off the annulus nothing is modelled: completion 0.
    xyz = camera.surface_xyz
    radius = np.hypot(xyz[..., 0] - model.center[0], xyz[..., 1] - model.center[1])
    off = np.abs(radius - model.circle_radius) > model.config.grid_half_width + 1e-4
    assert not frame.completion[off].any()
    # The groove looks different from the untouched shell.
    grey = frame.rgb.astype(float).mean(-1)
    assert (
        abs(grey[frame.completion > 0.875].mean() - grey[~off & (frame.completion == 0)].mean())
        > 10.0
    )


def test_drill_mask_covers_the_tip_and_moves_with_it(egg):
    model, camera = egg
    state = model.initial_state()
    pose = tip_pose(model, np.pi / 2, -0.5, lift=0.2e-3)
    frame = camera.render(state, pose, 0.0)
    u, v = np.rint(camera.project_points([pose.translation()])[0]).astype(int)
    assert frame.drill_mask[v, u]
    np.testing.assert_array_equal(frame.annotation[v, u], CLASS_COLOURS["drill"])
    assert frame.completion.max() == 0.0
    # The shaft (0.4 mm radius) seen end-on: a blob ~ 2 x 21 px wide.
    assert 800 < frame.drill_mask.sum() < 4000
    moved = RigidTransform(pose.rotation(), pose.translation() + [1e-3, 0.0, 0.0])
    frame_moved = camera.render(state, moved, 0.0)
    u2, v2 = np.rint(camera.project_points([moved.translation()])[0]).astype(int)
    assert frame_moved.drill_mask[v2, u2] and not frame_moved.drill_mask[v, u]
    assert u2 - u == pytest.approx(FOCAL_PX * 1e-3 / 0.2, abs=2)
    without = camera.render(state, AWAY, 0.0)
    assert not without.drill_mask.any()
    assert np.abs(frame.rgb[v, u].astype(int) - without.rgb[v, u]).max() > 20


def test_same_inputs_give_the_same_frame_whatever_came_before(egg, egg_sector):
    model, camera = egg
    pose = tip_pose(model, 0.1, 0.5)
    first = camera.render(egg_sector, pose, 2.0)
    camera.render(model.initial_state(), AWAY, 0.5)  # another state in between
    again = camera.render(egg_sector, pose, 2.0)
    fresh = CameraModel(model).render(egg_sector, pose, 2.0)
    for frame in (again, fresh):
        for name in ("rgb", "completion", "drill_mask", "annotation"):
            np.testing.assert_array_equal(getattr(frame, name), getattr(first, name))


def test_noise_changes_from_frame_to_frame(egg):
    model, camera = egg
    state = model.initial_state()
    a, b = camera.render(state, AWAY, 0.0).rgb, camera.render(state, AWAY, 0.1).rgb
    difference = np.abs(a.astype(int) - b)
    assert 0.5 < difference.mean() < 8.0
    quiet = CameraModel(model, config=CameraConfig(**QUIET))
    np.testing.assert_array_equal(
        quiet.render(state, AWAY, 0.0).rgb, quiet.render(state, AWAY, 0.1).rgb
    )


def test_blur_reduces_high_frequency_energy(egg):
    model, _ = egg
    state = model.initial_state()
    energy = []
    for sigma in (0.0, 1.5):
        camera = CameraModel(model, config=CameraConfig(blur_sigma_px=sigma, **QUIET))
        grey = camera.render(state, AWAY, 0.0).rgb.astype(np.float32).mean(-1)
        energy.append(float(np.var(cv2.Laplacian(grey, cv2.CV_32F))))
    assert energy[1] < 0.5 * energy[0]


def test_mouse_looks_different_and_its_groove_is_harder_to_read(egg, mouse):
    """Per-pixel colour explains less of the completion on the (wet) mouse than on the egg."""
    explained = {}
    for name, (model, camera) in (("egg", egg), ("mouse", mouse)):
        frame = camera.render(graded(model), AWAY, 1.0)
        xyz = camera.surface_xyz
        radius = np.hypot(xyz[..., 0] - model.center[0], xyz[..., 1] - model.center[1])
        groove = (np.abs(radius - model.circle_radius) < model.burr_radius) & camera.on_specimen
        features = np.column_stack([frame.rgb[groove].astype(float), np.ones(groove.sum())])
        target = frame.completion[groove]
        coefficients, *_ = np.linalg.lstsq(features, target, rcond=None)
        explained[name] = 1.0 - np.var(target - features @ coefficients) / np.var(target)
        explained[name + "_mean"] = frame.rgb.reshape(-1, 3).mean(0)
    assert np.abs(explained["egg_mean"] - explained["mouse_mean"]).max() > 10.0
    assert explained["mouse"] < 0.6 * explained["egg"]


def test_thin_mouse_bone_shows_the_dura_and_a_through_cut_stands_out(mouse):
    """On the wet mouse the cut barely changes colour while bone remains, but thin bone lets
    the dura show (``translucent_from``) and a through cut differs far more than a half cut."""
    model, _ = mouse
    camera = CameraModel(model, config=CameraConfig(**QUIET))
    frame = camera.render(graded(model), AWAY, 1.0)
    uncut = camera.render(model.initial_state(), AWAY, 1.0)
    change = np.abs(frame.rgb.astype(float) - uncut.rgb.astype(float)).mean(-1)
    c = frame.completion

    def median_change(lo, hi):
        return float(np.median(change[(c >= lo) & (c < hi)]))

    half, thin, through = median_change(0.3, 0.6), median_change(0.97, 0.999), median_change(1.0, 2)
    assert through > 3.0 * half and thin > 2.0 * half
    look = camera.appearance
    assert look.translucent_from < 1.0
    no_dura = CameraModel(
        model,
        config=CameraConfig(**QUIET, mouse=dc.replace(look, translucent_from=1.0)),
    )
    thin_without = no_dura.render(graded(model), AWAY, 1.0).rgb.astype(float)
    change_without = np.abs(thin_without - uncut.rgb.astype(float)).mean(-1)
    assert np.median(change_without[(c >= 0.97) & (c < 0.999)]) < 0.6 * thin


def test_translucent_from_out_of_range_is_a_one_line_error_naming_the_key(mouse):
    model, camera = mouse
    bad = CameraConfig(mouse=dc.replace(camera.appearance, translucent_from=0.5))
    with pytest.raises(ValueError, match=r"perception\.camera\.mouse\.translucent_from"):
        CameraModel(model, config=bad)


def test_bleeding_paints_blood_at_active_sites(mouse):
    model, camera = mouse
    dry = model.initial_state()
    bleeding = model.initial_state()
    bleeding.bleeding_active[0] = True
    bleeding.any_bleeding = True
    bleeding.bleeding_start[0] = 0.0
    bleeding.elapsed = 10.0
    x, y = model.bleeding_xy[0]
    u, v = np.rint(camera.project_points([[x, y, float(model.surface_height(x, y))]])[0])
    window = (slice(int(v) - 3, int(v) + 4), slice(int(u) - 3, int(u) + 4))
    redness = []
    for state in (dry, bleeding):
        patch = camera.render(state, AWAY, 0.0).rgb[window].astype(float)
        redness.append(float(np.mean(patch[..., 0] - patch[..., 1])))
    assert redness[1] > redness[0] + 20.0


def test_ruptured_membrane_shows(egg):
    model, camera = egg
    state = cut(model, np.arange(-0.1, 0.1, 0.004), 1.5, steps=3)
    assert model.membrane_ruptured(state)
    frame = camera.render(state, AWAY, 0.0)
    # Cut through counts exactly 1, as in the specimen's own completion map.
    assert frame.completion.max() == 1.0 == model.completion_map(state).max()
    plain = camera.render(cut(model, np.arange(-0.1, 0.1, 0.004), 0.97, steps=3), AWAY, 0.0)
    through = frame.completion > 0.99
    assert np.abs(frame.rgb[through].astype(float).mean(0) - plain.rgb[through].mean(0)).max() > 5


def test_camera_system_renders_at_its_rate_in_a_diagram(egg_sector, egg):
    model, _ = egg
    config = CameraConfig(width=320, height=240, field_of_view_width=0.012)
    builder = DiagramBuilder()
    camera = builder.AddSystem(Camera(CameraModel(model, config=config)))
    assert camera.get_name() == "camera"
    for port in ("tip_pose", "specimen_state"):
        builder.ExportInput(camera.GetInputPort(port), port)
    for port in ("rgb_image", "completion_map", "drill_mask", "annotation"):
        builder.ExportOutput(camera.GetOutputPort(port), port)
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    pose = tip_pose(model, 0.0, 0.5)
    diagram.GetInputPort("tip_pose").FixValue(context, pose)
    diagram.GetInputPort("specimen_state").FixValue(context, egg_sector)
    simulator = Simulator(diagram, context)
    simulator.AdvanceTo(0.25)
    assert camera.frames_rendered == 3  # t = 0, 0.1, 0.2 at 10 Hz
    frame = camera.frame(camera.GetMyContextFromRoot(context))
    assert frame.time_s == pytest.approx(0.2)
    rgb = diagram.GetOutputPort("rgb_image").Eval(context)
    completion = diagram.GetOutputPort("completion_map").Eval(context)
    mask = diagram.GetOutputPort("drill_mask").Eval(context)
    annotation = diagram.GetOutputPort("annotation").Eval(context)
    assert rgb.shape == (240, 320, 3) and rgb.dtype == np.uint8
    assert completion.shape == (240, 320) and completion.dtype == np.float32
    assert mask.shape == (240, 320) and mask.dtype == bool and mask.any()
    assert annotation.shape == (240, 320, 3) and annotation.dtype == np.uint8
    assert completion.max() > 0.875
    np.testing.assert_array_equal(annotation, annotation_from(completion, mask))
    # Copies of the state share the read-only frame arrays.
    twin = copy.deepcopy(frame)
    assert twin.rgb is frame.rgb and not twin.rgb.flags.writeable
