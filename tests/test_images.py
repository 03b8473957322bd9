"""decode_image refuses what is not a whole image, and decodes the rest exactly as cv2 does."""

import os

import cv2
import numpy as np
import pytest

from builders import cut_jpeg, cut_png, image, jpeg_with_size, png_header_only, png_without_last_idat
from conftest import KITTI_SAMPLE, SAV_SAMPLE
from monobev_data.pipeline.errors import InputError
from monobev_data.pipeline.sources import images

PROGRESSIVE = (cv2.IMWRITE_JPEG_PROGRESSIVE, 1)


def _jpeg(w=320, h=180, extra=()):
    params = [cv2.IMWRITE_JPEG_QUALITY, 95, *extra]
    return cv2.imencode(".jpg", image(w, h, seed=1), params)[1].tobytes()


def _png(w=320, h=180):
    return cv2.imencode(".png", image(w, h, seed=2))[1].tobytes()


def _cv2(data):
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)


@pytest.mark.parametrize("data", [
    _jpeg(), _jpeg(641, 361), _jpeg(extra=PROGRESSIVE),
    _jpeg(extra=(cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444)), _png(), _png(1241, 376),
], ids=["jpeg", "jpeg-odd-size", "jpeg-progressive", "jpeg-444", "png", "png-odd-size"])
def test_whole_images_decode_exactly_as_cv2(data):
    np.testing.assert_array_equal(images.decode_image(data, "x"), _cv2(data))


@pytest.mark.parametrize("data", [_jpeg(), _png(1241, 376)], ids=["jpeg", "png"])
def test_a_frame_in_its_decoders_order_gives_the_same_crops(data):
    """decode_frame skips the full-frame swap where the decoder gives RGB (PNG via libspng);
    a crop resized and encoded from it with rgb= is the same bytes as from the BGR frame."""
    from monobev_data.pipeline.sources import crops, decode

    frame, rgb = images.decode_frame(data, "x")
    assert rgb == decode.native_rgb(decode.sniff(data))
    bgr = images.decode_image(data, "x")
    np.testing.assert_array_equal(frame[..., ::-1] if rgb else frame, bgr)
    window = (17, 9, 211, 150)
    assert images.encode_image(crops.crop(frame, window), rgb=rgb) == images.encode_image(crops.crop(bgr, window))


def test_real_frames_decode_exactly_as_cv2():
    files = sorted((KITTI_SAMPLE / "training" / "image_2").glob("*.png")) + sorted(SAV_SAMPLE.glob("*.jpg"))
    if not files:
        pytest.skip("real sample data not present (../shared/data)")
    for p in files:
        data = p.read_bytes()
        np.testing.assert_array_equal(images.decode_image(data, str(p)), _cv2(data))
        assert images.image_size(data, str(p))[1:] == _cv2(data).shape[1::-1]


@pytest.mark.parametrize("make, reason", [
    (lambda: b"", r"^x\.img: image file is empty$"),
    (lambda: b"GIF89a" + bytes(100), r"not a PNG or JPEG file"),
    (lambda: cut_jpeg(_jpeg()), r"incomplete or corrupt JPEG \(libjpeg: Corrupt JPEG data: premature end of data segment\)"),
    (lambda: cut_jpeg(_jpeg(), keep=0.97), r"incomplete or corrupt JPEG"),
    (lambda: cut_jpeg(_jpeg(extra=PROGRESSIVE), keep=0.6), r"incomplete or corrupt JPEG"),
    (lambda: _jpeg()[:-2000], r"truncated JPEG \(no end-of-image marker\)"),
    (lambda: _jpeg()[:2] + b"\x00" * 100 + b"\xff\xd9", r"corrupt JPEG \(no marker at byte 2"),
    (lambda: cut_png(_png()), r"truncated PNG \(chunk b'IDAT' at byte \d+ needs \d+ bytes, the file has \d+\)"),
    (lambda: _png()[:-12], r"truncated PNG \(file ends at byte \d+ inside a chunk header, before IEND\)"),
    (lambda: png_without_last_idat(_png()), r"unreadable image \(decoder failed\)"),
    (lambda: _png() + b"trailing junk", r"PNG has 13 bytes of data after its IEND chunk"),
    (lambda: png_header_only(0, 10), r"image header gives a size of 0x10"),
    (lambda: png_header_only(60000, 60000), r"image is 60000x60000 = 3600\.0 megapixels, above the limit of 100 "),
    (lambda: png_header_only(30000, 30000), r"image is 30000x30000"),
    (lambda: jpeg_with_size(_jpeg(), 65000, 65000), r"image is 65000x65000 = 4225\.0 megapixels"),
])
def test_refusals_name_the_file(make, reason):
    with pytest.raises(InputError, match=reason) as e:
        images.decode_image(make(), "x.img")
    assert e.value.file == "x.img" and e.value.line is None and "\n" not in str(e.value)


