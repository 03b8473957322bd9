"""Run a conversion plan with a database's commit semantics.

1. Options are checked and the writer's lock is taken before anything in OUT is touched
   (:mod:`.lock`); a second writer is refused with one line.
2. If OUT already holds a committed dataset, this run must write the same dataset and
   splits (it will replace them); anything else is refused before any work starts.
3. Planning reads the labels or annotation files (once: it stages each task's bytes in
   ``_staging/plan/``). Shard tasks run (locally or on Ray); a finished task has put its
   tar and table under their content-addressed names into the staging area (object
   stores: the tar straight into ``shards/``, see ``format.manifest.tar_staging``) and its
   sidecar into ``_staging/tasks/``. ``resume=True`` keeps each staged or committed shard
   whose fingerprint (frames, inputs, options) still matches and whose files verify.
4. The commit: staged files move into ``shards/`` and ``tables/``, then ``manifest.json``
   is replaced in one atomic write, then ``rejects.jsonl``; only then are files that the new
   manifest no longer lists removed. A run that fails or is killed before the swap leaves
   the previous dataset exactly as it was: readable, and clean for ``verify``.
"""

from __future__ import annotations

import hashlib
import json
import re
from collections import Counter

from ... import __version__
from .. import progress as P
from ..format import manifest as M
from ..geometry import targets as T
from ..sources.discover import check_split_name, kitti_splits, sav_source
from ..storage.files import canonical_json, read_document, sha256_stream
from ..storage.store import Store
from .executors import EXECUTORS, run_local, run_ray
from .lock import writer_lock
from .plan import Options, Task, plan_kitti, plan_sav
from .tasks import TaskResult

_TMP = re.compile(r"^\..+\.tmp-")
_V1_NAME = re.compile(r"^.+-\d{6}\.(tar|parquet|done\.json)$")


class Interrupted(Exception):
    """Ctrl-C during a run: what was finished is staged and ``--resume`` continues from it."""

    def __init__(self, done: int, total: int, out: str):
        self.done, self.total, self.out = done, total, out
        super().__init__(f"interrupted: {done} of {total} shards finished and kept in {out}/{M.STAGING}; "
                         f"the committed dataset is unchanged; rerun with --resume to continue")


# --- checks before anything is touched ------------------------------------------------------

def check_run(executor: str, workers: int) -> None:
    if executor not in EXECUTORS:
        raise ValueError(f"executor {executor!r} not supported (allowed: {', '.join(EXECUTORS)})")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")


def committed_manifest(out: Store) -> dict | None:
    """The manifest OUT holds now, or None for a new folder."""
    return M.read_manifest(out) if out.exists(M.MANIFEST) else None


def check_compatible(out: Store, committed: dict | None, dataset: str, splits: set[str]) -> None:
    """A run replaces a committed dataset whole: same dataset, same splits, else refused."""
    if committed is None:
        return
    have = set(committed["splits"])
    if committed["dataset"] != dataset or have != splits:
        raise ValueError(
            f"{out.display()} holds a committed {committed['dataset']} dataset with splits {', '.join(sorted(have))}; "
            f"this run writes {dataset} splits {', '.join(sorted(splits))} and would replace it: "
            "convert every split in one run, or into another folder (or remove this one first)")


# --- resume -----------------------------------------------------------------------------------

def _verified(out: Store, name: str, size: int, sha256: str) -> bool:
    """The file is there with these bytes (object stores: this size; re-hashing would
    download every finished shard)."""
    try:
        if out.size(name) != size:
            return False
        if not out.local:
            return True
        with out.open(name, "rb") as f:
            return sha256_stream(f)[0] == sha256
    except FileNotFoundError:
        return False


def committed_result(out: Store, task: Task, opts: Options, committed: dict | None, rejects: dict) -> TaskResult | None:
    """The committed manifest's shard of this task, if its fingerprint matches and its files verify."""
    if committed is None or committed["version"] < 2:
        return None
    fp = task.fingerprint(opts)
    rec = next((r for r in committed["shards"] if r["fingerprint"] == fp), None)
    if rec is None or not (_verified(out, rec["name"], rec["bytes"], rec["sha256"])
                           and _verified(out, rec["table"]["name"], rec["table"]["bytes"], rec["table"]["sha256"])):
        return None
    stem = M.shard_stem(task.split, task.index)
    return TaskResult(dict(rec), rejects.get(stem, []), dict(rec["out_of_range"]), rec["dontcare"])


