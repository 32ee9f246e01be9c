"""Training of the image network on a dataset folder (CPU, seeded, checkpointed).

The dataset folder is the issue-4 contract (``index.json`` + frame and mask PNGs, split by
trial). Each split's frames are decoded once into memory (``FrameCache``: the RGB image
and one uint8 label map, 0/25/50/75/100 = completion class, 255 = drill; about 1.2 MB per
640×480 frame). Every training sample is then made fresh:

1. the paper's augmentations, applied with one affine warp to image and label map alike
   (random horizontal / vertical flip, rotation about the frame centre, random crop =
   zoom into a random window of ``crop_min_fraction``…1 of the frame, resized back;
   bilinear for the image, nearest for the labels, black / background outside) and a
   random brightness / contrast change of the image only;
2. the annotation pipeline on the warped labels (smoothing, box): the ground truth of an
   augmented frame is exactly that of its augmented mask, so no ring geometry
   (``circle_px``) has to be transformed; training needs none;
3. the map branch's input and targets are cropped at the ground-truth box grown by
   ``ImageNetConfig.crop_margin`` with a random jitter (``box_jitter`` of its size: the
   network must cope with its own box errors), snapped to whole pixels as at inference.

Losses: objectness BCE on every frame; on frames with a box, L1 + GIoU of the normalised
box, L1 of the completion (sigmoid) over non-drill target pixels, BCE of the drill logit,
and a co-training BCE of the dense 1/8 drilled / drill cells. AdamW with a short warm-up
and cosine decay over the steps; a time limit shortens the planned steps (re-planned from
the measured step time), so it ends the schedule rather than cutting it. Optional: an
exponential moving average of the weights (``ema_decay``) and a bf16 forward pass
(``autocast_bf16``), both off by default.
"""

import hashlib
import json
import math
import platform
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812  (the usual torch idiom)

from craniodrill.perception.annotation import (
    AnnotationConfig,
    box_from_completion,
    classify_mask,
    confidence_maps,
    crop_box,
    load_frame,
    read_index,
    smooth_completion,
)
from craniodrill.perception.image_net import (
    ImageCompletionNet,
    ImageNetConfig,
    crop_region,
    downscale,
    snap_box_px,
)

CHECKPOINT_FORMAT = "craniodrill.image_net/1"
DRILL_LABEL = 255  # label-map value of drill pixels (completion classes are 0…100)


@dataclass
class ImageTrainingConfig:
    learning_rate: float = 3e-3  # 1, AdamW peak learning rate
    weight_decay: float = 1e-4  # 1, AdamW decoupled weight decay
    warmup_fraction: float = 0.03  # 1, share of the schedule with a linear warm-up
    flip_probability: float = 0.5  # 1, per axis (horizontal, vertical)
    rotation_deg: float = 180.0  # deg, rotation drawn uniformly in ±this
    crop_min_fraction: float = 0.8  # 1, smallest random-crop window side / frame side
    brightness: float = 0.15  # 1, additive change drawn in ±this (of full scale)
    contrast: float = 0.2  # 1, gain drawn in 1 ± this about the image mean
    box_jitter: float = 0.08  # 1, map-branch box shift / scale noise, of the box size
    weight_box_l1: float = 5.0  # 1, normalised-box L1 loss weight
    weight_box_giou: float = 2.0  # 1, GIoU loss weight
    weight_completion: float = 10.0  # 1, completion L1 loss weight
    weight_drill: float = 1.0  # 1, drill BCE loss weight
    weight_dense: float = 0.5  # 1, co-training dense-cell BCE weight
    threads: int = 1  # torch threads of the optimisation (the second core augments)
    workers: int = 1  # DataLoader worker processes (0: augment in the training process)
    fps_threads: int = 2  # torch threads of the FPS measurement on the val split
    # 1, per-step decay of an exponential moving average of the weights and BatchNorm
    # statistics (torch.optim.swa_utils); the checkpoint then holds the average. 0: off.
    ema_decay: float = 0.0
    # Forward pass under torch.autocast("cpu", bfloat16): convolutions in bf16 (oneDNN),
    # weights, optimiser and losses in float32. The deployed network runs in float32.
    autocast_bf16: bool = False

    def __post_init__(self):
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in [0, 1), got {self.ema_decay}")