def test_the_pixel_limit_is_checked_before_decoding(monkeypatch):
    def boom(*args, **kw):
        raise AssertionError("decoded")
    monkeypatch.setattr(images.decode, "pixels", boom)
    with pytest.raises(InputError, match="above the limit"):
        images.decode_image(png_header_only(60000, 60000), "big.png")
    with pytest.raises(InputError, match="above the limit"):
        images.decode_image(jpeg_with_size(_jpeg(), 20000, 20000), "big.jpg")


def test_max_pixels_is_a_parameter():
    data = _png(320, 180)
    assert images.DEFAULT_MAX_PIXELS == 100_000_000
    assert images.decode_image(data, "x", max_pixels=320 * 180).shape == (180, 320, 3)
    with pytest.raises(InputError, match=r"320x180 = 0\.1 megapixels, above the limit of 0\.057599"):
        images.decode_image(data, "x", max_pixels=320 * 180 - 1)
    assert images.decode_rgb(data, "x", max_pixels=320 * 180)[0, 0].tolist() == _cv2(data)[0, 0, ::-1].tolist()


def test_opencv_errors_become_input_errors():
    # above OpenCV's own limit (2^30 pixels) when the caller raises max_pixels past it
    with pytest.raises(InputError, match=r"^x: unreadable image"):
        images.decode_image(png_header_only(40000, 40000), "x", max_pixels=10**10)


@pytest.mark.parametrize("fast", [True, False], ids=["simplejpeg", "opencv"])
def test_stderr_is_restored_and_other_output_passed_on(capfd, monkeypatch, fast):
    if not fast:  # OpenCV's path (CMYK files take it): libjpeg's warnings read from the C stderr
        monkeypatch.setattr(images.decode, "simplejpeg", None)
    with pytest.raises(InputError):
        images.decode_image(cut_jpeg(_jpeg()), "x")
    images.decode_image(_jpeg(), "x")
    os.write(2, b"after\n")
    assert capfd.readouterr().err == "after\n"  # libjpeg's warning became the error above, not stderr noise

    def noisy(buf, flags):
        os.write(2, b"unrelated\n")
        return _cv2(buf.tobytes())
    monkeypatch.setattr(images.decode, "simplejpeg", None)
    monkeypatch.setattr(images.decode, "_cv2_decode", noisy)
    assert images.decode_image(_jpeg(), "x").shape == (180, 320, 3)
    assert capfd.readouterr().err == "unrelated\n"


def test_stderr_is_restored_when_the_decoder_raises(capfd):
    def failing(buf):
        os.write(2, b"said before failing\n")
        raise RuntimeError("decoder blew up")
    with pytest.raises(RuntimeError, match="decoder blew up"):
        images.decode._TAP.call(failing, None)
    os.write(2, b"after\n")
    assert capfd.readouterr().err == "said before failing\nafter\n"
