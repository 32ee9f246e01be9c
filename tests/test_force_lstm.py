"""The force LSTM's data handling, training, checkpoints and accuracy curve (tiny sizes)."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from craniodrill.perception.force_lstm import (
    CHANNELS,
    ForceLstm,
    ForceLstmConfig,
    ForceTrainingConfig,
    accuracy_curve,
    accuracy_of_predictions,
    cut_windows,
    dataset_hash,
    dataset_kind,
    errors_by_completion,
    evaluate_force,
    fit_accuracy_line,
    force_blind_level,
    force_loss,
    horizon_times,
    jitter_height,
    load_force_lstm,
    measure_lstm_ms,
    normalisation_of,
    over_read_percent,
    plot_accuracy_curve,
    predict,
    predict_batch,
    relative_inputs,
    save_checkpoint,
    signals_by_completion,
    split_windows,
    train_force_lstm,
    write_accuracy_fit,
)

TINY = ForceLstmConfig(window=8, horizon=4, hidden=8, layers=1, head_hidden=8)


def indexed_sequence(rows: int) -> np.ndarray:
    """Row s, input column c holds 10 s + c; the completion column holds s / 1000."""
    sequence = 10.0 * np.arange(rows)[:, None] + np.arange(8)[None, :]
    sequence[:, 7] = np.arange(rows) / 1000.0
    return sequence


def write_dataset(root: Path, trials: list[np.ndarray], splits: list[str],
                  kind: str = "egg") -> Path:
    (root / "trials").mkdir(parents=True, exist_ok=True)
    entries = []
    for t, (sequence, split) in enumerate(zip(trials, splits, strict=True)):
        name = f"trials/t{t:04d}.npy"
        np.save(root / name, sequence)
        entries.append({"file": name, "trial": t, "seed": t, "split": split,
                        "rows": len(sequence)})
    index = {"kind": kind, "rate_hz": 20.0, "channels": list(CHANNELS), "trials": entries}
    (root / "index.json").write_text(json.dumps(index))
    return root


# -- windows -------------------------------------------------------------------------------


def test_cut_windows_maps_indices_exactly():
    window, horizon, stride = 3, 2, 2
    sequence = indexed_sequence(11)
    inputs, targets = cut_windows(sequence, window, horizon, stride)
    # starts 0, 2, 4, 6: (11 - 3 - 2) // 2 + 1 = 4 windows
    assert inputs.shape == (4, 3, 7) and targets.shape == (4, 2)
    for i, start in enumerate((0, 2, 4, 6)):
        for j in range(window):
            np.testing.assert_array_equal(inputs[i, j], 10.0 * (start + j) + np.arange(7))
        last = start + window - 1  # "now"
        np.testing.assert_array_equal(targets[i], [(last + 1) / 1000.0, (last + 2) / 1000.0])
    # The last window's last target is the sequence's row 6 + 3 + 1 = 10, the last row.
    assert targets[-1, -1] == sequence[-1, 7]


def test_cut_windows_stride_one_count_and_lengths():
    inputs, targets = cut_windows(indexed_sequence(9), 3, 2, 1)
    assert len(inputs) == 9 - 3 - 2 + 1
    assert targets[0].tolist() == [0.003, 0.004]
    one_input, one_target = cut_windows(indexed_sequence(5), 3, 2)
    assert one_input.shape == (1, 3, 7) and one_target.tolist() == [[0.003, 0.004]]
    none_input, none_target = cut_windows(indexed_sequence(4), 3, 2)
    assert none_input.shape == (0, 3, 7) and none_target.shape == (0, 2)
    assert cut_windows(np.zeros((0, 8)), 320, 80)[0].shape == (0, 320, 7)
    with pytest.raises(ValueError, match="S x 8"):
        cut_windows(np.zeros((10, 7)), 3, 2)


# -- normalisation -------------------------------------------------------------------------


def test_normalisation_round_trip_and_relative_height():
    rng = np.random.default_rng(3)
    scale = np.array([0.1, 0.1, 1.0, 4e-3, 4e-3, 1e-4, 1e-5])
    offset = np.array([0.0, 0.0, -0.5, 0.0, 0.0, 0.1, -6e-6])
    windows = offset + scale * rng.normal(size=(50, TINY.window, 7))
    relative = relative_inputs(windows)
    np.testing.assert_array_equal(relative[:, -1, 5], 0.0)  # z relative to the last sample
    np.testing.assert_allclose(relative[:, 0, 5], windows[:, 0, 5] - windows[:, -1, 5])
    mean, std = normalisation_of(windows)
    model = ForceLstm(TINY)
    model.set_normalisation(mean, std)
    normalised = model.normalise(torch.as_tensor(windows)).numpy().reshape(-1, 7)
    np.testing.assert_allclose(normalised.mean(axis=0), 0.0, atol=1e-5)
    np.testing.assert_allclose(normalised.std(axis=0), 1.0, atol=1e-4)
    back = normalised.astype(float) * std + mean
    # float32 after normalisation: recovered to ~1e-6 of each channel's scale.
    assert np.all(np.abs(back - relative.reshape(-1, 7)) < 1e-5 * scale)
    # A constant channel is only centred.
    constant = windows.copy()
    constant[..., 6] = 2.0
    assert normalisation_of(constant)[1][6] == 1.0


# -- checkpoints ---------------------------------------------------------------------------


def test_checkpoint_round_trip_and_accuracy_fit(tmp_path: Path):
    torch.manual_seed(0)
    model = ForceLstm(TINY).eval()
    model.set_normalisation(np.arange(7) * 0.1, np.arange(1, 8) * 0.5)
    path = tmp_path / "force.pt"
    save_checkpoint(model, path, {"format": "craniodrill.force_lstm/1",
                                  "config": TINY.__dict__.copy()})
    loaded = load_force_lstm(path)
    windows = np.random.default_rng(1).normal(size=(5, TINY.window, 7))
    np.testing.assert_array_equal(predict_batch(loaded, windows), predict_batch(model, windows))
    np.testing.assert_array_equal(loaded.input_std.numpy(), np.arange(1, 8) * 0.5)
    assert not loaded.training
    write_accuracy_fit(path, -7.5, 80.25)
    fitted = load_force_lstm(path)
    assert fitted.metadata["acc_fit"] == {"a": -7.5, "b": 80.25, "split": None}
    np.testing.assert_array_equal(predict_batch(fitted, windows), predict_batch(model, windows))
    single = predict(fitted, windows[0])
    assert single.shape == (TINY.horizon,)
    np.testing.assert_allclose(single, predict_batch(model, windows[:1])[0], rtol=1e-6)
    with pytest.raises(ValueError, match="force window"):
        predict(fitted, windows[0, :-1])


def test_bad_checkpoints_name_the_file(tmp_path: Path):
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a torch file")
    foreign = tmp_path / "foreign.pt"
    torch.save({"state_dict": {}, "metadata": {"format": "craniodrill.image_net/1"}}, foreign)
    mismatched = tmp_path / "mismatched.pt"
    torch.save({"state_dict": {}, "metadata": {"format": "craniodrill.force_lstm/1",
                                               "config": TINY.__dict__.copy()}}, mismatched)
    for path in (garbage, foreign, mismatched, tmp_path / "missing.pt"):
        with pytest.raises(ValueError, match=path.name):
            load_force_lstm(path)
    with pytest.raises(ValueError, match="garbage.pt"):
        write_accuracy_fit(garbage, 1.0, 2.0)


# -- accuracy ------------------------------------------------------------------------------


def constant_half_model(config: ForceLstmConfig) -> ForceLstm:
    """All weights zero: h = 0, so every output is sigmoid(0) = 0.5."""
    model = ForceLstm(config).eval()
    with torch.no_grad():
        for parameter in model.parameters():
            parameter.zero_()
    return model


def test_accuracy_curve_on_a_known_case(tmp_path: Path):
    config = ForceLstmConfig(window=4, horizon=3, hidden=4, head_hidden=4)
    rows, step_row = 20, 12
    sequence = np.zeros((rows, 8))
    sequence[:, 7] = np.where(np.arange(rows) < step_row, 0.55, 1.0)  # 0.55: at tolerance
    other = np.zeros((rows, 8))  # a train trial: must not count
    write_dataset(tmp_path, [sequence, other], ["test", "train"])
    model = constant_half_model(config)
    result = accuracy_curve(model, tmp_path, "test", tolerance=0.05)
    # Windows start at 0..13 (14); target k of start s0 is row s0 + 4 + k, 0.55 (hit)
    # while below row 12: 8, 7, 6 hits out of 14.
    expected = 100.0 * np.array([8, 7, 6]) / 14
    np.testing.assert_allclose(result["acc_curve"], expected)
    np.testing.assert_allclose(result["dt_s"], [0.0, 0.05, 0.10])
    assert result["n_windows"] == 14
    assert result["acc_at_0"] == pytest.approx(expected[0])
    assert result["a"] == pytest.approx(-100.0 / 14 / 0.05)
    assert result["b"] == pytest.approx(expected[0])
    evaluated = evaluate_force(model, tmp_path, "test")
    assert evaluated["lstm_ms_median"] > 0.0 and evaluated["acc_curve"] == result["acc_curve"]
    png = tmp_path / "curve.png"
    plot_accuracy_curve(evaluated, png)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="no window in split 'val'"):
        accuracy_curve(model, tmp_path, "val")


def test_several_folders_pool_their_splits_by_name(tmp_path: Path):
    config = ForceLstmConfig(window=4, horizon=2, hidden=4, head_hidden=4)
    first = write_dataset(tmp_path / "a", [indexed_sequence(10), indexed_sequence(7)],
                          ["test", "train"])
    second = write_dataset(tmp_path / "b", [indexed_sequence(8)], ["test"])
    # 10 - 4 - 2 + 1 = 5 windows from the first folder's test trial, then 3 from the
    # second's, in folder order; the train trial stays out.
    inputs, targets = split_windows([first, second], "test", config)
    assert len(inputs) == 8
    np.testing.assert_allclose(targets[:, 0], [0.004, 0.005, 0.006, 0.007, 0.008,
                                               0.004, 0.005, 0.006])
    assert dataset_kind([first, second]) == "egg"
    assert dataset_hash(first) != dataset_hash([first, second]) != dataset_hash([second, first])
    mouse = write_dataset(tmp_path / "m", [indexed_sequence(8)], ["test"], kind="mouse")
    with pytest.raises(ValueError, match="kind 'mouse' differs"):
        dataset_kind([first, mouse])


def test_accuracy_of_predictions_and_line_fit():
    truth = np.array([[0.0, 0.5], [1.0, 0.5]])
    predicted = np.array([[0.04, 0.6], [0.9, 0.5]])
    np.testing.assert_allclose(accuracy_of_predictions(predicted, truth, 0.05), [50.0, 50.0])
    dt = horizon_times(80, 20.0)
    assert dt[0] == 0.0 and dt[-1] == pytest.approx(3.95)
    a, b = fit_accuracy_line(dt, -7.94 * dt + 81.43)
    assert a == pytest.approx(-7.94) and b == pytest.approx(81.43)
    a, b = fit_accuracy_line([0.0, 1.0, 2.0], [0.0, 1.0, 0.0])
    assert a == pytest.approx(0.0, abs=1e-12) and b == pytest.approx(1.0 / 3.0)


# -- training ------------------------------------------------------------------------------


def synthetic_trial(rows: int, phase: float) -> np.ndarray:
    """Force oscillates; completion follows the force's phase (predictable from the past)."""
    s = np.arange(rows)
    angle = 2.0 * np.pi * s / 16.0 + phase
    sequence = np.zeros((rows, 8))
    sequence[:, 0] = np.sin(angle)
    sequence[:, 2] = -0.5 + 0.2 * np.cos(angle)
    sequence[:, 3] = 4e-3 * np.cos(angle)
    sequence[:, 4] = 4e-3 * np.sin(angle)
    sequence[:, 5] = 0.1 - 6e-6 * s / 20.0
    sequence[:, 6] = -6e-6
    sequence[:, 7] = 0.5 + 0.4 * np.sin(angle)
    return sequence


