"""Image network: shapes, size, RoIAlign, training smoke run, checkpoints, metrics.

The dataset is synthetic and self-contained (drawn with cv2 into tmp_path, following the
issue-4 dataset contract): a shell-coloured disc, a groove around the circle that darkens
with completion, and a grey drill with its shaft at the current angle.
"""

import json
import math
from dataclasses import asdict, replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from craniodrill.perception.annotation import (
    CLASS_COLOURS,
    MAP_SIZE,
    AnnotationConfig,
    crop_box,
    mask_from_completion,
    read_index,
)
from craniodrill.perception.image_metrics import evaluate
from craniodrill.perception.image_net import (
    ImageCompletionNet,
    ImageNetConfig,
    Inference,
    assemble_prediction,
    box_from_map,
    crop_region,
    dense_cells_box,
    downscale,
    fuse_for_inference,
    infer,
    measure_fps,
    parameter_bytes,
    predict,
    roi_align,
    snap_box_px,
)
from craniodrill.perception.image_training import (
    FrameCache,
    ImageTrainingConfig,
    apply_config_overrides,
    dataset_hash,
    load_image_net,
    make_sample,
    random_affine,
    save_checkpoint,
    train_image_net,
)


def synthetic_frame(
    rng: np.random.Generator,
    size: tuple[int, int],
    centre: tuple[float, float],
    radius: float,
    half_width: float,
    laps: float,
    start_angle: float,
    shaft_angle: float,
    shell_rgb: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """One (RGB image, RGB mask) pair: the drill has gone ``laps`` times round the circle."""
    width, height = size
    cols, rows = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height))
    dx, dy = cols - centre[0], rows - centre[1]
    rho, phi = np.hypot(dx, dy), np.arctan2(dy, dx)
    lap_position = np.mod(phi - start_angle, 2 * math.pi) / (2 * math.pi)
    passes = np.maximum(laps - lap_position, 0.0)  # how often the drill passed angle phi
    depth_rate = 0.45 * (1.0 + 0.3 * np.sin(2 * phi + 3 * start_angle))  # shell thickness varies
    across = np.clip((half_width - np.abs(rho - radius)) / (0.4 * half_width), 0.0, 1.0)
    completion = np.clip(passes * depth_rate, 0.0, 1.0) * across
    tip_angle = start_angle + 2 * math.pi * laps
    tip = np.array(centre) + radius * np.array([math.cos(tip_angle), math.sin(tip_angle)])
    to_tip = np.stack([cols - tip[0], rows - tip[1]], -1)
    axis = np.array([math.cos(shaft_angle), math.sin(shaft_angle)])
    along = to_tip @ axis
    beside = np.abs(to_tip @ np.array([-axis[1], axis[0]]))
    drill = (np.hypot(*np.moveaxis(to_tip, -1, 0)) < 0.9 * half_width) | (
        (along > 0) & (beside < 0.5 * half_width)
    )
    membrane = np.array([190.0, 120.0, 120.0])
    image = shell_rgb * (1 - 0.7 * completion[..., None]) + membrane * 0.7 * completion[..., None]
    image *= (1.0 - 0.25 * (rho / rho.max()) ** 2)[..., None]  # vignetting
    image[rho > 1.5 * radius] = (40, 45, 50)  # the clamp around the specimen
    shine = 150 + 60 * np.cos(beside / (0.5 * half_width) * math.pi / 2)
    image[drill] = np.stack([shine, shine, shine * 1.05], -1)[drill]
    image += rng.normal(0.0, 5.0, image.shape)
    return np.clip(image, 0, 255).astype(np.uint8), mask_from_completion(completion, drill)


def split_of(trial: int, trials: int) -> str:
    """80/10/10 by trial (the last two trials of a set under ten are val and test)."""
    if trials < 10:
        return {trials - 1: "test", trials - 2: "val"}.get(trial, "train")
    return {8: "val", 9: "test"}.get(trial % 10, "train")


