"""The shipped image networks (models/image_net_<kind>.pt) on a small fixed held-out set,
and a full image-mode egg trial.

The held-out set is recorded here by the project's own dataset recorder: one seeded trial
of each kind (seeds 9000 and 9001, far from the training seeds 1000…), a frame every 10
simulated seconds. Same seeds, same frames, so the set is fixed without committing
megabytes of PNGs.
"""

import json
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import pytest

from craniodrill.diagrams.dataset import record_image_dataset
from craniodrill.diagrams.scenario import load_scenario
from craniodrill.diagrams.trial import run_trial
from craniodrill.models import MODELS_DIR

# The bars on the simulated test sets (paper: egg 15 %, mouse 24 %).
MAPE_BAR = {"egg": 15.0, "mouse": 24.0}
# Detection regression guards (AP at IoU 0.5) on one held-out trial, below the measured
# test-split values (egg 94, mouse 70; the paper's mouse images were harder too).
AP50_BAR = {"egg": 85.0, "mouse": 55.0}
HELD_OUT_SEED = {"egg": 9000, "mouse": 9001}
# Every shipped image network: the default of each kind and the former mouse default,
# trained in float32 (README, The mouse network in bf16).
SHIPPED = [("egg", "image_net_egg"), ("mouse", "image_net_mouse"),
           ("mouse", "image_net_mouse_fp32")]


def _record(kind: str, folder: str) -> str:
    record_image_dataset(
        kind, 1, Path(folder), first_seed=HELD_OUT_SEED[kind], frame_period_s=10.0,
        max_time_s=600.0, workers=1, progress=False,
    )
    return folder


@pytest.fixture(scope="module")
def held_out(tmp_path_factory) -> dict[str, Path]:
    folders = {kind: tmp_path_factory.mktemp(f"held_out_{kind}") for kind in MAPE_BAR}
    with ProcessPoolExecutor(2) as pool:  # the two trials side by side (CI has 2 cores)
        done = {kind: pool.submit(_record, kind, str(folder)) for kind, folder in folders.items()}
        return {kind: Path(future.result()) for kind, future in done.items()}


@pytest.mark.parametrize(("kind", "name"), SHIPPED)
def test_shipped_weights_load_with_their_metadata(kind, name):
    from craniodrill.perception.image_net import parameter_bytes
    from craniodrill.perception.image_training import load_image_net

    path = Path(MODELS_DIR) / f"{name}.pt"
    assert path.stat().st_size <= 10e6
    model = load_image_net(path)
    assert parameter_bytes(model) <= 10e6
    metadata = model.metadata
    assert metadata["dataset_kind"] == kind
    assert metadata["input_size"] == [160, 120] and metadata["frame_size"] == [640, 480]
    assert len(metadata["normalisation"]["mean"]) == 3
    assert metadata["dataset_hash"] and metadata["command_line"]
    assert metadata["val_metrics"]["mape"]["original"] <= MAPE_BAR[kind]
    card = json.loads((Path(MODELS_DIR) / f"{name}.json").read_text())
    assert card["dataset_hash"] == metadata["dataset_hash"]
    assert card["steps_done"] == metadata["steps_done"]


@pytest.mark.parametrize(("kind", "name"), SHIPPED)
def test_shipped_weights_beat_the_mape_bar_on_held_out_trials(held_out, kind, name):
    from craniodrill.perception.image_metrics import evaluate
    from craniodrill.perception.image_training import load_image_net

    model = load_image_net(Path(MODELS_DIR) / f"{name}.pt")
    index = json.loads((held_out[kind] / "index.json").read_text())
    assert len(index["frames"]) >= 10
    result = evaluate(model, held_out[kind], split="train", blur_kernels=(0, 5), fps_repeats=5)
    assert result["mape"]["original"] <= MAPE_BAR[kind], result
    assert result["mape"]["k5"] <= MAPE_BAR[kind] * 1.5, result
    assert result["ap50"] >= AP50_BAR[kind], result


def test_image_mode_egg_trial_ends_by_its_own_criterion_without_over_drill(tmp_path):
    """The default egg, drilled on the shipped network's estimates alone: the controller
    stops itself (its estimate says 80 % of the ring is through) and the membrane is not
    ruptured. (Image-only trials can under-drill, as the paper's did: see README.)"""
    scenario = load_scenario(overrides=["simulation.progress=false", "perception.mode=image"])
    summary = run_trial(scenario, out_dir=tmp_path)
    assert summary["perception_mode"] == "image"
    assert summary["stop_reason"] == "completed", summary
    assert summary["outcome"] in ("success", "under_drill"), summary
    assert not summary["membrane_ruptured"]
    assert summary["cut_through_fraction"] >= 0.5, summary
