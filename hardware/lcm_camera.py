"""The camera over LCM: frames as Drake's ``lcmt_image_array`` on the ``CAMERA`` channel.

The capture process (or the emulator) publishes one RGB image per message: JPEG by
default (a raw 640 x 480 frame is 0.9 MB, which at 30 Hz overruns a UDP receive
buffer and takes the arm and force messages down with it; a JPEG at quality 95 is about
5 % of that), zlib as Drake's ``ImageToLcmImageArrayT`` writes it, or raw. The hardware
station turns each message back into the ``rgb_image`` the simulated camera gives,
resized to the network's input size, with the frame's own timestamp (``header.utime``).
"""

from __future__ import annotations

import zlib

import cv2
import numpy as np
from drake import lcmt_header, lcmt_image, lcmt_image_array
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem

CAMERA_CHANNEL = "CAMERA"

# lcmt_image pixel formats we read, with how to get RGB out of them.
_CHANNELS = {
    lcmt_image.PIXEL_FORMAT_RGB: 3,
    lcmt_image.PIXEL_FORMAT_BGR: 3,
    lcmt_image.PIXEL_FORMAT_RGBA: 4,
    lcmt_image.PIXEL_FORMAT_BGRA: 4,
}


class CameraMessageError(ValueError):
    """A CAMERA message this station cannot read; the text names the field."""


COMPRESSIONS = ("jpeg", "zlib", "none")


def encode_image_array(rgb: np.ndarray, utime: int, compression: str = "none",
                       jpeg_quality: int = 95) -> lcmt_image_array:
    """One RGB frame (H, W, 3 uint8) as an ``lcmt_image_array`` stamped ``utime`` (us);
    ``compression`` one of ``COMPRESSIONS``."""
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    height, width, channels = rgb.shape
    if channels != 3:
        raise CameraMessageError(f"encode_image_array: expected H x W x 3 RGB, got {rgb.shape}")
    if compression not in COMPRESSIONS:
        raise CameraMessageError(f"encode_image_array: compression '{compression}' is not one "
                                 f"of {COMPRESSIONS}")
    header = lcmt_header()
    header.utime = int(utime)
    image = lcmt_image()
    image.header = header
    image.width, image.height, image.row_stride = width, height, 3 * width
    image.bigendian = False
    image.pixel_format = lcmt_image.PIXEL_FORMAT_RGB
    image.channel_type = lcmt_image.CHANNEL_TYPE_UINT8
    if compression == "jpeg":
        image.compression_method = lcmt_image.COMPRESSION_METHOD_JPEG
        ok, encoded = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                                   [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
        data = encoded.tobytes()
    elif compression == "zlib":
        image.compression_method = lcmt_image.COMPRESSION_METHOD_ZLIB
        data = zlib.compress(rgb.tobytes(), 1)
    else:
        image.compression_method = lcmt_image.COMPRESSION_METHOD_NOT_COMPRESSED
        data = rgb.tobytes()
    image.data = data
    image.size = len(data)
    message = lcmt_image_array()
    message.header = header
    message.num_images = 1
    message.images = [image]
    return message


def decode_image_array(message: lcmt_image_array) -> tuple[np.ndarray, int]:
    """(RGB frame (H, W, 3 uint8), utime in us) of the first image of a CAMERA message.
    Raises ``CameraMessageError`` naming the field it cannot read."""
    if message.num_images < 1 or not message.images:
        raise CameraMessageError(f"{CAMERA_CHANNEL}: message has no image")
    image = message.images[0]
    if image.pixel_format not in _CHANNELS:
        raise CameraMessageError(
            f"{CAMERA_CHANNEL}: pixel_format {image.pixel_format} is not RGB, BGR, RGBA or BGRA"
        )
    if image.channel_type != lcmt_image.CHANNEL_TYPE_UINT8:
        raise CameraMessageError(f"{CAMERA_CHANNEL}: channel_type {image.channel_type} is not "
                                 "UINT8")
    data = bytes(image.data)
    if image.compression_method == lcmt_image.COMPRESSION_METHOD_ZLIB:
        data = zlib.decompress(data)
    elif image.compression_method == lcmt_image.COMPRESSION_METHOD_JPEG:
        decoded = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if decoded is None:
            raise CameraMessageError(f"{CAMERA_CHANNEL}: JPEG data does not decode")
        return cv2.cvtColor(decoded, cv2.COLOR_BGR2RGB), int(message.header.utime)
    elif image.compression_method != lcmt_image.COMPRESSION_METHOD_NOT_COMPRESSED:
        raise CameraMessageError(
            f"{CAMERA_CHANNEL}: compression_method {image.compression_method} is not none, "
            "zlib or JPEG"
        )
    channels = _CHANNELS[image.pixel_format]
    row = image.width * channels
    if image.row_stride < row or len(data) < image.row_stride * image.height:
        raise CameraMessageError(
            f"{CAMERA_CHANNEL}: {len(data)} bytes do not hold {image.height} rows of "
            f"stride {image.row_stride} for width {image.width}"
        )
    rows = np.frombuffer(data, np.uint8)[: image.row_stride * image.height]
    pixels = rows.reshape(image.height, image.row_stride)[:, :row].reshape(
        image.height, image.width, channels
    )
    if image.pixel_format in (lcmt_image.PIXEL_FORMAT_BGR, lcmt_image.PIXEL_FORMAT_BGRA):
        pixels = pixels[:, :, 2::-1]
    return np.ascontiguousarray(pixels[:, :, :3]), int(message.header.utime)


def fit_frame(rgb: np.ndarray, width: int, height: int) -> np.ndarray:
    """The frame at the network's input size (a 4K capture is down-scaled by area)."""
    if rgb.shape[1] == width and rgb.shape[0] == height:
        return rgb
    return cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA)


