"""Decoders of the same pixels, side by side: OpenCV against the candidates.

    python tools/bench/decode_speed.py [--frames 8] [--rounds 5] [--json out.json]

Image sets: synthetic KITTI PNGs (1242x375) and SAV JPEGs (1920x1080) made by the
project's generator, the real ``../shared/data`` samples where present, and 224x224 JPEG
crops cut from the SAV frames as the converter writes them (quality 95). Each decoder runs
in fresh processes with one thread and freed memory kept (as conversion workers run),
each decoded array kept until the next is made; ``--passes`` passes over the decoders in
turn (the machine's noise spread over all), ``--rounds`` rounds over the set in each
process; the time is the best round's. Also OpenCV with freed memory handed back (a process without
the project's memory setting). Every candidate's pixels are compared with OpenCV's
(channels swapped where it gives RGB). Ratios: ``cv2_vs_x`` = OpenCV's time / x's.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent
sys.path.insert(0, str(HERE))
from common import print_table  # noqa: E402

CANDIDATES = ("cv2", "cv2-freed", "ours", "simplejpeg", "pyspng", "imagecodecs")


def _decoder(name: str, fmt: str):
    """bytes -> BGR array of decoder ``name``, or None where it does not read ``fmt``."""
    import cv2
    import numpy as np

    if name in ("cv2", "cv2-freed"):
        return lambda d: cv2.imdecode(np.frombuffer(d, np.uint8), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    if name == "ours":
        from monobev_data.pipeline.sources import decode

        return lambda d: decode.pixels(d, fmt, "x")
    try:
        if name == "simplejpeg" and fmt == "jpg":
            import simplejpeg

            return lambda d: simplejpeg.decode_jpeg(d, "BGR")
        if name == "pyspng" and fmt == "png":
            import pyspng

            return lambda d: cv2.cvtColor(pyspng.load(d, "RGB"), cv2.COLOR_RGB2BGR)
        if name == "imagecodecs":
            import imagecodecs

            fn = imagecodecs.jpeg8_decode if fmt == "jpg" else imagecodecs.png_decode
            return lambda d: cv2.cvtColor(fn(d), cv2.COLOR_RGB2BGR)
    except ImportError:
        return None
    return None


def child(name: str, files: list[str], fmt: str, rounds: int) -> dict:
    import cv2
    import numpy as np

    from monobev_data.pipeline.sources.images import keep_freed_memory

    cv2.setNumThreads(1)
    if name != "cv2-freed":
        keep_freed_memory()
    fn = _decoder(name, fmt)
    if fn is None:
        return {}
    data = [Path(f).read_bytes() for f in files]
    ref = [cv2.imdecode(np.frombuffer(d, np.uint8), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION) for d in data]
    same = all(np.array_equal(fn(d), r) for d, r in zip(data, ref))
    del ref
    reps = max(1, int(0.3 / max(1e-4, _once(fn, data))))  # about 0.3 s a round
    times = []
    for _ in range(rounds):
        keep = None
        t = time.perf_counter()
        for _ in range(reps):
            for d in data:
                keep = fn(d)  # noqa: F841 (kept until the next is made)
        times.append((time.perf_counter() - t) / reps / len(data))
    return {"ms": [t * 1e3 for t in times], "same": same}


def _once(fn, data) -> float:
    t = time.perf_counter()
    for d in data:
        fn(d)
    return time.perf_counter() - t


def image_sets(tmp: Path, frames: int) -> list[tuple[str, str, list[str]]]:
    import cv2

    from monobev_data.pipeline.synth.writers import write_kitti, write_sav

    write_kitti(tmp / "k", frames, seed=0)
    write_sav(tmp / "s", frames, seed=0)
    sav = sorted(str(p) for p in (tmp / "s").rglob("*.jpg") if not p.stem.endswith("_b"))[:frames]
    sets = [("KITTI PNG 1242x375 (synthetic)", "png", sorted(str(p) for p in (tmp / "k").rglob("*.png"))),
            ("SAV JPEG 1920x1080 (synthetic)", "jpg", sav)]
    shared = ROOT / ".." / "shared" / "data"
    if (shared / "kitti_sample").is_dir():
        sets.append(("KITTI PNG (../shared/data)", "png", sorted(str(p) for p in (shared / "kitti_sample").rglob("*.png"))))
    if (shared / "sav_sample").is_dir():
        sets.append(("SAV JPEG (../shared/data)", "jpg", sorted(str(p) for p in (shared / "sav_sample").glob("*.jpg"))))
    crops = []
    for i, f in enumerate(sav):
        img = cv2.imread(f)
        for j in range(8):
            x, y = 100 + 200 * j, 300 + 40 * (j % 4)
            c = cv2.resize(img[y:y + 400, x:x + 300], (224, 224), interpolation=cv2.INTER_AREA)
            p = tmp / f"crop_{i}_{j}.jpg"
            p.write_bytes(cv2.imencode(".jpg", c, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes())
            crops.append(str(p))
    sets.append(("224x224 crop JPEG q95", "jpg", crops))
    return sets


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--passes", type=int, default=3)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--child", nargs=4, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child:
        name, fmt, rounds, files = a.child
        print(json.dumps(child(name, json.loads(files), fmt, int(rounds))))
        return []
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for label, fmt, files in image_sets(Path(tmp), a.frames):
            row, times = {"images": label, "n": len(files)}, {}
            for _ in range(a.passes):
                for name in CANDIDATES:
                    out = subprocess.run([sys.executable, __file__, "--child", name, fmt, str(a.rounds), json.dumps(files)],
                                         capture_output=True, text=True, check=True)
                    r = json.loads(out.stdout.strip().splitlines()[-1])
                    if r:
                        times.setdefault(name, []).extend(r["ms"])
                        row[f"{name}_same"] = r["same"]
            for name, ts in times.items():
                row[f"{name}_ms"] = round(min(ts), 3)
                row[f"{name}_median_ms"] = round(statistics.median(ts), 3)
            for name in CANDIDATES[1:]:
                if f"{name}_ms" in row:
                    row[f"cv2_vs_{name}"] = round(row["cv2_ms"] / row[f"{name}_ms"], 3)
            rows.append(row)
    cols = ["images", "n", "cv2_ms", "cv2-freed_ms", "ours_ms", "cv2_vs_ours", "simplejpeg_ms", "cv2_vs_simplejpeg",
            "pyspng_ms", "cv2_vs_pyspng", "imagecodecs_ms", "cv2_vs_imagecodecs", "ours_same"]
    print_table(rows, [c for c in cols if any(c in r for r in rows)])
    bad = [(r["images"], c[:-5]) for r in rows for c in r if c.endswith("_same") and not r[c]]
    if bad:
        print("pixels differ from OpenCV's:", bad)
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1))
    return rows


if __name__ == "__main__":
    main()
