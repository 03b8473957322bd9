"""The decode module gives OpenCV's pixels for every variant of JPEG and PNG, whichever
decoder reads the file, or refuses it with one line; EXIF orientation is ignored."""

from __future__ import annotations

import io
import struct
import zlib

import cv2
import numpy as np
import pytest
from PIL import Image

from builders import image
from monobev_data.pipeline.errors import InputError
from monobev_data.pipeline.sources import decode, images

W, H = 161, 97  # odd sizes: partial MCUs and chroma blocks at the edges


def _bgr(seed=0):
    return image(W, H, seed=seed)


def _cv2_jpeg(img, *params):
    return cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90, *params])[1].tobytes()


def _pil(img: Image.Image, fmt: str, **kw) -> bytes:
    buf = io.BytesIO()
    img.save(buf, fmt, **kw)
    return buf.getvalue()


def _chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))


def _interlaced_png(rgb: np.ndarray) -> bytes:
    """An Adam7-interlaced 8-bit RGB PNG (neither OpenCV nor PIL writes one)."""
    h, w = rgb.shape[:2]
    raw = b""
    for y0, x0, dy, dx in ((0, 0, 8, 8), (0, 4, 8, 8), (4, 0, 8, 4), (0, 2, 4, 4), (2, 0, 4, 2), (0, 1, 2, 2), (1, 0, 2, 1)):
        sub = rgb[y0::dy, x0::dx]
        if sub.size:
            raw += b"".join(b"\x00" + row.tobytes() for row in sub)
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 1)
    return b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", zlib.compress(raw)) + _chunk(b"IEND", b"")


def _exif_orientation_6(jpeg: bytes) -> bytes:
    """``jpeg`` with an APP1 Exif segment saying Orientation = 6 (rotate 90 degrees clockwise)."""
    ifd = struct.pack("<H", 1) + struct.pack("<HHII", 0x0112, 3, 1, 6) + struct.pack("<I", 0)
    body = b"Exif\x00\x00" + b"II*\x00" + struct.pack("<I", 8) + ifd
    return jpeg[:2] + b"\xff\xe1" + struct.pack(">H", len(body) + 2) + body + jpeg[2:]


def _variants() -> dict[str, bytes]:
    bgr = _bgr(1)
    rgb = np.ascontiguousarray(bgr[..., ::-1])
    grey = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    pil_rgb = Image.fromarray(rgb)
    out = {
        "jpeg-baseline-420": _cv2_jpeg(bgr),
        "jpeg-progressive": _cv2_jpeg(bgr, cv2.IMWRITE_JPEG_PROGRESSIVE, 1),
        "jpeg-422": _cv2_jpeg(bgr, cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_422),
        "jpeg-444": _cv2_jpeg(bgr, cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444),
        "jpeg-411": _cv2_jpeg(bgr, cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_411),
        "jpeg-440": _cv2_jpeg(bgr, cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_440),
        "jpeg-grey": _cv2_jpeg(grey),
        "jpeg-grey-progressive": _cv2_jpeg(grey, cv2.IMWRITE_JPEG_PROGRESSIVE, 1),
        "jpeg-restart-markers": _cv2_jpeg(bgr, cv2.IMWRITE_JPEG_RST_INTERVAL, 2),
        "jpeg-optimized-huffman": _cv2_jpeg(bgr, cv2.IMWRITE_JPEG_OPTIMIZE, 1),
        "jpeg-pil-420": _pil(pil_rgb, "JPEG", quality=85),
        "jpeg-pil-progressive-444": _pil(pil_rgb, "JPEG", quality=95, progressive=True, subsampling=0),
        "jpeg-cmyk": _pil(pil_rgb.convert("CMYK"), "JPEG", quality=90),
        "jpeg-exif-orientation-6": _exif_orientation_6(_cv2_jpeg(bgr)),
        "png-rgb8": cv2.imencode(".png", bgr)[1].tobytes(),
        "png-rgba8": cv2.imencode(".png", np.dstack([bgr, grey]))[1].tobytes(),
        "png-rgb16": cv2.imencode(".png", bgr.astype(np.uint16) * 257 + 3)[1].tobytes(),
        "png-rgba16": cv2.imencode(".png", np.dstack([bgr, grey]).astype(np.uint16) * 251)[1].tobytes(),
        "png-grey8": cv2.imencode(".png", grey)[1].tobytes(),
        "png-grey16": cv2.imencode(".png", grey.astype(np.uint16) * 200)[1].tobytes(),
        "png-grey-alpha": _pil(Image.fromarray(np.dstack([grey, 255 - grey]), "LA"), "PNG"),
        "png-palette": _pil(pil_rgb.quantize(64), "PNG"),
        "png-palette-transparent": _pil(pil_rgb.quantize(16), "PNG", transparency=3),
        "png-1bit": _pil(Image.fromarray(grey > 128), "PNG"),
        "png-interlaced": _interlaced_png(rgb),
    }
    return out


