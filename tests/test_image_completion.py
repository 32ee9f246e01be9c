"""The image_completion block: projection, progress-bar reading, occlusion, the system."""

import cv2
import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from craniodrill.perception.image_net import Prediction
from craniodrill.systems.camera import CameraConfig, CameraModel, default_camera_pose
from craniodrill.systems.image_completion import (
    ImageCompletion,
    Pinhole,
    bar_sample_points,
    filter_reading,
    read_progress_bar,
    update_bar,
)
from craniodrill.systems.specimen import SpecimenConfig, SpecimenModel

CONFIG = CameraConfig()
PINHOLE = Pinhole(default_camera_pose(), 640 * 0.2 / 0.012, (319.5, 239.5))
M = 32


def test_pinhole_matches_the_camera_model():
    camera = CameraModel(SpecimenModel(SpecimenConfig(kind="egg", seed=0)), config=CONFIG)
    points = np.array([[0.0, 0.0, 0.1], [0.004, 0.0, 0.1], [0.001, -0.003, 0.098]])
    np.testing.assert_allclose(PINHOLE.project(points), camera.project_points(points),
                               rtol=0, atol=1e-9)
    # On the optical axis: the principal point; 4 mm off at 0.2 m: f * 0.004 / 0.2 px.
    np.testing.assert_allclose(PINHOLE.project(points[:1]), [[319.5, 239.5]], atol=1e-9)
    assert PINHOLE.project(points[1:2])[0, 0] - 319.5 == pytest.approx(640 * 0.004 / 0.012)


def _ring_maps(levels: np.ndarray, half_width_px: float = 6.0):
    """A completion map with bar point k's arc at levels[k] (exact, hand-made)."""
    v, u = np.mgrid[0:480, 0:640]
    x = (u - 319.5) / PINHOLE.focal_px * 0.2
    y = -(v - 239.5) / PINHOLE.focal_px * 0.2  # image +y is F_R -y (camera rolled by pi)
    radius = np.hypot(x, y) * PINHOLE.focal_px / 0.2
    ring = np.abs(radius - 0.004 * PINHOLE.focal_px / 0.2) <= half_width_px
    k = np.rint((np.arctan2(y, x) + np.pi) / (2 * np.pi / M)).astype(int) % M
    return np.where(ring, levels[k], 0.0).astype(np.float32)


def test_reading_takes_each_points_arc_and_marks_the_drill():
    levels = np.linspace(0.0, 1.0, M)
    completion = _ring_maps(levels)
    drill = np.zeros_like(completion, dtype=bool)
    patch = bar_sample_points(np.zeros(2), 0.004, M, 0.15e-3, 7, 3, 0.1)
    samples = PINHOLE.project(patch.reshape(-1, 3)).reshape(*patch.shape[:3], 2)
    u, v = np.rint(samples[5, 1, 3]).astype(int)
    drill[v - 3 : v + 4, u - 3 : u + 4] = True  # a drill blob on bar point 5
    reading, covered = read_progress_bar(completion, drill, samples)
    np.testing.assert_allclose(reading, levels, atol=1e-6)
    assert np.flatnonzero(covered).tolist() == [5]


def test_bar_holds_hidden_points_and_never_decreases():
    previous = np.array([0.2, 0.5, 0.9])
    reading = np.array([0.4, 0.1, 1.0])
    hidden = np.array([False, False, True])
    np.testing.assert_array_equal(update_bar(previous, reading, hidden), [0.4, 0.5, 0.9])


def _system(predict, **options):
    builder = DiagramBuilder()
    block = builder.AddSystem(ImageCompletion(
        predict, PINHOLE, (640, 480), np.zeros(2), 0.008, 0.1, n=320, m=M, rate_hz=10.0,
        **options,
    ))
    builder.ExportInput(block.GetInputPort("rgb_image"), "rgb_image")
    builder.ExportInput(block.GetInputPort("tip_pose"), "tip_pose")
    builder.ExportOutput(block.GetOutputPort("c_image"), "c_image")
    builder.ExportOutput(block.GetOutputPort("box"), "box")
    builder.ExportOutput(block.GetOutputPort("overlay"), "overlay")
    return builder.Build()


