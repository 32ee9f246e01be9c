"""The image network: drilling-area box + 128×128×2 completion/drill map (paper Sec. III-A).

One network with two branches, inspired by DSSD (SSD + a deconvolution module, Fu 2017)
as in the paper's earlier study:

* **detection branch** on the frame downscaled to ``input_width × input_height``
  (160×120 for 640×480: a 4× area reduction, enough for a box that is hundreds of pixels
  wide): a strided conv encoder to 1/16, a DSSD deconvolution module that upsamples the
  1/16 features and multiplies them with a lateral branch of the 1/8 features, then a box
  head and, for co-training only, a dense 1/8 head that predicts which cells are drilled /
  drill (the paper credits co-training of detection and segmentation). The objectness
  logit comes from flattened 1/8 features through an FC layer. The box comes from one of
  two heads (``ImageNetConfig.box_head``):

  - ``"global"`` (the default, both shipped networks): the same FC layer also regresses
    the normalised box (cx, cy, w, h) through a sigmoid.
  - ``"edges"`` (tried, not better here): every 1/8 cell proposes each of the four box
    edges as an offset from its own centre (outwards: the left edge at or left of the
    cell, and so on), with one attention logit per edge; each edge is the
    softmax-weighted mean of the cells' proposals. The proposals are
    translation-equivariant, so a cell at the end of a drilled arc places that end from
    what it sees, to a fraction of a cell. On the mouse recording it scored test mAP
    75.3 against 74.2 (box head's boxes) but 74.2 against 74.9 on 80 trials neither
    network saw (README, *Image-based completion*).
* **map branch**: the full-resolution frame is cropped at the box grown by ``crop_margin``
  (10 % a side, so that a slightly short box still shows the whole drilled area) in whole
  pixels and resized to 128×128 (predicted box at inference, ground truth with jitter
  while training; the same bilinear :func:`~craniodrill.perception.annotation.crop_box`
  both times), run through a small U-Net whose bottleneck also receives the detection
  features cropped at the same box by ``grid_sample`` (a hand-written RoIAlign, to the
  bottleneck's map_size/8 cells). Output channel 0: completion logit (sigmoid → [0, 1]);
  channel 1: drill confidence logit. At inference the crop also covers the 1/8 cells that
  the co-training dense head reads as drilled (``crop_dense_threshold``, 0.5): the box
  head often cuts a partial arc short at its faint end, and a crop that misses the end
  cannot show it to the map (mouse mAP +0.8 val, +1.2 test; egg +2.4 val, +1.2 test;
  -0.2 on 80 unseen mouse trials). ``crop_square`` (train and infer on the grown box's
  enclosing square) is an option, tried and not better.
* **the reported box** is the box of the map's own completion (≥ ``map_box_percent``,
  outside drill pixels; :func:`box_from_map`), as the annotation defines the true box;
  the box head's box only places the crop (and is reported when the map is empty).

The input normalisation (per-channel mean / std of the training images) is a buffer of the
model, so it travels with the state dict. Torch only; no Drake imports.
"""

import math
import time
from dataclasses import dataclass

import cv2  # before torch, as the project requires
import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812  (the usual torch idiom)
from torch import nn

from craniodrill.perception.annotation import (
    MAP_SIZE,
    box_from_completion,
    crop_box,
    paste_box,
)
from craniodrill.perception.torch_threads import torch_threads

BOX_HEADS = ("edges", "global")


