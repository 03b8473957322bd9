"""Real-format fixtures written to tmp_path: tiny KITTI trees and SAV folders."""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import cv2
import numpy as np

P2 = "7.070493e+02 0.0 6.040814e+02 4.575831e+01 0.0 7.070493e+02 1.805066e+02 -3.454157e-01 0.0 0.0 1.0 4.981016e-03"
CALIB = f"P0: {P2}\nP1: {P2}\nP2: {P2}\nP3: {P2}\nR0_rect: 1 0 0 0 1 0 0 0 1\n"


def car(x1, y1, x2, y2, cls="Car", trunc=0.0, occ=0, z=20.0):
    return f"{cls} {trunc:.2f} {occ} -1.50 {x1:.2f} {y1:.2f} {x2:.2f} {y2:.2f} 1.50 1.60 3.90 1.00 1.60 {z:.2f} -1.55"


def image(w: int, h: int, seed: int = 0) -> np.ndarray:
    """A textured BGR image (gradients + noise) so crops are distinguishable."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    img = np.stack([xx * 255 // max(w - 1, 1), yy * 255 // max(h - 1, 1), (xx + yy) % 256], -1).astype(np.uint8)
    return np.clip(img.astype(int) + rng.integers(-20, 20, img.shape), 0, 255).astype(np.uint8)


def kitti_tree(root: Path, frames: dict[str, list[str]], size=(160, 90), calib: str = CALIB) -> Path:
    """frames: id -> label lines. Writes training/{image_2,label_2,calib}."""
    t = Path(root) / "training"
    for d in ("image_2", "label_2", "calib"):
        (t / d).mkdir(parents=True, exist_ok=True)
    for i, (fid, lines) in enumerate(sorted(frames.items())):
        cv2.imwrite(str(t / "image_2" / f"{fid}.png"), image(*size, seed=i))
        (t / "label_2" / f"{fid}.txt").write_text("".join(ln + "\n" for ln in lines))
        (t / "calib" / f"{fid}.txt").write_text(calib)
    return Path(root)


def sav_line(frame, bev, vid=1, dist=12.5, yaw=90.0, front=(0.1, 0.2, 0.4, 0.6), top=(0.4, 0.3, 0.5, 0.5)):
    return ", ".join([frame, bev, f"{vid:09d}", "004067225593", f"{dist:.3f}", f"{yaw:.3f}", *(f"{v:.3f}" for v in front), *(f"{v:.3f}" for v in top)])


def sav_folder(root: Path, lines: list[str], size=(192, 108), name="annotations.txt") -> Path:
    """Writes every frame the lines name (as JPEG) and the annotation file."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    for i, ln in enumerate(lines):
        for f in (x.strip() for x in ln.split(",")[:2]):
            p = root / f
            if f.endswith(".jpg") and ".." not in f and not p.exists():
                p.parent.mkdir(parents=True, exist_ok=True)
                cv2.imwrite(str(p), image(*size, seed=i))
    (root / name).write_text("".join(ln + "\n" for ln in lines))
    return root


def sav_shards(root: Path, frames: int, shard_size: int, vehicles: int = 3, size=(96, 54)) -> str:
    """A converted SAV folder at ``root/out`` (``frames`` pairs of ``vehicles`` each, one
    worker), from sources written to ``root/src``; returns its path."""
    from monobev_data.pipeline import convert as C

    lines = [sav_line(f"{i:06d}.jpg", f"{i:06d}_b.jpg", vid=v) for i in range(frames) for v in range(vehicles)]
    sav_folder(Path(root) / "src", lines, size=size)
    C.convert_sav(Path(root) / "src", Path(root) / "out", C.Options("sav", shard_size=shard_size), workers=1, progress=False)
    return str(Path(root) / "out")


def rows(out) -> list[dict]:
    """Every table row of a shard folder, read the stock way: the tables folder is plain Parquet."""
    import pyarrow.parquet as pq

    return pq.read_table(Path(out) / "tables").to_pylist()


