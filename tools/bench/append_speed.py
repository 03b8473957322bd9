"""Versions cost what a commit changes, not what the history holds.

    python tools/bench/append_speed.py --frames 1000 --base-samples 200000 --history 20

* append: ``--frames`` synthetic KITTI frames converted ``--append`` into a committed dataset
  of ``--base-samples`` samples, against the same frames converted into an empty folder
  (ratio append / fresh, goal <= 1.2), in alternating rounds (best of each). The base
  dataset is made at the format level, not converted (a conversion of 200,000 samples
  takes minutes here): its manifest and version record are the real ones, its tables real
  Parquet with a key column of distinct KITTI keys (all an append reads of them), its tars
  placeholders that nothing reads. What the append writes is counted too: its new shards,
  tables and rejects, one version record and one manifest.
* open: the metadata files ``open_dataset`` reads for the current and for a pinned
  version, with a history of 1 and of ``--history`` versions (ratio, goal 1.0: O(1)).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import print_table  # noqa: E402

GOAL_APPEND = 1.2


def _fabricated_base(out: Path, samples: int, shard_size: int = 4096) -> None:
    """A committed version 1 of ``samples`` KITTI samples whose tables hold their keys."""
    import hashlib

    import pyarrow as pa
    import pyarrow.parquet as pq

    from monobev_data import __version__
    from monobev_data.pipeline.format import layout as L
    from monobev_data.pipeline.format import manifest as M
    from monobev_data.pipeline.format import versions as V
    from monobev_data.pipeline.geometry import targets as T
    from monobev_data.pipeline.storage.store import Store

    store = Store(str(out))
    shards = []
    for i, start in enumerate(range(0, samples, shard_size)):
        n = min(shard_size, samples - start)
        keys = [f"kitti_{100000 + (start + j) // 4:06d}_{(start + j) % 4:03d}" for j in range(n)]
        buf = pa.BufferOutputStream()
        pq.write_table(pa.table({"key": keys}), buf, compression="zstd")
        table = buf.getvalue().to_pybytes()
        tar = f"placeholder {i}".encode()
        stem = L.shard_stem("train", i)
        tsha, sha = hashlib.sha256(table).hexdigest(), hashlib.sha256(tar).hexdigest()
        rec = {"split": "train", "index": i, "name": L.shard_name(stem, sha), "samples": n, "bytes": len(tar),
               "sha256": sha, "fingerprint": "0" * 64, "commit": 1, "rejected": {"objects": 0, "files": 0},
               "dontcare": 0, "out_of_range": {},
               "table": {"name": L.table_name(stem, tsha), "rows": n, "bytes": len(table), "sha256": tsha}}
        store.write_bytes(rec["name"], tar)
        store.write_bytes(rec["table"]["name"], table)
        shards.append(rec)
    opts = {"dataset": "kitti", "classes": None, "shard_size": shard_size, "on_error": "fail", "image_format": "jpg",
            "quality": 95, "max_pixels": 100_000_000}
    m = M.build_manifest(dataset="kitti", commit=1, shards=shards, rejects=[], options=opts, tool_version=__version__,
                         normalization=T.NORMALIZATION, top_box_frames=T.TOP_BOX_FRAMES)
    V.create_record(store, V.build_record(1, m, None, operation="create", command={"name": "bench"}))
    M.write_manifest(store, m)


def _written(before: set[str], out: Path) -> dict:
    new = sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file() and str(p.relative_to(out)) not in before)
    return {"data_files": sum(1 for n in new if n.startswith(("shards/", "tables/", "rejects/"))),
            "records": sum(1 for n in new if n.startswith("_versions/")), "other": [n for n in new if not n.startswith(
                ("shards/", "tables/", "rejects/", "_versions/"))]}


def bench_append(tmp: Path, frames: int, base_samples: int, workers: int, repeats: int) -> dict:
    from monobev_data.pipeline.convert import Options, convert_kitti
    from monobev_data.pipeline.synth.writers import write_kitti

    src = tmp / "src"
    write_kitti(src, frames, 7, workers=workers)
    base = tmp / "base"
    t = time.perf_counter()
    _fabricated_base(base, base_samples)
    made_s = time.perf_counter() - t
    best = {"fresh": 1e9, "append": 1e9}
    rounds, written = [], {}
    for r in range(repeats):
        fresh = tmp / f"fresh{r}"
        t = time.perf_counter()
        convert_kitti(str(src), str(fresh), Options("kitti"), workers=workers, progress=False)
        f_s = time.perf_counter() - t
        into = tmp / f"into{r}"
        shutil.copytree(base, into)
        before = {str(p.relative_to(into)) for p in into.rglob("*") if p.is_file()}
        t = time.perf_counter()
        rep = convert_kitti(str(src), str(into), Options("kitti"), workers=workers, progress=False, append=True)
        a_s = time.perf_counter() - t
        assert rep.manifest["samples"] == base_samples + convert_samples(fresh)
        written = _written(before, into) | {"manifest_rewritten": True}
        best["fresh"], best["append"] = min(best["fresh"], f_s), min(best["append"], a_s)
        rounds.append(round(a_s / f_s, 3))
        shutil.rmtree(fresh)
        shutil.rmtree(into)
    ratio = round(best["append"] / best["fresh"], 3)
    return {"what": f"append {frames} frames to {base_samples} samples / into an empty folder", "frames": frames,
            "base_samples": base_samples, "base_made_s": round(made_s, 2), "fresh_s": round(best["fresh"], 3),
            "append_s": round(best["append"], 3), "ratio": ratio, "rounds": rounds, "goal": f"<= {GOAL_APPEND}",
            "met": ratio <= GOAL_APPEND, "written": written}


def convert_samples(out: Path) -> int:
    return json.loads((out / "manifest.json").read_text())["samples"]


class _Reads:
    """Counts the metadata files (anything but shards and tables) a Store reads or stats."""

    def __init__(self):
        self.names: list[str] = []

    def __enter__(self):
        from monobev_data.pipeline.storage.store import Store

        self._orig = {m: getattr(Store, m) for m in ("read_bytes", "exists", "isdir", "listdir_detail", "open")}
        for m, fn in self._orig.items():
            setattr(Store, m, self._wrap(fn))
        return self

    def _wrap(self, fn):
        def counted(store, name="", *a, **kw):
            if not str(name).startswith(("shards/", "tables/", "_history/")):
                self.names.append(f"{fn.__name__} {name}")
            return fn(store, name, *a, **kw)
        return counted

    def __exit__(self, *exc):
        from monobev_data.pipeline.storage.store import Store

        for m, fn in self._orig.items():
            setattr(Store, m, fn)


def bench_open(tmp: Path, history: int, workers: int) -> list[dict]:
    from monobev_data.pipeline.convert import Options, convert_kitti
    from monobev_data.pipeline.format.stream import open_dataset
    from monobev_data.pipeline.synth.writers import write_kitti

    out = tmp / "history"
    rows, counts = [], {}
    for n in range(1, history + 1):
        src = tmp / f"h{n}"
        write_kitti(src, 1, 100 + n, workers=1)
        # each capture's one frame is 000000: rename it so every version adds a new key
        for d, ext in (("image_2", "png"), ("label_2", "txt"), ("calib", "txt")):
            os.rename(src / "training" / d / f"000000.{ext}", src / "training" / d / f"{n:06d}.{ext}")
        for f in (src / "ImageSets").glob("*.txt"):
            f.unlink()
        convert_kitti(str(src), str(out), Options("kitti"), workers=1, progress=False, append=True)
        if n in (1, history):
            for which, version in (("current", None), ("pinned", 1)):
                with _Reads() as reads:
                    open_dataset(str(out), version=version)
                counts[(which, n)] = len(reads.names)
    for which in ("current", "pinned"):
        a, b = counts[(which, 1)], counts[(which, history)]
        rows.append({"what": f"metadata reads to open the {which} version: {history} versions / 1", "history_1": a,
                     f"history_{history}": b, "ratio": round(b / a, 3), "goal": "1.0 (O(1))", "met": b == a})
    return rows


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=200, help="KITTI frames appended (and converted fresh)")
    ap.add_argument("--base-samples", type=int, default=200_000, help="samples the committed dataset holds")
    ap.add_argument("--history", type=int, default=10, help="versions for the open rows")
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        rows = [bench_append(Path(tmp), a.frames, a.base_samples, a.workers, a.repeats)]
        rows += bench_open(Path(tmp), a.history, a.workers)
    print_table(rows, ["what", "ratio", "goal", "met"])
    result = {"benchmark": "append_speed", "rows": rows}
    if a.json:
        a.json.write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
