"""The paper's annotation pipeline (Sec. III-A, Fig. 3): 6-class RGB mask → two maps.

The colour table below is the contract between the simulated camera (which renders
ground-truth masks with it), labelling tools (the lab exports PNG masks in these colours)
and this pipeline:

=============  ===============  ====================================================
class          RGB              meaning
=============  ===============  ====================================================
drill          (255, 0, 0)      bit and shaft, whatever lies below (occluder)
drilled_0      (0, 0, 0)        background: untouched shell, anything off the groove
drilled_25     (0, 0, 255)      completion rounded to 25 %
drilled_50     (0, 255, 0)      completion rounded to 50 %
drilled_75     (255, 255, 0)    completion rounded to 75 %
drilled_100    (255, 255, 255)  completion rounded to 100 % (cut through)
=============  ===============  ====================================================

A completion c in [0, 1] belongs to the nearest quarter (c < 0.125 → 0 %, < 0.375 → 25 %,
< 0.625 → 50 %, < 0.875 → 75 %, else 100 %); :func:`mask_from_completion` renders it.

Pipeline (:func:`annotate_mask`), exactly as the paper's Fig. 3 (b)→(g):

1. classify every pixel by its exact colour (an unknown colour is an error that names the
   file, the first such pixel (x, y) and its colour: anti-aliased label exports fail here);
2. drill confidence map: 255 on drill pixels, 0 elsewhere; completion map: the class
   percentage 0…100, 0 on drill pixels (the drill is removed from the map);
3. Gaussian smoothing of the completion map (``AnnotationConfig.gaussian_sigma_px``,
   kernel ``gaussian_kernel_px``), float32 0…100;
4. bounding box of the smoothed map's non-zero pixels; "non-zero" means at least
   ``box_threshold_percent`` (0.5: the pixel is non-zero on the paper's 8-bit 0…100
   grayscale after rounding, and the Gaussian's far tails do not grow the box);
5. both channels cropped to the box and resized to 128×128 → the 128×128×2 target
   (channel 0 completion 0…100, channel 1 drill confidence 0…255).

Boxes are ``(x1, y1, x2, y2)`` in continuous pixel coordinates: pixel (col, row) covers
[col, col+1) × [row, row+1), so a box from pixels has ``x1 = min col``, ``x2 = max col + 1``
(width ``x2 - x1``), and normalising by (W, H) maps the frame to [0, 1]. Resampling
(:func:`crop_box`, :func:`paste_box`) uses bilinear interpolation with pixel centres at
+0.5 (OpenCV's ``resize`` / torch's ``align_corners=False`` convention), so for an integer
box ``crop_box`` equals ``cv2.resize`` of the cropped array.

An empty mask (no pixel drilled, e.g. before the first cut or with the groove hidden under
the drill) has no box: ``Annotation.box`` is ``None`` and the target is all zeros; for
training such a frame only teaches box objectness 0 (no box or map loss), and for mAP it
is a negative frame.
"""

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

# Class → exact RGB colour of the mask PNG, and completion in percent (None: the drill).
CLASS_COLOURS: dict[str, tuple[int, int, int]] = {
    "drill": (255, 0, 0),
    "drilled_0": (0, 0, 0),  # background: untouched shell, or anything off the groove
    "drilled_25": (0, 0, 255),
    "drilled_50": (0, 255, 0),
    "drilled_75": (255, 255, 0),
    "drilled_100": (255, 255, 255),
}
CLASS_COMPLETION_PERCENT: dict[str, int | None] = {
    "drill": None,
    "drilled_0": 0,
    "drilled_25": 25,
    "drilled_50": 50,
    "drilled_75": 75,
    "drilled_100": 100,
}

CLASS_NAMES: tuple[str, ...] = tuple(CLASS_COLOURS)
DRILL_CLASS = CLASS_NAMES.index("drill")
DRILL_CONFIDENCE = 255  # drill map value on drill pixels (paper: full confidence)
MAP_SIZE = 128  # px, side of the completion-estimation branch's output

Box = tuple[float, float, float, float]  # (x1, y1, x2, y2), continuous pixel coordinates