def test_training_lowers_the_loss_and_writes_a_checkpoint(tmp_path: Path):
    trials = [synthetic_trial(60, phase) for phase in (0.0, 1.0, 2.0, 3.0)]
    data = write_dataset(tmp_path / "data", trials, ["train", "train", "val", "test"])
    out = tmp_path / "force.pt"
    metadata = train_force_lstm(
        data, out, steps=100, seed=0, batch_size=32, time_limit_s=None, config=TINY,
        train_config=ForceTrainingConfig(eval_every=50, learning_rate=1e-2, threads=1),
        progress=False,
    )
    history = metadata["history"]
    assert history[-1]["loss"] < 0.5 * history[0]["loss"]
    assert metadata["steps_done"] == 100 and metadata["val_metrics"]["n_windows"] > 0
    assert metadata["config"]["window"] == TINY.window and len(metadata["dataset_hash"]) == 64
    assert len(metadata["normalisation"]["mean"]) == 7 and "command_line" in metadata
    model = load_force_lstm(out)
    assert model.metadata["steps_done"] == 100
    np.testing.assert_allclose(model.input_mean.numpy(), metadata["normalisation"]["mean"])
    assert measure_lstm_ms(model, threads=1, repeats=5) > 0.0
    # Seeded: a second run gives the same weights.
    again = train_force_lstm(
        data, tmp_path / "again.pt", steps=100, seed=0, batch_size=32, time_limit_s=None,
        config=TINY, train_config=ForceTrainingConfig(eval_every=50, learning_rate=1e-2,
                                                      threads=1), progress=False,
    )
    assert again["history"] == history


