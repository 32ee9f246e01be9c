"""Image-based completion: camera frame -> network -> progress bar ``c_image`` (paper
Sec. III-A).

Per frame, the network (``perception.image_net``) gives the drilling area's box and, over
it, a completion map and a drill map, pasted back into the full frame. The progress bar
then reads the completion map at the m points of the circle, projected into the image
through the calibrated pinhole camera (``Pinhole``: the work cell's camera pose and the
lens's intrinsics):

- at each progress-bar point, the map is sampled on a small patch across the groove
  (radial offsets within ``groove_half_width`` of the circle, at ``angular_samples``
  angles within a third of the bar spacing); the point's reading is the largest value
  across the groove (a point is through once its groove shows through anywhere across it,
  as the specimen's ground truth defines it), the median along it;
- a point is hidden under the drill when a predicted drill pixel lies on its patch or
  its projection lies within ``occlusion_radius`` (m, on the specimen) of the tip's;
  a hidden point keeps its last value;
- the reading goes through the checkpoint's calibration table (``perception.
  bar_calibration``: the network learns smoothed completion, which reads ~0.9 over a
  groove that is through);
- each visible point's readings are low-pass filtered over frames (first order, time
  constant ``smoothing_time_constant``; 0: off) before the monotone hold: the bar is a
  running maximum, and a running maximum of raw, noisy readings creeps upwards with every
  frame (the largest of the ~160 frames a point is seen between two passes of the drill
  is ~2.5 noise deviations high: measured, that ended egg trials with 70 % of the ring
  cut while the bar said 80 % were through);
- the bar never decreases (the paper: drilling progress is monotone), and a frame with
  no box (objectness below the network's threshold) changes nothing.

Inference runs in a periodic unrestricted update at the camera's rate; the outputs copy
from the state. The update at tick k + 1 reads the frame the camera rendered at tick k,
so with a ``prefetch`` worker (``perception.frame_worker``) a periodic publish event just
after each tick hands the new frame over, and the next update takes the worker's answer
instead of running the network itself: the same prediction, overlapped with the rest of
the simulation. The heat-map overlay (``overlay``) is drawn from the stored maps when
pulled (for viewers only; nothing in the loop pulls it).
"""

from __future__ import annotations

import dataclasses as dc
import time

import cv2
import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import Context, EventStatus, LeafSystem, State

from craniodrill.perception.bar_calibration import (
    apply_bar_calibration,
    bar_patch_polar,
    read_progress_bar,
)
from craniodrill.perception.image_metrics import blur
from craniodrill.systems.oracle_completion import progress_bar_indices


@dc.dataclass(frozen=True)
class Pinhole:
    """A calibrated pinhole camera: pose X_R_C (4 x 4; +z the optical axis), focal length
    (px) and principal point (px)."""

    X_R_C: np.ndarray
    focal_px: float
    principal_point: tuple[float, float]

    def project(self, points_R: np.ndarray) -> np.ndarray:
        """(k, 2) pixels (u right, v down) of (k, 3) points in F_R, m."""
        points = np.atleast_2d(points_R) - self.X_R_C[:3, 3]
        in_camera = points @ self.X_R_C[:3, :3]  # R_CR p = (R_RC^T p)
        uv = self.focal_px * in_camera[:, :2] / in_camera[:, 2:3]
        return uv + np.asarray(self.principal_point)


def bar_sample_points(
    center: np.ndarray, radius: float, m: int, groove_half_width: float, radial_samples: int,
    angular_samples: int, height: float,
) -> np.ndarray:
    """(m, angular, radial, 3) points in F_R (m) of each progress-bar point's patch."""
    angle, r = bar_patch_polar(m, radius, groove_half_width, radial_samples, angular_samples)
    x = center[0] + r * np.cos(angle)
    y = center[1] + r * np.sin(angle)
    return np.stack([x, y, np.full_like(x, height)], axis=-1)


def update_bar(previous: np.ndarray, reading: np.ndarray, hidden: np.ndarray) -> np.ndarray:
    """The bar after one frame: hidden points hold, the rest never decrease."""
    return np.where(hidden, previous, np.maximum(previous, reading))


def filter_reading(
    filtered: np.ndarray, reading: np.ndarray, hidden: np.ndarray, weight: float
) -> np.ndarray:
    """One step of the per-point first-order filter: visible points move ``weight`` of
    the way to the new reading (1: no filtering), hidden points hold."""
    return np.where(hidden, filtered, filtered + weight * (reading - filtered))


def heatmap_overlay(rgb: np.ndarray, completion: np.ndarray, box: np.ndarray) -> np.ndarray:
    """The frame with the completion map as a JET heat map over it and the box drawn."""
    heat = cv2.applyColorMap(np.uint8(np.clip(completion, 0, 1) * 255), cv2.COLORMAP_JET)
    heat = cv2.cvtColor(heat, cv2.COLOR_BGR2RGB)
    weight = (0.6 * (completion > 0.02))[..., None]
    overlay = np.uint8(rgb * (1.0 - weight) + heat * weight)
    if np.all(np.isfinite(box)):
        x1, y1, x2, y2 = (int(round(b)) for b in box)
        cv2.rectangle(overlay, (x1, y1), (x2, y2), (0, 255, 0), 2)
    return overlay


