"""Image decoding and encoding at the I/O edge: completeness checks, decode once, JPEG/PNG out."""

from __future__ import annotations

import cv2
import numpy as np

from ..errors import InputError

_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_PNG_END = b"IEND\xaeB`\x82"


def check_complete(data: bytes, path: str) -> None:
    """Reject empty, unknown or truncated PNG/JPEG bytes (cv2 silently decodes truncated files)."""
    if not data:
        raise InputError(path, None, "image file is empty")
    if data.startswith(_PNG_MAGIC):
        if not data.rstrip(b"\x00").endswith(_PNG_END):
            raise InputError(path, None, "truncated PNG (no IEND chunk at the end)")
    elif data.startswith(b"\xff\xd8"):
        # Some encoders pad after EOI; look for it near the end.
        if b"\xff\xd9" not in data[-64:]:
            raise InputError(path, None, "truncated JPEG (no end-of-image marker)")
    else:
        raise InputError(path, None, "not a PNG or JPEG file")


def decode_image(data: bytes, path: str) -> np.ndarray:
    """Bytes -> (H, W, 3) uint8 BGR. Raises :class:`InputError` naming ``path``."""
    check_complete(data, path)
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None or img.size == 0:
        raise InputError(path, None, "unreadable image (decoder failed)")
    return img


def decode_rgb(data: bytes, path: str) -> np.ndarray:
    """Bytes -> (H, W, 3) uint8 RGB (:func:`decode_image`, then BGR -> RGB)."""
    return cv2.cvtColor(decode_image(data, path), cv2.COLOR_BGR2RGB)


def encode_image(img_bgr: np.ndarray, fmt: str = "jpg", quality: int = 95, png_params: list[int] | None = None) -> bytes:
    """(H, W, 3) uint8 BGR -> JPEG or PNG bytes (deterministic for the same libjpeg/libpng).

    ``png_params``: cv2 PNG settings (default: zlib level 3)."""
    if fmt == "jpg":
        params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)]
    elif fmt == "png":
        params = png_params or [cv2.IMWRITE_PNG_COMPRESSION, 3]
    else:
        raise ValueError(f"image format {fmt!r} not supported (allowed: jpg, png)")
    ok, buf = cv2.imencode("." + fmt, img_bgr, params)
    if not ok:
        raise RuntimeError(f"cv2 could not encode a {img_bgr.shape} {img_bgr.dtype} array as {fmt}")
    return buf.tobytes()
