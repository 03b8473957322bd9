"""Image decoding and encoding at the I/O edge: whole-image checks, decode once, JPEG/PNG out.

:func:`decode_image` refuses, with :class:`InputError` naming the file, everything that is
not a whole PNG or JPEG:

- the header's size is read first (PNG ``IHDR``, JPEG ``SOF``) and an image of more than
  ``max_pixels`` (default :data:`DEFAULT_MAX_PIXELS`) is refused before any pixel is
  decoded: a 2.6 MB PNG can claim 30000x30000 (2.7 GB of pixels);
- PNG: the chunk structure is walked (each chunk's length, ``IEND`` last); libpng itself
  fails on a short or corrupt ``IDAT`` stream;
- JPEG: libjpeg only *warns* when the entropy-coded data end early ("premature end of
  data segment") and fills the rest with grey, so a JPEG cut to 20% with an ``FFD9``
  marker appended decodes "fine" with OpenCV; :mod:`.decode` turns such a warning into
  a refusal, whichever decoder reads the file.

The pixels themselves come from :func:`.decode.pixels` (per format the fastest decoder
that gives OpenCV's pixels; EXIF orientation ignored).
"""

from __future__ import annotations

import contextlib
import ctypes
import struct
import sys

import cv2
import numpy as np

from ..defaults import DEFAULT_MAX_PIXELS  # noqa: F401 (re-exported)
from ..errors import InputError
from . import decode

_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_JPEG_SOI = b"\xff\xd8"
_JPEG_EOI = b"\xff\xd9"
# Start-of-frame markers (baseline, extended, progressive, lossless; Huffman or arithmetic).
_SOF = frozenset((0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF))


def png_size(data: bytes, path: str) -> tuple[int, int]:
    """(width, height) from the IHDR chunk, after checking the whole chunk structure."""
    if len(data) < 33 or data[12:16] != b"IHDR":
        raise InputError(path, None, "truncated PNG (no IHDR header chunk)")
    width, height = struct.unpack_from(">II", data, 16)
    pos, n = 8, len(data)
    while True:
        if pos + 12 > n:
            raise InputError(path, None, f"truncated PNG (file ends at byte {n} inside a chunk header, before IEND)")
        length, ctype = struct.unpack_from(">I4s", data, pos)
        end = pos + 12 + length
        if end > n:
            raise InputError(path, None, f"truncated PNG (chunk {ctype!r} at byte {pos} needs {end} bytes, the file has {n})")
        if ctype == b"IEND":
            break
        pos = end
    if data[end:].strip(b"\x00"):
        raise InputError(path, None, f"PNG has {n - end} bytes of data after its IEND chunk")
    return width, height


def jpeg_size(data: bytes, path: str) -> tuple[int, int]:
    """(width, height) from the first SOF segment; the file must also end with EOI."""
    # Some encoders pad after EOI; look for it near the end.
    if _JPEG_EOI not in data[-64:]:
        raise InputError(path, None, "truncated JPEG (no end-of-image marker)")
    pos, n = 2, len(data)
    while pos + 4 <= n:
        if data[pos] != 0xFF:
            raise InputError(path, None, f"corrupt JPEG (no marker at byte {pos} of its header)")
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:  # standalone markers
            pos += 2
            continue
        if marker in (0xD9, 0xDA):
            break  # EOI or start of scan before any frame header
        (length,) = struct.unpack_from(">H", data, pos + 2)
        if marker in _SOF:
            if pos + 9 > n:
                break
            height, width = struct.unpack_from(">HH", data, pos + 5)
            return width, height
        pos += 2 + length
    raise InputError(path, None, "corrupt JPEG (no frame header with the image size before the image data)")


def image_size(data: bytes, path: str) -> tuple[str, int, int]:
    """(format 'png' or 'jpg', width, height) from the header, checking the file's structure."""
    if not data:
        raise InputError(path, None, "image file is empty")
    if data.startswith(_PNG_MAGIC):
        return ("png", *png_size(data, path))
    if data.startswith(_JPEG_SOI):
        return ("jpg", *jpeg_size(data, path))
    raise InputError(path, None, "not a PNG or JPEG file")


def check_complete(data: bytes, path: str, max_pixels: int = DEFAULT_MAX_PIXELS) -> tuple[str, int, int]:
    """What can be refused from the header alone: empty, unknown, truncated, zero-sized or
    too large (more than ``max_pixels``). Returns (format, width, height)."""
    fmt, w, h = image_size(data, path)
    if w == 0 or h == 0:
        raise InputError(path, None, f"image header gives a size of {w}x{h}")
    if w * h > max_pixels:
        raise InputError(path, None, f"image is {w}x{h} = {w * h / 1e6:.1f} megapixels, above the limit of "
                                     f"{max_pixels / 1e6:g} (a hostile or broken header?)")
    return fmt, w, h