def test_the_weight_average_is_what_is_validated_and_saved(tmp_path: Path):
    """With ``ema_decay`` the checkpoint holds the moving average of the weights: with no
    val split (nothing to select) it is exactly the average the optimiser's steps give,
    which differs from the last step's weights; a bf16 forward pass still trains."""
    import torch

    trials = [synthetic_trial(60, phase) for phase in (0.0, 1.0, 2.0)]
    data = write_dataset(tmp_path / "data", trials, ["train", "train", "test"])
    common = dict(steps=30, seed=0, batch_size=16, time_limit_s=None, config=TINY,
                  progress=False)
    plain = train_force_lstm(data, tmp_path / "plain.pt", train_config=ForceTrainingConfig(
        learning_rate=1e-2, threads=1), **common)
    averaged = train_force_lstm(data, tmp_path / "ema.pt", train_config=ForceTrainingConfig(
        learning_rate=1e-2, threads=1, ema_decay=0.9), **common)
    # The same seeded steps: the raw weights follow the same path either way.
    assert averaged["history"] == plain["history"]
    assert averaged["train_config"]["ema_decay"] == 0.9
    last = load_force_lstm(tmp_path / "plain.pt").state_dict()
    mean = load_force_lstm(tmp_path / "ema.pt").state_dict()
    moved = [name for name in last if not torch.equal(last[name], mean[name])]
    assert "lstm.weight_ih_l0" in moved
    # The normalisation buffers are constants: their average is themselves.
    assert torch.equal(last["input_mean"], mean["input_mean"])
    with pytest.raises(ValueError, match="--ema-decay"):
        ForceTrainingConfig(ema_decay=1.0)
    bf16 = train_force_lstm(data, tmp_path / "bf16.pt", train_config=ForceTrainingConfig(
        learning_rate=1e-2, threads=1, autocast_bf16=True), **{**common, "steps": 60})
    assert bf16["history"][-1]["loss"] < bf16["history"][0]["loss"]


