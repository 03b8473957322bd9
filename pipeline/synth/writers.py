"""Writing synthetic datasets in their native layouts (the I/O edge of ``synth`` + ``render``).

Frame ``i`` of a run is a pure function of ``(seed, i, size)``: its RNG is
``np.random.default_rng([seed, i])``, so the bytes written do not depend on ``workers``.
Frames stream to disk one at a time (memory is flat in the number of frames); every file
is written atomically (``storage.files.atomic_write``), so a killed run never leaves a
half-written file under its final name.

KITTI layout (always flat, as the real benchmark)::

    OUT/training/image_2/NNNNNN.png  OUT/training/label_2/NNNNNN.txt  OUT/training/calib/NNNNNN.txt
    OUT/ImageSets/train.txt (even frame ids)  val.txt (odd ids)  trainval.txt (all)

SAV layout: below :data:`SAV_PART_SIZE` frames, flat::

    OUT/NNNNNN.jpg  OUT/NNNNNN_b.jpg  OUT/annotations.txt

from :data:`SAV_PART_SIZE` frames on, in parts of that many frames, each with its own
annotation file (frame paths relative to it), so no folder holds more than 10,000 images::

    OUT/part-0000/NNNNNN.jpg ... OUT/part-0000/annotations.txt  OUT/part-0001/...

Frame ids are 6 digits (more only past a million frames) and global across parts.
An annotation file is renamed into place after all its frames are written.
"""

from __future__ import annotations

import contextlib
import math
import multiprocessing as mp
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

import cv2
import numpy as np

from .. import progress as P
from ..sources import kitti
from ..sources.images import encode_image
from ..storage.files import atomic_open, atomic_write
from . import render
from . import scenes as synth

SAV_PART_SIZE = 5000  # frames per SAV part folder; runs of fewer frames stay flat
SAV_ANNOTATIONS = "annotations.txt"
JPEG_QUALITY = 92
MIN_SIZE = 32  # px, each side
# PNG: zlib level 1, Huffman only, the SUB filter: much faster than cv2's default on
# grainy frames at a similar size (pixels are lossless whatever the settings).
PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY,
              cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB]


# --- pure frame builders (no I/O) ------------------------------------------------------

def kitti_frame(scene: synth.Scene, P, size) -> tuple[np.ndarray, list[str]]:
    """Render a KITTI scene with projection ``P`` (3, 4): BGR image (H, W, 3) and label lines."""
    img, _, vis = render.render_frontal(scene, P, size)
    return img, synth.kitti_labels(scene, P, size, vis)


def sav_frame(scene: synth.Scene, size) -> tuple[np.ndarray, np.ndarray, list[synth.SceneObject]]:
    """Render a SAV scene: frontal (H, W, 3), bird's-eye (H, W, 3), and the vehicles
    that are visible enough in the frontal view to be annotated."""
    P = synth.sav_projection(size)
    front, _, vis = render.render_frontal(scene, P, size)
    bev = render.render_birdseye(scene, size, synth.sav_bev_m_per_px(size))
    return front, bev, [o for o, v in zip(scene.objects, vis) if v >= synth.SAV_MIN_VISIBLE]


# --- file helpers ----------------------------------------------------------------------

def frame_id_width(frames: int) -> int:
    """Digits of a frame id: 6, or more past a million frames."""
    return max(6, len(str(max(frames - 1, 0))))


def sav_frame_dir(out: Path, index: int, frames: int) -> Path:
    """Folder of SAV frame ``index`` in a run of ``frames`` (see the module docstring)."""
    return Path(out) if frames < SAV_PART_SIZE else Path(out) / f"part-{index // SAV_PART_SIZE:04d}"


# --- chunk workers (run in the pool; arguments are plain values) -----------------------

def _kitti_chunk(args) -> dict:
    out, seed, size, start, stop, width = args

    P = synth.kitti_calib(size)["P2"]
    calib = synth.kitti_calib_text(size).encode()
    counts: Counter = Counter()
    for i in range(start, stop):
        scene = synth.sample_kitti_scene(np.random.default_rng([seed, i]), size)
        img, lines = kitti_frame(scene, P, size)
        name = f"{i:0{width}d}"
        files = kitti.frame_names(name)
        atomic_write(Path(out) / files["image"], encode_image(img, "png", png_params=PNG_PARAMS))
        atomic_write(Path(out) / files["calib"], calib)
        atomic_write(Path(out) / files["label"], "".join(ln + "\n" for ln in lines).encode())
        counts.update(ln.split(" ", 1)[0] for ln in lines)
    return dict(counts)


def _sav_chunk(args) -> list[tuple[int, list[str]]]:
    out, seed, size, start, stop, width, frames = args
    P = synth.sav_projection(size)
    result = []
    for i in range(start, stop):
        scene = synth.sample_sav_scene(np.random.default_rng([seed, i]), size)
        front, bev, annotated = sav_frame(scene, size)
        d = sav_frame_dir(Path(out), i, frames)
        fn, bn = f"{i:0{width}d}.jpg", f"{i:0{width}d}_b.jpg"
        atomic_write(d / fn, encode_image(front, "jpg", JPEG_QUALITY))
        atomic_write(d / bn, encode_image(bev, "jpg", JPEG_QUALITY))
        result.append((i, [synth.sav_line(fn, bn, o, P, size) for o in annotated]))
    return result


def _worker_init() -> None:
    cv2.setNumThreads(1)  # the pool is the parallelism: no oversubscription by cv2's own threads


