"""Conversion throughput against the decode floor and a naive per-object loop (issue 7, item 1).

    python tools/bench/convert_speed.py --frames 200 --workers 2

For each of KITTI (1242x375 PNG) and SAV (1920x1080 JPEG pairs) synthetic sources:

* ours:  ``convert_kitti`` / ``convert_sav`` (plan, decode each frame once, crop, encode,
         write tar + Parquet + manifest), timed end to end in this process;
* floor: every source frame the conversion decodes (KITTI: the frames with at least one
         object; SAV: every frontal and bird's-eye frame), read and ``cv2.imdecode``d once,
         nothing else, in a spawn process pool of the same size;
* naive: per object, ``cv2.imread`` the frame again (SAV: both frames), crop, resize to
         224x224 and JPEG-encode (discarded), in the same pool; at most ``--naive-objects``
         objects (a throughput, in objects/s).

Ratios: ``ours_vs_floor`` = ours time / floor time (goal <= 1.25), ``naive_vs_ours`` =
ours objects/s / naive objects/s. Ours and the floor run ``--repeats`` times, alternately,
and the best time of each is kept (these machines are shared). ``--profile`` adds the top functions of a one-process
conversion under cProfile.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import multiprocessing as mp
import os
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import print_table, profile_rows  # noqa: E402

GOAL_VS_FLOOR = 1.25


# --- pool workers (module level: spawn pickles them by name) ---------------------------

def _init() -> None:
    import cv2

    cv2.setNumThreads(1)  # as the conversion's workers


def _decode_files(paths: list[str]) -> int:
    import cv2
    import numpy as np

    n = 0
    for p in paths:
        with open(p, "rb") as f:
            img = cv2.imdecode(np.frombuffer(f.read(), np.uint8), cv2.IMREAD_COLOR)
        n += img is not None
    return n


def _naive_objects(jobs: list[tuple]) -> int:
    """jobs: (path, window[, path, window]) -> decode per object, crop, resize, encode."""
    import cv2

    for job in jobs:  # one object: one (KITTI) or two (SAV) frames
        for path, (x1, y1, x2, y2) in zip(job[0::2], job[1::2]):
            img = cv2.imread(path, cv2.IMREAD_COLOR)
            crop = cv2.resize(img[y1:y2, x1:x2], (224, 224), interpolation=cv2.INTER_LINEAR)
            cv2.imencode(".jpg", crop, [cv2.IMWRITE_JPEG_QUALITY, 95])
    return len(jobs)


def _chunks(items: list, n: int) -> list[list]:
    n = max(1, min(n, len(items)))
    return [items[i::n] for i in range(n)]


def _pool_map(fn, items: list, workers: int) -> tuple[float, int]:
    """Wall seconds (pool start included, as for the conversion) and the summed result."""
    t = time.perf_counter()
    if workers <= 1:
        _init()
        r = fn(items)
    else:
        with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_init) as pool:
            r = sum(pool.map(fn, _chunks(items, workers * 4)))
    return time.perf_counter() - t, r


# --- sources and their work lists --------------------------------------------------------

def _kitti_work(src: Path, out: Path) -> tuple[list[str], list[tuple]]:
    from monobev_data.pipeline.format.tables import read_table

    t = read_table(str(out), columns=["frame", "crop_window"]).to_pylist()
    frames = sorted({r["frame"] for r in t})
    img = lambda f: str(src / "training" / "image_2" / f"{f}.png")  # noqa: E731
    return [img(f) for f in frames], [(img(r["frame"]), tuple(r["crop_window"])) for r in t]


def _sav_work(src: Path) -> tuple[list[str], list[tuple]]:
    import cv2

    from monobev_data.pipeline.sources import crops, sav

    lines = (src / "annotations.txt").read_text().splitlines()
    objs = [sav.parse_sav_line(t, "annotations.txt", i) for i, t in sav.iter_lines(lines)]
    frames = sorted({o.frame for o in objs} | {o.birdseye for o in objs})
    sizes = {}  # synthetic frames all share one size per view
    for name in {objs[0].frame, objs[0].birdseye} if objs else ():
        h, w = cv2.imread(str(src / name)).shape[:2]
        sizes[name] = (w, h)
    fw, fh = sizes.get(objs[0].frame, (0, 0)) if objs else (0, 0)
    tw, th = sizes.get(objs[0].birdseye, (0, 0)) if objs else (0, 0)
    jobs = []
    for o in objs:
        fwin, twin = crops.sav_window(o.front_rel, fw, fh), crops.sav_window(o.top_rel, tw, th)
        if crops.window_error(fwin) or crops.window_error(twin):
            continue
        jobs.append((str(src / o.frame), fwin, str(src / o.birdseye), twin))
    return [str(src / f) for f in frames], jobs


def _profile(dataset: str, src: Path, out: Path, shard_size: int, top: int) -> list[dict]:
    """Top functions (by own time) of a one-process conversion."""
    from monobev_data.pipeline.convert import Options, convert_kitti, convert_sav

    conv = convert_kitti if dataset == "kitti" else convert_sav
    prof = cProfile.Profile()
    prof.enable()
    conv(str(src), str(out), Options(dataset, shard_size=shard_size), workers=1, progress=False)
    prof.disable()
    return profile_rows(prof, top)


def bench_one(dataset: str, tmp: Path, frames: int, workers: int, shard_size: int, naive_objects: int,
              profile: bool, repeats: int = 2, seed: int = 0) -> dict:
    from monobev_data.pipeline.synth import writers as synth_io
    from monobev_data.pipeline.convert import Options, convert_kitti, convert_sav

    src, out = tmp / f"{dataset}-src", tmp / f"{dataset}-out"
    writer = synth_io.write_kitti if dataset == "kitti" else synth_io.write_sav
    writer(src, frames, seed, workers=max(1, workers))
    opts = Options(dataset, shard_size=shard_size)
    conv = convert_kitti if dataset == "kitti" else convert_sav

    ours_s = floor_s = float("inf")
    for _ in range(max(1, repeats)):  # alternate ours and floor; keep the best of each (shared machines)
        t = time.perf_counter()
        manifest = conv(str(src), str(out), opts, workers=workers, progress=False)
        ours_s = min(ours_s, time.perf_counter() - t)
        files, jobs = _kitti_work(src, out) if dataset == "kitti" else _sav_work(src)
        f_s, decoded = _pool_map(_decode_files, files, workers)
        floor_s = min(floor_s, f_s)
    objects = manifest["samples"]
    jobs = jobs[:naive_objects] if naive_objects > 0 else jobs
    naive_s, naive_n = _pool_map(_naive_objects, jobs, workers)

    ours_ops, naive_ops = objects / ours_s, naive_n / naive_s
    row = {
        "dataset": dataset, "frames": frames, "decoded_frames": decoded, "objects": objects,
        "shards": len(manifest["shards"]), "workers": workers, "repeats": repeats,
        "ours_s": round(ours_s, 2), "floor_s": round(floor_s, 2),
        "ours_obj_per_s": round(ours_ops, 1), "naive_obj_per_s": round(naive_ops, 1), "naive_objects": naive_n,
        "ours_vs_floor": round(ours_s / floor_s, 3), "goal_vs_floor": GOAL_VS_FLOOR,
        "naive_vs_ours": round(ours_ops / naive_ops, 2),
    }
    row["met"] = row["ours_vs_floor"] <= GOAL_VS_FLOOR
    if profile:
        row["profile"] = _profile(dataset, src, tmp / f"{dataset}-prof", shard_size, 15)
    return row


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=200, help="synthetic source frames per dataset")
    ap.add_argument("--datasets", default="kitti,sav")
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1), help="processes for ours, floor and naive alike")
    ap.add_argument("--shard-size", type=int, default=128,
                    help="objects per shard: a conversion runs one process per shard, so keep shards >= workers")
    ap.add_argument("--naive-objects", type=int, default=400, help="objects the naive loop converts (0: all)")
    ap.add_argument("--repeats", type=int, default=2, help="runs of ours and of the floor (best of each is kept)")
    ap.add_argument("--profile", action="store_true", help="also cProfile a one-process conversion")
    ap.add_argument("--json", type=Path, help="write the result here")
    a = ap.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for ds in a.datasets.split(","):
            rows.append(bench_one(ds, Path(tmp), a.frames, a.workers, a.shard_size, a.naive_objects, a.profile, a.repeats))
    print_table(rows, ["dataset", "frames", "objects", "shards", "workers", "ours_s", "floor_s", "ours_vs_floor",
                       "goal_vs_floor", "met", "ours_obj_per_s", "naive_obj_per_s", "naive_vs_ours"])
    for r in rows:
        for p in r.get("profile", []):
            print(f"  [{r['dataset']}] {p['share']:6.1%}  own {p['own_s']:7.3f}s  cum {p['cum_s']:7.3f}s  {p['function']}")
    result = {"benchmark": "convert_speed", "rows": rows}
    if a.json:
        a.json.write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