def test_turn_aligned_head_reads_sample_k_for_output_k():
    import torch

    from craniodrill.perception.force_lstm import ForceLstm, ForceLstmConfig

    torch.manual_seed(0)
    config = ForceLstmConfig(window=6, horizon=3, hidden=4, head_hidden=5)
    assert config.turn_aligned  # the default for new networks
    model = ForceLstm(config).eval()
    windows = torch.randn(2, 6, 7, dtype=torch.float64, requires_grad=True)
    outputs = model(windows)
    assert outputs.shape == (2, 3)
    # Output k sees sample k directly (its inputs feed the head), besides through the LSTM.
    gradient = torch.autograd.grad(outputs[0, 1], windows)[0][0]
    assert gradient[1].abs().sum() > 0 and gradient[2:5].abs().sum() > 0
    with pytest.raises(ValueError, match="horizon <= window"):
        ForceLstm(ForceLstmConfig(window=2, horizon=3))


def test_errors_by_completion_bins_by_the_truth():
    targets = np.array([[0.1, 0.2, 0.5], [0.95, 1.0, 0.7]])
    predicted = np.array([[0.1, 0.3, 0.5], [0.8, 0.9, 0.72]])
    rows = errors_by_completion(predicted, targets, 0.05)
    assert [(r["lo"], r["hi"]) for r in rows] == [(0.0, 0.3), (0.3, 0.6), (0.6, 0.9),
                                                  (0.9, 1.0)]
    np.testing.assert_allclose([r["share"] for r in rows], [2 / 6, 1 / 6, 1 / 6, 2 / 6])
    np.testing.assert_allclose(rows[0]["bias"], 0.05)
    np.testing.assert_allclose(rows[0]["acc"], 50.0)
    np.testing.assert_allclose(rows[2]["mae"], 0.02)
    # The top bin is closed: 1.0 is in it.
    np.testing.assert_allclose([rows[3]["mae"], rows[3]["bias"], rows[3]["acc"]],
                               [0.125, -0.125, 0.0])