def test_leaf_system_in_a_stepped_diagram():
    """Frames whose maps show growing completion: the bar follows, the point under the
    tip holds, and a frame with no box changes nothing."""
    frames = iter([0.3, 0.6, None, 0.9, 0.9, 0.9, 0.9])
    calls = []

    def predict(frame):
        level = next(frames)
        calls.append(level)
        if level is None:
            return Prediction(None, 0.1, np.zeros((480, 640), np.float32),
                              np.zeros((480, 640), bool))
        completion = _ring_maps(np.full(M, level))
        return Prediction(np.array([100.0, 20.0, 540.0, 460.0]), 0.9, completion,
                          np.zeros((480, 640), bool))

    diagram = _system(predict)
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    diagram.GetInputPort("rgb_image").FixValue(context, np.full((480, 640, 3), 90, np.uint8))
    tip_over_point_0 = RigidTransform(RollPitchYaw(np.pi, 0, 0), [-0.004, 0.0, 0.1])
    diagram.GetInputPort("tip_pose").FixValue(context, tip_over_point_0)
    simulator.AdvanceTo(0.05)  # frame at t = 0: 0.3
    bar = diagram.GetOutputPort("c_image").Eval(context)
    assert bar[0] == 0.0 and np.allclose(bar[1:], 0.3, atol=1e-6)
    simulator.AdvanceTo(0.25)  # 0.6, then no box
    bar = diagram.GetOutputPort("c_image").Eval(context)
    assert np.allclose(bar[1:], 0.6, atol=1e-6) and bar[0] == 0.0
    np.testing.assert_array_equal(diagram.GetOutputPort("box").Eval(context),
                                  [100.0, 20.0, 540.0, 460.0])
    overlay = diagram.GetOutputPort("overlay").Eval(context)
    assert overlay.shape == (480, 640, 3) and overlay.dtype == np.uint8
    assert calls == [0.3, 0.6, None]


def test_black_frame_before_the_camera_renders_is_skipped():
    called = []
    diagram = _system(lambda frame: called.append(1))
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    diagram.GetInputPort("rgb_image").FixValue(context, np.zeros((480, 640, 3), np.uint8))
    diagram.GetInputPort("tip_pose").FixValue(context, RigidTransform())
    simulator.AdvanceTo(0.15)
    assert not called
    assert np.all(diagram.GetOutputPort("c_image").Eval(context) == 0.0)


def test_test_blur_reaches_the_network_as_a_gaussian_of_the_frame():
    seen = []
    diagram = _system(lambda frame: seen.append(frame.copy()) or Prediction(
        None, 0.1, np.zeros((480, 640), np.float32), np.zeros((480, 640), bool)),
        test_blur_kernel=5)
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    frame = np.random.default_rng(0).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    diagram.GetInputPort("rgb_image").FixValue(context, frame)
    diagram.GetInputPort("tip_pose").FixValue(context, RigidTransform())
    simulator.AdvanceTo(0.05)
    np.testing.assert_array_equal(seen[0], cv2.GaussianBlur(frame, (5, 5), 0))


def test_filtered_bar_creeps_less_above_a_constant_truth_than_raw_readings():
    """A running maximum of noisy readings of a constant 0.5 drifts up; filtered first
    (the block's default in the loop), it stays close."""
    rng = np.random.default_rng(3)
    readings = 0.5 + 0.05 * rng.standard_normal((160, M))
    hidden = np.zeros(M, bool)
    raw = filtered = np.zeros(M)
    bar = np.zeros(M)
    weight = 1.0 - np.exp(-1.0 / (10.0 * 0.5))
    for reading in readings:
        raw = update_bar(raw, reading, hidden)
        filtered = filter_reading(filtered, reading, hidden, weight)
        bar = update_bar(bar, filtered, hidden)
    assert np.mean(raw) - 0.5 > 0.1  # ~2.5 sigma
    assert abs(np.mean(bar) - 0.5) < 0.04
    assert np.all(bar >= filtered - 1e-12)


def test_filter_moves_visible_points_by_the_weight_and_holds_hidden_ones():
    filtered = np.array([0.0, 0.4, 0.8])
    reading = np.array([1.0, 0.0, 0.0])
    hidden = np.array([False, False, True])
    np.testing.assert_allclose(filter_reading(filtered, reading, hidden, 0.25), [0.25, 0.3, 0.8])
    np.testing.assert_array_equal(filter_reading(filtered, reading, hidden, 1.0), [1.0, 0.0, 0.8])
