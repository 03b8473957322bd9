"""Pixels from PNG or JPEG bytes: per format the fastest decoder that gives OpenCV's pixels.

Which decoder reads what (measured and argued in docs/decoding.md):

- JPEG: simplejpeg (libjpeg-turbo, ISLOW DCT and fancy upsampling as OpenCV's build) for
  baseline and progressive YCbCr, RGB and grayscale files, any subsampling. With
  ``strict=True`` it raises on libjpeg's corrupt-data warnings, which OpenCV only prints:
  a JPEG cut short with an end marker appended is refused. CMYK/YCCK files and anything
  simplejpeg does not read (arithmetic coding, 12-bit) go to OpenCV, whose decode runs
  with file descriptor 2 pointed at a temporary file so that libjpeg's warnings refuse the
  image there too (:class:`_StderrTap`).
- PNG: pyspng (libspng) for 8-bit grey and RGB(A) and 16-bit RGB(A) files, interlaced or
  not; palette, grey+alpha and 16-bit grey go to OpenCV (libpng).
- EXIF orientation is ignored everywhere: the stored pixels, as the labels' pixel
  coordinates see them (OpenCV is called with ``IMREAD_IGNORE_ORIENTATION``).

Whatever the decoder, the pixels are OpenCV's (tests/test_decode.py checks a corpus of
variants); a file a decoder fails on is refused with one line naming it
(:class:`~..errors.InputError`). The whole-file checks before decoding (truncation, the
pixel limit from the header) are :mod:`.images`'.
"""

from __future__ import annotations

import os
import tempfile
import threading

import cv2
import numpy as np

from ..errors import InputError

# Used where importable (``monobev-data -V`` names them by the same rule): wheels exist for
# every platform the project installs on, and OpenCV reads everything without them.
try:
    import simplejpeg
except ImportError:  # pragma: no cover
    simplejpeg = None
try:
    import pyspng
except ImportError:  # pragma: no cover
    pyspng = None

# libjpeg's warnings that mean the pixels are not all there (jerror.h JWRN_*).
JPEG_CORRUPT = ("Corrupt JPEG data", "Premature end of JPEG file", "Inconsistent progression sequence",
                "Invalid SOS parameters")
_JPEG_COLOURS = frozenset(("YCbCr", "RGB", "Gray"))  # what simplejpeg converts to BGR/RGB as OpenCV does
# PNG (bit depth, colour type) libspng gives OpenCV's pixels for: grey 8, RGB 8/16, RGBA 8/16
# (alpha dropped, not composited, as OpenCV does).
_SPNG_TYPES = frozenset(((8, 0), (8, 2), (16, 2), (8, 6), (16, 6)))
_FLAGS = {False: cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION, True: cv2.IMREAD_COLOR_RGB | cv2.IMREAD_IGNORE_ORIENTATION}


class _StderrTap:
    """Collects what C code writes to file descriptor 2 during a call (libjpeg's warnings).

    Process-wide (a file descriptor), so one call at a time; converter workers decode
    one frame at a time anyway."""

    def __init__(self):
        self.lock = threading.Lock()
        self.file = None

    def call(self, fn, *args):
        with self.lock:
            try:
                if self.file is None:
                    self.file = tempfile.TemporaryFile()
                saved = os.dup(2)
            except OSError:  # no stderr to redirect (a detached daemon): decode untapped
                return fn(*args), b""
            self.file.seek(0)
            self.file.truncate()
            os.dup2(self.file.fileno(), 2)
            try:
                out = fn(*args)
            except BaseException:
                self._restore(saved)
                os.write(2, self._said())  # nothing said meanwhile is lost
                raise
            self._restore(saved)
            return out, self._said()

    def _restore(self, saved: int) -> None:
        os.dup2(saved, 2)
        os.close(saved)

    def _said(self) -> bytes:
        self.file.seek(0)
        return self.file.read()


_TAP = _StderrTap()