@dc.dataclass
class _Seen:
    """What the block keeps between frames (abstract state)."""

    bar: np.ndarray  # (m,) progress bar
    filtered: np.ndarray  # (m,) low-pass filtered readings (the bar is their running max)
    box: np.ndarray  # (4,) last box, px (NaN: none)
    completion: np.ndarray  # (H, W) last completion map
    drill: np.ndarray  # (H, W) last drill mask
    rgb: np.ndarray  # (H, W, 3) last frame (for the overlay)

    def __post_init__(self):
        # Each update makes a new _Seen: its own arrays become read only, so that copies
        # can share them (the frame is the camera's, which it never writes after handing
        # it on).
        for array in (self.bar, self.filtered, self.box, self.completion, self.drill):
            array.flags.writeable = False

    def __deepcopy__(self, memo: dict) -> _Seen:
        # Drake copies abstract state twice per update; deep copies of the three image
        # sized arrays cost ~0.2 ms a frame.
        return dc.replace(self)


class ImageCompletion(LeafSystem):
    """The image network in the loop: frames in, progress bar ``c_image`` out.

    .. pydrake_system::

        name: image_completion
        input_ports:
        - rgb_image
        - tip_pose
        output_ports:
        - c_image
        - box
        - drill_mask
        - overlay

    - ``rgb_image`` (abstract (H, W, 3) uint8 ndarray): the camera frame, RGB.
    - ``tip_pose`` (abstract ``RigidTransform`` X_R_tip): the drill tip in F_R.
    - ``c_image`` (m, 1): completion in [0, 1] at the progress-bar points.
    - ``box`` (4, px): the drilling area (x1, y1, x2, y2); NaN before the first box.
    - ``drill_mask`` (abstract (H, W) bool ndarray): the predicted drill pixels.
    - ``overlay`` (abstract (H, W, 3) uint8 ndarray): frame + heat map + box (viewing).

    ``predict(frame) -> Prediction`` is the deployed network (``perception.image_net.
    predict`` bound to a loaded model); ``camera`` the calibrated ``Pinhole``; the circle
    is ``center`` (2, m), ``diameter`` (m) at the nominal ``height`` (m, F_R; a 1 mm
    error moves the projection by ~1 px); ``m`` bar points; ``rate_hz`` the frame rate;
    ``smoothing_time_constant`` (s) the readings' low-pass filter (module docstring);
    ``calibration`` the checkpoint's reading → completion table
    (``perception.bar_calibration``; None: readings used as they are); ``gain`` a factor
    on the calibrated reading (capped at 1); ``test_blur_kernel`` k > 0 blurs each frame
    with a k x k Gaussian (``perception.image_metrics.blur``) before the network, the
    robustness test of the paper's Tables I and II (not part of the timed update).
    ``prefetch`` (optional) has ``submit(frame)`` and ``take(frame) -> Prediction | None``
    (``perception.frame_worker.FramePredictorProcess``): each new frame is submitted
    ``prefetch_delay_s`` after the tick that rendered it, and the next update uses
    ``take``'s answer (``predict`` when it gives None).
    """

    def __init__(
        self,
        predict,
        camera: Pinhole,
        image_size: tuple[int, int],
        center: np.ndarray,
        diameter: float,
        height: float,
        n: int,
        m: int,
        rate_hz: float,
        occlusion_radius: float = 0.5e-3,
        smoothing_time_constant: float = 0.0,
        calibration: dict | None = None,
        gain: float = 1.0,
        groove_half_width: float = 0.15e-3,
        radial_samples: int = 7,
        angular_samples: int = 3,
        test_blur_kernel: int = 0,
        prefetch=None,
        prefetch_delay_s: float = 1e-4,
    ):
        super().__init__()
        progress_bar_indices(n, m)  # n must be a multiple of m
        if prefetch is not None and not 0.0 < prefetch_delay_s < 1.0 / rate_hz:
            raise ValueError(f"prefetch_delay_s must lie inside one frame period "
                             f"(0, {1.0 / rate_hz}) s, got {prefetch_delay_s}")
        self._predict = predict
        self._camera = camera
        self._m = int(m)
        width, height_px = image_size
        center = np.asarray(center, dtype=float)
        patch = bar_sample_points(center, 0.5 * diameter, m, groove_half_width, radial_samples,
                                  angular_samples, height)
        self._samples_px = camera.project(patch.reshape(-1, 3)).reshape(*patch.shape[:3], 2)
        self._bar_xy = patch[:, angular_samples // 2, radial_samples // 2, :2]
        self._occlusion_radius = float(occlusion_radius)
        self._calibration = calibration
        self._gain = float(gain)
        self._test_blur_kernel = int(test_blur_kernel)
        # Filter weight per frame of a first-order lag with this time constant.
        self._filter_weight = (
            1.0 - np.exp(-1.0 / (rate_hz * smoothing_time_constant))
            if smoothing_time_constant > 0 else 1.0
        )
        self.update_seconds: list[float] = []  # wall time of each network update (benchmark)
        self.prefetched_frames = 0  # updates that took the prefetch worker's answer
        self._rgb = self.DeclareAbstractInputPort(
            "rgb_image", AbstractValue.Make(np.zeros((height_px, width, 3), np.uint8))
        )
        self._tip_pose = self.DeclareAbstractInputPort(
            "tip_pose", AbstractValue.Make(RigidTransform())
        )
        blank = _Seen(np.zeros(m), np.zeros(m), np.full(4, np.nan),
                      np.zeros((height_px, width), np.float32),
                      np.zeros((height_px, width), bool), np.zeros((height_px, width, 3), np.uint8))
        self._seen = self.DeclareAbstractState(AbstractValue.Make(blank))
        self.DeclarePeriodicUnrestrictedUpdateEvent(1.0 / rate_hz, 0.0, self._update)
        self._prefetch = prefetch
        if prefetch is not None:
            # A publish event sees the state after the updates of the tick before it.
            self.DeclarePeriodicPublishEvent(1.0 / rate_hz, prefetch_delay_s, self._submit)
        from_state = {self.abstract_state_ticket(self._seen)}
        self.DeclareVectorOutputPort(
            "c_image", m, lambda c, out: out.SetFromVector(self._state(c).bar), from_state
        )
        self.DeclareVectorOutputPort(
            "box", 4, lambda c, out: out.SetFromVector(self._state(c).box), from_state
        )
        self.DeclareAbstractOutputPort(
            "drill_mask", lambda: AbstractValue.Make(blank.drill),
            lambda c, out: out.set_value(self._state(c).drill), from_state,
        )
        self.DeclareAbstractOutputPort(
            "overlay", lambda: AbstractValue.Make(blank.rgb),
            lambda c, out: out.set_value(self._overlay(c)), from_state,
        )

    def _state(self, context: Context) -> _Seen:
        return context.get_abstract_state(self._seen).get_value()

    def _overlay(self, context: Context) -> np.ndarray:
        seen = self._state(context)
        return heatmap_overlay(seen.rgb, seen.completion, seen.box)

    def close(self) -> None:
        """Ends the prefetch worker, if any (the block predicts in process after it)."""
        if self._prefetch is not None:
            self._prefetch.close()
            self._prefetch = None

    @property
    def bar_xy(self) -> np.ndarray:
        """The m progress-bar points' xy in F_R (m, 2), m."""
        return self._bar_xy

    def raw_reading(self, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The network's bar readings of ``frame`` before calibration and gain (m,), and
        which points its drill map covers (m,): what ``perception.bar_calibration`` maps
        to completion (``diagrams.calibration`` fits it against the specimen's truth)."""
        prediction = self._predict(frame)
        if prediction.box_px is None:
            return np.zeros(self._m), np.ones(self._m, bool)
        return read_progress_bar(prediction.completion_full, prediction.drill_full,
                                 self._samples_px)

    def _network_input(self, context: Context) -> np.ndarray | None:
        """The frame on ``rgb_image`` as the network sees it; None before the first."""
        frame = self._rgb.Eval(context)
        if not frame.any():  # the camera has not rendered yet
            return None
        if self._test_blur_kernel:  # the robustness test's perturbation: not timed
            frame = blur(frame, self._test_blur_kernel)
        return frame

    def _submit(self, context: Context) -> EventStatus:
        frame = self._network_input(context) if self._prefetch is not None else None
        if frame is None:  # no frame yet, or the worker closed
            return EventStatus.DidNothing()
        self._prefetch.submit(frame)
        return EventStatus.Succeeded()

    def _update(self, context: Context, state: State) -> EventStatus:
        previous = self._state(context)
        frame = self._network_input(context)
        if frame is None:
            return EventStatus.DidNothing()
        start = time.perf_counter()
        prediction = self._prefetch.take(frame) if self._prefetch is not None else None
        if prediction is None:
            prediction = self._predict(frame)
        else:
            self.prefetched_frames += 1
        tip = self._tip_pose.Eval(context).translation()
        near_tip = np.hypot(*(self._bar_xy - tip[:2]).T) < self._occlusion_radius
        if prediction.box_px is None:
            bar, filtered, box = previous.bar, previous.filtered, previous.box
        else:
            reading, covered = read_progress_bar(
                prediction.completion_full, prediction.drill_full, self._samples_px
            )
            reading = np.minimum(self._gain * apply_bar_calibration(reading, self._calibration),
                                 1.0)
            hidden = covered | near_tip
            filtered = filter_reading(previous.filtered, reading, hidden, self._filter_weight)
            bar = update_bar(previous.bar, filtered, hidden)
            box = np.asarray(prediction.box_px, dtype=float)
        state.get_mutable_abstract_state(self._seen).set_value(
            _Seen(bar, filtered, box, prediction.completion_full, prediction.drill_full, frame)
        )
        self.update_seconds.append(time.perf_counter() - start)
        return EventStatus.Succeeded()
