"""The image dataset recorder: split by trial, files and masks as the contract says."""

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from craniodrill.diagrams.dataset import record_image_dataset, split_of_trials
from craniodrill.perception.annotation import CLASS_COLOURS


@given(trials=st.integers(min_value=3, max_value=200), seed=st.integers(0, 10_000))
def test_split_is_80_10_10_by_trial(trials, seed):
    split = split_of_trials(trials, seed)
    assert len(split) == trials
    counts = {name: split.count(name) for name in ("train", "val", "test")}
    assert counts["val"] >= 1 and counts["test"] >= 1
    assert counts["val"] == counts["test"] == max(round(0.1 * trials), 1)
    assert split == split_of_trials(trials, seed)  # seeded


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("dataset")
    index = record_image_dataset("mouse", 3, out, frame_period_s=3.0, max_time_s=6.0,
                                 workers=1, progress=False)
    return out, index


def test_recorded_frames_and_masks_follow_the_contract(tiny_dataset):
    out, index = tiny_dataset
    assert index == json.loads((out / "index.json").read_text())
    assert index["kind"] == "mouse" and index["image_size"] == [640, 480]
    # Frames at t = 0 and 3 s of each trial (the one due at the 6 s end is not rendered).
    assert len(index["frames"]) == 3 * 2
    allowed = {tuple(colour) for colour in CLASS_COLOURS.values()}
    splits_of_trial: dict[int, set[str]] = {}
    for entry in index["frames"]:
        image = cv2.imread(str(out / entry["image"]))
        mask = cv2.cvtColor(cv2.imread(str(out / entry["mask"])), cv2.COLOR_BGR2RGB)
        assert image.shape == mask.shape == (480, 640, 3)
        colours = {tuple(c) for c in np.unique(mask.reshape(-1, 3), axis=0)}
        assert colours <= allowed
        cx, cy, radius = entry["circle_px"]
        assert abs(cx - 319.5) < 15 and abs(cy - 239.5) < 15 and 180 < radius < 240
        splits_of_trial.setdefault(entry["trial"], set()).add(entry["split"])
    assert all(len(splits) == 1 for splits in splits_of_trial.values())
    assert {s.pop() for s in splits_of_trial.values()} == {"train", "val", "test"}
    # The first frame of a trial: the drill is in view and nothing is cut yet.
    first = cv2.cvtColor(cv2.imread(str(out / index["frames"][0]["mask"])), cv2.COLOR_BGR2RGB)
    drill = np.all(first == CLASS_COLOURS["drill"], axis=-1)
    assert 100 < np.count_nonzero(drill) < 20_000
    assert np.all(first[~drill] == CLASS_COLOURS["drilled_0"])


def test_bad_arguments_are_one_line_errors(tmp_path):
    with pytest.raises(ValueError, match="--trials must be at least 1"):
        record_image_dataset("egg", 0, tmp_path)
    with pytest.raises(ValueError, match="--kind must be egg or mouse"):
        record_image_dataset("cat", 1, tmp_path)


def test_overrides_apply_to_every_trial_and_are_recorded(tmp_path):
    """``--set`` reaches the trials (here the camera's size, which the index reports)
    and the index says what the frames were recorded with."""
    overrides = ["perception.camera.width=320", "perception.camera.height=240"]
    index = record_image_dataset("egg", 1, tmp_path, frame_period_s=2.0, max_time_s=3.0,
                                 workers=1, progress=False, overrides=overrides)
    assert index["image_size"] == [320, 240]
    assert len(index["frames"]) == 2  # t = 0 and 2 s
    assert index["recorded_with"]["overrides"] == overrides
    image = cv2.imread(str(tmp_path / index["frames"][0]["image"]))
    assert image.shape == (240, 320, 3)


def test_a_bad_override_is_a_one_line_error_before_any_trial(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "craniodrill.diagrams.cli", "dataset", "image", "--kind", "egg",
         "--trials", "1", "--out", str(tmp_path / "d"), "--set", "planner.no_such_key=1"],
        capture_output=True, text=True, check=False)
    assert result.returncode != 0
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "planner.no_such_key" in lines[0], result.stderr
    assert not (tmp_path / "d").exists()


def test_merged_datasets_keep_splits_and_point_at_the_recorded_frames(tiny_dataset, tmp_path):
    from craniodrill.diagrams.cli import _dataset_command
    from craniodrill.diagrams.dataset import merge_image_datasets
    from craniodrill.perception.annotation import load_frame, read_index

    source, recorded = tiny_dataset
    out = tmp_path / "merged"
    index = merge_image_datasets([source, source], out)
    assert read_index(out) == index
    assert len(index["frames"]) == 2 * len(recorded["frames"])
    trials = {frame["trial"] for frame in index["frames"]}
    assert trials == set(range(2 * len({f["trial"] for f in recorded["frames"]})))
    for split in ("train", "val", "test"):
        assert index["counts"][split] == 2 * recorded["counts"][split]
    # Each frame points at the recorded file (resolved from out/) and keeps its split.
    by_name = {Path(f["image"]).name: f for f in recorded["frames"]}
    for frame in index["frames"]:
        original = by_name[Path(frame["image"]).name]
        assert (out / frame["image"]).resolve() == (source / original["image"]).resolve()
        assert (out / frame["mask"]).resolve() == (source / original["mask"]).resolve()
        assert frame["split"] == original["split"]
        image, mask = load_frame(out, frame, index["image_size"])
        assert image.shape == (480, 640, 3) and mask.shape == image.shape
    command = _dataset_command(out, "image")
    assert command.count("craniodrill dataset image") == 2
    assert command.endswith(f"craniodrill dataset merge {source} {source} --out {out}")


def test_merging_different_kinds_is_a_one_line_error(tiny_dataset, tmp_path):
    from craniodrill.diagrams.dataset import merge_image_datasets

    source, recorded = tiny_dataset
    other = tmp_path / "egg"
    other.mkdir()
    (other / "index.json").write_text(json.dumps({**recorded, "kind": "egg"}))
    with pytest.raises(ValueError, match=r"^dataset merge: the sources mix kinds"):
        merge_image_datasets([source, other], tmp_path / "merged")
    with pytest.raises(ValueError, match=r"^dataset merge: .*index.json: no dataset"):
        merge_image_datasets([tmp_path / "nothing"], tmp_path / "merged")
