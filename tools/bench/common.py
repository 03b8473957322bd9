"""Shared helpers of the benchmark scripts: synthetic SAV sources, peak RSS of a child, tables."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np


def write_sav_lines(root: Path, lines: int, frames: int = 200, per_frame: int = 5, size=(128, 72)) -> Path:
    """An SAV folder of ``lines`` annotation lines over a pool of ``frames`` small JPEG
    pairs (line i names frame (i // per_frame) % frames): memory, not pixels, is measured."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for i in range(frames):
        img = rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)
        cv2.imwrite(str(root / f"{i:06d}.jpg"), img)
        cv2.imwrite(str(root / f"{i:06d}_b.jpg"), img[::-1])
    with open(root / "annotations.txt", "w") as f:
        for i in range(lines):
            fr = (i // per_frame) % frames
            x = 0.1 + 0.1 * (i % per_frame)
            f.write(f"{fr:06d}.jpg, {fr:06d}_b.jpg, {i:09d}, 004067225593, 12.500, 90.000, "
                    f"{x:.3f}, 0.300, {x + 0.08:.3f}, 0.600, 0.400, 0.300, 0.500, 0.500\n")
    return root


def run_child(cmd: list[str], env: dict | None = None) -> tuple[float, float]:
    """(wall seconds, peak RSS MB of the largest waited-for descendant) of a command.

    Runs through a fresh Python so RUSAGE_CHILDREN covers only this command's processes.
    """
    code = ("import resource, subprocess, sys, time, json; t = time.perf_counter(); "
            "rc = subprocess.run(sys.argv[1:]).returncode; "
            "print(json.dumps([rc, time.perf_counter() - t, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss]))")
    out = subprocess.run([sys.executable, "-c", code, *cmd], capture_output=True, text=True, env={**os.environ, **(env or {})})
    rc, wall, rss_kb = json.loads(out.stdout.strip().splitlines()[-1])
    if rc != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({rc}): {out.stderr[-2000:]}")
    return wall, rss_kb / 1024


def cli() -> list[str]:
    return [sys.executable, "-m", "monobev_data"]


def timed(fn, *args, **kw) -> tuple[float, object]:
    t = time.perf_counter()
    r = fn(*args, **kw)
    return time.perf_counter() - t, r


def print_table(rows: list[dict], cols: list[str]) -> None:
    widths = {c: max(len(c), *(len(str(r.get(c, ""))) for r in rows)) for c in cols}
    print("  ".join(c.ljust(widths[c]) for c in cols))
    for r in rows:
        print("  ".join(str(r.get(c, "")).ljust(widths[c]) for c in cols))


def spread(ratios: list[float]) -> str:
    """Paired per-round ratios as "min-max, median m" (one round: the value): how far the
    machine's noise moves a ratio whose table value is the ratio of the best times."""
    if not ratios:
        return ""
    r = sorted(ratios)
    med = r[len(r) // 2] if len(r) % 2 else (r[len(r) // 2 - 1] + r[len(r) // 2]) / 2
    return f"{r[0]:.3g}" if len(r) == 1 else f"{r[0]:.3g}-{r[-1]:.3g}, median {med:.3g}"


def profile_rows(prof, top: int = 15) -> list[dict]:
    """The ``top`` functions of a finished cProfile.Profile by own time, as table rows."""
    import io
    import pstats

    st = pstats.Stats(prof, stream=io.StringIO())
    total = sum(v[2] for v in st.stats.values())
    rows = sorted(st.stats.items(), key=lambda kv: -kv[1][2])[:top]
    return [{"function": f"{Path(k[0]).name}:{k[1]}({k[2]})", "own_s": round(v[2], 3), "cum_s": round(v[3], 3),
             "share": round(v[2] / total, 3) if total else 0.0, "calls": v[1]} for k, v in rows]