def committed_rejects(out: Store, committed: dict | None) -> dict[str, list[dict]]:
    """The committed rejects, by shard stem (version 2 lines carry it)."""
    if committed is None or committed["version"] < 2 or not out.exists(M.REJECTS):
        return {}
    by: dict[str, list[dict]] = {}
    for line in out.read_bytes(M.REJECTS).splitlines():
        doc = json.loads(line)
        by.setdefault(doc.get("shard", ""), []).append(doc)
    return by


def staged_result(out: Store, task: Task, opts: Options) -> TaskResult | None:
    """The result of a task a previous run finished, if its fingerprint matches and its files verify."""
    side = M.sidecar_name(M.shard_stem(task.split, task.index))
    try:
        doc = read_document(out.read_bytes(side), out.display(side), versions=(M.SIDECAR_VERSION,))
    except (FileNotFoundError, ValueError):
        return None  # none, torn or foreign: the task is redone
    if doc.get("fingerprint") != task.fingerprint(opts):
        return None
    r = TaskResult(**doc["result"])
    rec = r.record
    tar = M.tar_staging(out, rec["name"])
    if not out.exists(tar) and out.exists(rec["name"]):
        tar = rec["name"]  # killed during its commit: already moved in
    if _verified(out, tar, rec["bytes"], rec["sha256"]) and \
            _verified(out, M.staged(rec["table"]["name"]), rec["table"]["bytes"], rec["table"]["sha256"]):
        return r
    return None


# --- execution ----------------------------------------------------------------------------------

def _finish_record(task: Task, opts: Options, r: TaskResult) -> TaskResult:
    """The manifest's record of a finished task: where its files are, what it held and saw."""
    r.record.update(fingerprint=task.fingerprint(opts), rejected=len(r.rejects), dontcare=r.dontcare,
                    out_of_range=dict(sorted(r.out_of_range.items())))
    return r


def execute(src: Store, out: Store, tasks: list[Task], opts: Options, *, workers: int = 1, executor: str = "local",
            ray_address: str | None = None, resume: bool = False, progress: bool = True,
            committed: dict | None = None) -> list[TaskResult]:
    """Run every task not already finished (``resume``: in the staging area, or committed
    with the same fingerprint); results in plan order."""
    check_run(executor, workers)
    results: dict[int, TaskResult] = {}
    if resume:
        rejects = committed_rejects(out, committed)
        for i, t in enumerate(tasks):
            r = staged_result(out, t, opts) or committed_result(out, t, opts, committed, rejects)
            if r is not None:
                results[i] = _finish_record(t, opts, r)
    todo = [t for i, t in enumerate(tasks) if i not in results]
    index = {(t.split, t.index): i for i, t in enumerate(tasks)}
    with P.bar(f"convert {opts.dataset}", sum(t.planned for t in tasks), "obj", enabled=progress,
               initial=sum(tasks[i].planned for i in results)) as bar:
        def done(task: Task, result: dict) -> None:
            results[index[(task.split, task.index)]] = _finish_record(task, opts, TaskResult(**result))

        try:
            if executor == "ray":
                run_ray(src, out, todo, opts, workers, done, bar.update, ray_address)
            else:
                run_local(src, out, todo, opts, workers, done, bar.update)
        except KeyboardInterrupt:
            raise Interrupted(len(results), len(tasks), out.display()) from None
    return [results[i] for i in range(len(tasks))]


# --- the commit ---------------------------------------------------------------------------------

def build_manifest(dataset: str, results: list[TaskResult], opts: Options, rejects: bytes) -> dict:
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
        "format": M.FORMAT, "version": M.FORMAT_VERSION, "dataset": dataset,
        "tool_version": __version__, "sample_schema": "monobev-sample/2",
        "splits": splits, "shards": shards, "samples": sum(s["samples"] for s in shards),
        "normalization": T.NORMALIZATION, "top_box_frames": T.TOP_BOX_FRAMES,
        "rejected": sum(len(r.rejects) for r in results),
        "rejects": {"name": M.REJECTS, "lines": rejects.count(b"\n"), "bytes": len(rejects),
                    "sha256": hashlib.sha256(rejects).hexdigest()},
        "out_of_range": {k: oor.get(k, 0) for k in (*T.TARGET_NAMES[:6], "top_box", "samples")},
        "dontcare": sum(r.dontcare for r in results),
        "options": opts.to_json(),
        "integrity": {"members": "crc32"},
    }