VARIANTS = _variants()


def _fmt(name: str) -> str:
    return "jpg" if name.startswith("jpeg") else "png"


def _cv2(data: bytes, rgb=False) -> np.ndarray:
    flags = (cv2.IMREAD_COLOR_RGB if rgb else cv2.IMREAD_COLOR) | cv2.IMREAD_IGNORE_ORIENTATION
    return cv2.imdecode(np.frombuffer(data, np.uint8), flags)


@pytest.mark.parametrize("name", sorted(VARIANTS))
def test_every_variant_decodes_to_opencvs_pixels(name):
    data = VARIANTS[name]
    fmt, w, h = images.check_complete(data, name)
    for rgb in (False, True):
        got = decode.pixels(data, fmt, name, rgb=rgb)
        assert got.dtype == np.uint8 and got.shape == (h, w, 3)
        np.testing.assert_array_equal(got, _cv2(data, rgb), err_msg=name)
    np.testing.assert_array_equal(images.decode_image(data, name), _cv2(data))
    np.testing.assert_array_equal(images.decode_rgb(data, name), _cv2(data, rgb=True))


def test_the_fast_decoders_read_the_common_files():
    # what a camera or the converter writes goes to simplejpeg / pyspng, not to OpenCV
    calls = []
    real = decode._cv2_decode
    decode._cv2_decode = lambda buf, flags: calls.append(1) or real(buf, flags)
    try:
        for name in ("jpeg-baseline-420", "jpeg-progressive", "jpeg-444", "jpeg-grey", "jpeg-restart-markers",
                     "png-rgb8", "png-rgba8", "png-rgb16", "png-grey8", "png-interlaced"):
            decode.pixels(VARIANTS[name], _fmt(name), name)
        assert calls == []
        decode.pixels(VARIANTS["jpeg-cmyk"], "jpg", "cmyk")
        decode.pixels(VARIANTS["png-palette"], "png", "palette")
        assert calls == [1, 1]
    finally:
        decode._cv2_decode = real


def test_version_names_the_decoders_in_use():
    from monobev_data.pipeline.cli import decoders

    line = decoders()
    assert (f"JPEG simplejpeg {decode.simplejpeg.__version__}" in line) and "PNG pyspng 0.1." in line, line
    assert line.endswith(f"the rest OpenCV {cv2.__version__}") or f"OpenCV {cv2.__version__}." in line, line


def test_exif_orientation_is_ignored():
    data = VARIANTS["jpeg-exif-orientation-6"]
    assert images.image_size(data, "x.jpg") == ("jpg", W, H)
    img = images.decode_image(data, "x.jpg")
    assert img.shape == (H, W, 3)  # OpenCV's default (IMREAD_COLOR alone) gives (W, H, 3): rotated
    np.testing.assert_array_equal(img, _cv2(VARIANTS["jpeg-baseline-420"]))
    assert cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR).shape == (W, H, 3)


def test_a_buffer_is_written_into_when_it_fits():
    data = VARIANTS["jpeg-baseline-420"]
    buf = np.zeros((H, W, 3), np.uint8)
    got = decode.pixels(data, "jpg", "x", rgb=True, out=buf)
    assert np.shares_memory(got, buf)
    np.testing.assert_array_equal(buf, _cv2(data, rgb=True))
    other = np.zeros((H + 1, W, 3), np.uint8)  # not the file's size: a fresh array, the buffer untouched
    got = decode.pixels(data, "jpg", "x", rgb=True, out=other)
    assert not np.shares_memory(got, other) and not other.any()
    np.testing.assert_array_equal(got, _cv2(data, rgb=True))


