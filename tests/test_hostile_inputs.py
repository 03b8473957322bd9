"""Hostile and broken inputs through the real CLI: each case is refused with one line
``error: file:line: reason`` (exit 1, no traceback), skipped under ``--on-error skip``
where a single item is bad, or accepted when real files carry it (a byte-order mark).

Every fixture is a real-format tree written to tmp_path (tests/builders.py).
"""

from __future__ import annotations

import json
import os
import re
import threading
import time
from pathlib import Path

import cv2
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from builders import CALIB, car, cut_jpeg, cut_png, image, jpeg_with_size, kitti_tree, n_rejected, png_header_only, png_without_last_idat, rejects, sav_folder, sav_line
from monobev_data.pipeline.cli import app
from monobev_data.pipeline.storage.files import MAX_FILE_BYTES, MAX_LINE_BYTES

BOM = b"\xef\xbb\xbf"
LABEL = car(10, 10, 60, 50)  # one Car, 40 px tall
runner = CliRunner()


def _run(args) -> tuple[int, str]:
    r = runner.invoke(app, [str(a) for a in args])
    return r.exit_code, r.output


def _error_line(output: str) -> str:
    """The last line of the output, progress bars (carriage returns) stripped."""
    return output.strip().splitlines()[-1].rsplit("\r", 1)[-1].strip()


# ----------------------------------------------------------------------------- builders
def _kitti(tmp: Path, lines=(LABEL,), frames=("000000", "000001")) -> Path:
    return kitti_tree(tmp / "kitti", {f: list(lines) for f in frames})


def _label(tmp, data: bytes, frame="000000"):
    src = _kitti(tmp)
    (src / f"training/label_2/{frame}.txt").write_bytes(data)
    return ["convert", "kitti", src, tmp / "out", "--workers", 1]


def _calib(tmp, data: bytes):
    src = _kitti(tmp)
    (src / "training/calib/000000.txt").write_bytes(data)
    return ["convert", "kitti", src, tmp / "out", "--workers", 1]


def _png(tmp, make):
    src = _kitti(tmp)
    p = src / "training/image_2/000000.png"
    p.write_bytes(make(p.read_bytes()))
    return ["convert", "kitti", src, tmp / "out", "--workers", 1]


def _split_files(tmp, a: str, b: str):
    src = _kitti(tmp, frames=("000000", "000001", "000002"))
    (tmp / "train.txt").write_text(a)
    (tmp / "val.txt").write_text(b)
    return ["convert", "kitti", src, tmp / "out", "--split-file", tmp / "train.txt", "--split-file", tmp / "val.txt", "--workers", 1]


def _split_bom(tmp):
    src = _kitti(tmp)
    (src / "ImageSets").mkdir()
    (src / "ImageSets/train.txt").write_bytes(BOM + b"000000\n000001\n")
    return ["convert", "kitti", src, tmp / "out", "--split", "train", "--workers", 1]


def _split_name(tmp, name):
    src = _kitti(tmp)
    (src / "ImageSets").mkdir()
    (src / "ImageSets/train.txt").write_text("000000\n")
    return ["convert", "kitti", src, tmp / "out", "--split", name, "--workers", 1]


SAV_LINES = [sav_line("a.jpg", "a_b.jpg", vid=1), sav_line("b.jpg", "b_b.jpg", vid=2)]


def _sav(tmp, lines=SAV_LINES) -> Path:
    return sav_folder(tmp / "sav", list(lines))


def _sav_cmd(tmp, src=None):
    return ["convert", "sav", src or tmp / "sav", tmp / "out", "--workers", 1]


def _sav_annotations(tmp, data: bytes):
    src = _sav(tmp)
    (src / "annotations.txt").write_bytes(data)
    return _sav_cmd(tmp)


