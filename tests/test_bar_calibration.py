"""The progress bar's reading calibration: the monotone table, its use, the ring samples,
and fitting it into a checkpoint."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from craniodrill.perception.bar_calibration import (
    apply_bar_calibration,
    fit_bar_calibration,
    read_progress_bar,
    ring_samples_px,
)


def test_table_recovers_a_known_monotone_relation():
    rng = np.random.default_rng(0)
    readings = rng.uniform(0, 1, 20_000)
    completions = np.clip(readings / 0.9, 0, 1)  # smoothed maps read 10 % low
    table = fit_bar_calibration(readings, completions, knots=20)
    assert len(table["reading"]) == 20 and sum(table["counts"]) == 20_000
    probe = np.array([0.2, 0.45, 0.72])
    np.testing.assert_allclose(apply_bar_calibration(probe, table), probe / 0.9, atol=0.01)
    assert apply_bar_calibration(np.array([1.0]), table)[0] == 1.0


def test_bin_means_that_decrease_are_pooled():
    readings = np.repeat([0.1, 0.3, 0.5], 30)
    completions = np.repeat([0.2, 0.6, 0.4], 30)  # the middle bin reads too high
    table = fit_bar_calibration(readings, completions, knots=10, min_count=20)
    np.testing.assert_allclose(table["completion"], [0.2, 0.5, 0.5])
    np.testing.assert_allclose(table["reading"], [0.1, 0.3, 0.5])


def test_sparse_bins_merge_into_the_next():
    readings = np.array([0.01] * 30 + [0.55] * 3 + [0.62] * 30)
    completions = np.array([0.0] * 30 + [1.0] * 3 + [0.5] * 30)
    table = fit_bar_calibration(readings, completions, knots=10, min_count=20)
    assert table["counts"] == [30, 33]
    np.testing.assert_allclose(table["completion"][1], (3 * 1.0 + 30 * 0.5) / 33)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.tuples(st.floats(0, 1), st.floats(0, 1)), min_size=1, max_size=300))
def test_calibrated_readings_stay_in_range_and_in_order(pairs):
    readings, completions = np.array(pairs).T
    table = fit_bar_calibration(readings, completions, min_count=5)
    assert np.all(np.diff(table["completion"]) >= -1e-12)
    probe = np.linspace(0, 1, 50)
    out = apply_bar_calibration(probe, table)
    assert np.all((out >= 0) & (out <= 1)) and np.all(np.diff(out) >= -1e-12)


def test_no_table_is_the_identity():
    probe = np.array([0.0, 0.3, 1.0])
    np.testing.assert_array_equal(apply_bar_calibration(probe, None), probe)


def test_ring_samples_lie_across_the_projected_circle():
    samples = ring_samples_px((320.0, 240.0, 200.0), 32, 8.0, radial_samples=5)
    assert samples.shape == (32, 3, 5, 2)
    radius = np.hypot(samples[..., 0] - 320.0, samples[..., 1] - 240.0)
    np.testing.assert_allclose(radius[0, 0], [192, 196, 200, 204, 208])
    angle = np.arctan2(samples[:, 1, 2, 1] - 240.0, samples[:, 1, 2, 0] - 320.0)
    np.testing.assert_allclose(np.unwrap(angle), -np.pi + 2 * np.pi * np.arange(32) / 32,
                               atol=1e-9)


def test_reading_a_half_drilled_ring():
    """A ring at 1.0 on the left half and 0.5 on the right reads so at the bar points."""
    height, width = 480, 640
    v, u = np.mgrid[0:height, 0:width]
    ring = np.abs(np.hypot(u - 320.0, v - 240.0) - 200.0) <= 6
    completion = np.where(ring, np.where(u < 320, 1.0, 0.5), 0.0).astype(np.float32)
    samples = ring_samples_px((320.0, 240.0, 200.0), 32, 6.0)
    reading, covered = read_progress_bar(completion, np.zeros_like(ring), samples)
    phi = -np.pi + 2 * np.pi * np.arange(32) / 32
    left = np.cos(phi) < -0.2
    right = np.cos(phi) > 0.2
    assert np.all(reading[left] == 1.0) and np.all(reading[right] == 0.5)
    assert not covered.any()


def test_calibration_on_an_oracle_trial_against_the_continuous_truth(tmp_path):
    """A short oracle trial with the camera on (seed 3000, 110 s: the groove reaches
    about 0.8 where the drill started): the shipped egg network's raw readings against
    the specimen's continuous truth, fitted into a copy of the checkpoint."""
    import shutil

    import torch

    from craniodrill.diagrams.calibration import calibrate_on_trials, record_calibration_pairs
    from craniodrill.models import MODELS_DIR

    weights = tmp_path / "image_net_egg.pt"
    shutil.copy(MODELS_DIR / "image_net_egg.pt", weights)
    pairs = record_calibration_pairs("egg", 3000, str(weights), 2.0, 110.0)
    reading, truth = pairs["reading"], pairs["truth"]
    assert reading.shape == truth.shape and reading.size > 500
    assert np.all((reading >= 0) & (reading <= 1)) and np.all((truth >= 0) & (truth <= 1))
    # Untouched shell reads near 0; the readings follow the truth where it is cut.
    assert reading[truth < 0.02].mean() < 0.05
    cut = truth > 0.1
    assert cut.sum() > 50 and np.corrcoef(reading[cut], truth[cut])[0, 1] > 0.8

    with pytest.raises(ValueError, match="--trials"):
        calibrate_on_trials(weights, "egg", trials=0)
    table = calibrate_on_trials(weights, "egg", trials=1, max_time_s=110.0, workers=1,
                                progress=False)
    assert table["truth"] == "continuous" and table["n_pairs"] == reading.size
    assert np.all(np.diff(table["completion"]) >= 0) and table["mae_after"] <= table["mae_before"]
    stored = torch.load(str(weights), map_location="cpu", weights_only=True)["metadata"]
    assert stored["bar_calibration"]["reading"] == table["reading"]