def test_over_read_percent_counts_high_outputs_on_points_barely_cut():
    targets = np.array([[0.0, 0.1, 0.29], [0.3, 0.9, 0.05]])
    predicted = np.array([[0.25, 0.3, 0.5], [0.9, 0.1, 0.2]])
    # Truth under 0.3: 0.0 (reads 0.25: over), 0.1 (0.3: exactly 0.2 above, not over),
    # 0.29 (0.5: over), 0.05 (0.2: not over); 0.3 and 0.9 are not checked.
    assert over_read_percent(predicted, targets) == pytest.approx(50.0)
    assert over_read_percent(predicted, targets, margin=0.04) == pytest.approx(100.0)
    assert np.isnan(over_read_percent([[0.5]], [[0.6]]))


def test_signals_by_completion_on_hand_made_rows():
    rows = np.zeros((4, 8))
    rows[:, 7] = [0.0, 0.2, 0.95, 1.0]  # bins [0, 0.3): 2 rows; [0.9, 1]: 2 rows
    rows[:, 2] = [-0.1, -0.3, -0.02, -0.04]
    rows[:, 0], rows[:, 1] = [3.0, 0.0, 0.0, 0.0], [4.0, 0.0, 0.0, 0.0]
    rows[:, 6] = [-6e-6, -4e-6, 0.0, 0.0]
    table = signals_by_completion([rows[:2], rows[2:]], edges=(0.0, 0.3, 0.6, 0.9, 1.0))
    assert [(b["lo"], b["share"]) for b in table] == [(0.0, 0.5), (0.3, 0.0), (0.6, 0.0),
                                                      (0.9, 0.5)]
    assert table[0]["force_z_mean"] == pytest.approx(-0.2)
    assert table[0]["force_z_std"] == pytest.approx(0.1)
    assert table[0]["force_xy_mean"] == pytest.approx(2.5)
    assert table[0]["v_z_mean"] == pytest.approx(-5e-6)
    assert table[3]["force_z_mean"] == pytest.approx(-0.03)
    assert table[1]["force_z_mean"] is None