def listed(manifest: dict | None) -> set[str]:
    """Every file a manifest lists (shards and tables), by name relative to OUT."""
    if manifest is None:
        return set()
    return {n for s in manifest["shards"] for n in (s["name"], s["table"]["name"])}


def _ours(out: Store) -> list[str]:
    """Files under shards/ and tables/ (and a version-1 folder's shard files at the top)."""
    names = out.listdir(M.SHARDS_DIR) + out.listdir(M.TABLES_DIR)
    return names + [n for n in out.listdir() if _V1_NAME.match(n)]


def clean_start(out: Store, committed: dict | None, resume: bool) -> None:
    """Remove what no committed manifest lists and no resumable task needs: temporary
    files of killed runs, the staging area (unless resuming), and stale shards."""
    out.makedirs()
    if out.local:
        for folder in ("", M.SHARDS_DIR, M.TABLES_DIR, M.staged(M.TABLES_DIR), M.staged(M.SHARDS_DIR)):
            for name in out.listdir(folder):
                if _TMP.match(name.rsplit("/", 1)[-1]):
                    out.rm(name)
    if not resume:
        out.rm_tree(M.STAGING)
    keep = listed(committed) | {M.MANIFEST, M.REJECTS}
    if resume:  # tars that staged tasks (maybe) finished stay until the resumed run decides
        keep |= {n for n in out.listdir(M.SHARDS_DIR)}
    for name in _ours(out):
        if name not in keep:
            out.rm(name)


def commit(out: Store, dataset: str, results: list[TaskResult], opts: Options) -> dict:
    """Move the staged files in, swap the manifest, write the rejects, remove the old files."""
    if out.local:
        out.makedirs(M.SHARDS_DIR)
        out.makedirs(M.TABLES_DIR)
    for r in results:
        for name in (r.record["name"], r.record["table"]["name"]):
            if out.exists(M.staged(name)):
                out.move(M.staged(name), name)
    rejects = b"".join(canonical_json(x) + b"\n" for res in results for x in res.rejects)
    manifest = build_manifest(dataset, results, opts, rejects)
    M.write_manifest(out, manifest)  # the commit point
    out.write_bytes(M.REJECTS, rejects)
    keep = listed(manifest)
    for name in _ours(out):
        if name not in keep:
            out.rm(name)
    out.rm_tree(M.STAGING)
    return manifest


def stage_plan(out: Store):
    """Where planning keeps each task's source bytes (``Task.cache``): the staging area."""
    def stage(split: str, index: int, blob: bytes) -> str:
        name = M.staged(f"plan/{M.shard_stem(split, index)}.src")
        out.write_bytes(name, blob)
        return name
    return stage


def convert(dataset: str, src: Store, out: Store, plan, splits: set[str], opts: Options, *, workers: int = 1,
            executor: str = "local", ray_address: str | None = None, resume: bool = False, progress: bool = True,
            break_lock: bool = False) -> dict:
    """Plan (``plan(stage)`` -> tasks), run and commit a conversion of ``splits`` into ``out``.
    Returns the manifest."""
    check_run(executor, workers)
    with writer_lock(out, break_lock=break_lock):
        committed = committed_manifest(out)
        check_compatible(out, committed, dataset, splits)
        clean_start(out, committed, resume)
        tasks = plan(stage_plan(out))
        results = execute(src, out, tasks, opts, workers=workers, executor=executor, ray_address=ray_address,
                          resume=resume, progress=progress, committed=committed)
        return commit(out, dataset, results, opts)


def convert_kitti(src, out, opts: Options, *, splits=None, split_files=None, **run) -> dict:
    """KITTI object tree (path or URL) -> shards at ``out``. Returns the manifest.

    ``run``: workers, executor, ray_address, resume, progress, break_lock (see :func:`convert`).
    Raises InputError on bad data with on_error='fail'; FileNotFoundError/ValueError for
    bad arguments, before OUT is touched.
    """
    src_s = Store(src)
    chosen = kitti_splits(src_s, splits, split_files)
    return convert("kitti", src_s, Store(out), lambda stage: plan_kitti(src_s, chosen, opts, stage=stage), set(chosen), opts,
                   **run)


def convert_sav(src, out, opts: Options, *, split: str = "train", **run) -> dict:
    """SAV annotation file or folder (path or URL) -> shards at ``out``. Returns the manifest."""
    check_split_name(split)
    root, files = sav_source(str(src))
    return convert("sav", root, Store(out), lambda stage: plan_sav(root, files, split, opts, stage), {split}, opts, **run)