@dataclass
class ImageNetConfig:
    input_width: int = 160  # px, width of the downscaled frame seen by the detection branch
    input_height: int = 120  # px, height of the downscaled frame
    map_size: int = MAP_SIZE  # px, side of the cropped input and of the output map
    detection_width: int = 16  # channels of the first detection stage (then ×2, ×3, ×4)
    map_width: int = 16  # channels of the first map stage (then ×2, ×3)
    box_channels: int = 8  # channels of the 1/8 features flattened into the box head
    box_hidden: int = 128  # units of the box head's hidden layer
    score_threshold: float = 0.5  # objectness probability above which a box is reported
    crop_margin: float = 0.1  # 1, map-branch crop = box grown by this share of its size a side
    # the crop is the grown box's enclosing square (kept in the frame): isotropic maps, and
    # a slightly short side of an arc's elongated box still shows the arc's faint ends
    crop_square: bool = False
    # the crop also covers the 1/8 cells that the co-training dense head reads as drilled
    # with at least this probability (0: the box head's box alone), so that the map sees
    # the faint ends of an arc that the box head cut short; inference only, so checkpoints
    # from before it existed take it too
    crop_dense_threshold: float = 0.5
    box_head: str = "global"  # "global": FC regression; "edges": per-cell edge proposals
    # %, reported box = box of the map's completion ≥ this (0: the box head's box)
    map_box_percent: float = 2.0

    def __post_init__(self) -> None:
        if self.box_head not in BOX_HEADS:
            raise ValueError(f"box_head: {self.box_head!r} is not one of {BOX_HEADS}")


def conv_bn_relu(c_in: int, c_out: int, stride: int = 1, kernel: int = 3) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, kernel, stride, kernel // 2, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
    )


class DeconvolutionModule(nn.Module):
    """DSSD's deconvolution module: upsampled deep features ⊙ lateral shallow features."""

    def __init__(self, c_deep: int, c_shallow: int, c_out: int):
        super().__init__()
        self.deep = nn.Sequential(
            nn.ConvTranspose2d(c_deep, c_out, 2, 2, bias=False),
            nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False),
            nn.BatchNorm2d(c_out),
        )
        self.lateral = nn.Sequential(
            conv_bn_relu(c_shallow, c_out),
            nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False),
            nn.BatchNorm2d(c_out),
        )

    def forward(self, deep: torch.Tensor, shallow: torch.Tensor) -> torch.Tensor:
        up = self.deep(deep)[..., : shallow.shape[-2], : shallow.shape[-1]]
        return F.relu(up * self.lateral(shallow))


def upsample_to(x: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """Bilinear resize of x to like's height and width (half-pixel centres)."""
    return F.interpolate(x, size=like.shape[-2:], mode="bilinear", align_corners=False)


def box_cxcywh_to_xyxy(box: torch.Tensor) -> torch.Tensor:
    cx, cy, w, h = box.unbind(-1)
    return torch.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], dim=-1)


def roi_align(features: torch.Tensor, boxes: torch.Tensor, size: int) -> torch.Tensor:
    """Bilinear RoIAlign (one sample per bin) of B×C×h×w features at normalised xyxy boxes."""
    steps = (torch.arange(size, dtype=features.dtype, device=features.device) + 0.5) / size
    x1, y1, x2, y2 = (boxes[:, i : i + 1] for i in range(4))
    gx = (x1 + steps * (x2 - x1)) * 2 - 1  # B×size, grid_sample's [-1, 1] (frame edges)
    gy = (y1 + steps * (y2 - y1)) * 2 - 1
    grid = torch.stack(
        [gx[:, None, :].expand(-1, size, -1), gy[:, :, None].expand(-1, -1, size)], dim=-1
    )
    return F.grid_sample(features, grid, mode="bilinear", align_corners=False)