@pytest.mark.parametrize("name, damage, reason", [
    ("jpeg-baseline-420", lambda d: d[: len(d) // 3] + b"\xff\xd9", r"incomplete or corrupt JPEG \(libjpeg: Corrupt JPEG data"),
    ("jpeg-progressive", lambda d: d[: len(d) // 2] + b"\xff\xd9", r"unreadable image \(decoder failed\)"),  # a scan header cut
    ("jpeg-progressive", lambda d: d[: len(d) * 3 // 4] + b"\xff\xd9", r"incomplete or corrupt JPEG \(libjpeg: "),
    ("jpeg-cmyk", lambda d: d[: len(d) // 3] + b"\xff\xd9", r"incomplete or corrupt JPEG \(libjpeg: "),
    ("png-rgb8", lambda d: d[:40] + bytes(len(d) - 52) + d[-12:], r"unreadable image \(decoder failed\)"),
    ("png-palette", lambda d: d[:60] + bytes(len(d) - 72) + d[-12:], r"unreadable image \(decoder failed\)"),
])
def test_damaged_files_are_refused_in_one_line(name, damage, reason):
    data = damage(VARIANTS[name])
    with pytest.raises(InputError, match=reason) as e:
        decode.pixels(data, _fmt(name), "bad.img")
    assert e.value.file == "bad.img" and "\n" not in str(e.value)


def _crops(out) -> dict[str, bytes]:
    import tarfile

    got = {}
    for shard in sorted((out / "shards").glob("*.tar")):
        with tarfile.open(shard) as t:
            got.update({m.name: t.extractfile(m).read() for m in t.getmembers() if m.name.endswith(".jpg")})
    return got


def test_a_converted_frame_with_exif_orientation_keeps_its_stored_pixels(tmp_path):
    # issue 27, item 8: boxes are pixel coordinates of the stored image, not of a rotated one
    from builders import rows, sav_folder, sav_line
    from monobev_data.pipeline import convert as C

    lines = [sav_line("f.jpg", "f_b.jpg", front=(0.1, 0.2, 0.3, 0.8))]
    for name, exif in (("plain", False), ("rotated", True)):
        src = sav_folder(tmp_path / name, lines, size=(192, 108))
        if exif:
            (src / "f.jpg").write_bytes(_exif_orientation_6((src / "f.jpg").read_bytes()))
        C.convert_sav(src, tmp_path / f"out_{name}", C.Options("sav"), workers=1, progress=False)
    (plain,), (rotated,) = rows(tmp_path / "out_plain"), rows(tmp_path / "out_rotated")
    assert rotated["image_size"] == plain["image_size"] == [192, 108]
    assert rotated["crop_window"] == plain["crop_window"]
    assert _crops(tmp_path / "out_rotated") == _crops(tmp_path / "out_plain")


def test_a_crop_decodes_into_a_callers_buffer_as_into_its_own():
    # the reader's path (images.decode_crop): a batch's slot, or a fresh array, the same pixels
    jpg = cv2.imencode(".jpg", image(224, 224, seed=4), [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
    png = cv2.imencode(".png", image(224, 224, seed=5))[1].tobytes()
    batch = np.zeros((2, 224, 224, 3), np.uint8)
    got = images.decode_crop(jpg, "a.front.jpg", out=batch[1])
    assert np.shares_memory(got, batch) and not batch[0].any()
    np.testing.assert_array_equal(got, images.decode_crop(jpg, "a.front.jpg"))
    np.testing.assert_array_equal(got, _cv2(jpg, rgb=True))
    got = images.decode_crop(png, "b.front.png", out=batch[0])  # PNG: no decoder writes into a buffer
    np.testing.assert_array_equal(got, _cv2(png, rgb=True))
    with pytest.raises(InputError, match=r"^c\.front\.jpg: unreadable image"):
        images.decode_crop(b"GIF89a" + bytes(40), "c.front.jpg")
