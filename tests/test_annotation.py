"""Annotation pipeline, paste-back, MAPE and mAP on hand-made cases with known answers."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from craniodrill.perception.annotation import (
    CLASS_COLOURS,
    CLASS_COMPLETION_PERCENT,
    AnnotationConfig,
    MaskError,
    annotate_file,
    annotate_mask,
    box_from_completion,
    classify_mask,
    crop_box,
    gaussian_kernel_size,
    load_frame,
    mask_from_completion,
    paste_box,
    read_index,
    smooth_completion,
)
from craniodrill.perception.image_metrics import (
    average_precision,
    box_breakdown,
    box_iou,
    detection_map,
    frame_mape,
    mean_mape,
    ring_mask,
)

NO_SMOOTHING = AnnotationConfig(gaussian_sigma_px=0.0)


def write_rgb(path: Path, rgb: np.ndarray) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    return path


def hand_made_mask() -> np.ndarray:
    """20×20: 50 % at cols 4…11, rows 5…9; drill at cols 14…16, rows 2…4; a drill pixel
    inside the 50 % patch at (x=6, y=7)."""
    mask = np.zeros((20, 20, 3), np.uint8)
    mask[5:10, 4:12] = CLASS_COLOURS["drilled_50"]
    mask[2:5, 14:17] = CLASS_COLOURS["drill"]
    mask[7, 6] = CLASS_COLOURS["drill"]
    return mask


def test_colour_table_is_the_contract():
    assert CLASS_COLOURS == {
        "drill": (255, 0, 0),
        "drilled_0": (0, 0, 0),
        "drilled_25": (0, 0, 255),
        "drilled_50": (0, 255, 0),
        "drilled_75": (255, 255, 0),
        "drilled_100": (255, 255, 255),
    }
    assert list(CLASS_COMPLETION_PERCENT.values()) == [None, 0, 25, 50, 75, 100]


def test_hand_made_mask_gives_exact_maps_box_and_target():
    annotation = annotate_mask(hand_made_mask(), NO_SMOOTHING)
    expected_drill = np.zeros((20, 20), np.uint8)
    expected_drill[2:5, 14:17] = 255
    expected_drill[7, 6] = 255
    np.testing.assert_array_equal(annotation.drill, expected_drill)
    expected_completion = np.zeros((20, 20), np.uint8)
    expected_completion[5:10, 4:12] = 50
    expected_completion[7, 6] = 0  # the drill is removed from the completion map
    np.testing.assert_array_equal(annotation.completion_raw, expected_completion)
    np.testing.assert_array_equal(annotation.completion, expected_completion)
    assert annotation.box == (4, 5, 12, 10)  # (min col, min row, max col + 1, max row + 1)
    assert annotation.target.shape == (128, 128, 2)
    assert annotation.target.dtype == np.float32
    # The box's completion, 8×5 px, stretched to 128×128 (cv2.resize of the crop).
    expected = cv2.resize(
        expected_completion[5:10, 4:12].astype(np.float32), (128, 128), cv2.INTER_LINEAR
    )
    np.testing.assert_allclose(annotation.target[..., 0], expected, atol=1e-4)
    # The constant part of the region (right of the drill pixel) stays exactly 50.
    np.testing.assert_allclose(annotation.target[:, 64:, 0], 50.0, atol=1e-4)
    assert annotation.target[..., 1].max() > 200.0  # the drill pixel at (6, 7), 16× stretched
    assert annotation.target[:, 64:, 1].max() == 0.0


def test_constant_region_resizes_to_a_constant_map():
    mask = np.zeros((40, 60, 3), np.uint8)
    mask[10:30, 5:55] = CLASS_COLOURS["drilled_75"]
    annotation = annotate_mask(mask, NO_SMOOTHING)
    assert annotation.box == (5, 10, 55, 30)
    np.testing.assert_array_equal(annotation.target[..., 0], np.full((128, 128), 75.0))
    np.testing.assert_array_equal(annotation.target[..., 1], np.zeros((128, 128)))


def test_smoothing_is_the_documented_gaussian_and_the_box_follows_it():
    config = AnnotationConfig(gaussian_sigma_px=2.0)
    assert gaussian_kernel_size(config) == 13  # 2 ceil(3 sigma) + 1
    assert gaussian_kernel_size(AnnotationConfig(gaussian_sigma_px=2.0, gaussian_kernel_px=5)) == 5
    with pytest.raises(ValueError, match="odd"):
        gaussian_kernel_size(AnnotationConfig(gaussian_kernel_px=4))
    mask = np.zeros((40, 40, 3), np.uint8)
    mask[15:25, 12:20] = CLASS_COLOURS["drilled_100"]
    annotation = annotate_mask(mask, config)
    raw = annotation.completion_raw.astype(np.float32)
    np.testing.assert_allclose(
        annotation.completion, cv2.GaussianBlur(raw, (13, 13), 2.0), atol=1e-5
    )
    # Smoothing spreads completion: the box grows, the centre keeps near 100.
    x1, y1, x2, y2 = annotation.box
    assert x1 < 12 and y1 < 15 and x2 > 20 and y2 > 25
    assert x1 >= 12 - 6 and x2 <= 20 + 6  # not beyond the kernel's half width
    above = np.argwhere(annotation.completion >= 0.5)
    assert (x1, y1, x2, y2) == (
        above[:, 1].min(),
        above[:, 0].min(),
        above[:, 1].max() + 1,
        above[:, 0].max() + 1,
    )
    # Separable kernel: at (x=16, y=20) the patch covers offsets -4…3 (x) and -5…4 (y).
    kernel = cv2.getGaussianKernel(13, 2.0)[:, 0]  # offsets -6…6
    expected = 100.0 * kernel[6 - 4 : 6 + 4].sum() * kernel[6 - 5 : 6 + 5].sum()
    assert annotation.completion[20, 16] == pytest.approx(expected, abs=1e-3)


def test_empty_mask_has_no_box_and_a_zero_target():
    mask = np.zeros((30, 30, 3), np.uint8)
    mask[0:5, 0:5] = CLASS_COLOURS["drill"]  # a visible drill, nothing drilled yet
    annotation = annotate_mask(mask)
    assert annotation.box is None
    assert not annotation.target.any()
    assert box_from_completion(np.zeros((5, 5), np.float32)) is None


def test_unknown_colour_names_the_file_pixel_and_colour(tmp_path):
    mask = hand_made_mask()
    mask[7, 3] = (1, 2, 3)
    mask[12, 15] = (9, 9, 9)
    path = write_rgb(tmp_path / "masks" / "t0001_f0002.png", mask)
    with pytest.raises(MaskError) as error:
        annotate_file(path)
    message = str(error.value)
    assert str(path) in message
    assert "(x=3, y=7)" in message
    assert "RGB(1, 2, 3)" in message
    assert "2 such pixels" in message
    assert isinstance(error.value, ValueError)


def test_mask_of_another_size_than_its_image_names_the_file(tmp_path):
    image = write_rgb(tmp_path / "frames" / "a.png", np.zeros((20, 30, 3), np.uint8))
    mask = write_rgb(tmp_path / "masks" / "a.png", np.zeros((20, 20, 3), np.uint8))
    frame = {"image": "frames/a.png", "mask": "masks/a.png"}
    with pytest.raises(MaskError, match=str(mask)) as error:
        load_frame(tmp_path, frame)
    assert "20×20" in str(error.value) and "30×20" in str(error.value)
    with pytest.raises(MaskError, match=str(image)):
        load_frame(tmp_path, frame, image_size=(640, 480))
    with pytest.raises(MaskError, match="missing"):
        annotate_file(tmp_path / "masks" / "nothing.png")


def test_png_round_trip_keeps_rgb_order(tmp_path):
    mask = np.zeros((4, 4, 3), np.uint8)
    mask[1, 1] = CLASS_COLOURS["drilled_25"]  # blue: (0, 0, 255) in RGB
    mask[2, 2] = CLASS_COLOURS["drill"]  # red
    annotation = annotate_file(write_rgb(tmp_path / "m.png", mask), (4, 4), NO_SMOOTHING)
    assert annotation.completion_raw[1, 1] == 25 and annotation.drill[2, 2] == 255


def test_mask_from_completion_rounds_to_the_nearest_quarter():
    completion = np.array([[0.0, 0.124, 0.125, 0.374, 0.375, 0.624, 0.625, 0.874, 0.875, 1.0]])
    drill = np.zeros_like(completion, bool)
    drill[0, -1] = True
    classes = classify_mask(mask_from_completion(completion, drill))
    names = [
        "drilled_0", "drilled_0", "drilled_25", "drilled_25", "drilled_50",
        "drilled_50", "drilled_75", "drilled_75", "drilled_100", "drill",
    ]  # fmt: skip
    assert [list(CLASS_COLOURS)[c] for c in classes[0]] == names


def test_crop_box_is_crop_then_resize_and_paste_box_inverts_it():
    rng = np.random.default_rng(0)
    frame = rng.random((200, 300)).astype(np.float32)
    for box in [(10, 20, 138, 148), (5, 7, 152, 190), (100, 100, 140, 130)]:
        x1, y1, x2, y2 = box
        expected = cv2.resize(frame[y1:y2, x1:x2], (128, 128), interpolation=cv2.INTER_LINEAR)
        np.testing.assert_allclose(crop_box(frame, box), expected, atol=1e-6)
    # A 128 px box: crop and paste are exact inverses inside, 0 outside.
    box = (10, 20, 138, 148)
    pasted = paste_box(crop_box(frame, box), box, (300, 200))
    np.testing.assert_array_equal(pasted[20:148, 10:138], frame[20:148, 10:138])
    assert not pasted[:20].any() and not pasted[148:].any() and not pasted[:, 138:].any()
    square = rng.random((128, 128)).astype(np.float32)
    np.testing.assert_array_equal(crop_box(paste_box(square, box, (300, 200)), box), square)
    # Any box: a smooth map survives paste → crop to within interpolation error.
    u, v = np.meshgrid(np.linspace(0, 1, 128), np.linspace(0, 1, 128))
    smooth = (np.sin(3 * u) * np.cos(2 * v)).astype(np.float32)
    box = (31.3, 12.8, 250.6, 171.1)
    round_trip = crop_box(paste_box(smooth, box, (300, 200)), box)
    np.testing.assert_allclose(round_trip[2:-2, 2:-2], smooth[2:-2, 2:-2], atol=0.01)  # edges: 0s
    # The whole-pixel fast path (cv2.resize) samples like the general path (cv2.warpAffine).
    fast = paste_box(smooth, (31, 12, 250, 171), (300, 200))
    general = paste_box(smooth, (31, 12, 250, 171 + 1e-9), (300, 200))
    np.testing.assert_allclose(fast, general, atol=2e-3)  # warpAffine: 1/32 px coordinates
    two_channels = paste_box(np.stack([smooth, 1 - smooth], -1), (31, 12, 250, 171), (300, 200))
    np.testing.assert_array_equal(two_channels[..., 0], fast)
    # Paste-back covers exactly the pixels whose centres lie in the box.
    ones = paste_box(np.ones((128, 128), np.float32), (2.4, 3.6, 7.5, 9.5), (12, 12))
    assert ones.sum() == 5 * 5 and ones[4:9, 2:7].all()  # centres: cols 2…6, rows 4…8


def test_read_index_checks_keys_and_colour_table(tmp_path):
    (tmp_path / "index.json").write_text(json.dumps({"image_size": [4, 4], "frames": [{}]}))
    with pytest.raises(KeyError, match=r"frames\[0\] has no key 'image'"):
        read_index(tmp_path)
    frame = {
        "image": "f.png", "mask": "m.png", "trial": 0, "split": "train",
        "circle_px": [2, 2, 1], "ring_half_width_px": 1,
    }  # fmt: skip
    index = {"image_size": [4, 4], "frames": [frame], "colour_table": {"drill": [0, 0, 1]}}
    (tmp_path / "index.json").write_text(json.dumps(index))
    with pytest.raises(MaskError, match="colour_table"):
        read_index(tmp_path)
    with pytest.raises(FileNotFoundError, match="index.json"):
        read_index(tmp_path / "nowhere")


def test_smooth_completion_without_sigma_is_the_identity():
    raw = np.arange(25, dtype=np.uint8).reshape(5, 5)
    np.testing.assert_array_equal(smooth_completion(raw, NO_SMOOTHING), raw)


# -- metrics ------------------------------------------------------------------------------
def test_ring_mask_is_the_band_around_the_circle():
    ring = ring_mask((21, 21), (10.0, 10.0, 6.0), 1.0)
    assert ring[10, 16] and ring[10, 4] and ring[4, 10] and ring[10, 17]  # distance 6, 7
    assert not ring[10, 10] and not ring[10, 18]  # centre; distance 8
    rows, cols = np.nonzero(ring)
    assert np.all(np.abs(np.hypot(cols - 10, rows - 10) - 6.0) <= 1.0)


def test_mape_counts_ring_pixels_that_are_not_drill():
    truth = np.zeros((10, 10), np.float32)
    truth[:, :5] = 50.0
    ring = np.zeros((10, 10), bool)
    ring[4:6, :] = True  # 20 ring pixels
    drill = np.zeros((10, 10), bool)
    drill[4:6, 8:] = True  # 4 of them under the drill
    assert frame_mape(truth.copy(), truth, drill, ring) == 0.0  # perfect prediction
    predicted = np.full((10, 10), 50.0, np.float32)  # right on the left half, 50 pp off right
    # 16 counted pixels: 10 on the left (error 0), 6 on the right (error 50).
    assert frame_mape(predicted, truth, drill, ring) == pytest.approx(50.0 * 6 / 16)
    assert frame_mape(predicted, truth, ring, ring) is None  # every ring pixel under the drill
    assert mean_mape([10.0, None, 20.0]) == pytest.approx(15.0)
    assert mean_mape([None]) is None


def test_box_iou_and_ap_of_hand_made_detections():
    assert box_iou((0, 0, 10, 10), (0, 0, 10, 10)) == 1.0
    assert box_iou((0, 0, 10, 10), (5, 0, 15, 10)) == pytest.approx(50 / 150)
    assert box_iou((0, 0, 1, 1), (2, 2, 3, 3)) == 0.0
    # Ranked TP, FP, TP with 2 positives: precision 1, 1/2, 2/3 at recall 1/2, 1/2, 1.
    ap = average_precision(np.array([0.9, 0.8, 0.7]), np.array([True, False, True]), 2)
    assert ap == pytest.approx((51 * 1.0 + 50 * 2 / 3) / 101)
    assert np.isnan(average_precision(np.array([0.5]), np.array([False]), 0))


def test_perfect_detection_is_map_100_even_with_negative_frames():
    truth = [(10, 10, 50, 60), None, (0, 5, 30, 40)]
    predicted = [np.array(b, float) if b is not None else np.array([1.0, 1, 5, 5]) for b in truth]
    result = detection_map(predicted, [0.9, 0.1, 0.8], truth)
    assert result["map"] == pytest.approx(100.0)
    # The same detections with the negative frame ranked first: a false positive on top.
    ranked_badly = detection_map(predicted, [0.9, 0.95, 0.8], truth)
    assert ranked_badly["map"] == pytest.approx(100.0 * 2 / 3)  # precision 0, 1/2, 2/3
    assert detection_map(predicted, [0.9, 0.1, 0.8], [None, None, None])["map"] is None


def test_box_breakdown_bins_true_boxes_by_area_and_flags_crops_that_miss_them():
    small = (0.0, 0.0, 100.0, 100.0)  # 10,000 px^2: the first bin
    arc = (0.0, 0.0, 200.0, 250.0)  # 50,000 px^2
    ring = (0.0, 0.0, 400.0, 400.0)  # 160,000 px^2
    predicted = [
        np.array([0.0, 0.0, 100.0, 62.0]),  # IoU 0.62, inside its crop
        None,  # no box: IoU 0; no crop: outside
        np.array([0.0, 0.0, 200.0, 250.0]),  # exact
        np.array([0.0, 0.0, 400.0, 380.0]),  # IoU 0.95
        np.array([0.0, 0.0, 10.0, 10.0]),  # a frame without a true box: left out
    ]
    truth = [small, small, arc, ring, None]
    crops = [(0, 0, 120, 120), None, (0, 0, 150, 260), (0, 0, 400.5, 401), (0, 0, 20, 20)]
    bins = box_breakdown(predicted, truth, crops)
    assert [b["area_px2"] for b in bins] == [[0.0, 20_000.0], [20_000.0, 100_000.0],
                                            [100_000.0, None]]
    assert [b["n"] for b in bins] == [2, 1, 1]
    assert bins[0]["median_iou"] == pytest.approx(0.31)
    assert bins[0]["iou_at_least_0.5"] == 0.5 and bins[0]["iou_at_least_0.95"] == 0.0
    assert bins[0]["outside_crop"] == 0.5
    assert bins[1]["median_iou"] == pytest.approx(1.0)
    assert bins[1]["outside_crop"] == 1.0  # its crop ends 50 px short of the true box
    assert bins[2]["iou_at_least_0.95"] == 1.0  # 0.95 exactly counts
    assert bins[2]["outside_crop"] == 0.0  # within a pixel
    empty = box_breakdown([None], [None], [None])
    assert [b["n"] for b in empty] == [0, 0, 0] and empty[0]["median_iou"] is None


def test_box_at_iou_062_counts_for_thresholds_050_to_060_only():
    truth = (0.0, 0.0, 100.0, 100.0)
    shifted = np.array([0.0, 0.0, 100.0, 62.0])  # IoU 0.62
    assert box_iou(shifted, truth) == pytest.approx(0.62)
    result = detection_map([shifted], [0.7], [truth])
    assert result["per_threshold"] == pytest.approx([100.0] * 3 + [0.0] * 7)
    assert result["map"] == pytest.approx(30.0)
    assert result["ap50"] == 100.0 and result["ap75"] == 0.0