def _sav_line2(tmp, raw: bytes):
    """The second line replaced by ``raw`` (bytes), the first line good."""
    src = _sav(tmp)
    first = (src / "annotations.txt").read_bytes().splitlines()[0]
    (src / "annotations.txt").write_bytes(first + b"\n" + raw + b"\n")
    return _sav_cmd(tmp)


def _sav_frame(tmp, make, name="b.jpg"):
    src = _sav(tmp)
    p = src / name
    p.write_bytes(make(p.read_bytes()))
    return _sav_cmd(tmp)


def _outside(tmp) -> Path:
    out = tmp / "elsewhere"
    out.mkdir()
    cv2.imwrite(str(out / "secret.jpg"), image(192, 108, seed=9))
    return out


def _sav_symlinked_frame(tmp):
    src = _sav(tmp)
    os.remove(src / "b.jpg")
    (src / "b.jpg").symlink_to(_outside(tmp) / "secret.jpg")
    return _sav_cmd(tmp)


def _sav_symlinked_annotations(tmp):
    src = _sav(tmp)
    other = _outside(tmp) / "more.txt"
    other.write_text(sav_line("a.jpg", "a_b.jpg", vid=7) + "\n")
    (src / "more.txt").symlink_to(other)
    return _sav_cmd(tmp)


def _sav_symlinked_folder(tmp):
    src = _sav(tmp)
    (src / "linked").symlink_to(_outside(tmp), target_is_directory=True)
    (src / "annotations.txt").write_text(SAV_LINES[0] + "\n" + sav_line("linked/secret.jpg", "b_b.jpg", vid=3) + "\n")
    return _sav_cmd(tmp)


def _eval(tmp, result: bytes, *, label: bytes | None = None, extra=()):
    gt, pred = tmp / "label_2", tmp / "pred"
    gt.mkdir()
    pred.mkdir()
    (gt / "000000.txt").write_bytes(label if label is not None else (LABEL + "\n").encode())
    (pred / "000000.txt").write_bytes(result)
    return ["eval-kitti", gt, pred, "--out", tmp / "res" / "results.json", *extra]


def _result(label=LABEL, trunc_occ="-1 -1", score="0.9") -> bytes:
    f = label.split()
    return (" ".join([f[0], *trunc_occ.split(), *f[3:], score]) + "\n").encode()


def _eval_out_folder(tmp):
    args = _eval(tmp, _result())
    (tmp / "res").mkdir()
    return args[:-1] + [tmp / "res"]


def _fifo_unblocked_after(path: Path, seconds: float = 5.0) -> None:
    """``path`` made a FIFO; a writer opens and closes it once a reader waits (or gives up after
    ``seconds``), so code that still opens FIFOs reads them empty instead of hanging the test."""
    os.mkfifo(path)

    def unblock():
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            try:
                os.close(os.open(path, os.O_WRONLY | os.O_NONBLOCK))
                return
            except OSError:  # no reader yet
                time.sleep(0.05)
    threading.Thread(target=unblock, daemon=True).start()


def _kitti_special(tmp, rel: str, make):
    """One file of a KITTI tree replaced: ``make(path)`` makes the new one."""
    src = _kitti(tmp)
    p = src / "training" / rel
    p.unlink()
    make(p)
    return ["convert", "kitti", src, tmp / "out", "--workers", 1]


def _sparse(size: int):
    def make(p: Path):
        with open(p, "wb") as f:
            f.truncate(size)
    return make


def _sav_special(tmp, name: str, make):
    src = _sav(tmp)
    if (src / name).exists():
        (src / name).unlink()
    make(src / name)
    return _sav_cmd(tmp)


def _two_p2(tmp):
    args = _calib(tmp, CALIB.encode())
    p = Path(args[2]) / "training/calib/000000.txt"
    p.write_text(CALIB + CALIB.splitlines()[2] + "\n")
    return args


LABEL_B = LABEL.encode()
EXP = "Car 0.00 0 -1.50 1.0e+01 1.0E1 6.0e+01 5.0e+01 1.5e+00 1.60 3.90 1.00 1.60 2.0e+01 -1.55e+00"