@dataclass
class AnnotationConfig:
    gaussian_sigma_px: float = 3.0  # px, std of the completion-map smoothing (0: none)
    gaussian_kernel_px: int = 0  # px, odd kernel side; 0: 2 * ceil(3 sigma) + 1
    box_threshold_percent: float = 0.5  # percent, smoothed completion counted as non-zero
    map_size: int = MAP_SIZE  # px, side of the cropped target maps


@dataclass
class Annotation:
    """One frame's ground truth (paper Fig. 3 (c)-(g))."""

    drill: np.ndarray  # H×W uint8, 255 on drill pixels, 0 elsewhere
    completion_raw: np.ndarray  # H×W uint8, class percentage 0…100 before smoothing
    completion: np.ndarray  # H×W float32, smoothed completion 0…100
    box: tuple[int, int, int, int] | None  # box of the non-zero smoothed completion
    target: np.ndarray  # S×S×2 float32: completion 0…100, drill 0…255 (zeros if no box)


class MaskError(ValueError):
    """A mask that the pipeline cannot read; the message names the file."""


def gaussian_kernel_size(config: AnnotationConfig) -> int:
    """The odd kernel side used for the smoothing (0 when smoothing is off)."""
    if config.gaussian_sigma_px <= 0.0:
        return 0
    if config.gaussian_kernel_px:
        if config.gaussian_kernel_px % 2 == 0:
            raise ValueError(f"gaussian_kernel_px = {config.gaussian_kernel_px} must be odd")
        return config.gaussian_kernel_px
    return 2 * math.ceil(3.0 * config.gaussian_sigma_px) + 1


def classify_mask(mask_rgb: np.ndarray, source: str = "<array>") -> np.ndarray:
    """Class index (into CLASS_NAMES) of every pixel of an H×W×3 uint8 RGB mask."""
    if mask_rgb.ndim != 3 or mask_rgb.shape[2] != 3:
        raise MaskError(f"{source}: mask must be H×W×3 RGB, got shape {mask_rgb.shape}")
    rgb = mask_rgb.astype(np.int32)
    code = (rgb[..., 0] << 16) | (rgb[..., 1] << 8) | rgb[..., 2]
    classes = np.full(code.shape, -1, dtype=np.int8)
    for index, (r, g, b) in enumerate(CLASS_COLOURS.values()):
        classes[code == ((r << 16) | (g << 8) | b)] = index
    unknown = classes < 0
    if unknown.any():
        row, col = np.argwhere(unknown)[0]
        colour = tuple(int(v) for v in mask_rgb[row, col])
        raise MaskError(
            f"{source}: pixel (x={col}, y={row}) has colour RGB{colour}, not in the colour "
            f"table ({int(unknown.sum())} such pixels; table: {CLASS_COLOURS})"
        )
    return classes