class ImageCompletionNet(nn.Module):
    """Box of the drilling area and its 2×128×128 completion / drill map."""

    def __init__(self, config: ImageNetConfig | None = None):
        super().__init__()
        self.config = config = config or ImageNetConfig()
        d, m = config.detection_width, config.map_width
        self.register_buffer("mean", torch.full((1, 3, 1, 1), 0.5))
        self.register_buffer("std", torch.full((1, 3, 1, 1), 0.25))
        # Detection branch: 1/2, 1/4, 1/8, 1/16 of the downscaled frame.
        self.stage1 = conv_bn_relu(3, d, 2)
        self.stage2 = nn.Sequential(conv_bn_relu(d, 2 * d, 2), conv_bn_relu(2 * d, 2 * d))
        self.stage3 = nn.Sequential(conv_bn_relu(2 * d, 3 * d, 2), conv_bn_relu(3 * d, 3 * d))
        self.stage4 = nn.Sequential(conv_bn_relu(3 * d, 4 * d, 2), conv_bn_relu(4 * d, 4 * d))
        self.deconv = DeconvolutionModule(4 * d, 3 * d, 2 * d)
        cells = -(-config.input_height // 8) * -(-config.input_width // 8)
        self.box_reduce = conv_bn_relu(2 * d, config.box_channels, kernel=1)
        global_box = config.box_head == "global"
        self.box_head = nn.Sequential(  # objectness (and the "global" head's box)
            nn.Flatten(),
            nn.Linear(config.box_channels * cells, config.box_hidden),
            nn.ReLU(inplace=True),
            nn.Linear(config.box_hidden, 5 if global_box else 1),
        )
        if not global_box:
            # 4 outward edge offsets (softplus, normalised units) + 4 attention logits.
            self.edge_head = nn.Sequential(conv_bn_relu(2 * d, 2 * d), nn.Conv2d(2 * d, 8, 1))
            with torch.no_grad():  # start from offsets of 0.15 (softplus⁻¹): boxes, not points
                self.edge_head[-1].bias[:4].fill_(math.log(math.expm1(0.15)))
        self.dense_head = nn.Conv2d(2 * d, 2, 1)  # co-training: drilled / drill per 1/8 cell
        # Map branch: U-Net on the 128×128 crop (1/2, 1/4, 1/8), RoI features joined at 1/8;
        # the decoder adds projected, upsampled features to the skips (FPN-style: cheaper
        # than concatenation at 64×64) and predicts at 1/2, upsampled bilinearly.
        self.map_enc1 = nn.Sequential(conv_bn_relu(3, m, 2), conv_bn_relu(m, m))
        self.map_enc2 = conv_bn_relu(m, 2 * m, 2)
        self.map_enc3 = conv_bn_relu(2 * m, 3 * m, 2)
        self.roi_reduce = conv_bn_relu(2 * d, 2 * m, kernel=1)
        self.map_mid = conv_bn_relu(5 * m, 3 * m)
        self.map_up2 = nn.Conv2d(3 * m, 2 * m, 1)
        self.map_dec2 = conv_bn_relu(2 * m, 2 * m)
        self.map_up1 = nn.Conv2d(2 * m, m, 1)
        self.map_dec1 = conv_bn_relu(m, m)
        self.map_head = nn.Conv2d(m, 2, 1)

    # -- normalisation -------------------------------------------------------------------
    def set_normalisation(self, mean_rgb: np.ndarray, std_rgb: np.ndarray) -> None:
        """Per-channel mean / std of training pixels in [0, 1] (stored in the state dict)."""
        self.mean.copy_(torch.as_tensor(mean_rgb, dtype=torch.float32).view(1, 3, 1, 1))
        self.std.copy_(torch.as_tensor(std_rgb, dtype=torch.float32).view(1, 3, 1, 1))

    def normalise(self, images_uint8: torch.Tensor) -> torch.Tensor:
        """B×3×H×W uint8 (or float 0…255) → (x / 255 - mean) / std, as one multiply-add."""
        scale = 1.0 / (255.0 * self.std)
        return torch.addcmul(-self.mean / self.std, images_uint8.float(), scale)

    # -- branches ------------------------------------------------------------------------
    def detect(self, small: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Downscaled frames (B×3×h×w uint8) → xyxy boxes in [0,1], objectness logits, P3."""
        x = self.normalise(small)
        c3 = self.stage3(self.stage2(self.stage1(x)))
        p3 = self.deconv(self.stage4(c3), c3)
        raw = self.box_head(self.box_reduce(p3))
        if self.config.box_head == "global":
            return box_cxcywh_to_xyxy(torch.sigmoid(raw[:, :4])), raw[:, 4], p3
        return self.edge_box(self.edge_head(p3)), raw[:, 0], p3

    def edge_box(self, edges: torch.Tensor) -> torch.Tensor:
        """B×8×h×w edge proposals → B×4 normalised xyxy boxes (see the module docstring).

        Cell centres sit at (j + 1/2)·8 / input_width (and so for rows): the 1/8 grid of
        the downscaled frame, in the frame's normalised coordinates.
        """
        rows, cols = edges.shape[-2:]
        config = self.config
        u = (torch.arange(cols, dtype=edges.dtype) + 0.5) * 8.0 / config.input_width
        v = (torch.arange(rows, dtype=edges.dtype) + 0.5) * 8.0 / config.input_height
        centre = torch.stack(
            [u.expand(rows, cols), v[:, None].expand(rows, cols)] * 2
        )  # 4×h×w: x, y, x, y
        outward = torch.tensor([-1.0, -1.0, 1.0, 1.0], dtype=edges.dtype).view(4, 1, 1)
        proposals = centre + outward * F.softplus(edges[:, :4])
        weights = torch.softmax(edges[:, 4:].flatten(2), dim=-1)
        box = (weights * proposals.flatten(2)).sum(-1)
        # Each edge has its own weights, so order the pairs (a no-op once trained).
        return torch.cat(
            [torch.minimum(box[:, :2], box[:, 2:]), torch.maximum(box[:, :2], box[:, 2:])], 1
        )

    def dense(self, p3: torch.Tensor) -> torch.Tensor:
        """Co-training logits (B×2×h/8×w/8): drilled cell, drill cell."""
        return self.dense_head(p3)

    def estimate_map(
        self, crops: torch.Tensor, p3: torch.Tensor, boxes: torch.Tensor
    ) -> torch.Tensor:
        """Crops (B×3×S×S uint8) at normalised xyxy boxes → B×2×S×S logits."""
        e1 = self.map_enc1(self.normalise(crops))
        e2 = self.map_enc2(e1)
        e3 = self.map_enc3(e2)
        roi = self.roi_reduce(roi_align(p3, boxes, e3.shape[-1]))
        x = self.map_mid(torch.cat([e3, roi], 1))
        x = self.map_dec2(F.relu(upsample_to(self.map_up2(x), e2) + e2))
        x = self.map_dec1(F.relu(upsample_to(self.map_up1(x), e1) + e1))
        return upsample_to(self.map_head(x), crops)

    def forward(
        self, small: torch.Tensor, crops: torch.Tensor, boxes: torch.Tensor
    ) -> dict[str, torch.Tensor]:
        """Training forward: the map branch runs on the given (ground-truth) boxes."""
        box, objectness, p3 = self.detect(small)
        return {
            "box": box,
            "objectness": objectness,
            "dense": self.dense(p3),
            "map": self.estimate_map(crops, p3, boxes),
        }


def parameter_bytes(model: nn.Module) -> int:
    """Size of the state dict's tensors (parameters and buffers), bytes."""
    return sum(t.numel() * t.element_size() for t in model.state_dict().values())


def fuse_for_inference(model: ImageCompletionNet) -> ImageCompletionNet:
    """An eval copy for deployment: each Conv+BatchNorm folded into one conv, NHWC weights
    (the same outputs to float rounding, faster)."""
    import copy

    fused = copy.deepcopy(model).eval()
    for module in fused.modules():
        if isinstance(module, nn.Sequential):
            for i in range(len(module) - 1):
                conv, bn = module[i], module[i + 1]
                if isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d):
                    module[i] = torch.nn.utils.fusion.fuse_conv_bn_eval(conv, bn)
                    module[i + 1] = nn.Identity()
    # NHWC weights: the frames arrive NHWC (from numpy) and oneDNN is ~15 % faster so.
    return fused.to(memory_format=torch.channels_last)


@dataclass
class Prediction:
    """One frame's deployed output (full-frame maps, for the image_completion block).

    The map covers ``crop_px`` (:func:`infer`); with no detection
    (score below ``score_threshold``) both maps are empty and ``box_px`` is None.
    """

    box_px: np.ndarray | None  # (x1, y1, x2, y2) px, continuous coordinates; None: no box
    score: float  # objectness probability in [0, 1]
    completion_full: np.ndarray  # H×W float32 completion in [0, 1]; 0 outside the map's crop
    drill_full: np.ndarray  # H×W bool, drill pixels (found inside the map's crop only)


def downscale(rgb_uint8: np.ndarray, config: ImageNetConfig) -> np.ndarray:
    """The detection branch's input: the frame area-averaged to input_width×input_height.

    Halving by bilinear resize averages 2×2 blocks exactly, and is ~3× faster than
    INTER_AREA, so power-of-two factors (640×480 → 160×120) halve repeatedly.
    """
    size = (config.input_width, config.input_height)
    image = rgb_uint8
    while True:
        height, width = image.shape[:2]
        if width % (2 * size[0]) or height % (2 * size[1]):
            break
        if width // size[0] != height // size[1]:
            break
        image = cv2.resize(image, (width // 2, height // 2), interpolation=cv2.INTER_LINEAR)
    if (image.shape[1], image.shape[0]) == size:
        return image
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA)


def to_tensor(rgb_uint8: np.ndarray) -> torch.Tensor:
    """H×W×3 uint8 → 1×3×H×W uint8 tensor (no copy of the pixels beyond the permute)."""
    return torch.from_numpy(np.ascontiguousarray(rgb_uint8)).permute(2, 0, 1)[None]


def snap_box_px(box_px: np.ndarray, width: int, height: int) -> np.ndarray:
    """The box grown to whole pixels (floor / ceil), clipped to the frame, ≥ 2 px a side.

    Whole-pixel boxes make crop and paste-back plain ``cv2.resize`` calls (fast, exact
    inverses); growing by under a pixel a side changes an IoU of a 100 px box by < 2 %.
    """
    x1, y1, x2, y2 = (float(v) for v in box_px)
    x1, x2 = math.floor(min(max(x1, 0.0), width)), math.ceil(min(max(x2, 0.0), width))
    y1, y2 = math.floor(min(max(y1, 0.0), height)), math.ceil(min(max(y2, 0.0), height))
    if x2 - x1 < 2:
        x1 = min(max(x1 - 1, 0), width - 2)
        x2 = x1 + 2
    if y2 - y1 < 2:
        y1 = min(max(y1 - 1, 0), height - 2)
        y2 = y1 + 2
    return np.array([x1, y1, x2, y2], dtype=np.float64)


def grow_box(box_px: np.ndarray, margin: float) -> np.ndarray:
    """The box grown by ``margin`` of its width / height on each side."""
    x1, y1, x2, y2 = (float(v) for v in box_px)
    dx, dy = margin * (x2 - x1), margin * (y2 - y1)
    return np.array([x1 - dx, y1 - dy, x2 + dx, y2 + dy])


def dense_cells_box(dense_logits: torch.Tensor, threshold: float) -> np.ndarray | None:
    """Normalised xyxy box of the 1/8 cells whose drilled probability is ≥ ``threshold``
    (channel 0 of one frame's dense logits, 2×h×w); None when no cell is."""
    drilled = torch.sigmoid(dense_logits[0]).numpy()
    box = box_from_completion(drilled, threshold)  # cells, as the annotation boxes pixels
    if box is None:
        return None
    h, w = drilled.shape
    return np.asarray(box, dtype=np.float64) / [w, h, w, h]


def crop_region(
    box_px: np.ndarray, config: ImageNetConfig, frame_size: tuple[int, int]
) -> np.ndarray:
    """The map branch's crop (px, not yet snapped) for a box: grown by ``crop_margin``; with
    ``crop_square`` its enclosing square, shifted (not cut) to lie in the frame when it fits.
    """
    grown = grow_box(box_px, config.crop_margin)
    if not config.crop_square:
        return grown
    width, height = frame_size
    x1, y1, x2, y2 = grown
    side = max(x2 - x1, y2 - y1)
    centre = np.array([(x1 + x2) / 2, (y1 + y2) / 2])
    low = centre - side / 2
    for axis, extent in enumerate((width, height)):
        if side <= extent:  # shift into the frame; a larger square is cut by the snap
            low[axis] = min(max(low[axis], 0.0), extent - side)
    return np.array([low[0], low[1], low[0] + side, low[1] + side])


def box_from_map(
    maps: np.ndarray, crop_px: np.ndarray, threshold_percent: float
) -> np.ndarray | None:
    """The box (px) of the map's completion ≥ ``threshold_percent`` where it sees no drill.

    The ground-truth box is the box of the smoothed completion's non-zero pixels, so the
    network's own estimate of it is the box of its own map. The map sees the frame at the
    full resolution of its crop (the detection branch at a quarter), which places a
    faint groove's ends better than the box head (mouse mAP +1.5 on 80 fresh trials). Its
    completion under the drill is not trained (the loss leaves drill pixels out), so
    those pixels are not counted. None when no pixel qualifies.
    """
    completion_percent = np.where(maps[..., 1] < 0.5, 100.0 * maps[..., 0], 0.0)
    box = box_from_completion(completion_percent, threshold_percent)  # map pixels
    if box is None:
        return None
    size_y, size_x = maps.shape[:2]
    x1, y1, x2, y2 = (float(v) for v in crop_px)
    scale = np.array([(x2 - x1) / size_x, (y2 - y1) / size_y] * 2)
    return np.array([x1, y1, x1, y1]) + scale * np.asarray(box, dtype=np.float64)


@dataclass
class Inference:
    """The network's raw answer for one frame (before the score threshold)."""

    box_px: np.ndarray  # (x1, y1, x2, y2) px: the map's box, else the box head's (clipped)
    score: float  # objectness probability
    maps: np.ndarray  # S×S×2: completion in [0, 1], drill probability, over crop_px
    crop_px: np.ndarray  # whole-pixel box the map saw (box head's box ∪ dense cells + margin)
    head_box_px: np.ndarray | None = None  # the box head's box (clipped), for diagnosis


@torch.inference_mode()
def infer(model: ImageCompletionNet, rgb_uint8: np.ndarray) -> Inference:
    """Detection → crop at the box head's box ∪ the dense head's drilled cells, grown by
    ``crop_margin`` (:func:`crop_region`), in whole pixels → map; the reported box is the
    map's own (``map_box_percent``) when it has one."""
    if rgb_uint8.ndim != 3 or rgb_uint8.shape[2] != 3 or rgb_uint8.dtype != np.uint8:
        raise ValueError(
            f"expected an H×W×3 uint8 RGB frame, got {rgb_uint8.shape} {rgb_uint8.dtype}"
        )
    config = model.config
    height, width = rgb_uint8.shape[:2]
    scale = np.array([width, height, width, height], dtype=np.float64)
    box, objectness, p3 = model.detect(to_tensor(downscale(rgb_uint8, config)))
    head_box = box[0].numpy().astype(np.float64) * scale
    crop_around = head_box
    if config.crop_dense_threshold > 0:
        cells = dense_cells_box(model.dense(p3)[0], config.crop_dense_threshold)
        if cells is not None:
            cells = cells * scale
            crop_around = np.concatenate([np.minimum(head_box[:2], cells[:2]),
                                          np.maximum(head_box[2:], cells[2:])])
    crop_px = snap_box_px(crop_region(crop_around, config, (width, height)), width, height)
    crop = crop_box(rgb_uint8, tuple(crop_px), config.map_size)
    crop_norm = torch.from_numpy(crop_px / scale).float()[None]
    logits = model.estimate_map(to_tensor(crop), p3, crop_norm)
    maps = torch.sigmoid(logits[0]).permute(1, 2, 0).numpy()
    head_box = np.clip(head_box, 0, scale)
    box_px = None
    if config.map_box_percent > 0:
        box_px = box_from_map(maps, crop_px, config.map_box_percent)
    return Inference(
        head_box if box_px is None else box_px,
        float(torch.sigmoid(objectness[0])),
        maps,
        crop_px,
        head_box,
    )


def assemble_prediction(
    inference: Inference, frame_size: tuple[int, int], score_threshold: float = 0.5
) -> Prediction:
    """Full-frame maps from :func:`infer`'s output (nothing when score < threshold)."""
    width, height = frame_size
    if inference.score < score_threshold:
        empty = np.zeros((height, width), np.float32)
        return Prediction(None, inference.score, empty, np.zeros((height, width), bool))
    crop = tuple(inference.crop_px)
    completion = paste_box(inference.maps[..., 0], crop, (width, height))
    drill = paste_box(inference.maps[..., 1], crop, (width, height)) > 0.5  # 0 outside
    return Prediction(inference.box_px, inference.score, completion, drill)


def predict(model: ImageCompletionNet, rgb_uint8: np.ndarray) -> Prediction:
    """The deployed pass: frame (H×W×3 uint8 RGB) → box, score and full-frame maps."""
    frame_size = (rgb_uint8.shape[1], rgb_uint8.shape[0])
    return assemble_prediction(infer(model, rgb_uint8), frame_size, model.config.score_threshold)


def make_frame_predictor(model: ImageCompletionNet, threads: int = 1):
    """``predict`` bound to ``model`` for ``systems.image_completion.ImageCompletion``, run
    with ``threads`` torch threads (0: whatever the process has), restored after each call
    so that the process's other torch work keeps its own setting."""

    def predict_frame(rgb_uint8: np.ndarray) -> Prediction:
        with torch_threads(threads):
            return predict(model, rgb_uint8)

    return predict_frame


def measure_fps(
    model: ImageCompletionNet,
    frames: list[np.ndarray],
    threads: int = 2,
    repeats: int = 50,
    warmup: int = 5,
) -> dict[str, float]:
    """Frames per second of :func:`predict` (preprocessing and paste-back included).

    Runs on ``threads`` torch threads (restored afterwards); reports the median and the
    mean time per frame as well.
    """
    with torch_threads(threads):
        for i in range(warmup):
            predict(model, frames[i % len(frames)])
        times = []
        for i in range(repeats):
            start = time.perf_counter()
            predict(model, frames[i % len(frames)])
            times.append(time.perf_counter() - start)
    median = float(np.median(times))
    return {"fps": 1.0 / median, "median_ms": 1e3 * median, "mean_ms": 1e3 * float(np.mean(times))}


def main(argv: list[str] | None = None) -> None:
    """Benchmark: ms per frame of the deployed pass (``python -m ...image_net``)."""
    import argparse
    import json

    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("--checkpoint", help="a trained checkpoint (default: random weights)")
    parser.add_argument("--threads", type=int, nargs="+", default=[2, 1])
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    args = parser.parse_args(argv)
    if args.checkpoint:
        from craniodrill.perception.image_training import load_image_net

        model = load_image_net(args.checkpoint)
    else:
        model = ImageCompletionNet().eval()
    deployed = fuse_for_inference(model)
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (args.height, args.width, 3), dtype=np.uint8) for _ in range(4)]
    report = {
        "frame": [args.width, args.height],
        "weights_mb": parameter_bytes(model) / 1e6,
        "cpu_count": len(__import__("os").sched_getaffinity(0)),
    }
    for threads in args.threads:
        report[f"threads_{threads}"] = measure_fps(
            deployed, frames, threads=threads, repeats=args.repeats, warmup=20
        )
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