# id -> (build(tmp) -> argv, expected). Expected: ("error", regex of the line after
# "error: ", anchored), or ("ok", {manifest field: value} or a callable(tmp) -> None).
CASES = {
    # item 8: Python's float() reads '3_4.38' as 34.38; hex and spelled-out numbers too
    "label-underscore-number": (lambda t: _label(t, LABEL.replace("20.00", "3_4.38").encode() + b"\n"),
                                ("error", r".*/training/label_2/000000\.txt:1: field 'z' is not a number: '3_4\.38'")),
    "label-hex-number": (lambda t: _label(t, LABEL.replace("1.60 3.90", "0x1A 3.90").encode() + b"\n"),
                         ("error", r".*/label_2/000000\.txt:1: field 'w' is not a number: '0x1A'")),
    "label-infinity": (lambda t: _label(t, LABEL.replace("3.90", "Infinity").encode() + b"\n"),
                       ("error", r".*/label_2/000000\.txt:1: field 'l' is not finite: 'Infinity'")),
    "label-nan": (lambda t: _label(t, LABEL.replace("20.00", "nan").encode() + b"\n"),
                  ("error", r".*/label_2/000000\.txt:1: field 'z' is not finite: 'nan'")),
    "label-non-ascii-digits": (lambda t: _label(t, LABEL.replace("20.00", "\u0662\u0660").encode() + b"\n"),
                               ("error", r".*/label_2/000000\.txt:1: field 'z' is not a number: '\u0662\u0660'")),
    "label-exponent-numbers": (lambda t: _label(t, EXP.encode() + b"\n"), ("ok", {"samples": 2})),
    "label-underscore-skip": (lambda t: _label(t, LABEL_B + b"\n" + LABEL.replace("20.00", "3_4.38").encode() + b"\n") + ["--on-error", "skip"],
                              ("ok", {"samples": 2, "rejected": 1})),
    # item 15: a UTF-8 byte-order mark at the start of a file (Windows editors)
    "label-bom": (lambda t: _label(t, BOM + LABEL_B + b"\n"), ("ok", {"samples": 2, "rejected": 0})),
    "calib-bom": (lambda t: _calib(t, BOM + CALIB.encode()), ("ok", {"samples": 2})),
    "split-list-bom": (_split_bom, ("ok", {"samples": 2, "splits": {"train": {"samples": 2, "shards": 1}}})),
    # item 14: NUL and bytes that are not UTF-8: file and line
    "label-nul-byte": (lambda t: _label(t, LABEL_B + b"\n" + LABEL_B.replace(b"Car", b"C\x00r") + b"\n"),
                       ("error", r".*/label_2/000000\.txt:2: NUL byte at column 2 \(a binary file\?\)")),
    "label-latin1": (lambda t: _label(t, LABEL_B + b"\nCar\xe9 " + LABEL_B[4:] + b"\n"),
                     ("error", r".*/label_2/000000\.txt:2: not UTF-8 text: byte 0xe9 at column 4")),
    "label-binary-skip": (lambda t: _label(t, b"\x89PNG\r\n\x1a\n\x00\x00") + ["--on-error", "skip"],
                          ("ok", {"samples": 1, "rejected": 1})),
    "calib-latin1": (lambda t: _calib(t, b"P2: 1 2\xff\n"), ("error", r".*/calib/000000\.txt:1: not UTF-8 text: byte 0xff at column 8")),
    # item 5: a frame in two split files (train/val leakage)
    "frame-in-two-split-files": (lambda t: _split_files(t, "000000\n000001\n", "000002\n000001\n"),
                                 ("error", r"frame 000001 is listed in two splits, .*/train\.txt and .*/val\.txt: a frame may belong to one split only")),
    "disjoint-split-files": (lambda t: _split_files(t, "000000\n000001\n", "000002\n"), ("ok", {"samples": 3})),
    # item 17: a split name is a plain file stem
    "split-name-with-slash": (lambda t: _split_name(t, "a/b"), ("error", r"--split 'a/b' is not a plain name .*")),
    "split-name-dotdot": (lambda t: _split_name(t, "../x"), ("error", r"--split '\.\./x' is not a plain name .*")),
    # item 3 / 10: images that are not whole, or too big to decode
    "png-truncated": (lambda t: _png(t, cut_png), ("error", r".*/image_2/000000\.png: truncated PNG \(chunk b'IDAT' .*")),
    "png-short-pixel-data": (lambda t: _png(t, png_without_last_idat), ("error", r".*/image_2/000000\.png: unreadable image \(decoder failed\)")),
    "png-huge-header": (lambda t: _png(t, lambda d: png_header_only(60000, 60000)),
                        ("error", r".*/image_2/000000\.png: image is 60000x60000 = 3600\.0 megapixels, above the limit of 100 .*")),
    "png-huge-header-skip": (lambda t: _png(t, lambda d: png_header_only(60000, 60000)) + ["--on-error", "skip"],
                             ("ok", {"samples": 1, "rejected": 1})),
    "max-pixels-flag": (lambda t: _label(t, LABEL_B + b"\n") + ["--max-pixels", 10000],
                        ("error", r".*/image_2/000000\.png: image is 160x90 = 0\.0 megapixels, above the limit of 0\.01 .*")),
    "max-pixels-flag-skip": (lambda t: _label(t, LABEL_B + b"\n") + ["--max-pixels", 10000, "--on-error", "skip"],
                             ("ok", {"samples": 0, "rejected": 2})),  # both frames refused
    "sav-split-name-dotdot": (lambda t: _sav_annotations(t, "\n".join(SAV_LINES).encode() + b"\n") + ["--split", "../x"],
                              ("error", r"split name '\.\./x' is not a plain name .*")),
    "png-truncated-skip": (lambda t: _png(t, cut_png) + ["--on-error", "skip"], ("ok", {"samples": 1, "rejected": 1})),
    "jpeg-cut-with-eoi": (lambda t: _sav_frame(t, cut_jpeg),
                          ("error", r".*/annotations\.txt:2: frontal frame b\.jpg: incomplete or corrupt JPEG \(libjpeg: Corrupt JPEG data: premature end of data segment\)")),
    "jpeg-cut-with-eoi-skip": (lambda t: _sav_frame(t, cut_jpeg) + ["--on-error", "skip"], ("ok", {"samples": 1, "rejected": 1})),
    "jpeg-huge-header": (lambda t: _sav_frame(t, lambda d: jpeg_with_size(d, 65000, 65000), "b_b.jpg"),
                         ("error", r".*/annotations\.txt:2: bird's-eye frame b_b\.jpg: image is 65000x65000 = 4225\.0 megapixels, above the limit of 100 .*")),
    # item 14: NUL in a SAV frame path; skip mode skips that line only
    "sav-nul-in-frame-path": (lambda t: _sav_line2(t, sav_line("b.jpg", "b_b.jpg").encode().replace(b"b.jpg", b"b.j\x00pg", 1)),
                              ("error", r".*/annotations\.txt:2: NUL byte at column 4 \(a binary file\?\)")),
    "sav-nul-in-frame-path-skip": (lambda t: _sav_line2(t, sav_line("b.jpg", "b_b.jpg").encode().replace(b"b.jpg", b"b.j\x00pg", 1)) + ["--on-error", "skip"],
                                   ("ok", {"samples": 1, "rejected": 1})),
    "sav-latin1-skip": (lambda t: _sav_line2(t, b"caf\xe9.jpg" + sav_line("", "b_b.jpg").encode()) + ["--on-error", "skip"],
                        ("ok", {"samples": 1, "rejected": 1})),
    "sav-underscore-number": (lambda t: _sav_line2(t, sav_line("b.jpg", "b_b.jpg", dist=34.38).replace("34.380", "3_4.38").encode()),
                              ("error", r".*/annotations\.txt:2: field 'distance' is not a number: '3_4\.38'")),
    "sav-bom": (lambda t: _sav_annotations(t, BOM + "\n".join(SAV_LINES).encode() + b"\n"),
                ("ok", lambda t: _sav_frames_are(t, ["a.jpg", "b.jpg"]))),
    # item 6 / 7: a symlink out of SRC is not followed (a frame named in a line, the walk)
    "sav-symlinked-frame": (_sav_symlinked_frame,
                            ("error", r".*/annotations\.txt:2: frontal frame b\.jpg: resolves to .*/elsewhere/secret\.jpg, outside the source folder .*")),
    "sav-symlinked-frame-skip": (lambda t: _sav_symlinked_frame(t) + ["--on-error", "skip"], ("ok", {"samples": 1, "rejected": 1})),
    "sav-frame-under-symlinked-folder": (_sav_symlinked_folder,
                                         ("error", r".*/annotations\.txt:2: frontal frame linked/secret\.jpg: resolves to .*/elsewhere/secret\.jpg, outside .*")),
    "sav-symlinked-annotation-file": (_sav_symlinked_annotations,
                                      ("error", r".*/sav/more\.txt: resolves to .*/elsewhere/more\.txt, outside the source folder .*")),
    # items 20 / 14 / 13: eval-kitti result files
    "eval-result-minus-one": (lambda t: _eval(t, _result()), ("ok", lambda t: _eval_ok(t, "devkit"))),
    "eval-result-bom-port": (lambda t: _eval(t, BOM + _result(), extra=["--protocol", "python-port"]), ("ok", lambda t: _eval_ok(t, "python-port"))),
    "eval-result-bad-truncation": (lambda t: _eval(t, _result(trunc_occ="2 -1")),
                                   ("error", r".*/pred/000000\.txt:1: truncated must lie in \[0, 1\] \(or -1 in a result line\), got '2'")),
    "eval-result-underscore-score": (lambda t: _eval(t, _result(score="0_9")), ("error", r".*/pred/000000\.txt:1: field 'score' is not a number: '0_9'")),
    "eval-result-latin1": (lambda t: _eval(t, b"Caf\xe9 -1 -1\n"), ("error", r".*/pred/000000\.txt:1: not UTF-8 text: byte 0xe9 at column 4")),
    "eval-label-minus-one": (lambda t: _eval(t, _result(), label=_result(score="")),
                             ("error", r".*/label_2/000000\.txt:1: occluded must be 0, 1, 2 or 3, got '-1'")),
    "eval-out-is-a-folder": (_eval_out_folder, ("error", r"--out .*/res is a folder: give the results file, e\.g\. --out .*/res/results\.json")),
    # issue 27 item 6: only regular files, read within a cap (docs/reliability.md)
    "label-fifo": (lambda t: _kitti_special(t, "label_2/000000.txt", _fifo_unblocked_after),
                   ("error", r".*/label_2/000000\.txt: not a regular file \(a FIFO\); only regular files are read")),
    "label-fifo-skip": (lambda t: _kitti_special(t, "label_2/000000.txt", _fifo_unblocked_after) + ["--on-error", "skip"],
                        ("ok", {"samples": 1, "rejected": 1})),
    "image-dev-zero": (lambda t: _kitti_special(t, "image_2/000000.png", lambda p: p.symlink_to("/dev/zero")),
                       ("error", r".*/image_2/000000\.png: not a regular file \(a character device\); only regular files are read")),
    "calib-dev-zero": (lambda t: _kitti_special(t, "calib/000000.txt", lambda p: p.symlink_to("/dev/zero")),
                       ("error", r".*/calib/000000\.txt: not a regular file \(a character device\); .*")),
    "label-dev-zero": (lambda t: _kitti_special(t, "label_2/000001.txt", lambda p: p.symlink_to("/dev/zero")),
                       ("error", r".*/label_2/000001\.txt: not a regular file \(a character device\); .*")),
    "label-above-cap": (lambda t: _kitti_special(t, "label_2/000000.txt", _sparse(MAX_FILE_BYTES + 1)),
                        ("error", rf".*/label_2/000000\.txt: {MAX_FILE_BYTES + 1} bytes, above the cap of {MAX_FILE_BYTES} bytes for this kind of file")),
    "sav-annotations-fifo": (lambda t: _sav_special(t, "more.txt", _fifo_unblocked_after),
                             ("error", r".*/sav/more\.txt: not a regular file \(a FIFO\); only regular files are read")),
    "sav-frame-fifo": (lambda t: _sav_special(t, "b.jpg", _fifo_unblocked_after),
                       ("error", r".*/annotations\.txt:2: frontal frame b\.jpg: not a regular file \(a FIFO\); .*")),
    "sav-line-above-cap": (lambda t: _sav_special(t, "more.txt", _sparse(MAX_LINE_BYTES + 10)),
                           ("error", rf".*/sav/more\.txt:1: line longer than {MAX_LINE_BYTES} bytes \(the cap for one line\)")),
    # issue 27 item 9: a value a float32 cannot hold, a singular P2, a key given twice
    "label-beyond-float32": (lambda t: _label(t, LABEL.replace("1.00 1.60 20.00", "1e308 1.60 20.00").encode() + b"\n"),
                             ("error", r".*/label_2/000000\.txt:1: field 'x' is beyond what a float32 holds \(\|value\| <= 3\.4e38\): '1e308'")),
    "sav-beyond-float32": (lambda t: _sav_line2(t, sav_line("b.jpg", "b_b.jpg").replace("12.500", "1e39").encode()),
                           ("error", r".*/annotations\.txt:2: field 'distance' is beyond what a float32 holds .*: '1e39'")),
    "calib-singular-p2": (lambda t: _calib(t, CALIB.replace(CALIB.splitlines()[2], "P2: " + " ".join(["0"] * 12)).encode()),
                          ("error", r".*/calib/000000\.txt:3: P2 is singular \(its left 3x3 block has no inverse\): not a camera projection")),
    "calib-two-p2": (_two_p2, ("error", r".*/calib/000000\.txt:6: P2 given twice \(first at line 3\); a calib file has one line per key")),
}


