"""Metrics of the image network (paper Sec. III-A and Table I): MAPE, mAP and FPS.

* **MAPE** (percentage points), as in the issue-4 contract: per frame, the mean over ring
  pixels (distance to the projected circle ≤ ``ring_half_width_px``) that are not drill in
  the ground truth of |predicted − ground-truth completion| in percent, where the ground
  truth is the annotation's smoothed completion channel and the prediction is the
  network's map pasted back into the full frame through the box it was predicted for
  (the predicted box grown by ``crop_margin``, 10 % a side; 0 outside it, and 0
  everywhere when the objectness is below the score threshold); then the mean over
  frames. A frame without such pixels (the ring fully hidden) is left out. Most ring
  pixels of most frames are not drilled yet and easy (0 read as 0), so the report adds
  ``mape_drilled_ring``: the same over the ring pixels whose truth is above 0 only
  (original frames), the harder figure.
  Ring pixel positions follow the pinhole convention of Drake and OpenCV: pixel
  (col, row) sits at (col, row) in the coordinates of ``circle_px``.
* **mAP** (0…100): COCO-style AP of the single-class, one-box-per-frame detection, with
  the objectness probability as the score, averaged over IoU thresholds 0.50:0.05:0.95;
  each AP is COCO's 101-point interpolated precision over recall. Every frame contributes
  its one detection; a frame without a ground-truth box only adds a false positive.
* **FPS**: :func:`~craniodrill.perception.image_net.measure_fps` (2 torch threads, the
  deployed :func:`~craniodrill.perception.image_net.predict` with preprocessing and
  paste-back, Conv+BN folded).

The robustness test of Table I blurs the input with ``cv2.GaussianBlur`` (k×k kernel,
σ from k as OpenCV derives it) before inference: keys ``k3``, ``k5``, ``k7``.
"""

from pathlib import Path

import cv2
import numpy as np

from craniodrill.perception.annotation import (
    AnnotationConfig,
    annotate_mask,
    load_frame,
    read_index,
)

COCO_IOU_THRESHOLDS = np.linspace(0.5, 0.95, 10)
COCO_RECALL_POINTS = np.linspace(0.0, 1.0, 101)


def ring_mask(
    frame_size: tuple[int, int], circle_px: tuple[float, float, float], half_width_px: float
) -> np.ndarray:
    """H×W bool: pixels within ``half_width_px`` of the circle (cx, cy, r) in pixels."""
    width, height = frame_size
    cx, cy, radius = circle_px
    cols = np.arange(width, dtype=np.float64) - cx
    rows = np.arange(height, dtype=np.float64)[:, None] - cy
    return np.abs(np.hypot(cols, rows) - radius) <= half_width_px


def frame_mape(
    predicted_percent: np.ndarray,
    true_percent: np.ndarray,
    true_drill: np.ndarray,
    ring: np.ndarray,
) -> float | None:
    """One frame's MAPE (percentage points) over ring pixels not drill; None: no pixel."""
    pixels = ring & ~np.asarray(true_drill, dtype=bool)
    if not pixels.any():
        return None
    return float(np.mean(np.abs(predicted_percent[pixels] - true_percent[pixels])))


def mean_mape(per_frame: list[float | None]) -> float | None:
    """Mean over the frames that have ring pixels; None if none has."""
    values = [v for v in per_frame if v is not None]
    return float(np.mean(values)) if values else None


def box_iou(a: np.ndarray | tuple, b: np.ndarray | tuple) -> float:
    """IoU of two (x1, y1, x2, y2) boxes."""
    ax1, ay1, ax2, ay2 = (float(v) for v in a)
    bx1, by1, bx2, by2 = (float(v) for v in b)
    inter = max(0.0, min(ax2, bx2) - max(ax1, bx1)) * max(0.0, min(ay2, by2) - max(ay1, by1))
    union = (ax2 - ax1) * (ay2 - ay1) + (bx2 - bx1) * (by2 - by1) - inter
    return inter / union if union > 0 else 0.0