def make_dataset(
    directory: Path,
    trials: int = 5,
    frames_per_trial: int = 4,
    size: tuple[int, int] = (160, 120),
    seed: int = 0,
) -> Path:
    """A dataset folder following the issue-4 contract (index.json + frames/ + masks/)."""
    rng = np.random.default_rng(seed)
    (directory / "frames").mkdir(parents=True, exist_ok=True)
    (directory / "masks").mkdir(exist_ok=True)
    width, height = size
    frames = []
    for trial in range(trials):
        split = split_of(trial, trials)
        centre = (width / 2 + rng.uniform(-0.05, 0.05) * width, height / 2 + rng.uniform(-4, 4))
        radius = 0.4 * height * rng.uniform(0.9, 1.05)
        half_width = 0.05 * height
        start, shaft = rng.uniform(-math.pi, math.pi, 2)
        shell = rng.uniform([190, 170, 130], [235, 215, 180])
        for number in range(frames_per_trial):
            laps = 2.5 * number / max(frames_per_trial - 1, 1)
            image, mask = synthetic_frame(
                rng, size, centre, radius, half_width, laps, start, shaft, shell
            )
            name = f"t{trial:04d}_f{number:04d}.png"
            cv2.imwrite(str(directory / "frames" / name), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
            cv2.imwrite(str(directory / "masks" / name), cv2.cvtColor(mask, cv2.COLOR_RGB2BGR))
            frames.append(
                {
                    "image": f"frames/{name}",
                    "mask": f"masks/{name}",
                    "trial": trial,
                    "split": split,
                    "seed": 1000 + trial,
                    "time_s": 16.0 * laps,
                    "circle_px": [centre[0], centre[1], radius],
                    "ring_half_width_px": half_width,
                }
            )
    index = {
        "kind": "egg",
        "image_size": [width, height],
        "colour_table": {k: list(v) for k, v in CLASS_COLOURS.items()},
        "frames": frames,
    }
    (directory / "index.json").write_text(json.dumps(index, indent=1))
    return directory


SMALL = ImageNetConfig(input_width=80, input_height=60, map_size=64)  # fast tests
NO_AUGMENTATION = ImageTrainingConfig(
    flip_probability=0.0,
    rotation_deg=0.0,
    crop_min_fraction=1.0,
    brightness=0.0,
    contrast=0.0,
    box_jitter=0.0,
    threads=1,  # a test need not race other processes for the two cores
    workers=0,
    fps_threads=1,
)


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    """Tests need no speed; two threads racing other processes for two cores can be 10×
    slower than one."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("image_dataset"))


@pytest.fixture(scope="module")
def trained(dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("checkpoint") / "image_net.pt"
    metadata = train_image_net(
        dataset,
        out,
        steps=30,
        seed=3,
        batch_size=4,
        net_config=SMALL,
        train_config=NO_AUGMENTATION,
        progress=False,
    )
    return out, metadata


def test_network_output_shapes_for_the_default_and_a_small_input():
    assert ImageNetConfig().map_size == MAP_SIZE == 128
    edges = replace(SMALL, box_head="edges")
    for config, frame in (
        (ImageNetConfig(), (480, 640)), (SMALL, (120, 160)), (edges, (120, 160))
    ):
        model = ImageCompletionNet(config).eval()
        small = torch.zeros(2, 3, config.input_height, config.input_width, dtype=torch.uint8)
        size = config.map_size
        crops = torch.zeros(2, 3, size, size, dtype=torch.uint8)
        boxes = torch.tensor([[0.1, 0.2, 0.7, 0.9], [0.0, 0.0, 1.0, 1.0]])
        with torch.inference_mode():
            out = model(small, crops, boxes)
        assert out["box"].shape == (2, 4)
        assert out["objectness"].shape == (2,)
        assert out["map"].shape == (2, 2, size, size)
        cells = (-(-config.input_height // 8), -(-config.input_width // 8))
        assert out["dense"].shape == (2, 2, *cells)
        assert torch.all(out["box"][:, 2:] >= out["box"][:, :2])  # x2 ≥ x1, y2 ≥ y1
        prediction = predict(model, np.zeros((*frame, 3), np.uint8))
        assert prediction.completion_full.shape == frame
        assert prediction.drill_full.shape == frame and prediction.drill_full.dtype == bool


def test_default_network_weighs_under_10_mb(tmp_path):
    model = ImageCompletionNet()
    assert parameter_bytes(model) <= 10e6
    save_checkpoint(model, tmp_path / "net.pt", {"format": "craniodrill.image_net/1"})
    assert (tmp_path / "net.pt").stat().st_size <= 10e6
    torch.save({"state_dict": {}}, str(tmp_path / "other.pt"))
    with pytest.raises(ValueError, match="other.pt"):
        load_image_net(tmp_path / "other.pt")


def test_edge_head_places_each_edge_from_the_cells_it_attends_to():
    """Hand-made proposals: each edge attends (almost only) to one cell, whose outward
    offset is known, so the box is that cell's centre ± the offset."""
    # 80×60 input: a 10×8 grid of 1/8 cells (the last row half outside the frame)
    model = ImageCompletionNet(replace(SMALL, box_head="edges"))
    edges = torch.full((1, 8, 8, 10), -50.0)  # attention logits far below the chosen cells
    offset = math.log(math.expm1(0.05))  # softplus⁻¹(0.05)
    chosen = {0: (2, 3), 1: (1, 4), 2: (5, 7), 3: (6, 6)}  # edge → (row, col)
    for edge, (row, col) in chosen.items():
        edges[0, edge, row, col] = offset
        edges[0, 4 + edge, row, col] = 50.0
    box = model.edge_box(edges)[0].detach().numpy()
    centre_x = lambda col: (col + 0.5) * 8 / 80  # noqa: E731
    centre_y = lambda row: (row + 0.5) * 8 / 60  # noqa: E731
    expected = [
        centre_x(3) - 0.05,  # x1: left of its cell
        centre_y(1) - 0.05,  # y1: above
        centre_x(7) + 0.05,  # x2: right
        centre_y(6) + 0.05,  # y2: below
    ]
    np.testing.assert_allclose(box, expected, atol=1e-6)
    # Equal attention everywhere: each edge is the mean of all proposals.
    uniform = model.edge_box(torch.zeros(1, 8, 8, 10))[0].detach().numpy()
    spread = math.log(2.0)  # softplus(0)
    mean_x = np.mean([centre_x(c) for c in range(10)])
    mean_y = np.mean([centre_y(r) for r in range(8)])
    np.testing.assert_allclose(
        uniform, [mean_x - spread, mean_y - spread, mean_x + spread, mean_y + spread], atol=1e-6
    )


def test_box_head_is_checked_and_old_checkpoints_load_with_the_global_head(tmp_path):
    with pytest.raises(ValueError, match="box_head"):
        ImageNetConfig(box_head="anchors")
    old = ImageCompletionNet(ImageNetConfig(box_head="global"))
    net_config = {k: v for k, v in asdict(old.config).items() if k != "box_head"}
    save_checkpoint(old, tmp_path / "old.pt",
                    {"format": "craniodrill.image_net/1", "net_config": net_config})
    loaded = load_image_net(tmp_path / "old.pt")
    assert loaded.config.box_head == "global" and not hasattr(loaded, "edge_head")
    small = torch.randint(0, 256, (1, 3, 120, 160), dtype=torch.uint8)
    with torch.inference_mode():
        torch.testing.assert_close(loaded.detect(small)[0], old.eval().detect(small)[0])


def test_square_crop_encloses_the_grown_box_and_is_shifted_into_the_frame():
    square = replace(ImageNetConfig(), crop_square=True)
    frame = (640, 480)
    # 60 x 120 grown by 10 % a side -> 72 x 144 -> the 144 px square about its centre.
    np.testing.assert_allclose(
        crop_region(np.array([100.0, 100, 160, 220]), square, frame), [58, 88, 202, 232]
    )
    np.testing.assert_allclose(  # without crop_square: the grown box itself
        crop_region(np.array([100.0, 100, 160, 220]), ImageNetConfig(), frame),
        [94, 88, 166, 232],
    )
    edge = replace(square, crop_margin=0.0)
    np.testing.assert_allclose(  # at the left edge: shifted right, still 200 px square
        crop_region(np.array([0.0, 0, 40, 200]), edge, frame), [0, 0, 200, 200]
    )
    np.testing.assert_allclose(  # taller than the frame can hold: only x is shifted
        crop_region(np.array([10.0, 0, 60, 600]), edge, frame), [0, 0, 600, 600]
    )


def test_box_from_map_is_the_box_of_the_maps_completion_outside_the_drill():
    maps = np.zeros((8, 8, 2), np.float32)
    maps[2:5, 1:4, 0] = 0.5  # a drilled patch: rows 2-4, cols 1-3
    maps[6, 6, 0] = 0.01  # below 2 %: not drilled
    maps[0, 7, 0] = 0.9
    maps[0, 7, 1] = 0.8  # under the drill: not counted
    crop_px = np.array([100.0, 40.0, 180.0, 80.0])  # 10 px per map column, 5 per row
    box = box_from_map(maps, crop_px, threshold_percent=2.0)
    np.testing.assert_allclose(box, [110.0, 50.0, 140.0, 65.0])
    assert box_from_map(maps, crop_px, threshold_percent=95.0) is None


def test_dense_cells_box_and_the_crop_that_covers_them():
    logits = torch.full((2, 15, 20), -5.0)
    logits[0, 3:6, 12:15] = 5.0  # drilled cells: rows 3-5, cols 12-14 of a 20 x 15 grid
    logits[1, 0, 0] = 5.0  # a drill cell is not a drilled one
    np.testing.assert_allclose(dense_cells_box(logits, 0.5), [12 / 20, 3 / 15, 15 / 20, 6 / 15])
    assert dense_cells_box(logits, 0.999) is None
    # In infer: a dense head that reads every cell drilled makes the crop the whole frame.
    torch.manual_seed(0)
    model = ImageCompletionNet(replace(SMALL, crop_dense_threshold=0.5)).eval()
    frame = np.full((120, 160, 3), 128, np.uint8)
    with torch.no_grad():
        model.dense_head.weight.zero_()
        model.dense_head.bias.fill_(5.0)
    np.testing.assert_allclose(infer(model, frame).crop_px, [0, 0, 160, 120])
    with torch.no_grad():
        model.dense_head.bias.fill_(-5.0)  # no cell drilled: the box head alone places it
    alone = infer(model, frame)
    model.config.crop_dense_threshold = 0.0
    np.testing.assert_allclose(alone.crop_px, infer(model, frame).crop_px)


def test_roi_align_samples_like_crop_box():
    features = torch.rand(1, 3, 30, 40)
    box_px = (5.0, 4.0, 31.0, 22.0)
    box_norm = torch.tensor([[5.0 / 40, 4.0 / 30, 31.0 / 40, 22.0 / 30]])
    pooled = roi_align(features, box_norm, 16)[0].permute(1, 2, 0).numpy()
    expected = crop_box(features[0].permute(1, 2, 0).numpy(), box_px, 16)
    np.testing.assert_allclose(pooled, expected, atol=2e-2)  # cv2 uses 1/32-px coordinates


def test_conv_bn_folding_keeps_the_outputs():
    torch.manual_seed(0)
    model = ImageCompletionNet(SMALL)
    model.train()
    with torch.no_grad():  # give the BatchNorms non-trivial running statistics
        for _ in range(3):
            model(
                torch.randint(0, 255, (4, 3, 60, 80), dtype=torch.uint8),
                torch.randint(0, 255, (4, 3, SMALL.map_size, SMALL.map_size), dtype=torch.uint8),
                torch.tensor([[0.1, 0.2, 0.7, 0.9]] * 4),
            )
    model.eval()
    fused = fuse_for_inference(model)
    frame = np.random.default_rng(1).integers(0, 255, (120, 160, 3), dtype=np.uint8)
    a, b = predict(model, frame), predict(fused, frame)
    assert a.score == pytest.approx(b.score, abs=1e-5)
    np.testing.assert_allclose(a.completion_full, b.completion_full, atol=1e-4)


def test_prediction_below_the_score_threshold_reports_nothing():
    maps = np.full((MAP_SIZE, MAP_SIZE, 2), 0.8, np.float32)
    box = np.array([10.0, 20.0, 74.0, 84.0])
    none = assemble_prediction(Inference(box, 0.3, maps, box), (160, 120), score_threshold=0.5)
    assert none.box_px is None and not none.completion_full.any() and not none.drill_full.any()
    some = assemble_prediction(Inference(box, 0.7, maps, box), (160, 120), score_threshold=0.5)
    np.testing.assert_allclose(some.completion_full[20:84, 10:74], 0.8, rtol=1e-6)
    assert some.completion_full.sum() == pytest.approx(0.8 * 64 * 64, rel=1e-5)
    assert some.drill_full.sum() == 64 * 64


def test_augmentation_moves_image_and_labels_together(dataset):
    cache = FrameCache(dataset, "train")
    image_is_mask = ImageTrainingConfig(brightness=0.0, contrast=0.0, box_jitter=0.1)
    rng = np.random.default_rng(5)
    checked = 0
    for i in range(len(cache)):
        label = cache.labels[i]
        if not (label == 255).any() or not ((label > 0) & (label < 255)).any():
            continue
        # An image that is the drill mask in red: after any augmentation, red = drill.
        red = np.zeros((*label.shape, 3), np.uint8)
        red[label == 255] = (255, 0, 0)
        sample = make_sample(red, label, rng, SMALL, AnnotationConfig(), image_is_mask)
        assert sample["has_box"] == 1.0
        # Bilinear image vs nearest labels: only edge pixels may differ.
        drill_target = sample["target"][1] > 0.5
        red_in_crop = sample["crop"][0] > 127
        if (drill_target | red_in_crop).sum() >= 20:  # a few edge pixels may all differ
            overlap = (drill_target & red_in_crop).sum() / (drill_target | red_in_crop).sum()
            assert overlap > 0.9
            checked += 1
        cells = sample["dense"].shape[1:][::-1]
        red_cells = cv2.resize(sample["small"][0] / 255.0, cells, interpolation=cv2.INTER_AREA)
        assert np.abs(red_cells - sample["dense"][1]).max() < 0.15
    assert checked >= 2
    identity = random_affine(np.random.default_rng(0), (160, 120), NO_AUGMENTATION)
    np.testing.assert_allclose(identity, [[1, 0, 0], [0, 1, 0]], atol=1e-12)


def test_frame_without_a_drilled_pixel_only_teaches_objectness_zero(dataset):
    cache = FrameCache(dataset, "train")
    first = [i for i, f in enumerate(cache.frames) if f["time_s"] == 0.0][0]
    sample = make_sample(
        cache.images[first], cache.labels[first], None, SMALL, AnnotationConfig(), NO_AUGMENTATION
    )
    assert sample["has_box"] == 0.0 and not sample["target"].any()


def test_training_smoke_run_lowers_the_loss(trained):
    _, metadata = trained
    totals = [entry["total"] for entry in metadata["history"]]
    assert len(totals) == 30
    assert np.mean(totals[-5:]) < 0.7 * np.mean(totals[:5])
    for key in (
        "input_size",
        "normalisation",
        "dataset_hash",
        "val_metrics",
        "arguments",
        "command_line",
        "torch_version",
        "wall_time_s",
    ):
        assert key in metadata
    assert metadata["val_metrics"]["n_frames"] == 4
    assert set(metadata["val_metrics"]["mape"]) == {"original"}


def test_training_is_reproducible_with_a_worker_process(dataset, tmp_path):
    config = ImageTrainingConfig(workers=1, threads=1, fps_threads=1)
    runs = [
        train_image_net(
            dataset,
            tmp_path / f"run{i}.pt",
            steps=4,
            seed=7,
            batch_size=4,
            net_config=SMALL,
            train_config=config,
            evaluate_val=False,
            progress=False,
        )["history"]
        for i in range(2)
    ]
    assert [h["total"] for h in runs[0]] == [h["total"] for h in runs[1]]


def test_weight_average_is_the_exponential_average_of_the_steps(dataset, tmp_path):
    """With ``ema_decay`` the checkpoint holds the EMA of the weights and the BatchNorm
    statistics: its first update copies the weights, each later one moves them by
    (1 - decay) towards the step's. The first step is the same in a 1- and a 2-step run
    (same batch, learning-rate factor at progress 0), so the 2-step average is known."""

    def weights(steps: int, decay: float) -> dict[str, torch.Tensor]:
        path = tmp_path / f"s{steps}_d{decay}.pt"
        train_image_net(
            dataset, path, steps=steps, seed=3, batch_size=4, net_config=SMALL,
            train_config=replace(NO_AUGMENTATION, ema_decay=decay),
            evaluate_val=False, progress=False,
        )
        return torch.load(path, weights_only=True)["state_dict"]

    first, second, averaged = weights(1, 0.0), weights(2, 0.0), weights(2, 0.75)
    floating = [k for k, v in first.items() if v.is_floating_point()]
    moved = [k for k in floating if not torch.equal(first[k], second[k])]
    assert len(moved) > len(floating) // 2  # the second step changed the weights
    for key in floating:
        torch.testing.assert_close(
            averaged[key], 0.75 * first[key] + 0.25 * second[key], rtol=1e-5, atol=1e-6
        )


def test_bf16_autocast_trains_and_keeps_float32_weights(dataset, tmp_path):
    path = tmp_path / "bf16.pt"
    metadata = train_image_net(
        dataset, path, steps=30, seed=0, batch_size=4, net_config=SMALL,
        train_config=replace(NO_AUGMENTATION, autocast_bf16=True),
        evaluate_val=False, progress=False,
    )
    history = metadata["history"]
    assert history[-1]["total"] < history[0]["total"]
    state = torch.load(path, weights_only=True)["state_dict"]
    assert {v.dtype for v in state.values() if v.is_floating_point()} == {torch.float32}
    assert metadata["train_config"]["autocast_bf16"] is True


def test_a_bad_weight_average_decay_is_refused():
    with pytest.raises(ValueError, match="ema_decay"):
        ImageTrainingConfig(ema_decay=1.0)
    with pytest.raises(ValueError, match="ema_decay"):
        apply_config_overrides(["train.ema_decay=-0.1"])


def test_checkpoint_round_trip_gives_identical_outputs(trained, dataset):
    path, metadata = trained
    model = load_image_net(path)
    again = load_image_net(path)
    assert model.metadata["dataset_hash"] == dataset_hash(dataset) == metadata["dataset_hash"]
    np.testing.assert_allclose(
        model.mean.flatten().numpy(), metadata["normalisation"]["mean"], rtol=1e-6
    )
    frame = cv2.cvtColor(cv2.imread(str(dataset / "frames/t0000_f0002.png")), cv2.COLOR_BGR2RGB)
    a, b = predict(model, frame), predict(again, frame)
    assert a.score == b.score
    np.testing.assert_array_equal(a.completion_full, b.completion_full)
    fused = load_image_net(path, fuse=True)
    assert predict(fused, frame).score == pytest.approx(a.score, abs=1e-5)


def test_evaluate_reports_mape_per_blur_map_and_fps(trained, dataset):
    model = load_image_net(trained[0])
    result = evaluate(
        model, dataset, "test", blur_kernels=(0, 3, 5, 7), fps_repeats=5, fps_threads=1
    )
    assert set(result["mape"]) == {"original", "k3", "k5", "k7"}
    for value in result["mape"].values():
        assert 0.0 <= value <= 100.0
    assert 0.0 <= result["map"] <= 100.0
    assert result["fps"] > 0 and result["n_frames"] == 4
    assert len(read_index(dataset)["frames"]) == 20


def test_evaluate_image_writes_the_test_figures_into_the_card_of_its_own_weights(
    trained, dataset, tmp_path
):
    import shutil

    from craniodrill.diagrams.cli import main

    weights = tmp_path / "image_net_egg.pt"
    shutil.copy(trained[0], weights)
    card = weights.with_suffix(".json")
    card.write_text(json.dumps({"reproduce": ["craniodrill train image --kind egg"]}))
    other = make_dataset(tmp_path / "other", seed=7)  # another recording: the card stays
    assert main(["evaluate", "image", "--kind", "egg", "--data", str(other), "--weights",
                 str(weights), "--out", str(tmp_path / "e_other")]) == 0
    assert "image_eval" not in json.loads(card.read_text())
    assert main(["evaluate", "image", "--kind", "egg", "--data", str(dataset), "--weights",
                 str(weights), "--out", str(tmp_path / "e_own")]) == 0
    written = json.loads(card.read_text())
    evaluation = json.loads((tmp_path / "e_own" / "image_eval.json").read_text())
    assert written["image_eval"]["map"] == evaluation["map"]
    assert written["image_eval"]["mape"] == evaluation["mape"]
    assert written["reproduce"][0] == "craniodrill train image --kind egg"
    assert written["reproduce"][1].startswith("craniodrill evaluate image --kind egg --data")


def test_config_overrides_are_typed_and_a_bad_one_names_its_key():
    net, annotation, train = apply_config_overrides(
        ["net.crop_margin=0.2", "train.box_jitter=1", "annotation.gaussian_sigma_px=2.5",
         "net.box_head=edges"]
    )
    assert net.crop_margin == 0.2 and net.box_head == "edges"
    assert train.box_jitter == 1.0 and isinstance(train.box_jitter, float)
    assert annotation.gaussian_sigma_px == 2.5
    assert net.input_width == ImageNetConfig().input_width  # the rest untouched
    assert train.learning_rate == ImageTrainingConfig().learning_rate
    for override, named in (
        ("net.crop_marg=0.2", "crop_marg"),  # a typo: the known keys are listed
        ("net.input_width=1.5", "net.input_width"),  # an int field given a float
        ("train.threads=two", "train.threads"),
        ("net.box_head=ring", "box_head"),  # the dataclass's own check
        ("model.crop_margin=0.2", "SECTION"),
        ("net.crop_margin", "SECTION.KEY=VALUE"),
    ):
        with pytest.raises(ValueError, match=named) as error:
            apply_config_overrides([override])
        assert "\n" not in str(error.value)


def test_train_image_set_reaches_the_checkpoint_and_the_card(dataset, tmp_path):
    from craniodrill.diagrams.cli import main

    out = tmp_path / "image_net_egg.pt"
    small = [f"net.{key}={getattr(SMALL, key)}" for key in ("input_width", "input_height",
                                                            "map_size")]
    args = ["train", "image", "--kind", "egg", "--data", str(dataset), "--out", str(out),
            "--steps", "2", *[item for o in small for item in ("--set", o)],
            "--set", "net.crop_margin=0.25", "--set", "train.workers=0",
            "--set", "train.fps_threads=1"]
    assert main(args) == 0
    model = load_image_net(out)
    assert model.config.crop_margin == 0.25 and model.config.map_size == SMALL.map_size
    assert model.metadata["train_config"]["workers"] == 0
    card = json.loads(out.with_suffix(".json").read_text())
    assert card["reproduce"][-1] == " ".join(["craniodrill", *args])
    assert main([*args[:-2], "--set", "train.worker=0"]) == 2  # a typo: nothing trained


def test_fps_measurement_restores_the_thread_count():
    before = torch.get_num_threads()
    timing = measure_fps(
        ImageCompletionNet(SMALL).eval(),
        [np.zeros((120, 160, 3), np.uint8)],
        threads=1,
        repeats=3,
        warmup=1,
    )
    assert timing["fps"] > 0 and torch.get_num_threads() == before


def test_box_snaps_to_whole_pixels_inside_the_frame():
    np.testing.assert_array_equal(
        snap_box_px(np.array([10.2, 5.9, 99.1, 60.0]), 160, 120), [10, 5, 100, 60]
    )
    np.testing.assert_array_equal(
        snap_box_px(np.array([-5.0, -1.0, 170.0, 130.0]), 160, 120), [0, 0, 160, 120]
    )
    np.testing.assert_array_equal(
        snap_box_px(np.array([159.6, 50.0, 159.8, 50.0]), 160, 120), [158, 49, 160, 51]
    )


def test_downscale_is_an_area_average():
    rng = np.random.default_rng(2)
    for height, width in ((480, 640), (720, 960), (1080, 1920), (120, 160)):
        frame = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
        area = cv2.resize(frame, (160, 120), interpolation=cv2.INTER_AREA).astype(int)
        assert np.abs(downscale(frame, ImageNetConfig()).astype(int) - area).max() <= 1


def test_calibration_is_fitted_into_the_checkpoint(trained, dataset, tmp_path):
    import shutil

    from craniodrill.perception.image_training import calibrate_checkpoint

    path = tmp_path / "calibrated.pt"
    shutil.copy(trained[0], path)
    table = calibrate_checkpoint(path, dataset, split="val")
    assert table["n_pairs"] > 0 and table["split"] == "val"
    assert np.all(np.diff(table["completion"]) >= -1e-12)
    model = load_image_net(path)
    assert model.metadata["bar_calibration"]["reading"] == table["reading"]
    assert model.metadata["dataset_hash"] == trained[1]["dataset_hash"]


def test_frame_predictor_runs_on_its_threads_and_restores_the_process_setting(monkeypatch):
    from craniodrill.perception import image_net

    seen = []
    monkeypatch.setattr(image_net, "predict", lambda model, frame: seen.append(
        torch.get_num_threads()) or frame.sum())
    frame = np.ones((4, 4, 3), np.uint8)
    torch.set_num_threads(2)  # the module's fixture restores its own setting afterwards
    assert image_net.make_frame_predictor(None, threads=1)(frame) == 48
    assert image_net.make_frame_predictor(None, threads=0)(frame) == 48  # 0: as it is
    assert seen == [1, 2] and torch.get_num_threads() == 2
    torch.set_num_threads(1)
