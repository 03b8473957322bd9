"""Run a conversion plan: local process pool or Ray, resumable, committed by the manifest.

Every shard task is independent and idempotent. A finished task leaves its shard, its
table and then its sidecar ``<stem>.done.json`` (fingerprint of the work, hashes and the
task's rejects). ``resume=True`` keeps every shard whose sidecar matches the plan and
whose files still hash to it, and redoes the rest. The manifest is written only after
every task has succeeded, so a failed or killed run never leaves one.
"""

from __future__ import annotations

import json
import os
import re
from collections import Counter

from tqdm import tqdm

from . import __version__
from . import shards as S
from . import targets as T
from .plan import DEFAULT_SHARD_SIZE, Options, Task, kitti_splits, plan_kitti, plan_sav, sav_source  # noqa: F401
from .storage import Store
from .tasks import TaskResult, run_task

EXECUTORS = ("local", "ray")
_TMP = re.compile(r"^\..+\.tmp-")


def default_workers() -> int:
    return os.cpu_count() or 1


# --- resume ------------------------------------------------------------------------------

def _sidecar(task: Task, opts: Options, result: TaskResult) -> bytes:
    return S.dumps({"version": S.SIDECAR_VERSION, "fingerprint": task.fingerprint(opts), "result": result.to_json()})


def _verified(out: Store, name: str, size: int, sha256: str) -> bool:
    try:
        if out.size(name) != size:
            return False
        with out.open(name, "rb") as f:
            return S.sha256_stream(f)[0] == sha256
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

def _task_and_sidecar(src_url: str, out_url: str, task: Task, opts: Options) -> dict:
    result = run_task(src_url, out_url, task, opts)
    Store(out_url).write_bytes(S.sidecar_name(S.shard_stem(task.split, task.index)), _sidecar(task, opts, result))
    return result.to_json()


def _worker_init() -> None:
    import cv2

    cv2.setNumThreads(1)  # one process per core already


def _run_local(src: Store, out: Store, todo: list[Task], opts: Options, workers: int, done):
    if workers <= 1 or len(todo) <= 1:
        for t in todo:
            done(t, _task_and_sidecar(src.url, out.url, t, opts))
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    # spawn, not fork: the parent may hold threads (tqdm, s3fs's event loop).
    with ProcessPoolExecutor(min(workers, len(todo)), mp_context=mp.get_context("spawn"), initializer=_worker_init) as pool:
        futs = {pool.submit(_task_and_sidecar, src.url, out.url, t, opts): t for t in todo}
        try:
            for fut in as_completed(futs):
                done(futs[fut], fut.result())
        except BaseException:
            for f in futs:
                f.cancel()
            raise


def _run_ray(src: Store, out: Store, todo: list[Task], opts: Options, workers: int, done, address: str | None):
    try:
        import ray
    except ImportError:
        raise ValueError("--executor ray needs Ray: pip install 'monobev-data[ray]'") from None
    if not ray.is_initialized():
        # Local paths must be absolute so every node resolves them alike (shared FS or a URL).
        kwargs = {"address": address} if address else {"num_cpus": workers}
        ray.init(ignore_reinit_error=True, log_to_driver=False, include_dashboard=False, **kwargs)
    remote = ray.remote(num_cpus=1, max_retries=3, retry_exceptions=[OSError, ConnectionError])(_task_and_sidecar)
    refs = {remote.remote(src.url, out.url, t, opts): t for t in todo}
    pending = list(refs)
    try:
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            for ref in ready:
                try:
                    done(refs[ref], ray.get(ref))
                except ray.exceptions.RayTaskError as e:
                    cause = getattr(e, "cause", None)  # the task's own exception (InputError, ...)
                    raise (cause if isinstance(cause, BaseException) else e) from None
    except BaseException:
        for ref in pending:
            ray.cancel(ref, force=True)
        raise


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
            _run_ray(src, out, todo, opts, workers, done, ray_address)
        else:
            _run_local(src, out, todo, opts, workers, done)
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
    out.write_bytes(S.REJECTS, b"".join(S.dumps(r) + b"\n" for res in results for r in res.rejects))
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