def test_force_blind_level_is_where_the_force_stops_telling_bins_apart():
    def table(means, stds):
        edges = np.linspace(0.0, 1.0, len(means) + 1)
        return [{"lo": float(lo), "force_z_mean": mean, "force_z_std": std}
                for lo, mean, std in zip(edges[:-1], means, stds, strict=True)]

    # Bins 0.5-0.75 and 0.75-1 alike within a std; 0.25-0.5 differs by 0.2 > 0.05.
    assert force_blind_level(table([0.0, -0.25, -0.06, -0.05], [0.02, 0.05, 0.03, 0.02])) \
        == pytest.approx(0.5)
    # The bin below the top already differs: no blind range.
    assert force_blind_level(table([0.0, -0.3, -0.2, -0.05], [0.01] * 4)) == 1.0
    # Empty bins are skipped, and a single measured bin gives no blind range.
    rows = table([0.0, -0.06, -0.3, -0.05], [0.02, 0.03, 0.05, 0.02])
    rows[2] = {**rows[2], "force_z_mean": None, "force_z_std": None}
    assert force_blind_level(rows) == pytest.approx(0.25)
    assert force_blind_level(rows[-1:]) == 1.0


def test_force_loss_weights_high_targets_by_top_weight():
    torch.manual_seed(0)
    model = ForceLstm(ForceLstmConfig())
    model.set_normalisation(np.zeros(7), np.ones(7))
    inputs = torch.randn(3, 320, 7)
    targets = torch.rand(3, 80)
    with torch.no_grad():
        plain = torch.nn.functional.smooth_l1_loss(model(inputs), targets, beta=0.05,
                                                   reduction="none")
        weighted = force_loss(model, inputs, targets, 0.05, top_weight=2.0)
        np.testing.assert_allclose(float(weighted), float(((1 + 2 * targets) * plain).mean()),
                                   rtol=1e-6)
        np.testing.assert_allclose(float(force_loss(model, inputs, targets, 0.05)),
                                   float(plain.mean()), rtol=1e-6)


def test_height_jitter_moves_only_the_height_and_its_descent_speed_consistently():
    rng = np.random.default_rng(3)
    window = rng.normal(size=(320, 7))
    jittered = jitter_height(window, 2e-6, 20.0, np.random.default_rng(5))
    noise = np.random.default_rng(5).normal(0.0, 2e-6, size=321)
    np.testing.assert_array_equal(jittered[:, :5], window[:, :5])
    np.testing.assert_allclose(jittered[:, 5] - window[:, 5], noise[1:], rtol=0, atol=1e-15)
    # v_z gains exactly the backward difference of the added height, at 20 Hz.
    np.testing.assert_allclose(jittered[:, 6] - window[:, 6], np.diff(noise) * 20.0,
                               rtol=0, atol=1e-12)
    np.testing.assert_array_equal(jitter_height(window, 0.0, 20.0, rng), window)


def test_the_sampler_jitters_training_windows_only_when_asked():
    from craniodrill.perception.force_lstm import WindowSampler

    config = ForceLstmConfig(window=40, horizon=10)
    trial = np.random.default_rng(0).normal(size=(200, 8))
    clean = WindowSampler([trial], config, seed=1).sample(16)
    noisy = WindowSampler([trial], config, seed=1, height_jitter_m=5e-6).sample(16)
    np.testing.assert_array_equal(noisy[1], clean[1])  # targets untouched
    np.testing.assert_array_equal(noisy[0][..., :5], clean[0][..., :5])
    height_noise = noisy[0][..., 5] - clean[0][..., 5]
    assert 0 < np.abs(height_noise).max() < 5 * 5e-6
    assert ForceTrainingConfig().height_jitter_m == 5e-6


def test_an_ignored_input_cannot_change_the_prediction():
    torch.manual_seed(0)
    model = ForceLstm(ForceLstmConfig(window=40, horizon=10, ignored_inputs=("v_z", "z")))
    windows = np.random.default_rng(1).normal(size=(3, 40, 7))
    other = windows.copy()
    other[..., 5:7] = np.random.default_rng(2).normal(size=(3, 40, 2)) * 1e3
    np.testing.assert_array_equal(predict_batch(model, windows), predict_batch(model, other))
    changed = windows.copy()
    changed[..., 2] += 1.0  # a channel it sees
    assert np.abs(predict_batch(model, changed) - predict_batch(model, windows)).max() > 1e-6
    with pytest.raises(ValueError, match="unknown channel.*'speed'"):
        ForceLstm(ForceLstmConfig(ignored_inputs=("speed",)))