def _sav_frames_are(tmp, frames):
    assert rejects(tmp / "out") == []
    assert sorted(r["frame"] for r in pq.read_table(tmp / "out" / "tables").to_pylist()) == frames


def _eval_ok(tmp, protocol):
    res = json.loads((tmp / "res" / "results.json").read_text())
    assert res["protocol"] == protocol and res["n_frames"] == 1
    assert {r["n_gt"] for r in res["rows"] if r["class"] == "Car" and r["difficulty"] == "moderate"} == {1}


@pytest.mark.parametrize("case", sorted(CASES))
def test_hostile_input(case, tmp_path):
    build, (kind, want) = CASES[case]
    code, output = _run(build(tmp_path))
    assert "Traceback" not in output, output
    if kind == "error":
        assert code == 1, output
        line = _error_line(output)
        assert re.fullmatch("error: " + want, line), line
        assert not (tmp_path / "out" / "manifest.json").exists()
        return
    assert code == 0, output
    if callable(want):
        want(tmp_path)
        return
    manifest = json.loads((tmp_path / "out" / "manifest.json").read_text())  # every "ok" row converts into OUT
    for k, v in want.items():
        got = n_rejected(manifest) if k == "rejected" else manifest[k]
        assert got == v, (k, got)
    got = rejects(tmp_path / "out")
    assert len(got) == n_rejected(manifest)
    assert all(r["file"] and r["reason"] and "\n" not in r["reason"] for r in got)
