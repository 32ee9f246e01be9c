"""The camera captured in-process with OpenCV's ``VideoCapture``.

``capture_device`` is a device index (``"0"``), a video file, or a GStreamer pipeline
(any text with ``!``, opened with ``cv2.CAP_GSTREAMER``). Frames (a 4K microscope
included) are down-scaled to the network's input size as they are read.
"""

from __future__ import annotations

import time

import cv2
import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem

from craniodrill.hardware.lcm_camera import fit_frame


class CaptureError(RuntimeError):
    """The capture device cannot be opened; the text names it."""


def open_capture(device: str) -> cv2.VideoCapture:
    """Opens ``device`` (index, file or GStreamer pipeline) or raises ``CaptureError``."""
    if device.strip().isdigit():
        capture = cv2.VideoCapture(int(device))
    elif "!" in device:
        capture = cv2.VideoCapture(device, cv2.CAP_GSTREAMER)
    else:
        capture = cv2.VideoCapture(device)
    if not capture.isOpened():
        raise CaptureError(f"hardware.capture_device: cannot open '{device}' with OpenCV")
    return capture


class VideoCaptureCamera(LeafSystem):
    """Reads frames from an OpenCV capture at ``rate_hz``.

    .. pydrake_system::

        name: camera
        output_ports:
        - rgb_image
        - frame_time

    ``rgb_image``: abstract (height, width, 3) uint8 RGB. ``frame_time``: 1, s, the wall
    clock (since the epoch, as the lab's drivers stamp their messages) when the latest
    frame was read; NaN before the first. A failed read keeps
    the last frame and its time, so the input monitor sees the camera as lost.
    """

    def __init__(self, capture: cv2.VideoCapture, width: int, height: int, rate_hz: float):
        super().__init__()
        self._capture = capture
        self._size = (width, height)
        blank = np.zeros((height, width, 3), np.uint8)
        self._frame = self.DeclareAbstractState(AbstractValue.Make(blank))
        self._time = self.DeclareDiscreteState([np.nan])
        self.DeclarePeriodicUnrestrictedUpdateEvent(1.0 / rate_hz, 0.0, self._update)
        self.DeclareStateOutputPort("rgb_image", self._frame)
        self.DeclareStateOutputPort("frame_time", self._time)

    def _update(self, context, state) -> None:
        ok, bgr = self._capture.read()
        if not ok or bgr is None:
            return
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        state.get_mutable_abstract_state(self._frame).set_value(fit_frame(rgb, *self._size))
        state.get_mutable_discrete_state(self._time).SetFromVector([time.time()])
