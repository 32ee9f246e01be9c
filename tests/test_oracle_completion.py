"""Oracle completion: sampling, occlusion, monotone progress, the LeafSystem."""

import numpy as np
import pytest
from pydrake.math import RigidTransform
from pydrake.systems.analysis import Simulator

from craniodrill.systems.oracle_completion import (
    OracleCompletion,
    observe_progress,
    occluded,
    progress_bar_indices,
)
from craniodrill.systems.spline import circle_points_xy


def test_progress_bar_indices():
    np.testing.assert_array_equal(progress_bar_indices(320, 32)[:3], [0, 10, 20])
    with pytest.raises(ValueError):
        progress_bar_indices(320, 33)


def test_hidden_points_hold_and_seen_points_never_decrease():
    previous = np.array([0.2, 0.5, 0.0])
    seen = np.array([0.9, 0.1, 1.5])
    hidden = np.array([True, False, False])
    np.testing.assert_allclose(observe_progress(previous, seen, hidden), [0.2, 0.5, 1.0])


def test_occlusion_by_distance():
    points = np.array([[0.0, 0.0], [0.0015, 0.0], [0.003, 0.0]])
    np.testing.assert_array_equal(occluded(points, np.zeros(2), 0.002), [True, True, False])


def test_system_samples_truth_and_hides_points_under_the_drill():
    points = circle_points_xy(np.zeros(2), 0.008, 320)
    oracle = OracleCompletion(points, m=32, rate_hz=10.0, occlusion_radius=0.002)
    context = oracle.CreateDefaultContext()
    truth = np.linspace(0, 1, 320)
    oracle.GetInputPort("completion_true").FixValue(context, truth)
    tip = RigidTransform([points[0, 0], points[0, 1], 0.1])  # over trajectory point 0
    oracle.GetInputPort("tip_pose").FixValue(context, tip)
    Simulator(oracle, context).AdvanceTo(0.05)
    c = oracle.GetOutputPort("c_image").Eval(context)
    expected = truth[::10].copy()
    # Progress-bar points 0, 1, 2, 30, 31 lie within 2 mm (bar spacing 0.785 mm): hidden,
    # they keep their initial zero.
    expected[[0, 1, 2, 30, 31]] = 0.0
    np.testing.assert_allclose(c, expected)


def test_exponent_bends_the_middle_and_keeps_zero_and_one():
    points = circle_points_xy(np.zeros(2), 0.008, 320)
    oracle = OracleCompletion(points, m=32, rate_hz=10.0, occlusion_radius=0.0, exponent=2.0)
    context = oracle.CreateDefaultContext()
    truth = np.linspace(0, 1, 320)
    oracle.GetInputPort("completion_true").FixValue(context, truth)
    oracle.GetInputPort("tip_pose").FixValue(context, RigidTransform([0.0, 0.0, 0.1]))
    Simulator(oracle, context).AdvanceTo(0.05)
    c = oracle.GetOutputPort("c_image").Eval(context)
    np.testing.assert_allclose(c, truth[::10] ** 2)
    with pytest.raises(ValueError, match="oracle_exponent"):
        OracleCompletion(points, m=32, rate_hz=10.0, occlusion_radius=0.0, exponent=0.0)