def tars(out) -> list[Path]:
    """The tar shards of a folder, sorted."""
    return sorted((Path(out) / "shards").glob("*.tar"))


def tree_bytes(out, records: bool = True) -> dict[str, bytes]:
    """Every file of a shard folder except the lock: relative name -> bytes. ``records=False``:
    the version records without their time (what two identical runs share)."""
    import json

    out = Path(out)
    got = {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file() and p.name != "_lock.json"}
    if not records:
        for k in [k for k in got if k.startswith("_versions/")]:
            doc = json.loads(got[k])
            got[k] = json.dumps({f: v for f, v in doc.items() if f not in ("time", "digest")}, sort_keys=True).encode()
    return got


# --- hostile bytes (tests/test_hostile_inputs.py, tests/test_images.py) --------------------

PNG_IEND = b"\x00\x00\x00\x00IEND\xaeB`\x82"


def png_header_only(w: int, h: int) -> bytes:
    """A well-formed PNG signature + IHDR claiming w x h, one empty IDAT, IEND: a tiny file
    whose header asks for a huge image."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)) + chunk(b"IDAT", zlib.compress(b"")) + PNG_IEND


def jpeg_with_size(data: bytes, w: int, h: int) -> bytes:
    """A JPEG's bytes with the size in its SOF header replaced (the entropy data unchanged)."""
    i = next(i for i in range(2, len(data) - 1) if data[i] == 0xFF and data[i + 1] in (0xC0, 0xC1, 0xC2))
    return data[:i + 5] + h.to_bytes(2, "big") + w.to_bytes(2, "big") + data[i + 9:]


def cut_jpeg(data: bytes, keep: float = 0.2) -> bytes:
    """The first ``keep`` of a JPEG with an end-of-image marker appended: cv2 decodes it
    without an error (the rest grey)."""
    return data[: int(len(data) * keep)] + b"\xff\xd9"


def cut_png(data: bytes, keep: float = 0.2) -> bytes:
    """The first ``keep`` of a PNG with an IEND chunk appended."""
    return data[: int(len(data) * keep)] + PNG_IEND


def png_without_last_idat(data: bytes) -> bytes:
    """A PNG whose last IDAT chunk is dropped: every chunk whole, the pixel data short."""
    pos, last = 8, None
    while data[pos + 4:pos + 8] != b"IEND":
        n = struct.unpack(">I", data[pos:pos + 4])[0]
        if data[pos + 4:pos + 8] == b"IDAT":
            last = (pos, pos + 12 + n)
        pos += 12 + n
    return data[:last[0]] + data[last[1]:]


def synth_shards(root: Path, sav_frames: int, kitti_frames: int, sav_seed: int, kitti_seed: int) -> dict[str, str]:
    """Synthetic SAV (320x180) and KITTI sources under ``root``, each converted with
    8 objects a shard: {"sav": shards, "kitti": shards, "root": root}."""
    from monobev_data.pipeline.convert import Options, convert_kitti, convert_sav
    from monobev_data.pipeline.synth import writers

    writers.write_sav(root / "sav", sav_frames, seed=sav_seed, size=(320, 180))
    writers.write_kitti(root / "kitti", kitti_frames, seed=kitti_seed)
    convert_sav(root / "sav", root / "sav_sh", Options("sav", shard_size=8), progress=False)
    convert_kitti(root / "kitti", root / "kitti_sh", Options("kitti", shard_size=8), progress=False)
    return {"sav": str(root / "sav_sh"), "kitti": str(root / "kitti_sh"), "root": str(root)}


def rejects(out) -> list[dict]:
    """Every rejects line of a shard folder's current version (its listed rejects files, in order)."""
    import json

    out = Path(out)
    m = json.loads((out / "manifest.json").read_text())
    return [json.loads(ln) for r in m["rejects"] for ln in (out / r["name"]).read_text().splitlines()]


def n_rejected(m: dict) -> int:
    """A version 3 manifest's rejects, objects and whole files together."""
    return m["rejected"]["objects"] + m["rejected"]["files"]
