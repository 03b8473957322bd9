"""Run a conversion plan: local process pool or Ray, resumable, committed by the manifest.

Every shard task is independent and idempotent. A finished task leaves its shard, its
table and then its sidecar ``<stem>.done.json`` (fingerprint of the work, hashes and the
task's rejects). ``resume=True`` keeps every shard whose sidecar matches the plan and
whose files still hash to it, and redoes the rest. The manifest is written only after
every task has succeeded, so a failed or killed run never leaves one.
"""

from __future__ import annotations

import json
import re
from collections import Counter

from tqdm import tqdm

from ... import __version__
from ..format import manifest as S
from ..geometry import targets as T
from ..sources.discover import kitti_splits, sav_source
from ..storage.files import canonical_json, sha256_stream
from ..storage.store import Store
from .executors import EXECUTORS, run_local, run_ray
from .plan import Options, Task, plan_kitti, plan_sav
from .tasks import TaskResult

_TMP = re.compile(r"^\..+\.tmp-")


# --- resume ------------------------------------------------------------------------------

def _verified(out: Store, name: str, size: int, sha256: str) -> bool:
    try:
        if out.size(name) != size:
            return False
        with out.open(name, "rb") as f:
            return sha256_stream(f)[0] == sha256
    except FileNotFoundError:
        return False


def completed(out: Store, task: Task, opts: Options) -> TaskResult | None:
    """The result of an already-finished task, if its sidecar matches and its files verify."""
    stem = S.shard_stem(task.split, task.index)
    try:
        side = json.loads(out.read_bytes(S.sidecar_name(stem)))
    except (FileNotFoundError, json.JSONDecodeError):
        return None
    if side.get("version") != S.SIDECAR_VERSION or side.get("fingerprint") != task.fingerprint(opts):
        return None
    r = TaskResult(**side["result"])
    rec = r.record
    if _verified(out, rec["name"], rec["bytes"], rec["sha256"]) and _verified(out, rec["table"]["name"], rec["table"]["bytes"], rec["table"]["sha256"]):
        return r
    return None


# --- executors ---------------------------------------------------------------------------

def execute(src: Store, out: Store, tasks: list[Task], opts: Options, *, workers: int = 1, executor: str = "local",
            ray_address: str | None = None, resume: bool = False, progress: bool = True) -> list[TaskResult]:
    """Run every task not already complete; results in plan order."""
    if executor not in EXECUTORS:
        raise ValueError(f"executor {executor!r} not supported (allowed: {', '.join(EXECUTORS)})")
    results: dict[int, TaskResult] = {}
    if resume:
        for i, t in enumerate(tasks):
            if (r := completed(out, t, opts)) is not None:
                results[i] = r
    todo = [t for i, t in enumerate(tasks) if i not in results]
    index = {(t.split, t.index): i for i, t in enumerate(tasks)}
    with tqdm(total=sum(t.planned for t in tasks), initial=sum(tasks[i].planned for i in results), unit="obj",
              desc=f"convert {opts.dataset}", disable=not progress, leave=False) as bar:
        def done(task: Task, result: dict) -> None:
            results[index[(task.split, task.index)]] = TaskResult(**result)
            bar.update(task.planned)

        if executor == "ray":
            run_ray(src, out, todo, opts, workers, done, ray_address)
        else:
            run_local(src, out, todo, opts, workers, done)
    return [results[i] for i in range(len(tasks))]


# --- the run as a whole ------------------------------------------------------------------

def build_manifest(dataset: str, results: list[TaskResult], opts: Options) -> dict:
    shards = [r.record for r in results]
    splits: dict[str, dict] = {}
    for s in shards:
        d = splits.setdefault(s["split"], {"samples": 0, "shards": 0})
        d["samples"] += s["samples"]
        d["shards"] += 1
    oor: Counter = Counter()
    for r in results:
        oor.update(r.out_of_range)
    return {
        "format": S.FORMAT, "version": S.FORMAT_VERSION, "dataset": dataset,
        "tool_version": __version__, "sample_schema": "monobev-sample/1",
        "splits": splits, "shards": shards, "samples": sum(s["samples"] for s in shards),
        "normalization": T.NORMALIZATION, "top_box_frames": T.TOP_BOX_FRAMES,
        "rejected": sum(len(r.rejects) for r in results),
        "out_of_range": {k: oor.get(k, 0) for k in (*T.TARGET_NAMES[:6], "top_box", "samples")},
        "dontcare": sum(r.dontcare for r in results),
        "options": opts.to_json(),
    }


def prepare_out(out: Store) -> None:
    """Create OUT, drop an old manifest (a failing run must never leave one behind) and
    any temporary files a killed run left."""
    out.makedirs()
    out.rm(S.MANIFEST)
    if out.local:
        for name in out.listdir():
            if _TMP.match(name.rsplit("/", 1)[-1]):
                out.rm(name)


def finish(out: Store, dataset: str, results: list[TaskResult], opts: Options) -> dict:
    """Write rejects.jsonl, then commit the manifest (the last file written)."""
    out.write_bytes(S.REJECTS, b"".join(canonical_json(r) + b"\n" for res in results for r in res.rejects))
    manifest = build_manifest(dataset, results, opts)
    S.write_manifest(out, manifest)
    return manifest


def convert_kitti(src, out, opts: Options, *, splits=None, split_files=None, **run) -> dict:
    """KITTI object tree (path or URL) -> shards at ``out``. Returns the manifest.

    ``run``: workers, executor, ray_address, resume, progress (see :func:`execute`).
    Raises InputError on bad data with on_error='fail'; FileNotFoundError/ValueError for
    bad arguments.
    """
    src_s, out_s = Store(src), Store(out)
    tasks = plan_kitti(src_s, kitti_splits(src_s, splits, split_files), opts)
    prepare_out(out_s)
    return finish(out_s, "kitti", execute(src_s, out_s, tasks, opts, **run), opts)


def convert_sav(src, out, opts: Options, *, split: str = "train", **run) -> dict:
    """SAV annotation file or folder (path or URL) -> shards at ``out``. Returns the manifest."""
    root, files = sav_source(str(src))
    tasks = plan_sav(root, files, split, opts)
    out_s = Store(out)
    prepare_out(out_s)
    return finish(out_s, "sav", execute(root, out_s, tasks, opts, **run), opts)