def decode_image(data: bytes, path: str, *, max_pixels: int = DEFAULT_MAX_PIXELS) -> np.ndarray:
    """Bytes -> (H, W, 3) uint8 BGR of a whole PNG or JPEG, its stored pixels (EXIF
    orientation ignored), decoded by :func:`.decode.pixels`.

    Raises :class:`InputError` naming ``path`` for an empty, unknown, truncated or corrupt
    file and for an image above ``max_pixels`` (checked from the header, before decoding).
    """
    fmt = check_complete(data, path, max_pixels)[0]
    return decode.pixels(data, fmt, path)


def decode_rgb(data: bytes, path: str, *, max_pixels: int = DEFAULT_MAX_PIXELS) -> np.ndarray:
    """Bytes -> (H, W, 3) uint8 RGB: :func:`decode_image`'s checks and pixels, in RGB order."""
    fmt = check_complete(data, path, max_pixels)[0]
    return decode.pixels(data, fmt, path, rgb=True)


def decode_frame(data: bytes, path: str, *, max_pixels: int = DEFAULT_MAX_PIXELS) -> tuple[np.ndarray, bool]:
    """:func:`decode_image`'s checks and pixels in the order the decoder gives them at no
    cost: ((H, W, 3) uint8, True if RGB, False if BGR). For a frame that is only cropped,
    resized (per channel: the order does not change a value) and encoded
    (:func:`encode_image` with ``rgb=``): a KITTI PNG skips a full-frame swap."""
    fmt = check_complete(data, path, max_pixels)[0]
    rgb = decode.native_rgb(fmt)
    return decode.pixels(data, fmt, path, rgb=rgb), rgb


def decode_crop(data: bytes, path: str, out: np.ndarray | None = None) -> np.ndarray:
    """A shard's crop member -> (H, W, 3) uint8 RGB, straight from the decoder (into ``out``
    where the decoder can write into a caller's array of the crop's shape).

    For bytes the reader has checked against their table row (size and sha256), so none of
    :func:`decode_image`'s checks of strangers' files is needed on this hot path."""
    fmt = decode.sniff(data)
    if not fmt:
        raise InputError(path, None, "unreadable image (decoder failed)")
    return decode.pixels(data, fmt, path, rgb=True, out=out)


def encode_image(img_bgr: np.ndarray, fmt: str = "jpg", quality: int = 95, png_params: list[int] | None = None,
                 *, rgb: bool = False) -> bytes:
    """(H, W, 3) uint8 BGR (RGB with ``rgb=True``) -> JPEG or PNG bytes (deterministic for
    the same libjpeg/libpng; the same bytes for the same pixels in either order).

    ``png_params``: cv2 PNG settings (default: zlib level 3)."""
    if rgb:
        img_bgr = cv2.cvtColor(img_bgr, cv2.COLOR_RGB2BGR)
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


# glibc's mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3


def keep_freed_memory() -> None:
    """Keep freed memory in this process instead of handing it back to the kernel.

    By default glibc hands a freed frame's pages back to the kernel (a frame above its mmap
    threshold is unmapped, a heap top above its trim threshold is trimmed), so the next
    frame's decode faults every page in again and the kernel zeroes each (the page faults and
    times it saves: docs/benchmarks.md, "Behind the code"). Allocations up to 32 MB (glibc's
    maximum; a 4K frame is 25 MB) then come from the heap, which returns memory above 256 MB
    of free top. In a DataLoader worker each sample's tensors are freed a batch later, so it
    helps less there. Linux with glibc only; elsewhere nothing changes."""
    if sys.platform.startswith("linux"):
        try:
            mallopt = ctypes.CDLL(None).mallopt
        except (OSError, AttributeError):  # not glibc
            return
        mallopt(_M_MMAP_THRESHOLD, 32 << 20)
        mallopt(_M_TRIM_THRESHOLD, 256 << 20)


def worker_setup() -> None:
    """What a conversion worker process does first (pool workers, Ray tasks, and
    ``convert --workers 1`` in its own process): one OpenCV thread, freed memory kept.

    One OpenCV thread: one process per core already, and OpenCV's own thread pool (as many
    threads as cores, by default) only contends with the other workers on small crops. A
    forked child may call this only if it was forked inside :func:`opencv_fork_safe`."""
    cv2.setNumThreads(1)
    keep_freed_memory()


@contextlib.contextmanager
def opencv_fork_safe():
    """Fork worker processes inside this block: OpenCV's pool threads (started by any
    parallel cv2 call in this process, such as a large resize) do not survive a fork, and a
    child that then changes its thread count waits for them forever (``pthread_cond_destroy``
    in ``cv2.setNumThreads``). Here the count is 1, so the pool has no threads to lose; the
    caller's count comes back on exit. Measured: a 2-worker conversion from a process that
    had resized a 4000x4000 image hung in both workers' set-up; inside this block it runs."""
    n = cv2.getNumThreads()
    if n != 1:
        cv2.setNumThreads(1)
    try:
        yield
    finally:
        if n != 1:
            cv2.setNumThreads(n)