def confidence_maps(classes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drill map (uint8, 255 = drill) and raw completion map (uint8, 0…100) of a class map."""
    percent = np.array(
        [p if p is not None else 0 for p in CLASS_COMPLETION_PERCENT.values()], dtype=np.uint8
    )
    drill = np.where(classes == DRILL_CLASS, DRILL_CONFIDENCE, 0).astype(np.uint8)
    return drill, percent[classes]


def smooth_completion(completion_raw: np.ndarray, config: AnnotationConfig) -> np.ndarray:
    """The Gaussian-smoothed completion map, float32 0…100 (paper Fig. 3 (e))."""
    completion = completion_raw.astype(np.float32)
    kernel = gaussian_kernel_size(config)
    if kernel == 0:
        return completion
    return cv2.GaussianBlur(
        completion, (kernel, kernel), config.gaussian_sigma_px, borderType=cv2.BORDER_REFLECT_101
    )


def box_from_completion(
    completion: np.ndarray, threshold_percent: float = 0.5
) -> tuple[int, int, int, int] | None:
    """(min col, min row, max col + 1, max row + 1) of pixels ≥ threshold; None if none."""
    nonzero = completion >= threshold_percent
    cols = np.flatnonzero(nonzero.any(axis=0))
    if cols.size == 0:
        return None
    rows = np.flatnonzero(nonzero.any(axis=1))
    return int(cols[0]), int(rows[0]), int(cols[-1]) + 1, int(rows[-1]) + 1


def crop_box(array: np.ndarray, box: Box, size: int = MAP_SIZE) -> np.ndarray:
    """Crop an H×W(×C) array to a (float) box and resize it to size×size, bilinearly.

    Samples outside the box's covering pixels repeat the edge (as cv2.resize of the crop
    does); for an integer box the result equals ``cv2.resize(array[y1:y2, x1:x2])``.
    """
    height, width = array.shape[:2]
    x1, y1, x2, y2 = (float(v) for v in box)
    if not (x2 > x1 and y2 > y1):
        raise ValueError(f"empty box {box}")
    ix1 = min(max(math.floor(x1), 0), width - 1)
    iy1 = min(max(math.floor(y1), 0), height - 1)
    ix2 = max(min(math.ceil(x2), width), ix1 + 1)
    iy2 = max(min(math.ceil(y2), height), iy1 + 1)
    sub = np.ascontiguousarray(array[iy1:iy2, ix1:ix2])
    scale_x, scale_y = (x2 - x1) / size, (y2 - y1) / size
    # dst pixel centre (u + 0.5) ↦ src x1 + (u + 0.5) scale_x, in sub's half-pixel coordinates.
    dst_to_src = np.array(
        [
            [scale_x, 0.0, x1 - ix1 + 0.5 * scale_x - 0.5],
            [0.0, scale_y, y1 - iy1 + 0.5 * scale_y - 0.5],
        ]
    )
    return cv2.warpAffine(
        sub,
        dst_to_src,
        (size, size),
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_REPLICATE,
    )


def paste_box(square: np.ndarray, box: Box, frame_size: tuple[int, int]) -> np.ndarray:
    """Inverse of :func:`crop_box`: a size×size(×C) map back into a (W, H) frame via a box.

    Pixels whose centres lie in the box are sampled bilinearly from the map; the rest are 0.
    An integer box inside the frame takes the fast path (``cv2.resize``, the same sampling).
    """
    width, height = frame_size
    size_y, size_x = square.shape[:2]
    x1, y1, x2, y2 = (float(v) for v in box)
    frame = np.zeros((height, width) + square.shape[2:], dtype=np.float32)
    if not (x2 > x1 and y2 > y1):
        return frame
    channels = [square] if square.ndim == 2 else [square[..., i] for i in range(square.shape[2])]
    channels = [np.ascontiguousarray(c, dtype=np.float32) for c in channels]
    if (
        all(v.is_integer() for v in (x1, y1, x2, y2))
        and x1 >= 0
        and y1 >= 0
        and (x2 <= width and y2 <= height)
    ):
        c0, r0, c1, r1 = int(x1), int(y1), int(x2), int(y2)
        resized = [
            cv2.resize(c, (c1 - c0, r1 - r0), interpolation=cv2.INTER_LINEAR) for c in channels
        ]
    else:
        # Columns c with x1 <= c + 0.5 < x2, clipped to the frame.
        c0, c1 = max(math.ceil(x1 - 0.5), 0), min(math.ceil(x2 - 0.5), width)
        r0, r1 = max(math.ceil(y1 - 0.5), 0), min(math.ceil(y2 - 0.5), height)
        if c1 <= c0 or r1 <= r0:
            return frame
        scale_x, scale_y = size_x / (x2 - x1), size_y / (y2 - y1)
        dst_to_src = np.array(
            [
                [scale_x, 0.0, (c0 + 0.5 - x1) * scale_x - 0.5],
                [0.0, scale_y, (r0 + 0.5 - y1) * scale_y - 0.5],
            ]
        )
        resized = [
            cv2.warpAffine(
                c,
                dst_to_src,
                (c1 - c0, r1 - r0),
                flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                borderMode=cv2.BORDER_REPLICATE,
            )
            for c in channels
        ]
    frame[r0:r1, c0:c1] = resized[0] if square.ndim == 2 else np.stack(resized, axis=-1)
    return frame


def annotate_maps(
    drill: np.ndarray, completion_raw: np.ndarray, config: AnnotationConfig | None = None
) -> Annotation:
    """Steps 3-5 of the pipeline from the two confidence maps."""
    config = config or AnnotationConfig()
    completion = smooth_completion(completion_raw, config)
    box = box_from_completion(completion, config.box_threshold_percent)
    size = config.map_size
    if box is None:
        target = np.zeros((size, size, 2), dtype=np.float32)
    else:
        target = np.stack(
            [crop_box(completion, box, size), crop_box(drill.astype(np.float32), box, size)],
            axis=-1,
        )
    return Annotation(drill, completion_raw, completion, box, target)


def annotate_mask(
    mask_rgb: np.ndarray, config: AnnotationConfig | None = None, source: str = "<array>"
) -> Annotation:
    """The whole pipeline on an H×W×3 uint8 RGB mask (``source`` names it in errors)."""
    drill, completion_raw = confidence_maps(classify_mask(mask_rgb, source))
    return annotate_maps(drill, completion_raw, config)


def read_rgb(path: str | Path) -> np.ndarray:
    """An 8-bit RGB PNG (or any image OpenCV reads) as H×W×3 uint8 RGB."""
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise MaskError(f"{path}: cannot read the image (missing or not an image)")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def read_mask(path: str | Path, image_size: tuple[int, int] | None = None) -> np.ndarray:
    """A mask PNG as RGB; ``image_size`` (W, H) of its image, checked if given."""
    mask = read_rgb(path)
    if image_size is not None and (mask.shape[1], mask.shape[0]) != tuple(image_size):
        raise MaskError(
            f"{path}: mask is {mask.shape[1]}×{mask.shape[0]} px but its image is "
            f"{image_size[0]}×{image_size[1]} px"
        )
    return mask


def annotate_file(
    mask_path: str | Path,
    image_size: tuple[int, int] | None = None,
    config: AnnotationConfig | None = None,
) -> Annotation:
    """The pipeline on a mask PNG (e.g. exported by a labelling tool)."""
    return annotate_mask(read_mask(mask_path, image_size), config, source=str(mask_path))


def mask_from_completion(completion: np.ndarray, drill: np.ndarray) -> np.ndarray:
    """H×W×3 uint8 RGB mask of a completion map (0…1) and a drill mask (bool)."""
    quarters = np.digitize(np.asarray(completion), [0.125, 0.375, 0.625, 0.875])
    palette = np.array(
        [CLASS_COLOURS[f"drilled_{25 * q}"] for q in range(5)] + [CLASS_COLOURS["drill"]],
        dtype=np.uint8,
    )
    return palette[np.where(np.asarray(drill, dtype=bool), 5, quarters)]


# -- the dataset folder (index.json + PNGs; the contract of `craniodrill dataset image`) ----
INDEX_FRAME_KEYS = ("image", "mask", "trial", "split", "circle_px", "ring_half_width_px")


def read_index(dataset_dir: str | Path) -> dict:
    """DIR/index.json, checked for the keys that training and evaluation use."""
    import json

    path = Path(dataset_dir) / "index.json"
    try:
        index = json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(
            f"{path}: no dataset index (run `craniodrill dataset image`)"
        ) from None
    for key in ("image_size", "frames"):
        if key not in index:
            raise KeyError(f"{path}: missing key '{key}'")
    for number, frame in enumerate(index["frames"]):
        for key in INDEX_FRAME_KEYS:
            if key not in frame:
                raise KeyError(f"{path}: frames[{number}] has no key '{key}'")
    table = index.get("colour_table")
    if table is not None:
        for name, colour in table.items():
            if tuple(colour) != CLASS_COLOURS.get(name):
                raise MaskError(
                    f"{path}: colour_table['{name}'] = {colour} differs from this pipeline's "
                    f"{CLASS_COLOURS.get(name)}"
                )
    return index


def load_frame(
    dataset_dir: str | Path, frame: dict, image_size: tuple[int, int] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """A frame's RGB image and RGB mask, sizes checked (``image_size`` = index's (W, H))."""
    image_path = Path(dataset_dir) / frame["image"]
    image = read_rgb(image_path)
    size = (image.shape[1], image.shape[0])
    if image_size is not None and size != tuple(image_size):
        raise MaskError(
            f"{image_path}: image is {size[0]}×{size[1]} px but index.json says "
            f"{image_size[0]}×{image_size[1]}"
        )
    return image, read_mask(Path(dataset_dir) / frame["mask"], size)