def average_precision(scores: np.ndarray, true_positive: np.ndarray, n_positives: int) -> float:
    """COCO's 101-point interpolated AP (0…1) of ranked detections."""
    if n_positives == 0:
        return float("nan")
    order = np.argsort(-np.asarray(scores, dtype=np.float64), kind="mergesort")
    tp = np.asarray(true_positive, dtype=bool)[order]
    tp_cum = np.cumsum(tp)
    fp_cum = np.cumsum(~tp)
    recall = tp_cum / n_positives
    precision = tp_cum / np.maximum(tp_cum + fp_cum, np.finfo(np.float64).eps)
    envelope = np.maximum.accumulate(precision[::-1])[::-1]  # precision made monotone
    index = np.searchsorted(recall, COCO_RECALL_POINTS, side="left")
    sampled = np.where(index < len(envelope), envelope[np.minimum(index, len(envelope) - 1)], 0)
    return float(np.mean(sampled))


def detection_map(
    predicted_boxes: list,
    scores: list[float],
    true_boxes: list,
    iou_thresholds: np.ndarray = COCO_IOU_THRESHOLDS,
) -> dict[str, float | None]:
    """COCO mAP (0…100) of one detection per frame; ``true_boxes[i]`` None: no object.

    Returns {"map": mean over thresholds, "ap50", "ap75", "per_threshold": [...]}; values
    are None when no frame has a ground-truth box.
    """
    n_positives = sum(box is not None for box in true_boxes)
    if n_positives == 0:
        return {"map": None, "ap50": None, "ap75": None, "per_threshold": None}
    ious = np.array(
        [
            box_iou(p, t) if (t is not None and p is not None) else -1.0
            for p, t in zip(predicted_boxes, true_boxes, strict=True)
        ]
    )
    aps = [
        100.0 * average_precision(np.asarray(scores), ious >= threshold, n_positives)
        for threshold in iou_thresholds
    ]
    lookup = {round(float(t), 2): ap for t, ap in zip(iou_thresholds, aps, strict=True)}
    return {
        "map": float(np.mean(aps)),
        "ap50": lookup.get(0.5),
        "ap75": lookup.get(0.75),
        "per_threshold": aps,
    }


# Bins of the true box's area (px^2, 640 x 480 frames) for ``box_breakdown``: the first
# seconds of a cut (a short arc), partly cut rings, and rings cut all round.
BOX_AREA_BINS = (0.0, 20_000.0, 100_000.0, float("inf"))


def box_breakdown(
    predicted_boxes: list,
    true_boxes: list,
    crops: list,
    area_bins: tuple[float, ...] = BOX_AREA_BINS,
) -> list[dict]:
    """Where the detection loses: per bin of the true box's area (px^2), the number of
    true boxes, their median IoU, the share read at IoU ≥ 0.5 and ≥ 0.95, and the share
    that reach outside the map's crop by more than a pixel (the map cannot have seen
    those parts; ``crops[i]`` None: no crop). Frames without a true box are left out;
    a frame without a predicted box counts as IoU 0."""
    rows = []
    for predicted, truth, crop in zip(predicted_boxes, true_boxes, crops, strict=True):
        if truth is None:
            continue
        truth = np.asarray(truth, dtype=np.float64)
        iou = box_iou(predicted, truth) if predicted is not None else 0.0
        outside = crop is None or bool(
            np.any(truth[:2] < np.asarray(crop[:2], dtype=np.float64) - 1.0)
            or np.any(truth[2:] > np.asarray(crop[2:], dtype=np.float64) + 1.0)
        )
        rows.append(((truth[2] - truth[0]) * (truth[3] - truth[1]), iou, outside))
    table = np.array(rows, dtype=np.float64).reshape(-1, 3)
    breakdown = []
    for low, high in zip(area_bins[:-1], area_bins[1:], strict=True):
        in_bin = table[(table[:, 0] >= low) & (table[:, 0] < high)]
        n = len(in_bin)
        breakdown.append({
            "area_px2": [low, high if np.isfinite(high) else None],
            "n": n,
            "median_iou": float(np.median(in_bin[:, 1])) if n else None,
            "iou_at_least_0.5": float(np.mean(in_bin[:, 1] >= 0.5)) if n else None,
            "iou_at_least_0.95": float(np.mean(in_bin[:, 1] >= 0.95)) if n else None,
            "outside_crop": float(np.mean(in_bin[:, 2])) if n else None,
        })
    return breakdown