CONFIG_SECTIONS = ("net", "annotation", "train")  # the prefixes of `train image --set`


def apply_config_overrides(
    overrides: Sequence[str],
    net_config: ImageNetConfig | None = None,
    annotation_config: AnnotationConfig | None = None,
    train_config: ImageTrainingConfig | None = None,
) -> tuple[ImageNetConfig, AnnotationConfig, ImageTrainingConfig]:
    """The three configurations with ``SECTION.KEY=VALUE`` overrides applied.

    SECTION is ``net`` (:class:`ImageNetConfig`), ``annotation`` (:class:`AnnotationConfig`)
    or ``train`` (:class:`ImageTrainingConfig`); VALUE is read as YAML and must have the
    field's type (an int is accepted for a float). A bad override raises ValueError naming
    it. The configurations are stored in the checkpoint, so the override travels with it.
    """
    import yaml

    configs = {
        "net": net_config or ImageNetConfig(),
        "annotation": annotation_config or AnnotationConfig(),
        "train": train_config or ImageTrainingConfig(),
    }
    for override in overrides:
        key, sep, text = override.partition("=")
        section, dot, field = key.strip().partition(".")
        if not sep or not dot or section not in configs:
            raise ValueError(
                f"--set {override!r}: expected SECTION.KEY=VALUE with SECTION one of "
                f"{', '.join(CONFIG_SECTIONS)}"
            )
        config = configs[section]
        names = [f.name for f in fields(config)]
        if field not in names:
            raise ValueError(
                f"--set {key}: {type(config).__name__} has no key '{field}' "
                f"(keys: {', '.join(names)})"
            )
        try:
            value = yaml.safe_load(text)
        except yaml.YAMLError:
            raise ValueError(f"--set {key}: {text!r} is not a YAML value") from None
        default = getattr(config, field)
        if isinstance(default, float) and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if type(value) is not type(default):
            raise ValueError(
                f"--set {key}: expected {type(default).__name__}, got {text!r}"
            )
        try:
            configs[section] = replace(config, **{field: value})
        except ValueError as error:  # the dataclass's own check, e.g. an unknown box_head
            raise ValueError(f"--set {key}: {error}") from None
    return configs["net"], configs["annotation"], configs["train"]


def dataset_hash(dataset_dir: str | Path) -> str:
    """sha256 of index.json and of the listed files' names and sizes."""
    dataset_dir = Path(dataset_dir)
    digest = hashlib.sha256((dataset_dir / "index.json").read_bytes())
    for frame in json.loads((dataset_dir / "index.json").read_text())["frames"]:
        for key in ("image", "mask"):
            path = dataset_dir / frame[key]
            size = path.stat().st_size if path.exists() else -1
            digest.update(f"{frame[key]}:{size}\n".encode())
    return digest.hexdigest()