def _run_chunks(fn, chunks: list, workers: int):
    """Results of ``fn`` over ``chunks`` in order; a spawn pool when ``workers > 1``."""
    if workers <= 1 or len(chunks) <= 1:
        yield from map(fn, chunks)
        return
    # spawn, not fork: the caller may hold threads (torch, cv2) that fork would copy mid-lock.
    # An executor, not mp.Pool: a worker that dies while starting (a script without an
    # ``if __name__ == "__main__":`` guard re-runs itself in it) breaks the run instead of
    # being replaced by another that dies the same way, forever.
    try:
        with ProcessPoolExecutor(min(workers, len(chunks)), mp_context=mp.get_context("spawn"),
                                 initializer=_worker_init) as pool:
            yield from pool.map(fn, chunks)
    except BrokenProcessPool:
        raise RuntimeError("a synth worker process died before finishing its frames; from a script, call the "
                           "writers under `if __name__ == \"__main__\":` (the workers are spawned and import the "
                           "script), or pass workers=1") from None


def _chunks(frames: int, workers: int, part: int | None = None) -> list[tuple[int, int]]:
    step = max(1, min(32, math.ceil(frames / (max(workers, 1) * 4))))
    out, a = [], 0
    while a < frames:
        b = min(a + step, frames)
        if part:  # never straddle a part boundary
            b = min(b, (a // part + 1) * part)
        out.append((a, b))
        a = b
    return out


def _check(frames: int, size, workers: int) -> tuple[int, int]:
    if frames < 1:
        raise ValueError(f"frames must be at least 1, got {frames}")
    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    W, H = (int(v) for v in size)
    if W < MIN_SIZE or H < MIN_SIZE:
        raise ValueError(f"size must be at least {MIN_SIZE}x{MIN_SIZE}, got {W}x{H}")
    return W, H


# --- public writers --------------------------------------------------------------------

def write_kitti(out: Path, frames: int, seed: int, size=synth.KITTI_SIZE, workers: int = 1, progress: bool = False) -> dict:
    """Write ``frames`` synthetic KITTI object frames under ``out``; returns a summary
    (frames, size, seed, workers, objects per class, seconds, frames_per_second)."""
    size = _check(frames, size, workers)
    out = Path(out)
    for sub in (kitti.IMAGE_DIR, kitti.LABEL_DIR, kitti.CALIB_DIR, kitti.SPLIT_DIR):
        (out / sub).mkdir(parents=True, exist_ok=True)
    width = frame_id_width(frames)
    t0 = time.perf_counter()
    counts: Counter = Counter()
    tasks = [(str(out), int(seed), size, a, b, width) for a, b in _chunks(frames, workers)]
    with P.bar("synth kitti", frames, "frame", enabled=progress) as bar:
        for (a, b), c in zip(_chunks(frames, workers), _run_chunks(_kitti_chunk, tasks, workers)):
            counts.update(c)
            bar.update(b - a)
    ids = [f"{i:0{width}d}" for i in range(frames)]
    for name, sel in (("train", ids[0::2]), ("val", ids[1::2]), ("trainval", ids)):
        atomic_write(out / kitti.SPLIT_DIR / f"{name}.txt", "".join(s + "\n" for s in sel).encode())
    dt = time.perf_counter() - t0
    return {"dataset": "kitti", "out": str(out), "frames": frames, "size": list(size), "seed": int(seed),
            "workers": workers, "objects": dict(sorted(counts.items())), "seconds": round(dt, 3),
            "frames_per_second": round(frames / dt, 2) if dt > 0 else None}


def write_sav(out: Path, frames: int, seed: int, size=synth.SAV_SIZE, workers: int = 1, progress: bool = False) -> dict:
    """Write ``frames`` synthetic SAV frontal/bird's-eye pairs and annotation file(s) under
    ``out`` (layout: module docstring); returns a summary (frames, vehicles, annotation
    files, bev_m_per_px, seconds, frames_per_second)."""
    size = _check(frames, size, workers)
    out = Path(out)
    width = frame_id_width(frames)
    n_parts = 1 if frames < SAV_PART_SIZE else math.ceil(frames / SAV_PART_SIZE)
    for k in range(n_parts):
        sav_frame_dir(out, k * SAV_PART_SIZE, frames).mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    tasks = [(str(out), int(seed), size, a, b, width, frames)
             for a, b in _chunks(frames, workers, SAV_PART_SIZE if n_parts > 1 else None)]
    ann_files, vehicles = [], 0
    with contextlib.ExitStack() as part, P.bar("synth sav", frames, "frame", enabled=progress) as bar:
        # part: the open annotation file, committed when its part ends
        cur_dir, fh = None, None
        for chunk in _run_chunks(_sav_chunk, tasks, workers):
            for i, lines in chunk:
                d = sav_frame_dir(out, i, frames)
                if d != cur_dir:  # frames come in order: a new part starts, the old one is done
                    part.close()
                    cur_dir, fh = d, part.enter_context(atomic_open(d / SAV_ANNOTATIONS))
                    ann_files.append(str(d / SAV_ANNOTATIONS))
                fh.write("".join(ln + "\n" for ln in lines).encode())
                vehicles += len(lines)
                bar.update(1)
    dt = time.perf_counter() - t0
    return {"dataset": "sav", "out": str(out), "frames": frames, "size": list(size), "seed": int(seed),
            "workers": workers, "vehicles": vehicles, "annotation_files": ann_files,
            "bev_m_per_px": synth.sav_bev_m_per_px(size), "seconds": round(dt, 3),
            "frames_per_second": round(frames / dt, 2) if dt > 0 else None}
