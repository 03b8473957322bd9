"""Reduced-scale JPEG decoding: how close its crops come to the exact ones, and the time saved.

    python tools/bench/reduced_decode.py [--frames 8] [--rounds 5]

libjpeg can decode at 1/2, 1/4 and 1/8 of the size in the DCT domain. A frame whose every
crop is downscaled by a factor f >= 2 on its way to 224x224 could be decoded at the
largest such 1/2^k with 2^k <= f, its windows scaled by 1/2^k, and cropped from that.
For synthetic SAV frames (1920x1080) and windows of several sizes (224 px to 896 px, the
sizes where it would apply), this prints the PSNR of such crops against the exact ones
(full decode, ``crops.crop``) and the decode time of each scale (simplejpeg, one thread,
best round). Measurement only: nothing in the project decodes at reduced scale.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import print_table  # noqa: E402

SIDES = (224, 448, 672, 896)  # window sides: downscale factors 1, 2, 3, 4


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float("inf") if mse == 0 else 10 * np.log10(255.0 ** 2 / mse)


def _best(fn, rounds: int) -> float:
    ts = []
    for _ in range(rounds):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return min(ts)


def main(argv=None) -> list[dict]:
    import simplejpeg

    from monobev_data.pipeline.sources import crops
    from monobev_data.pipeline.sources.images import keep_freed_memory
    from monobev_data.pipeline.synth.writers import write_sav

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--rounds", type=int, default=5)
    a = ap.parse_args(argv)
    cv2.setNumThreads(1)
    keep_freed_memory()
    with tempfile.TemporaryDirectory() as tmp:
        write_sav(Path(tmp), a.frames, seed=0)
        data = [p.read_bytes() for p in sorted(Path(tmp).rglob("*.jpg")) if not p.stem.endswith("_b")][: a.frames]
    full = [simplejpeg.decode_jpeg(d, "BGR") for d in data]
    h, w = full[0].shape[:2]

    def scaled(d: bytes, k: int) -> np.ndarray:  # libjpeg's scale 1/k (the smallest that is at least this size)
        return simplejpeg.decode_jpeg(d, "BGR", min_height=-(-h // k), min_width=-(-w // k)) if k > 1 else \
            simplejpeg.decode_jpeg(d, "BGR")

    assert scaled(data[0], 2).shape[:2] == (-(-h // 2), -(-w // 2))
    rows = []
    times = {k: _best(lambda k=k: [scaled(d, k) for d in data], a.rounds) / len(data) for k in (1, 2, 4, 8)}
    for side in SIDES:
        f = side / crops.CROP_SIZE
        for k in (2, 4, 8):
            if k > f:
                continue
            scores = []
            for d, img in zip(data, full):
                small = scaled(d, k)
                sh, sw = small.shape[:2]
                for x1 in range(0, w - side, max(1, (w - side) // 6)):
                    y1 = (h - side) // 2
                    win = (x1, y1, x1 + side, y1 + side)
                    exact = crops.crop(img, win)
                    # the window in the reduced frame, rounded to its pixel grid
                    sx, sy = sw / w, sh / h
                    rw = (round(x1 * sx), round(y1 * sy), round((x1 + side) * sx), round((y1 + side) * sy))
                    scores.append(psnr(crops.crop(small, rw), exact))
            rows.append({"window_px": side, "downscale": round(f, 2), "dct_scale": f"1/{k}",
                         "psnr_db_median": round(statistics.median(scores), 1), "psnr_db_min": round(min(scores), 1),
                         "crops": len(scores), "decode_ms": round(times[k] * 1e3, 2),
                         "full_decode_ms": round(times[1] * 1e3, 2), "time_saved": f"{1 - times[k] / times[1]:.0%}"})
    print(f"{len(data)} synthetic SAV frames {w}x{h}; decode per frame: "
          + ", ".join(f"1/{k} {t * 1e3:.2f} ms" for k, t in times.items()))
    print_table(rows, list(rows[0]))
    return rows


if __name__ == "__main__":
    main()
