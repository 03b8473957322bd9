"""Conversion throughput against the decode floor, the peers' writers and a naive loop.

    python tools/bench/convert_speed.py --frames 200 --workers 2

For each of KITTI (1242x375 PNG) and SAV (1920x1080 JPEG pairs) synthetic sources, every
contender in the same number of processes (``--workers``), timed end to end:

* ours:    ``convert_kitti`` / ``convert_sav`` at the default shard size (plan, decode each
           frame once, crop, encode, write tar + Parquet, commit the manifest);
* floor:   every source frame the conversion decodes (KITTI: the frames with at least one
           object; SAV: every frontal and bird's-eye frame), read and ``cv2.imdecode``d once
           and nothing else, in a pool started the way ours is (fork where safe) whose
           workers are set up as ours (``sources.images.worker_setup``: one OpenCV thread,
           freed memory kept, which makes the floor itself 10-25% faster);
* fast floor: the same, each frame decoded by the fastest decoder that gives OpenCV's
           pixels (``sources.decode.pixels``: simplejpeg, pyspng; docs/decoding.md), which
           is what ours decodes with, in the channel order that decoder gives (a PNG stays
           RGB, as ours keeps it: ``images.decode_frame``): the limit of a conversion that
           decodes each frame once;
* fixed:   a run's fixed cost, apart: ours on a 2-frame source of the same kind (pool
           start, plan, commit; the command's own start-up is ``startup_s``, ``monobev-data
           -V`` in a fresh interpreter), and the fast floor's pool on those 2 frames;
* litdata: the same crops and JSON (our parsers, windows, encoder and sample dicts, one
           call per source frame) written by LitData's ``optimize()`` with ``--workers``
           workers, as its documentation runs it;
* mds:     the same items written by MosaicML's ``MDSWriter``, one writer per worker in a
           pool of ``--workers``, then ``merge_index`` (its documented parallel recipe);
* naive:   per object, ``cv2.imread`` the frame again (SAV: both frames), crop, resize to
           224x224 and JPEG-encode (discarded); at most ``--naive-objects`` objects (obj/s).

Ratios: ``ours_vs_floor`` = ours time / floor time (goal <= 1.25; ``ours_vs_floor_rounds``:
the same ratio in each round, ours and the floor run back to back); ``ours_vs_fast_floor``
= ours / fast floor, and ``less_fixed`` the same with each side's fixed cost taken out
(goals: KITTI <= 1.2, SAV <= 1.1); ``litdata_vs_ours`` and
``mds_vs_ours`` = their time / ours (goal >= 1.0: ours at least as fast); ``naive_vs_ours``
= ours obj/s / naive obj/s. Every contender runs ``--repeats`` times, round-robin, and the
best time of each is kept (these machines are shared). ``--profile`` adds the top functions
of a one-process conversion under cProfile.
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
GOAL_VS_FAST_FLOOR = {"kitti": 1.2, "sav": 1.1}  # fixed costs taken out


# --- pool workers (module level: spawn pickles them by name) ---------------------------

def _init() -> None:
    from monobev_data.pipeline.sources.images import worker_setup

    worker_setup()  # as the conversion's workers: one OpenCV thread, freed memory kept


def _decode_files(paths: list[str]) -> int:
    import cv2
    import numpy as np

    n = 0
    for p in paths:
        with open(p, "rb") as f:
            img = cv2.imdecode(np.frombuffer(f.read(), np.uint8), cv2.IMREAD_COLOR)
        n += img is not None
    return n


def _decode_files_fast(paths: list[str]) -> int:
    from monobev_data.pipeline.sources import decode

    n = 0
    for p in paths:
        with open(p, "rb") as f:
            data = f.read()
        fmt = decode.sniff(data)
        img = decode.pixels(data, fmt, p, rgb=decode.native_rgb(fmt))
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
    from monobev_data.pipeline.convert.executors import pool_context
    from monobev_data.pipeline.sources.images import opencv_fork_safe

    t = time.perf_counter()
    if workers <= 1:  # in this process, set up once by bench_ours
        r = fn(items)
    else:
        with opencv_fork_safe(), ProcessPoolExecutor(workers, mp_context=pool_context(), initializer=_init) as pool:
            r = sum(pool.map(fn, _chunks(items, workers * 4)))
    return time.perf_counter() - t, r


# --- peers: the same crops and JSON through LitData's optimize() and MosaicML's MDSWriter -

def _jpeg(img, window, quality=95) -> bytes:
    from monobev_data.pipeline.sources import crops, images

    return images.encode_image(crops.crop(img, window), "jpg", quality)


def peer_items(job):
    """One source frame -> its samples as the peers store them: {"front": JPEG bytes,
    "json": str} (SAV: + "top"), made with this project's own parsers, windows, encoder and
    sample dicts, so the contenders differ only in how they write."""
    from monobev_data.pipeline.convert.samples import kitti_sample, sav_sample
    from monobev_data.pipeline.format.shards import json_doc
    from monobev_data.pipeline.sources import crops, images, kitti, sav
    from monobev_data.pipeline.storage.files import canonical_json

    dataset, src, unit = job
    src = Path(src)
    if dataset == "kitti":
        names = kitti.frame_names(unit)
        objs = [o for o in kitti.parse_label_file((src / names["label"]).read_bytes(), names["label"])
                if o.cls in kitti.LABELED_CLASSES]
        if not objs:
            return
        P2 = kitti.parse_calib((src / names["calib"]).read_bytes(), names["calib"])["P2"]
        img = images.decode_image((src / names["image"]).read_bytes(), names["image"])
        h, w = img.shape[:2]
        for o in objs:
            window = crops.kitti_window(o.bbox, w, h)
            if crops.window_error(window):
                continue
            sample = kitti_sample(o, frame=unit, split="training", source=names["label"], image_size=(w, h), P2=P2, window=window)
            yield {"front": _jpeg(img, window), "json": canonical_json(json_doc(sample)).decode()}
        return
    rel, lines = unit
    objs = [sav.parse_sav_line(t, rel, i) for i, t in lines]
    front = images.decode_image((src / objs[0].frame).read_bytes(), objs[0].frame)
    top = images.decode_image((src / objs[0].birdseye).read_bytes(), objs[0].birdseye)
    (fh, fw), (th, tw) = front.shape[:2], top.shape[:2]
    for o in objs:
        fwin, twin = crops.sav_window(o.front_rel, fw, fh), crops.sav_window(o.top_rel, tw, th)
        if crops.window_error(fwin) or crops.window_error(twin):
            continue
        sample = sav_sample(o, frame=o.frame, split="train", source=rel, image_size=(fw, fh), window=fwin)
        yield {"front": _jpeg(front, fwin), "top": _jpeg(top, twin), "json": canonical_json(json_doc(sample)).decode()}


def peer_jobs(dataset: str, src: Path) -> list[tuple]:
    """One job per source frame (KITTI: frame id; SAV: a frame's annotation lines)."""
    from monobev_data.pipeline.sources import sav

    if dataset == "kitti":
        return [("kitti", str(src), p.stem) for p in sorted((src / "training/label_2").glob("*.txt"))]
    groups: dict[str, list] = {}
    for i, text in sav.iter_lines((src / "annotations.txt").read_bytes().splitlines(keepends=True)):
        groups.setdefault(text.split(",", 1)[0].strip(), []).append((i, text))
    return [("sav", str(src), ("annotations.txt", lines)) for lines in groups.values()]


def _columns(dataset: str) -> dict[str, str]:
    return {"front": "bytes", "json": "str", **({"top": "bytes"} if dataset == "sav" else {})}


def _mds_worker(args) -> int:
    from streaming import MDSWriter

    out, dataset, jobs = args
    n = 0
    with MDSWriter(out=out, columns=_columns(dataset), compression=None, size_limit=1 << 26) as w:
        for job in jobs:
            for item in peer_items(job):
                w.write(item)
                n += 1
    return n


def run_mds(dataset: str, jobs: list[tuple], out: Path, workers: int) -> float:
    """MosaicML's parallel recipe: one MDSWriter per worker into out/<i>, then merge_index."""
    from streaming.base.util import merge_index

    from monobev_data.pipeline.convert.executors import pool_context
    from monobev_data.pipeline.sources.images import opencv_fork_safe

    t = time.perf_counter()
    parts = [(str(out / str(i)), dataset, jobs[i::workers]) for i in range(workers)]
    with opencv_fork_safe(), ProcessPoolExecutor(workers, mp_context=pool_context(), initializer=_init) as pool:
        list(pool.map(_mds_worker, parts))
    merge_index(str(out), keep_local=True)  # the root holding one subfolder per writer
    return time.perf_counter() - t


def run_litdata(jobs: list[tuple], out: Path, workers: int) -> float:
    import litdata

    start = mp.get_start_method(allow_none=True)
    t = time.perf_counter()
    try:
        litdata.optimize(fn=peer_items, inputs=jobs, output_dir=str(out), num_workers=workers, chunk_bytes="64MB",
                         mode="overwrite", verbose=False)
    finally:
        # optimize() sets the process-wide start method (force=True); every later pool and
        # DataLoader of this run would spawn, unlike the same benchmark run alone
        mp.set_start_method(start, force=True)
    return time.perf_counter() - t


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


def _fixed_costs(dataset: str, tmp: Path, writer, conv, opts, workers: int, repeats: int) -> dict:
    """What a run costs whatever its size: ours and the fast floor on a 2-frame source (best
    of ``repeats``), and the command's start-up (``monobev-data -V``, a fresh interpreter)."""
    import subprocess

    src = tmp / f"{dataset}-src-2"
    writer(src, 2, 1, workers=1)
    files = [str(p) for p in sorted(src.rglob("*")) if p.suffix in (".png", ".jpg")]
    best = {"ours_fixed_s": 1e9, "floor_fixed_s": 1e9, "startup_s": 1e9}
    for r in range(max(1, repeats)):
        t = time.perf_counter()
        conv(str(src), str(tmp / f"{dataset}-out-2-{r}"), opts, workers=workers, progress=False)
        best["ours_fixed_s"] = min(best["ours_fixed_s"], time.perf_counter() - t)
        best["floor_fixed_s"] = min(best["floor_fixed_s"], _pool_map(_decode_files_fast, files, workers)[0])
        t = time.perf_counter()
        subprocess.run([sys.executable, "-m", "monobev_data", "-V"], check=True, capture_output=True)
        best["startup_s"] = min(best["startup_s"], time.perf_counter() - t)
    return best


def bench_ours(dataset: str, tmp: Path, frames: int, workers: int, shard_size: int, naive_objects: int,
               profile: bool, repeats: int = 2, seed: int = 0) -> tuple[dict, float]:
    """Ours, the floor and the naive loop on a new synthetic source (kept in ``tmp`` for
    :func:`bench_peers`): (the row without the peers, our best time in seconds)."""
    from monobev_data.pipeline.convert import Options, convert_kitti, convert_sav
    from monobev_data.pipeline.convert.executors import pool_context
    from monobev_data.pipeline.synth import writers as synth_io

    src = tmp / f"{dataset}-src"
    writer = synth_io.write_kitti if dataset == "kitti" else synth_io.write_sav
    writer(src, frames, seed, workers=max(1, workers))
    opts = Options(dataset, shard_size=shard_size)
    conv = convert_kitti if dataset == "kitti" else convert_sav
    pool = pool_context().get_start_method()  # as `monobev-data convert`: fork (spawn: +imports)
    if workers <= 1:
        _init()  # every contender runs in this process: set up before all, as `convert --workers 1` is
    best: dict[str, float] = {}
    rounds, fast_rounds = [], []  # ours / floor of each round: the two run back to back
    for r in range(max(1, repeats)):  # round-robin; the best of each (shared machines)
        out = tmp / f"{dataset}-out-{r}"
        t = time.perf_counter()
        manifest = conv(str(src), str(out), opts, workers=workers, progress=False).manifest
        o_s = time.perf_counter() - t
        files, naive_jobs = _kitti_work(src, out) if dataset == "kitti" else _sav_work(src)
        f_s, decoded = _pool_map(_decode_files, files, workers)
        ff_s, _ = _pool_map(_decode_files_fast, files, workers)
        for k, v in (("ours", o_s), ("floor", f_s), ("fast_floor", ff_s)):
            best[k] = min(best.get(k, 1e9), v)
        rounds.append(round(o_s / f_s, 3))
        fast_rounds.append(round(o_s / ff_s, 3))
    fixed = _fixed_costs(dataset, tmp, writer, conv, opts, workers, repeats)
    objects = manifest["samples"]
    naive_jobs = naive_jobs[:naive_objects] if naive_objects > 0 else naive_jobs
    naive_s, naive_n = _pool_map(_naive_objects, naive_jobs, workers)
    ours_s, floor_s = best["ours"], best["floor"]
    ours_ops, naive_ops = objects / ours_s, naive_n / naive_s
    row = {
        "dataset": dataset, "frames": frames, "decoded_frames": decoded, "objects": objects,
        "shards": len(manifest["shards"]), "workers": workers, "pool": pool, "repeats": repeats,
        "ours_s": round(ours_s, 2), "floor_s": round(floor_s, 2),
        "ours_obj_per_s": round(ours_ops, 1), "naive_obj_per_s": round(naive_ops, 1), "naive_objects": naive_n,
        "ours_vs_floor": round(ours_s / floor_s, 3), "goal_vs_floor": GOAL_VS_FLOOR, "ours_vs_floor_rounds": rounds,
        "naive_vs_ours": round(ours_ops / naive_ops, 2),
        "fast_floor_s": round(best["fast_floor"], 2), "ours_vs_fast_floor": round(ours_s / best["fast_floor"], 3),
        "ours_vs_fast_floor_rounds": fast_rounds, "floor_vs_fast_floor": round(floor_s / best["fast_floor"], 3),
        **{k: round(v, 3) for k, v in fixed.items()},
        "less_fixed": round((ours_s - fixed["ours_fixed_s"]) / max(1e-9, best["fast_floor"] - fixed["floor_fixed_s"]), 3),
        "goal_less_fixed": GOAL_VS_FAST_FLOOR.get(dataset),
    }
    row["met"] = row["ours_vs_floor"] <= GOAL_VS_FLOOR
    row["met_less_fixed"] = row["less_fixed"] <= GOAL_VS_FAST_FLOOR.get(dataset, 1e9)
    if profile:
        row["profile"] = _profile(dataset, src, tmp / f"{dataset}-prof", shard_size, 15)
    return row, ours_s


def bench_peers(row: dict, ours_s: float, tmp: Path, workers: int, repeats: int, peers: tuple[str, ...]) -> dict:
    """The peers' writers on the source :func:`bench_ours` made for ``row``, added to it.
    Run after every dataset's own contenders: LitData imports torch, after which this
    process's pools spawn rather than fork (executors.pool_context), which would tax them
    alone."""
    dataset = row["dataset"]
    jobs = peer_jobs(dataset, tmp / f"{dataset}-src")
    best: dict[str, float] = {}
    unavailable: dict[str, str] = {}
    for r in range(max(1, repeats)):
        for peer in peers:
            if peer in unavailable:
                continue
            try:
                dt = run_litdata(jobs, tmp / f"{dataset}-lit-{r}", workers) if peer == "litdata" else \
                    run_mds(dataset, jobs, tmp / f"{dataset}-mds-{r}", workers)
                best[peer] = min(best.get(peer, 1e9), dt)
            except Exception as e:  # noqa: BLE001 - a peer that cannot install or run is reported
                unavailable[peer] = f"{type(e).__name__}: {str(e).splitlines()[0][:160] if str(e) else ''}"
    for peer in peers:
        if peer in best:
            row[f"{peer}_s"] = round(best[peer], 2)
            row[f"{peer}_vs_ours"] = round(best[peer] / ours_s, 3)
        else:
            row[f"{peer}_vs_ours"] = f"unavailable: {unavailable.get(peer, 'not run')}"
    return row


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=200, help="synthetic source frames per dataset")
    ap.add_argument("--datasets", default="kitti,sav")
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1), help="processes for ours, floor and naive alike")
    ap.add_argument("--shard-size", type=int, default=4096, help="objects per shard (the converter's default)")
    ap.add_argument("--peers", default="litdata,mds", help="peer writers to time (comma-separated; empty: none)")
    ap.add_argument("--naive-objects", type=int, default=400, help="objects the naive loop converts (0: all)")
    ap.add_argument("--repeats", type=int, default=5, help="runs of ours and of the floor (best of each is kept)")
    ap.add_argument("--profile", action="store_true", help="also cProfile a one-process conversion")
    ap.add_argument("--json", type=Path, help="write the result here")
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        ours = [bench_ours(ds, Path(tmp), a.frames, a.workers, a.shard_size, a.naive_objects, a.profile, a.repeats)
                for ds in a.datasets.split(",")]
        for row, ours_s in ours:  # every pool of ours, the floor and naive forked before the peers load torch
            bench_peers(row, ours_s, Path(tmp), a.workers, a.repeats, tuple(filter(None, a.peers.split(","))))
    rows = [row for row, _ in ours]
    print_table(rows, ["dataset", "frames", "objects", "shards", "workers", "pool", "ours_s", "floor_s", "ours_vs_floor",
                       "goal_vs_floor", "met", "fast_floor_s", "ours_vs_fast_floor", "ours_fixed_s", "floor_fixed_s",
                       "startup_s", "less_fixed", "goal_less_fixed", "met_less_fixed", "litdata_s", "litdata_vs_ours", "mds_s", "mds_vs_ours",
                       "ours_obj_per_s", "naive_obj_per_s", "naive_vs_ours"])
    for r in rows:
        for p in r.get("profile", []):
            print(f"  [{r['dataset']}] {p['share']:6.1%}  own {p['own_s']:7.3f}s  cum {p['cum_s']:7.3f}s  {p['function']}")
    result = {"benchmark": "convert_speed", "rows": rows}
    if a.json:
        a.json.write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
