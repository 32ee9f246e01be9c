"""Fusion: up-sampling, force placement and weights, and the LeafSystem."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from pydrake.systems.analysis import Simulator

from craniodrill.systems.fusion import (
    Fusion,
    drill_index_of,
    force_weights,
    fuse,
    fuse_with_memory,
    upsample_periodic,
)


def test_upsample_is_periodic_linear_interpolation():
    c = upsample_periodic(np.array([0.0, 1.0, 0.5, 0.0]), 8)
    np.testing.assert_allclose(c, [0.0, 0.5, 1.0, 0.75, 0.5, 0.25, 0.0, 0.0])
    # The last points interpolate back towards the first (wrap-around).
    np.testing.assert_allclose(upsample_periodic(np.array([1.0, 0.0]), 4), [1, 0.5, 0, 0.5])


def test_force_weights_follow_the_accuracy_line():
    w = force_weights(4, 20.0, a=-7.94, b=81.43)
    np.testing.assert_allclose(w, (81.43 - 7.94 * np.arange(4) / 20.0) / 100.0)  # acc(0) first
    assert np.all(force_weights(80, 20.0, a=-50.0, b=60.0) >= 0.0)  # clipped at 0


def test_fuse_places_force_ahead_of_the_drill_cyclically():
    c_image = np.full(10, 0.2)
    c = fuse(c_image, np.array([1.0, 1.0, 1.0]), drill_index=8, w2_force=np.array([0.5, 0.5, 0]))
    expected = np.full(10, 0.2)
    expected[9] = expected[0] = 0.6  # 0.5 * 0.2 + 0.5 * 1.0
    np.testing.assert_allclose(c, expected)


def test_drill_index_of_matches_the_circle_angles():
    n = 320
    for i in (0, 1, 159, 160, 319):
        phi = -np.pi + 2 * np.pi * i / n
        assert drill_index_of(np.array([np.cos(phi), np.sin(phi)]) * 0.004, np.zeros(2), n) == i


@settings(max_examples=200, deadline=None)
@given(
    c_image=st.lists(st.floats(-0.5, 1.5), min_size=32, max_size=32),
    c_force=st.lists(st.floats(-0.5, 1.5), min_size=80, max_size=80),
    index=st.integers(0, 319),
)
def test_fused_completion_in_range_and_equal_to_image_away_from_force(c_image, c_force, index):
    up = upsample_periodic(np.clip(c_image, 0, 1), 320)
    w2 = force_weights(80, 20.0, -7.94, 81.43)
    c = fuse(up, np.array(c_force), index, w2)
    assert np.all((c >= 0) & (c <= 1))
    untouched = np.ones(320, bool)
    untouched[(index + 1 + np.arange(80)) % 320] = False
    np.testing.assert_array_equal(c[untouched], up[untouched])


@settings(max_examples=30, deadline=None)
@given(frames=st.lists(st.lists(st.floats(0, 1), min_size=4, max_size=4), min_size=2,
                       max_size=6))
def test_fusion_system_output_never_decreases(frames):
    fusion = Fusion(n=16, m=4, rate_hz=10.0)
    context = fusion.CreateDefaultContext()
    simulator = Simulator(fusion, context)
    previous = np.zeros(16)
    for k, frame in enumerate(frames):
        fusion.get_input_port(0).FixValue(context, frame)
        simulator.AdvanceTo(0.1 * k + 0.05)
        c = fusion.get_output_port(0).Eval(context)
        assert np.all(c >= previous - 1e-15) and np.all((c >= 0) & (c <= 1))
        np.testing.assert_allclose(c, np.maximum(previous, upsample_periodic(frame, 16)))
        previous = c.copy()


# Ticks of a 16-point fusion with 3 force outputs: (c_image, c_force, valid, index).
FORCE_TICKS = st.lists(
    st.tuples(
        st.lists(st.floats(0, 1), min_size=4, max_size=4),  # c_image
        st.lists(st.floats(-0.2, 1.2), min_size=3, max_size=3),  # c_force
        st.booleans(),  # c_force_valid
        st.integers(0, 15),  # drill_index
    ),
    min_size=1, max_size=6,
)
W2 = force_weights(3, 20.0, a=-100.0, b=90.0)  # 0.9, 0.85, 0.8


def _stepped_outputs(fusion, ticks):
    """Feeds each tick to ``fusion`` for one update; yields (tick, c after it)."""
    context = fusion.CreateDefaultContext()
    simulator = Simulator(fusion, context)
    ports = {name: fusion.GetInputPort(name)
             for name in ("c_image", "c_force", "c_force_valid", "drill_index")}
    for k, tick in enumerate(ticks):
        c_image, c_force, valid, index = tick
        ports["c_image"].FixValue(context, c_image)
        ports["c_force"].FixValue(context, c_force)
        ports["c_force_valid"].FixValue(context, [1.0 if valid else 0.0])
        ports["drill_index"].FixValue(context, [float(index)])
        simulator.AdvanceTo(0.1 * k + 0.05)
        yield tick, fusion.GetOutputPort("c").Eval(context).copy()


@settings(max_examples=25, deadline=None)
@given(ticks=FORCE_TICKS)
def test_fusion_system_with_force_uses_valid_predictions_ahead_of_the_drill(ticks):
    fusion = Fusion(n=16, m=4, rate_hz=10.0, force_window=3, force_weights_k=W2)
    previous = np.zeros(16)
    for (c_image, c_force, valid, index), c in _stepped_outputs(fusion, ticks):
        expected = upsample_periodic(np.array(c_image), 16)
        if valid:  # the three points after the drill's, by their weights
            ahead = (index + 1 + np.arange(3)) % 16
            expected[ahead] = (1 - W2) * expected[ahead] + W2 * np.array(c_force)
        expected = np.maximum(previous, np.clip(expected, 0.0, 1.0))
        np.testing.assert_allclose(c, expected, atol=1e-12)
        assert np.all(c >= previous) and np.all((c >= 0) & (c <= 1))
        previous = c.copy()


def test_a_force_ceiling_reads_predictions_above_it_as_the_ceiling():
    c_image = np.array([0.2, 0.2, 0.9, 0.5, 0.2])
    w2 = np.array([0.5, 0.5, 0.5])
    c_force = np.array([0.95, 0.9, 0.6])  # drill at 0: points 1, 2, 3
    c = fuse(c_image, c_force, 0, w2, force_ceiling=0.8)
    # 0.95 and 0.9 count as 0.8; 0.6, under the ceiling, as itself; 0 and 4 the image.
    np.testing.assert_allclose(c, [0.2, 0.5, 0.85, 0.55, 0.2])
    np.testing.assert_allclose(fuse(c_image, c_force, 0, w2, force_ceiling=0.95),
                               fuse(c_image, c_force, 0, w2))  # none above it


@settings(max_examples=25, deadline=None)
@given(ticks=FORCE_TICKS, ceiling=st.floats(0.0, 1.0))
def test_the_force_alone_never_lifts_a_point_above_its_ceiling(ticks, ceiling):
    # Where c exceeds the ceiling it is the image's own reading that got it there.
    fusion = Fusion(n=16, m=4, rate_hz=10.0, force_window=3, force_weights_k=W2,
                    force_ceiling=ceiling)
    image_max = np.zeros(16)
    for (c_image, _, _, _), c in _stepped_outputs(fusion, ticks):
        image_max = np.maximum(image_max, upsample_periodic(np.array(c_image), 16))
        assert np.all(c <= np.maximum(image_max, ceiling) + 1e-12)
        assert np.all(c >= 0.0)


def test_fuse_with_memory_matches_fuse_in_the_window_and_keeps_the_correction_after():
    c_image = np.linspace(0.1, 0.8, 8)
    w2 = np.array([0.9, 0.8])
    c_force = np.array([0.3, 1.0])
    # Blend 1, drill at 2: points 3 and 4 get the paper's mixture, the rest the image.
    estimate, correction = fuse_with_memory(c_image, c_force, 2, w2, np.zeros(8), 1.0)
    np.testing.assert_allclose(estimate, fuse(c_image, c_force, 2, w2))
    np.testing.assert_allclose(correction[[3, 4]], w2 * (c_force - c_image[[3, 4]]))
    # Later, no prediction: the correction stays where it was made, and the image's
    # increments carry on from it.
    later = c_image + 0.05
    estimate, kept = fuse_with_memory(later, None, 0, None, correction, 1.0)
    np.testing.assert_array_equal(kept, correction)
    np.testing.assert_allclose(estimate, np.clip(later + correction, 0, 1))
    # A blend below 1 moves the correction that fraction of the way.
    _, half = fuse_with_memory(c_image, c_force, 2, w2, np.zeros(8), 0.5)
    np.testing.assert_allclose(half, 0.5 * correction)


def test_predictions_in_the_blind_range_raise_the_image_but_never_lower_it():
    c_image = np.full(6, 0.9)
    w2 = np.array([0.5, 0.5, 0.5])
    c_force = np.array([0.8, 1.0, 0.4])  # drill at 0: points 1, 2, 3
    estimate, correction = fuse_with_memory(c_image, c_force, 0, w2, np.zeros(6), 1.0,
                                            blind_level=0.7)
    # 0.8 >= 0.7 would lower: held at the image; 1.0 raises; 0.4 < 0.7 lowers.
    np.testing.assert_allclose(correction[[1, 2, 3]], [0.0, 0.05, -0.25])
    np.testing.assert_allclose(estimate[[1, 2, 3]], [0.9, 0.95, 0.65])
    # Without a blind range it is the plain carried mixture.
    _, plain = fuse_with_memory(c_image, c_force, 0, w2, np.zeros(6), 1.0)
    np.testing.assert_allclose(plain[[1, 2, 3]], [-0.05, 0.05, -0.25])


@settings(max_examples=25, deadline=None)
@given(ticks=FORCE_TICKS)
def test_an_all_blind_force_never_takes_fusion_below_the_image(ticks):
    # blind_level -inf: every prediction (the strategy's out-of-range ones too) is in the
    # blind range, so c >= the image's running maximum.
    fusion = Fusion(n=16, m=4, rate_hz=10.0, force_window=3, force_weights_k=W2,
                    memory_s=0.3, blind_level=-np.inf)
    image_max = np.zeros(16)
    for (c_image, _, _, _), c in _stepped_outputs(fusion, ticks):
        image_max = np.maximum(image_max, upsample_periodic(np.array(c_image), 16))
        assert np.all(c >= image_max - 1e-12) and np.all(c <= 1.0)


@settings(max_examples=25, deadline=None)
@given(ticks=FORCE_TICKS)
def test_fusion_with_memory_in_range_monotone_and_image_where_force_never_came(ticks):
    fusion = Fusion(n=16, m=4, rate_hz=10.0, force_window=3, force_weights_k=W2,
                    memory_s=0.3)
    previous, reached = np.zeros(16), np.zeros(16, bool)
    for (c_image, _, valid, index), c in _stepped_outputs(fusion, ticks):
        if valid:
            reached[(index + 1 + np.arange(3)) % 16] = True
        assert np.all(c >= previous) and np.all((c >= 0) & (c <= 1))
        image_max = np.maximum(previous, upsample_periodic(np.array(c_image), 16))
        np.testing.assert_allclose(c[~reached], image_max[~reached], atol=1e-12)
        previous = c.copy()
