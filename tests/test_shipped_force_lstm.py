"""The shipped force LSTMs (models/force_lstm_<kind>.pt) on a fixed held-out set.

The held-out set is the test-split trials of the dataset each network was trained on
(never seen in training or model selection), committed as ``tests/data/force_heldout_
<kind>.npz`` (one S x 8 array of rows per trial, ``trial_<seed>``, float32: the network
computes in float32 anyway).
"""

import json
from pathlib import Path

import numpy as np
import pytest

from craniodrill.models import MODELS_DIR
from craniodrill.perception.force_lstm import (
    accuracy_of_predictions,
    cut_windows,
    load_force_lstm,
    predict_batch,
)

DATA = Path(__file__).parent / "data"
KINDS = ("egg", "mouse")  # the kinds with shipped weights
# The bar on a fixed held-out set (paper: egg 88.6, mouse 77.4). The mouse
# network does not reach it yet (59 %: README, Force-based completion); it is held to
# beating the best constant guess instead.
ACC_AT_0_BAR = {"egg": 70.0}


@pytest.mark.parametrize("kind", KINDS)
def test_shipped_force_lstm_loads_with_its_metadata(kind):
    path = Path(MODELS_DIR) / f"force_lstm_{kind}.pt"
    assert path.stat().st_size <= 10e6
    model = load_force_lstm(path)
    metadata = model.metadata
    assert metadata["config"]["window"] == 320 and metadata["config"]["horizon"] == 80
    assert len(metadata["normalisation"]["mean"]) == 7
    assert metadata["dataset_hash"] and metadata["command_line"]
    fit = metadata["acc_fit"]
    assert fit["a"] < 0 < fit["b"] <= 100  # accuracy falls with the horizon
    card = json.loads((Path(MODELS_DIR) / f"force_lstm_{kind}.json").read_text())
    assert card["acc_fit"]["a"] == pytest.approx(fit["a"])
    assert any(command.startswith("craniodrill dataset force") for command in card["reproduce"])
    assert any(command.startswith("craniodrill train force") for command in card["reproduce"])


@pytest.mark.parametrize("kind", KINDS)
def test_shipped_force_lstm_beats_the_accuracy_bar_on_held_out_rows(kind):
    model = load_force_lstm(Path(MODELS_DIR) / f"force_lstm_{kind}.pt")
    held_out = np.load(DATA / f"force_heldout_{kind}.npz")
    windows = [cut_windows(held_out[name].astype(float), model.config.window,
                           model.config.horizon, stride=4) for name in held_out.files]
    inputs = np.concatenate([w[0] for w in windows])
    targets = np.concatenate([w[1] for w in windows])
    assert len(held_out.files) >= 2 and len(inputs) > 1000
    accuracy = accuracy_of_predictions(predict_batch(model, inputs), targets,
                                       model.config.tolerance)
    assert accuracy[0] >= ACC_AT_0_BAR.get(kind, 0.0)
    # Better than any constant guess by 5 points (the best constant, chosen knowing the
    # held-out targets: 43 % egg, 50 % mouse, mostly the rows before contact at 0).
    best_constant = max(
        accuracy_of_predictions(np.full((len(targets), 1), guess), targets[:, :1],
                                model.config.tolerance)[0]
        for guess in np.linspace(0.0, 1.0, 101)
    )
    assert accuracy[0] >= best_constant + 5.0
    # Nearer predictions are the better ones, as in the paper's curve.
    assert accuracy[:10].mean() >= accuracy[-10:].mean()
