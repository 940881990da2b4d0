"""Images: raw and compressed, checked before decoding, and the image topics."""

from __future__ import annotations

import cv2
import numpy as np
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from std_msgs.msg import Header

from .errors import MessageError

# Encodings a camera driver commonly publishes, as (channels, dtype, OpenCV conversion to BGR).
_ENCODINGS = {
    "bgr8": (3, np.uint8, None),
    "rgb8": (3, np.uint8, cv2.COLOR_RGB2BGR),
    "bgra8": (4, np.uint8, cv2.COLOR_BGRA2BGR),
    "rgba8": (4, np.uint8, cv2.COLOR_RGBA2BGR),
    "mono8": (1, np.uint8, cv2.COLOR_GRAY2BGR),
    "8uc1": (1, np.uint8, cv2.COLOR_GRAY2BGR),
    "8uc3": (3, np.uint8, None),
    "uyvy": (2, np.uint8, cv2.COLOR_YUV2BGR_UYVY),
    "yuv422": (2, np.uint8, cv2.COLOR_YUV2BGR_UYVY),
    "yuyv": (2, np.uint8, cv2.COLOR_YUV2BGR_YUY2),
    "yuv422_yuy2": (2, np.uint8, cv2.COLOR_YUV2BGR_YUY2),
}
IMAGE_TRANSPORTS = ("raw", "compressed")
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# JPEG start-of-frame markers (baseline, progressive, lossless, arithmetic); C4, C8 and CC are
# other segments with the same high nibble.
_JPEG_FRAME_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


def image_topic(transport: str) -> tuple[type, str]:
    """The message type and the topic below ``<cam>/`` of a camera's images: 'raw' is the
    Image, 'compressed' image_transport's JPEG/PNG topic."""
    if transport == "compressed":
        return CompressedImage, "image_raw/compressed"
    if transport == "raw":
        return Image, "image_raw"
    raise ValueError(f"image transport '{transport}' is not one of {list(IMAGE_TRANSPORTS)}")


def image_to_array(
    message: Image, camera_info: CameraInfo | None = None, max_pixels: int | None = None
) -> np.ndarray:
    """(H, W, 3) uint8 BGR pixels of a sensor_msgs/Image, checked against its camera_info."""
    channels, row_bytes, conversion = _check_raw(message, camera_info, max_pixels)
    rows = np.frombuffer(bytes(message.data), np.uint8).reshape(message.height, message.step)
    pixels = rows[:, :row_bytes].reshape(message.height, message.width, channels)
    if conversion is None:
        return np.ascontiguousarray(pixels)
    return cv2.cvtColor(pixels if channels > 1 else pixels[..., 0], conversion)


def _check_raw(
    message: Image, camera_info: CameraInfo | None, max_pixels: int | None
) -> tuple[int, int, int | None]:
    """(channels, bytes of a row's pixels, OpenCV conversion) of a well-formed Image."""
    encoding = message.encoding.lower()
    if encoding not in _ENCODINGS:
        raise MessageError(
            f"image encoding '{message.encoding}' is not supported; use one of "
            f"{sorted(_ENCODINGS)}",
            "image_encoding",
        )
    channels, dtype, conversion = _ENCODINGS[encoding]
    row_bytes = message.width * channels * np.dtype(dtype).itemsize
    if message.width == 0 or message.height == 0 or message.step < row_bytes:
        raise MessageError(
            f"image {message.width}x{message.height} with step {message.step} is empty or its "
            f"step is shorter than a row of {row_bytes} bytes",
            "image_layout",
        )
    _check_pixels(message.width, message.height, max_pixels)
    if len(message.data) != message.step * message.height:
        raise MessageError(
            f"image holds {len(message.data)} bytes, but step x height = "
            f"{message.step * message.height}",
            "image_layout",
        )
    _check_size(message.width, message.height, camera_info)
    return channels, row_bytes, conversion


def compressed_image_size(data: bytes) -> tuple[int, int]:
    """(width, height) that a PNG or JPEG declares in its header, read without decoding.

    Raises:
        MessageError: for bytes that are neither, or whose header is cut short or declares
            an empty image.
    """
    if data.startswith(_PNG_SIGNATURE):
        if len(data) < 24 or data[12:16] != b"IHDR":
            raise MessageError("PNG without an IHDR header chunk", "compressed_format")
        width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    elif data.startswith(b"\xff\xd8"):
        width, height = _jpeg_size(data)
    else:
        raise MessageError(
            f"compressed image is neither PNG nor JPEG (it starts with {data[:8].hex(' ')})",
            "compressed_format",
        )
    if width == 0 or height == 0:
        raise MessageError(f"compressed image declares size {width}x{height}", "compressed_format")
    return width, height