def _cv2_decode(buf: np.ndarray, flags: int):
    return cv2.imdecode(buf, flags)


def _opencv(data: bytes, fmt: str, path: str, rgb: bool) -> np.ndarray:
    buf = np.frombuffer(data, np.uint8)
    try:
        if fmt == "jpg":
            img, said = _TAP.call(_cv2_decode, buf, _FLAGS[rgb])
        else:
            img, said = _cv2_decode(buf, _FLAGS[rgb]), b""
    except cv2.error as e:  # e.g. OpenCV's own size limit, above a raised max_pixels
        raise InputError(path, None, f"unreadable image ({str(e).strip().splitlines()[-1]})") from None
    bad = [ln for ln in said.splitlines() if ln.startswith(tuple(w.encode() for w in JPEG_CORRUPT))]
    if said and not bad:
        os.write(2, said)  # not libjpeg's complaint: pass it on
    if bad:
        raise InputError(path, None, f"incomplete or corrupt JPEG (libjpeg: {bad[0].decode('ascii', 'replace').strip()})")
    if img is None or img.size == 0:
        raise InputError(path, None, "unreadable image (decoder failed)")
    return img


def _jpeg(data: bytes, path: str, rgb: bool, out: np.ndarray | None) -> np.ndarray | None:
    """simplejpeg's pixels, or None where OpenCV decodes this file."""
    try:
        h, w, colour, _ = simplejpeg.decode_jpeg_header(data)
    except ValueError:
        return None
    if colour not in _JPEG_COLOURS:
        return None
    if out is not None and out.shape != (h, w, 3):
        out = None  # not the size the caller expected: a fresh array
    try:
        return simplejpeg.decode_jpeg(data, "RGB" if rgb else "BGR", strict=True, buffer=out)
    except ValueError as e:
        msg = str(e).strip()
        if msg.startswith(JPEG_CORRUPT):
            raise InputError(path, None, f"incomplete or corrupt JPEG (libjpeg: {msg.splitlines()[0]})") from None
        return None  # a file simplejpeg does not read (12-bit, arithmetic coding): OpenCV's turn


def _png(data: bytes, path: str, rgb: bool) -> np.ndarray | None:
    """libspng's pixels, or None where OpenCV decodes this file."""
    if len(data) < 29 or (data[24], data[25]) not in _SPNG_TYPES:
        return None
    try:
        img = pyspng.load(data, "RGB")
    except RuntimeError:
        raise InputError(path, None, "unreadable image (decoder failed)") from None
    return img if rgb else cv2.cvtColor(img, cv2.COLOR_RGB2BGR, dst=img)


def pixels(data: bytes, fmt: str, path: str, *, rgb: bool = False, out: np.ndarray | None = None) -> np.ndarray:
    """Bytes of a ``fmt`` ('jpg' or 'png') image -> (H, W, 3) uint8, BGR (or RGB), the stored
    pixels (EXIF orientation ignored). ``out``: a (H, W, 3) uint8 C-contiguous array the
    JPEG decoder may write into (returned then; any other size gets a new array).

    Raises :class:`InputError` naming ``path`` for data the decoder fails on. The file's
    structure and size are not checked here (:func:`.images.check_complete` does)."""
    img = None
    if fmt == "jpg" and simplejpeg is not None:
        img = _jpeg(data, path, rgb, out)
    elif fmt == "png" and pyspng is not None:
        img = _png(data, path, rgb)
    return _opencv(data, fmt, path, rgb) if img is None else img


def native_rgb(fmt: str) -> bool:
    """Whether ``fmt``'s fast decoder gives RGB (libspng does, and only RGB): a caller that
    takes either order saves the full-frame channel swap to BGR."""
    return fmt == "png" and pyspng is not None


def sniff(data: bytes) -> str:
    """'jpg', 'png', or '' from the first bytes."""
    return "jpg" if data[:2] == b"\xff\xd8" else "png" if data[:8] == b"\x89PNG\r\n\x1a\n" else ""

