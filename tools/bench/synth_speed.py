"""Benchmark of the synthetic generator: frames per second, KITTI and SAV, workers 1 and 2.

    python tools/bench/synth_speed.py                      # small sizes, 40 frames each (< 1 min)
    python tools/bench/synth_speed.py --frames 200 --kitti-size 1242x375 --sav-size 1920x1080

A benchmark, not a test: numbers depend on the machine (and on what else runs on it).
The worker pool's start-up (spawned processes importing numpy/cv2) is included; the CPU
column (this process plus its workers) shows the cost per frame when the machine is busy.
"""

from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
from pathlib import Path

from monobev_data.pipeline.synth import writers as synth_io


def _size(text: str) -> tuple[int, int]:
    w, _, h = text.lower().partition("x")
    return int(w), int(h)


def _cpu() -> float:
    """CPU seconds of this process and its reaped children (the pool's workers)."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=40, help="frames per measurement (default 40)")
    ap.add_argument("--kitti-size", type=_size, default=(621, 188), help="WxH (default 621x188, half KITTI)")
    ap.add_argument("--sav-size", type=_size, default=(960, 540), help="WxH (default 960x540, half SAV)")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="worker counts (default 1 2)")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    print(f"{'dataset':8s} {'size':>10s} {'workers':>7s} {'frames':>6s} {'seconds':>8s} {'frames/s':>9s} {'cpu ms/frame':>12s}")
    with tempfile.TemporaryDirectory(prefix="bench_synth_") as tmp:
        for name, writer, size in (("kitti", synth_io.write_kitti, a.kitti_size), ("sav", synth_io.write_sav, a.sav_size)):
            for w in a.workers:
                out = Path(tmp) / f"{name}_{w}"
                c0, t0 = _cpu(), time.perf_counter()
                writer(out, a.frames, a.seed, size=size, workers=w)
                dt, cpu = time.perf_counter() - t0, _cpu() - c0
                print(f"{name:8s} {size[0]:>5d}x{size[1]:<4d} {w:>7d} {a.frames:>6d} {dt:>8.2f} {a.frames / dt:>9.1f} "
                      f"{1000 * cpu / a.frames:>12.1f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