def _jpeg_size(data: bytes) -> tuple[int, int]:
    """The frame size of a JPEG: its first start-of-frame segment's (width, height)."""
    position = 2
    while position + 4 <= len(data):
        if data[position] != 0xFF:
            break
        marker = data[position + 1]
        if marker == 0xFF:  # fill byte before a marker
            position += 1
            continue
        if marker in (0x01, *range(0xD0, 0xD8)):  # markers without a length
            position += 2
            continue
        if marker in (0xD9, 0xDA):  # end of image, start of scan: no frame header before
            break
        length = int.from_bytes(data[position + 2 : position + 4], "big")
        if marker in _JPEG_FRAME_MARKERS:
            if length < 7 or position + 9 > len(data):
                break
            height = int.from_bytes(data[position + 5 : position + 7], "big")
            width = int.from_bytes(data[position + 7 : position + 9], "big")
            return width, height
        if length < 2:
            break
        position += 2 + length
    raise MessageError(
        f"JPEG without a readable frame header (SOF) in its {len(data)} bytes",
        "compressed_format",
    )


def compressed_to_array(
    message: CompressedImage,
    camera_info: CameraInfo | None = None,
    max_pixels: int | None = None,
) -> np.ndarray:
    """(H, W, 3) uint8 BGR pixels of a JPEG or PNG sensor_msgs/CompressedImage; its size is
    checked from its header (against ``max_pixels`` and the camera_info) before decoding."""
    width, height = _check_compressed(message, camera_info, max_pixels)
    pixels = cv2.imdecode(np.frombuffer(bytes(message.data), np.uint8), cv2.IMREAD_COLOR)
    if pixels is None:
        raise MessageError(
            f"compressed image (format '{message.format}', {len(message.data)} bytes) does not "
            "decode as JPEG or PNG",
            "compressed_decode",
        )
    if pixels.shape[:2] != (height, width):
        raise MessageError(
            f"compressed image declares {width}x{height} but decodes to "
            f"{pixels.shape[1]}x{pixels.shape[0]}",
            "compressed_decode",
        )
    return pixels


def _check_compressed(
    message: CompressedImage, camera_info: CameraInfo | None, max_pixels: int | None
) -> tuple[int, int]:
    width, height = compressed_image_size(bytes(message.data))
    _check_pixels(width, height, max_pixels)
    _check_size(width, height, camera_info)
    return width, height


def check_image_message(
    message, camera_info: CameraInfo | None = None, max_pixels: int | None = None
) -> None:
    """What can be checked of an Image or CompressedImage without decoding it: the raw layout,
    or the compressed header's format and declared size; MessageError otherwise."""
    if isinstance(message, CompressedImage):
        _check_compressed(message, camera_info, max_pixels)
    else:
        _check_raw(message, camera_info, max_pixels)


def image_message_to_array(
    message, camera_info: CameraInfo | None = None, max_pixels: int | None = None
) -> np.ndarray:
    """Image or CompressedImage to (H, W, 3) BGR."""
    if isinstance(message, CompressedImage):
        return compressed_to_array(message, camera_info, max_pixels)
    return image_to_array(message, camera_info, max_pixels)


def _check_pixels(width: int, height: int, max_pixels: int | None) -> None:
    if max_pixels is not None and width * height > max_pixels:
        raise MessageError(
            f"image of {width}x{height} = {width * height} pixels is larger than "
            f"max_image_pixels {max_pixels}",
            "image_too_large",
        )


def _check_size(width: int, height: int, camera_info: CameraInfo | None) -> None:
    if camera_info is None or (camera_info.width == 0 and camera_info.height == 0):
        return
    if (width, height) != (camera_info.width, camera_info.height):
        raise MessageError(
            f"image is {width}x{height} but its camera_info says "
            f"{camera_info.width}x{camera_info.height}; the intrinsics would not fit it",
            "image_size",
        )


def array_to_image(pixels: np.ndarray, message_header: Header) -> Image:
    """A bgr8 Image from (H, W, 3) uint8 pixels."""
    pixels = np.ascontiguousarray(pixels, dtype=np.uint8)
    if pixels.ndim != 3 or pixels.shape[2] != 3:
        raise MessageError(f"pixels must be (H, W, 3) uint8 BGR, got {pixels.shape}", "pose_shape")
    height, width = pixels.shape[:2]
    return Image(
        header=message_header,
        height=height,
        width=width,
        encoding="bgr8",
        is_bigendian=0,
        step=3 * width,
        data=pixels.tobytes(),
    )


def array_to_compressed(
    pixels: np.ndarray, message_header: Header, quality: int = 90
) -> CompressedImage:
    """A JPEG CompressedImage (as image_transport's compressed plugin names it)."""
    ok, encoded = cv2.imencode(".jpg", pixels, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise MessageError(f"OpenCV could not JPEG-encode pixels of shape {pixels.shape}")
    return CompressedImage(
        header=message_header, format="bgr8; jpeg compressed bgr8", data=encoded.tobytes()
    )