def blur(rgb_uint8: np.ndarray, kernel: int) -> np.ndarray:
    """The robustness test's input: k×k Gaussian blur (k = 0: the original)."""
    if kernel == 0:
        return rgb_uint8
    return cv2.GaussianBlur(rgb_uint8, (kernel, kernel), 0)


def blur_key(kernel: int) -> str:
    return "original" if kernel == 0 else f"k{kernel}"


def evaluate(
    model,
    dataset_dir: str | Path,
    split: str = "test",
    blur_kernels: tuple[int, ...] = (0, 3, 5, 7),
    annotation_config: AnnotationConfig | None = None,
    fps_repeats: int = 50,
    fps_threads: int = 2,
    max_frames: int | None = None,
    progress: bool = False,
) -> dict:
    """MAPE per blur level, mAP and FPS of ``model`` on a dataset split.

    Returns {"mape": {"original", "k3", ...}, "map", "ap50", "ap75", "boxes_by_area"
    (:func:`box_breakdown`), "fps", "ms_per_frame", "n_frames"}. ``annotation_config``
    defaults to the one stored with the model; FPS is measured on ``fps_threads`` torch
    threads (the issue's budget: 2).
    """
    from craniodrill.perception.image_net import (
        assemble_prediction,
        fuse_for_inference,
        infer,
        measure_fps,
    )

    index = read_index(dataset_dir)
    frames = [f for f in index["frames"] if f["split"] == split][:max_frames]
    if not frames:
        raise ValueError(f"{Path(dataset_dir) / 'index.json'}: no frame in split '{split}'")
    if annotation_config is None:
        stored = getattr(model, "metadata", {}).get("annotation_config")
        annotation_config = AnnotationConfig(**stored) if stored else AnnotationConfig()
    deployed = fuse_for_inference(model)
    threshold = model.config.score_threshold
    kernels = tuple(dict.fromkeys((0, *blur_kernels)))
    per_frame: dict[int, list[float | None]] = {k: [] for k in kernels}
    per_frame_drilled: list[float | None] = []  # ring pixels drilled in the truth only
    boxes, scores, true_boxes, crops, images = [], [], [], [], []
    iterator = frames
    if progress:
        from tqdm import tqdm

        iterator = tqdm(frames, desc=f"evaluate {split}")
    for frame in iterator:
        image, mask = load_frame(dataset_dir, frame, index.get("image_size"))
        truth = annotate_mask(mask, annotation_config, source=frame["mask"])
        size = (image.shape[1], image.shape[0])
        ring = ring_mask(size, frame["circle_px"], frame["ring_half_width_px"])
        drill = truth.drill > 0
        for kernel in kernels:
            inference = infer(deployed, blur(image, kernel))
            prediction = assemble_prediction(inference, size, threshold)
            per_frame[kernel].append(
                frame_mape(100.0 * prediction.completion_full, truth.completion, drill, ring)
            )
            if kernel == 0:  # mAP on the original frames, every detection ranked by score
                per_frame_drilled.append(frame_mape(
                    100.0 * prediction.completion_full, truth.completion, drill,
                    ring & (truth.completion > 0),
                ))
                boxes.append(inference.box_px)
                scores.append(inference.score)
                true_boxes.append(truth.box)
                crops.append(inference.crop_px)
        if len(images) < 8:
            images.append(image)
    detection = detection_map(boxes, scores, true_boxes)
    timing = measure_fps(deployed, images, threads=fps_threads, repeats=fps_repeats)
    return {
        "mape": {blur_key(k): mean_mape(per_frame[k]) for k in kernels if k in blur_kernels},
        "mape_drilled_ring": mean_mape(per_frame_drilled),
        "map": detection["map"],
        "ap50": detection["ap50"],
        "ap75": detection["ap75"],
        "boxes_by_area": box_breakdown(boxes, true_boxes, crops),
        "fps": timing["fps"],
        "ms_per_frame": timing["median_ms"],
        "n_frames": len(frames),
    }
