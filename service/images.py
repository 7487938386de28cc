"""Image decoding with limits checked *before* decompressing (no decompression bombs)."""

from __future__ import annotations

import struct

import numpy as np

from service.errors import InvalidArgument

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def encoded_size(data: bytes) -> tuple[int, int, str]:
    """(width, height, format) from a PNG or JPEG header; raises on anything else."""
    if data[:8] == PNG_MAGIC:
        if len(data) < 24 or data[12:16] != b"IHDR":
            raise ValueError("truncated PNG header")
        width, height = struct.unpack(">II", data[16:24])
        return width, height, "png"
    if data[:2] == b"\xff\xd8":
        i = 2
        while i + 4 <= len(data):
            if data[i] != 0xFF:
                raise ValueError("corrupt JPEG marker stream")
            marker = data[i + 1]
            if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
                i += 2
                continue
            length = struct.unpack(">H", data[i + 2:i + 4])[0]
            if marker in (0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF):
                if i + 9 > len(data):
                    break
                height, width = struct.unpack(">HH", data[i + 5:i + 9])
                return width, height, "jpeg"
            i += 2 + length
        raise ValueError("JPEG without a frame header")
    raise ValueError("not a PNG or JPEG")


def decode_encoded(data: bytes, max_pixels: int, field: str = "image.encoded") -> np.ndarray:
    """PNG/JPEG bytes -> (H, W, 3) uint8 RGB."""
    import cv2  # noqa: PLC0415

    if not data:
        raise InvalidArgument(field, "empty image")
    try:
        width, height, fmt = encoded_size(data)
    except (ValueError, struct.error) as exc:
        raise InvalidArgument(field, f"cannot read the image header ({exc})") from None
    _check_size(width, height, max_pixels, field)
    # IMREAD_COLOR_RGB (OpenCV >= 4.10) decodes straight to RGB: no second pass over the image
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR_RGB)
    if img is None or img.shape[0] != height or img.shape[1] != width:
        raise InvalidArgument(field, f"{fmt.upper()} data is corrupt or truncated")
    return img


def decode_raw(width: int, height: int, rgb8: bytes, max_pixels: int, field: str = "image.raw") -> np.ndarray:
    _check_size(width, height, max_pixels, field)
    expected = width * height * 3
    if len(rgb8) != expected:
        raise InvalidArgument(f"{field}.rgb8", f"has {len(rgb8)} bytes, expected width*height*3 = {expected}")
    return np.frombuffer(rgb8, dtype=np.uint8).reshape(height, width, 3)


def _check_size(width: int, height: int, max_pixels: int, field: str) -> None:
    if width <= 0 or height <= 0:
        raise InvalidArgument(field, f"image size {width}x{height} is empty")
    if width < 16 or height < 16:
        raise InvalidArgument(field, f"image size {width}x{height} is below the 16x16 minimum")
    if width * height > max_pixels:
        raise InvalidArgument(field, f"image of {width}x{height} pixels exceeds the limit of {max_pixels} pixels")