class FrameCache:
    """One split's frames, decoded: images (N×H×W×3 uint8) and label maps (N×H×W uint8)."""

    def __init__(self, dataset_dir: str | Path, split: str):
        index = read_index(dataset_dir)
        self.frames = [f for f in index["frames"] if f["split"] == split]
        self.images, self.labels = [], []
        for frame in self.frames:
            image, mask = load_frame(dataset_dir, frame, index.get("image_size"))
            drill, completion_raw = confidence_maps(classify_mask(mask, frame["mask"]))
            self.images.append(image)
            self.labels.append(np.where(drill > 0, DRILL_LABEL, completion_raw).astype(np.uint8))

    def __len__(self) -> int:
        return len(self.frames)

    def normalisation(self, samples: int = 200_000, seed: int = 0) -> tuple[np.ndarray, ...]:
        """Per-channel mean and std of the pixels (in [0, 1]), from a random subsample."""
        rng = np.random.default_rng(seed)
        per_image = max(samples // max(len(self.images), 1), 1)
        chosen = (
            np.concatenate(
                [
                    image.reshape(-1, 3)[
                        rng.integers(0, image.shape[0] * image.shape[1], per_image)
                    ]
                    for image in self.images
                ]
            ).astype(np.float64)
            / 255.0
        )
        return chosen.mean(0), np.maximum(chosen.std(0), 1e-3)


def random_affine(
    rng: np.random.Generator, frame_size: tuple[int, int], config: ImageTrainingConfig
) -> np.ndarray:
    """2×3 src→dst affine: flips and rotation about the centre, then a random crop-zoom."""
    width, height = frame_size
    centre = np.array([(width - 1) / 2.0, (height - 1) / 2.0])  # cv2: pixel centres at integers
    flip = np.diag(
        [
            -1.0 if rng.random() < config.flip_probability else 1.0,
            -1.0 if rng.random() < config.flip_probability else 1.0,
        ]
    )
    angle = math.radians(rng.uniform(-config.rotation_deg, config.rotation_deg))
    rotation = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    fraction = rng.uniform(config.crop_min_fraction, 1.0)
    slack = (1.0 - fraction) * np.array([width, height])
    window_origin = rng.uniform(0.0, 1.0, 2) * slack  # crop window's top-left, in the frame
    zoom = 1.0 / fraction
    linear = zoom * rotation @ flip
    # p ↦ linear (p - centre) + centre, then the window [origin, origin + fraction·size]
    # stretched over the frame: q ↦ zoom (q - origin).
    offset = centre - linear @ centre / zoom  # before the crop (in frame units)
    translation = zoom * (offset - window_origin)
    return np.hstack([linear, translation[:, None]])


def make_sample(
    image: np.ndarray,
    label: np.ndarray,
    rng: np.random.Generator | None,
    net_config: ImageNetConfig,
    annotation_config: AnnotationConfig,
    train_config: ImageTrainingConfig,
) -> dict[str, np.ndarray]:
    """One training sample (augmented when ``rng`` is given): inputs and targets."""
    height, width = image.shape[:2]
    if rng is not None:
        affine = random_affine(rng, (width, height), train_config)
        image = cv2.warpAffine(image, affine, (width, height), flags=cv2.INTER_LINEAR)
        label = cv2.warpAffine(label, affine, (width, height), flags=cv2.INTER_NEAREST)
        gain = 1.0 + rng.uniform(-train_config.contrast, train_config.contrast)
        shift = 255.0 * rng.uniform(-train_config.brightness, train_config.brightness)
        mean = float(np.mean(cv2.mean(image)[:3]))
        lut = np.clip(gain * (np.arange(256) - mean) + mean + shift, 0, 255).astype(np.uint8)
        image = cv2.LUT(image, lut)
    # Labels: 0…100 completion class, 255 drill (cv2 thresholds: fast on full frames).
    drill = cv2.threshold(label, 100, 255, cv2.THRESH_BINARY)[1]  # uint8 0 / 255
    completion_raw = cv2.threshold(label, 100, 0, cv2.THRESH_TOZERO_INV)[1]
    completion = smooth_completion(completion_raw, annotation_config)
    box = box_from_completion(completion, annotation_config.box_threshold_percent)
    cells = (-(-net_config.input_width // 8), -(-net_config.input_height // 8))
    threshold = annotation_config.box_threshold_percent
    drilled = cv2.threshold(completion, threshold - 1e-6, 1.0, cv2.THRESH_BINARY)[1]
    dense = np.stack(
        [
            cv2.resize(drilled, cells, interpolation=cv2.INTER_AREA),
            cv2.resize(drill, cells, interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0,
        ]
    )
    size = net_config.map_size
    scale = np.array([width, height, width, height], dtype=np.float64)
    if box is None:
        has_box = 0.0
        box_norm = crop_norm = np.array([0.25, 0.25, 0.75, 0.75])
        crop = np.zeros((size, size, 3), np.uint8)
        target = np.zeros((2, size, size), np.float32)
    else:
        has_box = 1.0
        box_norm = np.asarray(box, dtype=np.float64) / scale
        crop_px = crop_region(np.asarray(box, dtype=np.float64), net_config, (width, height))
        if rng is not None:
            crop_px = jitter_box(crop_px, rng, train_config.box_jitter, (width, height))
        crop_px = snap_box_px(crop_px, width, height)  # whole pixels in the frame, as deployed
        crop_norm = crop_px / scale
        crop = crop_box(image, tuple(crop_px), size)
        target = np.stack(
            [
                crop_box(completion, tuple(crop_px), size) / 100.0,
                crop_box(drill, tuple(crop_px), size) / 255.0,
            ]
        ).astype(np.float32)
    return {
        "small": downscale(image, net_config).transpose(2, 0, 1).copy(),
        "crop": crop.transpose(2, 0, 1).copy(),
        "has_box": np.float32(has_box),
        "box": box_norm.astype(np.float32),
        "crop_box": crop_norm.astype(np.float32),
        "target": target,
        "dense": dense.astype(np.float32),
    }


def jitter_box(
    box_px: np.ndarray, rng: np.random.Generator, jitter: float, frame_size: tuple[int, int]
) -> np.ndarray:
    """Shift and scale a box by up to ``jitter`` of its size; kept ≥ 2 px and in the frame."""
    width, height = frame_size
    x1, y1, x2, y2 = box_px
    w, h = x2 - x1, y2 - y1
    cx = (x1 + x2) / 2 + rng.uniform(-jitter, jitter) * w
    cy = (y1 + y2) / 2 + rng.uniform(-jitter, jitter) * h
    w = max(w * (1 + rng.uniform(-jitter, jitter)), 2.0)
    h = max(h * (1 + rng.uniform(-jitter, jitter)), 2.0)
    x1, x2 = np.clip([cx - w / 2, cx + w / 2], 0.0, width)
    y1, y2 = np.clip([cy - h / 2, cy + h / 2], 0.0, height)
    if x2 - x1 < 2.0 or y2 - y1 < 2.0:
        return np.asarray(box_px, dtype=np.float64)
    return np.array([x1, y1, x2, y2])


class ImageDataset(torch.utils.data.Dataset):
    """Samples of a FrameCache, augmented with a seeded generator when ``augment``."""

    def __init__(
        self,
        cache: FrameCache,
        net_config: ImageNetConfig,
        annotation_config: AnnotationConfig,
        train_config: ImageTrainingConfig,
        augment: bool = True,
        seed: int = 0,
    ):
        self.cache, self.net_config = cache, net_config
        self.annotation_config, self.train_config = annotation_config, train_config
        self.rng = np.random.default_rng(seed) if augment else None

    def __len__(self) -> int:
        return len(self.cache)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        sample = make_sample(
            self.cache.images[i],
            self.cache.labels[i],
            self.rng,
            self.net_config,
            self.annotation_config,
            self.train_config,
        )
        return {k: torch.as_tensor(v) for k, v in sample.items()}


def seed_worker(worker_id: int) -> None:
    """A worker's augmentation generator from torch's per-worker seed (itself drawn from
    the loader's seeded generator), so runs with workers are reproducible too."""
    info = torch.utils.data.get_worker_info()
    if info is not None and info.dataset.rng is not None:
        info.dataset.rng = np.random.default_rng(torch.initial_seed() % 2**63)


def generalized_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """GIoU of matching rows of two N×4 xyxy box tensors."""
    area_a = (a[:, 2] - a[:, 0]).clamp(min=0) * (a[:, 3] - a[:, 1]).clamp(min=0)
    area_b = (b[:, 2] - b[:, 0]).clamp(min=0) * (b[:, 3] - b[:, 1]).clamp(min=0)
    inter_wh = (torch.minimum(a[:, 2:], b[:, 2:]) - torch.maximum(a[:, :2], b[:, :2])).clamp(0)
    inter = inter_wh[:, 0] * inter_wh[:, 1]
    union = area_a + area_b - inter
    iou = inter / union.clamp(min=1e-9)
    hull_wh = (torch.maximum(a[:, 2:], b[:, 2:]) - torch.minimum(a[:, :2], b[:, :2])).clamp(0)
    hull = (hull_wh[:, 0] * hull_wh[:, 1]).clamp(min=1e-9)
    return iou - (hull - union) / hull


def image_losses(
    model: ImageCompletionNet, batch: dict[str, torch.Tensor], config: ImageTrainingConfig
) -> dict[str, torch.Tensor]:
    """The weighted losses of one batch (``total`` is their sum)."""
    box, objectness, p3 = model.detect(batch["small"])
    # Losses in float32 also under bf16 autocast (.float() is a no-op without it).
    box, objectness = box.float(), objectness.float()
    losses = {
        "objectness": F.binary_cross_entropy_with_logits(objectness, batch["has_box"]),
    }
    positive = batch["has_box"] > 0.5
    zero = objectness.sum() * 0.0
    if positive.any():
        true_box = batch["box"][positive]
        predicted_box = box[positive]
        losses["box_l1"] = config.weight_box_l1 * (predicted_box - true_box).abs().sum(1).mean()
        losses["box_giou"] = (
            config.weight_box_giou * (1.0 - generalized_iou(predicted_box, true_box)).mean()
        )
        logits = model.estimate_map(
            batch["crop"][positive], p3[positive], batch["crop_box"][positive]
        ).float()
        target = batch["target"][positive]
        not_drill = 1.0 - target[:, 1]
        error = (torch.sigmoid(logits[:, 0]) - target[:, 0]).abs()
        losses["completion"] = (
            config.weight_completion * (error * not_drill).sum() / (not_drill.sum().clamp(min=1.0))
        )
        losses["drill"] = config.weight_drill * F.binary_cross_entropy_with_logits(
            logits[:, 1], target[:, 1]
        )
    else:
        for key in ("box_l1", "box_giou", "completion", "drill"):
            losses[key] = zero
    losses["dense"] = config.weight_dense * F.binary_cross_entropy_with_logits(
        model.dense(p3).float(), batch["dense"]
    )
    losses["total"] = sum(losses.values())
    return losses


def learning_rate_factor(progress: float, warmup_fraction: float) -> float:
    """Linear warm-up, then cosine decay to 0 at progress 1."""
    if progress < warmup_fraction:
        return (progress + 1e-3) / (warmup_fraction + 1e-3)
    ratio = (progress - warmup_fraction) / max(1.0 - warmup_fraction, 1e-9)
    return 0.5 * (1.0 + math.cos(math.pi * min(ratio, 1.0)))


def train_image_net(
    dataset_dir: str | Path,
    out_path: str | Path,
    steps: int = 8000,
    seed: int = 0,
    batch_size: int = 16,
    time_limit_s: float | None = 1680.0,
    net_config: ImageNetConfig | None = None,
    annotation_config: AnnotationConfig | None = None,
    train_config: ImageTrainingConfig | None = None,
    evaluate_val: bool = True,
    progress: bool = True,
) -> dict:
    """Train on the ``train`` split, evaluate on ``val``, write a checkpoint to ``out_path``.

    Returns the checkpoint's metadata (everything but the state dict), including
    ``history``: the mean losses of each 1/50 of the run.
    """
    arguments = {
        "dataset_dir": str(dataset_dir),
        "out_path": str(out_path),
        "steps": steps,
        "seed": seed,
        "batch_size": batch_size,
        "time_limit_s": time_limit_s,
        "evaluate_val": evaluate_val,
    }
    net_config = net_config or ImageNetConfig()
    annotation_config = annotation_config or AnnotationConfig()
    train_config = train_config or ImageTrainingConfig()
    start = time.perf_counter()
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(train_config.threads)
    try:
        torch.manual_seed(seed)
        cache = FrameCache(dataset_dir, "train")
        if len(cache) == 0:
            raise ValueError(f"{Path(dataset_dir) / 'index.json'}: no frame in split 'train'")
        model = ImageCompletionNet(net_config)
        mean, std = cache.normalisation(seed=seed)
        model.set_normalisation(mean, std)
        dataset = ImageDataset(
            cache, net_config, annotation_config, train_config, augment=True, seed=seed
        )
        loader = torch.utils.data.DataLoader(
            dataset,
            batch_size=min(batch_size, len(dataset)),
            shuffle=True,
            drop_last=True,
            num_workers=train_config.workers,
            persistent_workers=train_config.workers > 0,
            worker_init_fn=seed_worker,
            generator=torch.Generator().manual_seed(seed),
        )
        optimiser = torch.optim.AdamW(
            model.parameters(),
            lr=train_config.learning_rate,
            weight_decay=train_config.weight_decay,
        )
        average = make_weight_average(model, train_config.ema_decay)
        history = run_steps(
            model, loader, optimiser, steps, time_limit_s, train_config, start, progress,
            average,
        )
        if average is not None:
            model.load_state_dict(average.module.state_dict())
        model.eval()
        train_wall = time.perf_counter() - start
        metadata = {
            "format": CHECKPOINT_FORMAT,
            "net_config": asdict(net_config),
            "annotation_config": asdict(annotation_config),
            "train_config": asdict(train_config),
            "input_size": [net_config.input_width, net_config.input_height],
            "frame_size": [int(cache.images[0].shape[1]), int(cache.images[0].shape[0])],
            "normalisation": {"mean": [float(v) for v in mean], "std": [float(v) for v in std]},
            "dataset_hash": dataset_hash(dataset_dir),
            "dataset_kind": read_index(dataset_dir).get("kind"),
            "n_train_frames": len(cache),
            "arguments": arguments,
            "command_line": list(sys.argv),
            "torch_version": str(torch.__version__),
            "python": platform.python_version(),
            "steps_done": history[-1]["step"] if history else 0,
            "train_wall_time_s": train_wall,
            "history": history,
        }
        model.metadata = metadata
        metadata["val_metrics"] = None
        if evaluate_val and any(f["split"] == "val" for f in read_index(dataset_dir)["frames"]):
            from craniodrill.perception.image_metrics import evaluate

            metadata["val_metrics"] = evaluate(
                model,
                dataset_dir,
                "val",
                blur_kernels=(0,),
                fps_repeats=20,
                fps_threads=train_config.fps_threads,
            )
        metadata["wall_time_s"] = time.perf_counter() - start
        save_checkpoint(model, out_path, metadata)
        return metadata
    finally:
        torch.set_num_threads(previous_threads)


def make_weight_average(
    model: ImageCompletionNet, decay: float
) -> torch.optim.swa_utils.AveragedModel | None:
    """An exponential moving average of ``model``'s parameters and buffers (the BatchNorm
    statistics), updated after every step by :func:`run_steps`; None when ``decay`` is 0."""
    if decay <= 0.0:
        return None
    return torch.optim.swa_utils.AveragedModel(
        model,
        multi_avg_fn=torch.optim.swa_utils.get_ema_multi_avg_fn(decay),
        use_buffers=True,
    )


def run_steps(
    model: ImageCompletionNet,
    loader: torch.utils.data.DataLoader,
    optimiser: torch.optim.Optimizer,
    steps: int,
    time_limit_s: float | None,
    config: ImageTrainingConfig,
    start: float,
    progress: bool,
    average: torch.optim.swa_utils.AveragedModel | None = None,
) -> list[dict]:
    """The optimisation loop; returns mean losses per 1/50 of the run.

    With a time limit, the schedule's length is re-planned at each 1/50 of the run from
    the measured step time (never above ``steps``): the cosine ends when the time does.
    While the limit does not bind, the schedule is step-based and the run reproducible.
    """
    from tqdm import tqdm

    model.train()
    bar = tqdm(total=steps, desc="train image net", disable=not progress, unit="step")
    chunk = max(steps // 50, 1)
    history, sums, count, step = [], {}, 0, 0
    planned = steps
    loop_start = time.perf_counter()
    done = False
    while not done:
        for batch in loader:
            now = time.perf_counter()
            if step >= planned or (time_limit_s and now - start >= time_limit_s):
                done = True
                break
            for group in optimiser.param_groups:
                group["lr"] = config.learning_rate * learning_rate_factor(
                    step / planned, config.warmup_fraction
                )
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=config.autocast_bf16):
                losses = image_losses(model, batch, config)
            optimiser.zero_grad(set_to_none=True)
            losses["total"].backward()
            optimiser.step()
            if average is not None:
                average.update_parameters(model)
            step += 1
            count += 1
            for key, value in losses.items():
                sums[key] = sums.get(key, 0.0) + float(value.detach())
            bar.update(1)
            if count == chunk:
                history.append({"step": step, **{k: v / count for k, v in sums.items()}})
                bar.set_postfix(loss=f"{history[-1]['total']:.3f}")
                sums, count = {}, 0
                if time_limit_s:
                    now = time.perf_counter()
                    per_step = (now - loop_start) / step
                    affordable = step + int((time_limit_s - (now - start)) / per_step)
                    planned = min(steps, max(affordable, step + 1))
                    bar.total = planned
    if count:
        history.append({"step": step, **{k: v / count for k, v in sums.items()}})
    bar.close()
    return history


def save_checkpoint(model: ImageCompletionNet, path: str | Path, metadata: dict) -> None:
    """state dict + metadata (plain Python values) in one ``torch.save`` file."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    torch.save({"state_dict": model.state_dict(), "metadata": metadata}, str(path))


def load_image_net(path: str | Path, fuse: bool = False) -> ImageCompletionNet:
    """The model of a checkpoint, in eval mode, with ``.metadata``; ``fuse``: Conv+BN
    folded for deployment (:func:`~craniodrill.perception.image_net.fuse_for_inference`)."""
    from craniodrill.perception.image_net import fuse_for_inference

    checkpoint = torch.load(str(path), map_location="cpu", weights_only=True)
    metadata = checkpoint.get("metadata", {})
    if metadata.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not an image-net checkpoint ({CHECKPOINT_FORMAT})")
    # Checkpoints from before ``box_head`` existed carry the global box head.
    model = ImageCompletionNet(ImageNetConfig(**{"box_head": "global", **metadata["net_config"]}))
    model.load_state_dict(checkpoint["state_dict"])
    model.eval()
    model.metadata = metadata
    if fuse:
        fused = fuse_for_inference(model)
        fused.metadata = metadata
        return fused
    return model


def bar_calibration_pairs(
    model: ImageCompletionNet, dataset_dir: str | Path, split: str = "val", m: int = 32,
    groove_half_width_m: float = 0.15e-3, circle_radius_m: float = 4e-3,
) -> tuple[np.ndarray, np.ndarray]:
    """(readings, mask completions) at m bar patches round each frame's projected circle
    (``perception.bar_calibration``), through the deployed network."""
    from craniodrill.perception.bar_calibration import read_progress_bar, ring_samples_px
    from craniodrill.perception.image_net import fuse_for_inference, predict

    deployed = fuse_for_inference(model)
    index = read_index(dataset_dir)
    frames = [f for f in index["frames"] if f["split"] == split]
    if not frames:
        raise ValueError(f"{Path(dataset_dir) / 'index.json'}: no frame in split '{split}'")
    readings, completions = [], []
    for frame in frames:
        image, mask = load_frame(dataset_dir, frame, index.get("image_size"))
        drill, completion = confidence_maps(classify_mask(mask, frame["mask"]))
        circle = frame["circle_px"]
        samples = ring_samples_px(circle, m, groove_half_width_m * circle[2] / circle_radius_m)
        prediction = predict(deployed, image)
        reading, covered = read_progress_bar(
            prediction.completion_full, prediction.drill_full, samples
        )
        truth, truth_covered = read_progress_bar(
            completion.astype(np.float32) / 100.0, drill > 0, samples
        )
        keep = ~(covered | truth_covered)
        readings.append(reading[keep])
        completions.append(truth[keep])
    return np.concatenate(readings), np.concatenate(completions)


def calibrate_checkpoint(path: str | Path, dataset_dir: str | Path, split: str = "val") -> dict:
    """Fits the bar calibration on ``split`` and stores it in the checkpoint's metadata
    (``bar_calibration``, with the mean absolute error of the readings before and after)."""
    from craniodrill.perception.bar_calibration import (
        apply_bar_calibration,
        fit_bar_calibration,
    )

    model = load_image_net(path)
    readings, completions = bar_calibration_pairs(model, dataset_dir, split)
    table = fit_bar_calibration(readings, completions)
    calibrated = apply_bar_calibration(readings, table)
    table.update({
        "split": split,
        "dataset_hash": dataset_hash(dataset_dir),
        "n_pairs": int(len(readings)),
        "mae_before": float(np.mean(np.abs(readings - completions))),
        "mae_after": float(np.mean(np.abs(calibrated - completions))),
    })
    store_bar_calibration(path, table)
    return table


def store_bar_calibration(path: str | Path, table: dict) -> None:
    """Replaces the checkpoint's ``bar_calibration`` metadata by ``table``, in place."""
    checkpoint = torch.load(str(path), map_location="cpu", weights_only=True)
    save_checkpoint_atomic(checkpoint["state_dict"], path,
                           {**checkpoint["metadata"], "bar_calibration": table})


def save_checkpoint_atomic(state_dict: dict, path: str | Path, metadata: dict) -> None:
    """Rewrites a checkpoint through a temporary file (a reader never sees half a file)."""
    path = Path(path)
    temporary = path.with_suffix(path.suffix + ".tmp")
    torch.save({"state_dict": state_dict, "metadata": metadata}, str(temporary))
    temporary.replace(path)