class ImageArrayReceiver(LeafSystem):
    """Unpacks CAMERA messages into the station's ``camera.rgb_image``.

    .. pydrake_system::

        name: camera
        input_ports:
        - lcmt_image_array
        output_ports:
        - rgb_image
        - frame_time

    ``rgb_image``: abstract (height, width, 3) uint8 RGB, resized to the configured size
    (black until the first frame). ``frame_time``: 1, s, the frame's own timestamp
    (``header.utime``), NaN before the first frame. A message that cannot be read keeps
    the last good frame (so the monitor sees the camera as lost) and counts in
    ``bad_messages``; its error text is kept in ``last_error``.

    A per-step *discrete* update decodes a new message: Drake applies the subscriber's
    (unrestricted) update of the same step first, so a frame is decoded in the step that
    receives it, not one step later as an unrestricted update would. The discrete state
    is [frame time s, utime seen, utime of the frame shown]; the decoded frames (the
    latest two) live in the system, keyed by their utime, as the IK's solver does;
    cloned contexts share them.
    """

    def __init__(self, width: int, height: int):
        super().__init__()
        self._size = (width, height)
        self._message = self.DeclareAbstractInputPort(
            "lcmt_image_array", AbstractValue.Make(lcmt_image_array())
        )
        self._blank = np.zeros((height, width, 3), np.uint8)
        self._frames: dict[float, np.ndarray] = {}
        self._time = self.DeclareDiscreteState([np.nan, -1.0, -1.0])
        self.DeclarePerStepDiscreteUpdateEvent(self._update)
        self.DeclareAbstractOutputPort(
            "rgb_image", lambda: AbstractValue.Make(self._blank), self._calc_rgb,
            prerequisites_of_calc={self.xd_ticket()},
        )
        self.DeclareVectorOutputPort(
            "frame_time", 1, lambda context, output: output.SetFromVector(
                context.get_discrete_state(self._time).value()[:1]
            ), prerequisites_of_calc={self.xd_ticket()},
        )
        self.bad_messages = 0
        self.last_error = ""

    def _calc_rgb(self, context, output) -> None:
        shown = context.get_discrete_state(self._time).value()[2]
        output.set_value(self._frames.get(shown, self._blank))

    def _update(self, context, discrete_state) -> None:
        message = self._message.Eval(context)
        if message.num_images < 1:
            return  # nothing received yet
        utime = float(message.header.utime)
        times = context.get_discrete_state(self._time).value()
        if utime == times[1]:
            return
        try:
            rgb, _ = decode_image_array(message)
        except CameraMessageError as error:
            self.bad_messages += 1
            self.last_error = str(error)
            discrete_state.get_mutable_vector().SetFromVector([times[0], utime, times[2]])
            return
        self._frames[utime] = fit_frame(rgb, *self._size)
        for old in [key for key in self._frames if key not in (utime, times[2])]:
            del self._frames[old]
        discrete_state.get_mutable_vector().SetFromVector([utime * 1e-6, utime, utime])


class ImageArraySender(LeafSystem):
    """Packs ``rgb_image`` frames into CAMERA messages stamped with the context time.

    .. pydrake_system::

        name: camera_sender
        input_ports:
        - rgb_image
        output_ports:
        - lcmt_image_array
    """

    def __init__(self, width: int, height: int, compression: str = "jpeg",
                 jpeg_quality: int = 95):
        super().__init__()
        self._compression, self._quality = compression, jpeg_quality
        self._rgb = self.DeclareAbstractInputPort(
            "rgb_image", AbstractValue.Make(np.zeros((height, width, 3), np.uint8))
        )
        self.DeclareAbstractOutputPort(
            "lcmt_image_array", lambda: AbstractValue.Make(lcmt_image_array()), self._calc
        )

    def _calc(self, context, output) -> None:
        utime = int(round(context.get_time() * 1e6))
        output.set_value(encode_image_array(self._rgb.Eval(context), utime, self._compression,
                                            self._quality))
