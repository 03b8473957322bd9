"""Run a conversion plan as one commit of the dataset's history (:mod:`..format.commit`).

1. Options and split names are checked, and OUT is checked to be ours (it holds a
   manifest or version records, or nothing but a staging area of ours), before anything
   in OUT is touched: a folder of someone else's files is refused with one line.
2. The writer's lock is taken (:mod:`.lock`); a commit that a killed run left unpublished
   is finished first.
3. ``append=True`` adds a version with new shards only: the committed dataset's kind and
   format options must match, keys already committed are refused (or left out:
   ``on_duplicate="skip"``), and new shards are numbered after their split's committed
   ones. Otherwise the run's shards replace the listing; the old files stay in the
   history until a vacuum.
4. Planning reads the labels or annotation files once, staging each task's bytes in
   ``_staging/plan/``. Shard tasks run (locally or on Ray); a finished task has put its
   tar and table under their content-addressed names into the staging area (object
   stores: the tar straight to its final name, after a note saying so) and its sidecar
   into ``_staging/tasks/``. ``resume=True`` keeps each staged or committed shard whose
   fingerprint (frames, inputs, options) still matches and whose content still does.
5. The commit. A run that fails or is killed before the commit point changes nothing a
   reader sees, and deletes nothing.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace

from ... import __version__
from .. import progress as P
from ..format import commit as K
from ..format import layout as L
from ..format import manifest as M
from ..format import versions as V
from ..format.tables import CommittedKeys, read_listed
from ..geometry import targets as T
from ..sources.discover import DEFAULT_SPLIT, check_split_name, kitti_splits, sav_source
from ..storage.files import MAX_DOCUMENT_BYTES, canonical_json, read_document, sha256_stream
from ..storage.store import DEFAULT_IO_TIMEOUT_S, IoBudget, Store
from .executors import EXECUTORS, run_local, run_ray
from ..format.lock import writer_lock
from .parts import cut as cut_parts
from .plan import Options, Planned, Task, plan_kitti, plan_sav
from .samples import escape_key_part
from .tasks import TaskResult

DUPLICATE_POLICIES = ("fail", "skip")


class Interrupted(Exception):
    """Ctrl-C during a run: what was finished is staged and ``--resume`` continues from it."""

    def __init__(self, done: int, total: int, out: str):
        self.done, self.total, self.out = done, total, out
        super().__init__(f"interrupted: {done} of {total} shards finished and kept in {out}/{L.STAGING}; "
                         f"the committed dataset is unchanged; rerun with --resume to continue")


@dataclass(frozen=True)
class Run:
    """How a conversion runs (what it writes is :class:`~.plan.Options`)."""

    workers: int = 1
    executor: str = "local"
    ray_address: str | None = None
    ray_forward_credentials: bool = False  # AWS credentials into the Ray job's runtime_env (visible there)
    resume: bool = False
    progress: bool = True
    break_lock: bool = False
    append: bool = False
    on_duplicate: str = "fail"  # an append's committed keys: "fail" (refuse) or "skip" (leave those frames out)
    retry_on_conflict: bool = False  # another writer holds OUT or commits first: wait, then commit on top of it
    io_timeout: float = DEFAULT_IO_TIMEOUT_S  # the command's storage budget (IoBudget), workers included
    # Plan with parts (the module .parts), which the local pool runs its last shards as;
    # False: every task whole, the same bytes. For tools/bench/parts_speed.py, which times
    # one against the other; no CLI flag.
    tail_parts: bool = True

    def __post_init__(self):
        if self.executor not in EXECUTORS:
            raise ValueError(f"executor {self.executor!r} not supported (allowed: {', '.join(EXECUTORS)})")
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")
        if self.on_duplicate not in DUPLICATE_POLICIES:
            raise ValueError(f"on_duplicate {self.on_duplicate!r} not allowed (fail or skip)")


# --- checks before anything is touched ------------------------------------------------------

def _ours(out: Store) -> list[str]:
    """What of OUT is not ours, for a folder without a dataset (top-level names, sorted)."""
    foreign = []
    for name in out.listdir():
        base = name.rsplit("/", 1)[-1]
        if base == L.LOCK or L.TOP_TEMPORARY.match(base):
            continue
        if base in L.DATA_DIRS and not out.find(name):
            continue  # an empty folder of ours
        if base == L.STAGING and (K.staged_files(out) or not out.find(name)):
            continue  # a staging area of ours (a run killed before its journal is one too), or empty
        foreign.append(base + ("/" if out.isdir(name) else ""))
    return foreign


def committed_state(out: Store) -> dict | None:
    """The manifest OUT holds now (None for a new folder); ValueError for a folder that is
    neither a dataset nor empty, so that no run ever writes among someone else's files."""
    if out.exists(L.MANIFEST):
        return V.read_version(out)
    if out.isdir(L.VERSIONS_DIR):
        return None  # a first commit killed before its manifest: finished under the lock
    if out.isdir():
        foreign = _ours(out)
        if foreign:
            shown = ", ".join(repr(f) for f in foreign[:3]) + (f" and {len(foreign) - 3} more" if len(foreign) > 3 else "")
            raise ValueError(f"{out.display()}: not empty and not a monobev-shards dataset (it holds {shown}): "
                             "convert into a new or empty folder")
    return None


def check_append(out: Store, committed: dict | None, opts: Options) -> None:
    """An append adds samples of the same kind, encoded the same way; else refused, naming what differs."""
    if committed is None:
        return
    if committed["version"] < 2:
        raise ValueError(f"{out.display()} holds a format version 1 dataset: convert into a new folder")
    want = {"dataset": opts.dataset, "sample_schema": "monobev-sample/2", "normalization": T.NORMALIZATION,
            "top_box_frames": T.TOP_BOX_FRAMES}
    for k in M.COMPATIBLE:
        if committed[k] != want[k]:
            raise ValueError(f"{out.display()}: the committed dataset's {k} is {_short(committed[k])}, this run's "
                             f"{_short(want[k])}: an append must match it")
    for k in M.COMPATIBLE_OPTIONS:
        have, mine = committed["options"].get(k), getattr(opts, k)
        if have != mine:
            raise ValueError(f"{out.display()}: committed with --{k.replace('_', '-')} {have}, this run has {mine}: "
                             "an append must match it")


def _short(v) -> str:
    text = json.dumps(v, sort_keys=True)
    return text if len(text) <= 60 else text[:57] + "..."


# --- duplicates ---------------------------------------------------------------------------------

class Duplicates:
    """Frames (KITTI) and annotation lines (SAV) whose keys an append finds committed:
    refused with one line naming the key and its version, or counted and left out."""

    def __init__(self, out: Store, committed: dict | None, policy: str, dataset: str):
        self.out, self.policy, self.dataset, self.skipped = out, policy, dataset, 0
        self.keys = CommittedKeys.of(out, committed)

    def _hit(self, prefix: str, lo: int = 0, hi: int | None = None) -> bool:
        found = self.keys.first_in(prefix, lo, hi)
        if found is None:
            return False
        if self.policy == "fail":
            line, version = found
            width = 3 if self.dataset == "kitti" else 7
            raise ValueError(f"{prefix}_{line:0{width}d}: already committed in version {version} of {self.out.display()} "
                             "(--on-duplicate skip leaves such samples out)")
        self.skipped += 1
        return True

    def keep_frame(self, frame: str) -> bool:
        return not self._hit(f"kitti_{escape_key_part(frame)}")

    def keep_group(self, group: Planned) -> bool:
        u, data = group.unit, group.read.data
        stem = u.rel[:-4] if u.rel.endswith(".txt") else u.rel
        lines = data.count(b"\n") + (0 if data.endswith(b"\n") else 1)
        return not self._hit(f"sav_{escape_key_part(stem)}", u.first_line, u.first_line + lines)


def first_indices(committed: dict | None) -> dict[str, int]:
    """Split -> the index an appended split's first new shard takes."""
    out: dict[str, int] = {}
    for s in committed["shards"] if committed else []:
        out[s["split"]] = max(out.get(s["split"], 0), s["index"] + 1)
    return out


# --- resume -----------------------------------------------------------------------------------

def _verified(out: Store, name: str, size: int, sha256: str, etag: str | None = None) -> bool:
    """The file is there with these bytes: locally re-hashed; on object stores its ETag
    equals the one its upload recorded (any change of content changes it), else re-hashed."""
    try:
        info = out.info(name)
        if info["size"] != size:
            return False
        if not out.local and etag is not None:
            return out.etag(info) == etag
        with out.open(name, "rb") as f:
            return sha256_stream(f)[0] == sha256
    except FileNotFoundError:
        return False


def committed_result(out: Store, task: Task, opts: Options, committed: dict | None, rejects: dict,
                     etags: dict) -> TaskResult | None:
    """The committed manifest's shard of this task, if its fingerprint matches and its files verify."""
    if committed is None or committed["version"] < 2:
        return None
    fp = task.fingerprint(opts)
    rec = next((r for r in committed["shards"] if r["fingerprint"] == fp), None)
    if rec is None or not (_verified(out, rec["name"], rec["bytes"], rec["sha256"], etags.get(rec["name"]))
                           and _verified(out, rec["table"]["name"], rec["table"]["bytes"], rec["table"]["sha256"])):
        return None
    stem = L.shard_stem(task.split, task.index)
    rec = dict(rec) if committed["version"] >= 3 else upgrade_shard(rec, rejects.get(stem, []))
    return TaskResult(rec, rejects.get(stem, []), dict(rec["out_of_range"]), rec["dontcare"],
                      etags.get(rec["name"]))


def committed_rejects(out: Store, committed: dict | None) -> dict[str, list[dict]]:
    """The committed rejects, by shard stem (version 2 and 3 lines carry it)."""
    by: dict[str, list[dict]] = {}
    for r in M.rejects_files(committed) if committed else []:
        for line in read_listed(out, r["name"]).splitlines():
            doc = json.loads(line)
            by.setdefault(doc.get("shard", ""), []).append(doc)
    return by


def upgrade_shard(rec: dict, rejects: list[dict]) -> dict:
    """A version 2 shard record as version 3 lists it (rejects as objects and whole files; version 0)."""
    files = sum(1 for r in rejects if r.get("line") is None)
    return {**rec, "rejected": {"objects": rec["rejected"] - files, "files": files}, "commit": 0}


def staged_result(out: Store, task: Task, opts: Options) -> TaskResult | None:
    """The result of a task a previous run finished, if its fingerprint matches and its files verify."""
    side = L.sidecar_name(L.shard_stem(task.split, task.index))
    try:
        doc = read_document(out.read_bytes(side, MAX_DOCUMENT_BYTES), out.display(side), versions=(M.SIDECAR_VERSION,))
    except (FileNotFoundError, ValueError):
        return None  # none, torn or foreign: the task is redone
    if doc.get("fingerprint") != task.fingerprint(opts):
        return None
    r = TaskResult(**doc["result"])
    rec = r.record
    tar = L.tar_staging(out.local, rec["name"])
    if not out.exists(tar) and out.exists(rec["name"]):
        tar = rec["name"]  # killed while its commit was published: moved in already
    if _verified(out, tar, rec["bytes"], rec["sha256"], r.etag) and \
            _verified(out, L.staged(rec["table"]["name"]), rec["table"]["bytes"], rec["table"]["sha256"]):
        return r
    return None


def committed_etags(out: Store, committed: dict | None) -> dict:
    """Object stores: the ETags the committed version's uploads recorded (name -> ETag)."""
    if committed is None or out.local or not out.exists(L.version_name(V.version_of(committed))):
        return {}
    return V.read_record(out, V.version_of(committed))["etags"]


def staged_count(out: Store) -> int:
    """Finished tasks whose sidecars are in the staging area (what ``--resume`` may keep)."""
    return sum(1 for n in out.listdir(f"{L.STAGING}/tasks") if n.endswith(".done.json"))


# --- execution ----------------------------------------------------------------------------------

def _finish_record(task: Task, opts: Options, r: TaskResult) -> TaskResult:
    """The manifest's record of a finished task: where its files are, what it held and saw."""
    files = sum(1 for x in r.rejects if x.get("line") is None)
    commit = r.record.get("commit")  # a committed shard kept by --resume keeps the version that wrote it
    r.record = M.shard_record(r.record, fingerprint=task.fingerprint(opts), dontcare=r.dontcare,
                              rejected={"objects": len(r.rejects) - files, "files": files}, out_of_range=r.out_of_range)
    if commit is not None:
        r.record["commit"] = commit
    return r


def execute(src: Store, out: Store, tasks: list[Task], opts: Options, run: Run, committed: dict | None = None,
            etags: dict | None = None) -> tuple[list[TaskResult], int]:
    """Run every task not already finished (``run.resume``: in the staging area, or
    committed with the same fingerprint); (results in plan order, how many were kept)."""
    results: dict[int, TaskResult] = {}
    if run.resume:
        rejects = committed_rejects(out, committed) if committed and committed["shards"] else {}
        for i, t in enumerate(tasks):
            r = staged_result(out, t, opts) or committed_result(out, t, opts, committed, rejects, etags or {})
            if r is not None:
                results[i] = _finish_record(t, opts, r)
    kept = len(results)
    todo = [t for i, t in enumerate(tasks) if i not in results]
    index = {(t.split, t.index): i for i, t in enumerate(tasks)}
    with P.bar(f"convert {opts.dataset}", sum(t.planned for t in tasks), "object", enabled=run.progress,
               initial=sum(tasks[i].planned for i in results)) as bar:
        def done(task: Task, result: dict) -> None:
            results[index[(task.split, task.index)]] = _finish_record(task, opts, TaskResult(**result))

        try:
            if run.executor == "ray":
                run_ray(src, out, todo, opts, run.workers, done, bar.update, run.ray_address,
                        run.ray_forward_credentials)
            else:
                run_local(src, out, todo, opts, run.workers, done, bar.update)
        except KeyboardInterrupt:
            # the sidecars count: a worker may have finished a task the driver had not taken yet
            raise Interrupted(max(len(results), staged_count(out)), len(tasks), out.display()) from None
    return [results[i] for i in range(len(tasks))], kept


def stage_plan(out: Store):
    """Where planning keeps each task's source bytes (``Task.cache``): the staging area."""
    def stage(split: str, index: int, blob: bytes) -> str:
        name = L.staged(f"plan/{L.shard_stem(split, index)}.src")
        out.write_bytes(name, blob)
        return name
    return stage


@dataclass
class Report:
    """What a conversion did, for its summary: the manifest it committed and how it got there."""

    manifest: dict
    operation: str
    kept: int = 0  # shards --resume kept (staged or committed)
    written: int = 0  # shards this run wrote
    staged_before: int = 0  # sidecars of an earlier run found in the staging area (without --resume: redone)
    skipped_duplicates: int = 0  # frames or annotation line groups an append left out (--on-duplicate skip)


def convert(dataset: str, src: Store, out: Store, plan, opts: Options, run: Run, command: dict) -> Report:
    """Plan (``plan(stage, first, dup)`` -> tasks), run and commit a conversion into
    ``out``: a new version (see the module docstring)."""
    committed_state(out)  # refuse a foreign folder before the lock file is made in it
    while True:
        try:
            return _convert_locked(dataset, src, out, plan, opts, run, command)
        except V.CommitConflict:
            if not run.retry_on_conflict:
                raise
            run = replace(run, resume=True)  # on top of the new version; staged shards that still match are kept


def _convert_locked(dataset: str, src: Store, out: Store, plan, opts: Options, run: Run, command: dict) -> Report:
    with writer_lock(out, break_lock=run.break_lock, wait=run.retry_on_conflict):
        committed = committed_state(out)
        committed = K.roll_forward(out, committed)
        if run.append:
            check_append(out, committed, opts)
        elif committed is not None and committed["dataset"] != dataset:
            raise ValueError(f"{out.display()} holds a {committed['dataset']} dataset; this run writes {dataset}: "
                             "convert into another folder")
        elif committed is not None and committed["version"] < 2:
            raise ValueError(f"{out.display()} holds a format version 1 dataset: convert into a new folder")
        staged_before = staged_count(out)
        fresh = not K.staged_files(out)
        K.write_journal(out, committed, command)  # first: the staging area is ours from its first file
        dup = Duplicates(out, committed, run.on_duplicate, dataset) if run.append else None
        base = committed if run.append else None
        etags = committed_etags(out, committed) if run.resume else {}
        try:
            tasks = plan(stage_plan(out), first_indices(base), dup)
        except BaseException:
            if fresh:  # refused while planning: what this run staged is of no use to a --resume
                K.clean_staging(out, committed)
            raise
        if run.append:
            tasks = [t for t in tasks if t.units]  # a split with nothing new gets no empty shard
            if committed is not None and not tasks:
                K.clean_staging(out, committed)
                return Report(committed, "none", staged_before=staged_before, skipped_duplicates=dup.skipped)
        results, kept = execute(src, out, tasks, opts, run, committed, etags)
        if run.append and committed is not None:
            old = committed["shards"] if committed["version"] >= 3 else \
                [upgrade_shard(s, r) for s, r in _v2_rejects(out, committed)]
            shards, keep_rejects = old + [r.record for r in results], M.rejects_files(committed)
        else:
            shards, keep_rejects = [r.record for r in results], []
        rejects = b"".join(_reject_line(x) for res in results for x in res.rejects)
        operation = "append" if run.append and committed is not None else "replace" if committed is not None else "create"
        manifest = K.commit(out, base=committed, shards=shards, rejects=rejects, keep_rejects=keep_rejects,
                            operation=operation, command=command, options=opts.to_json(), dataset=dataset,
                            tool_version=__version__, normalization=T.NORMALIZATION, top_box_frames=T.TOP_BOX_FRAMES,
                            etags={r.record["name"]: r.etag for r in results if r.etag})
        if manifest is None:  # the same listing as the committed version: nothing to commit
            manifest, operation = committed, "none"
        return Report(manifest, operation, kept=kept, written=len(results) - kept, staged_before=staged_before,
                      skipped_duplicates=dup.skipped if dup else 0)


def _v2_rejects(out: Store, committed: dict):
    by = committed_rejects(out, committed)
    return [(s, by.get(L.shard_stem(s["split"], s["index"]), [])) for s in committed["shards"]]


def _reject_line(doc: dict) -> bytes:
    return canonical_json(doc) + b"\n"


def _command(name: str, src, opts: Options, run: Run, **extra) -> dict:
    """What a version record keeps of the command: its name, source and options (no secrets)."""
    return {"name": name, "source": V.public_url(src), "options": opts.to_json(), "append": run.append,
            "on_duplicate": run.on_duplicate, **extra}


def convert_kitti(src, out, opts: Options, *, splits=None, split_files=None, **run) -> Report:
    """KITTI object tree (path or URL) -> shards at ``out``: a new version. Returns its
    :class:`Report` (``.manifest``: what was committed). ``run``: :class:`Run`'s fields.

    Raises InputError on bad data with on_error='fail'; FileNotFoundError/ValueError for
    bad arguments, before OUT is touched.
    """
    run = Run(**run)
    src_s = Store(src, IoBudget(run.io_timeout))
    chosen = kitti_splits(src_s, splits, split_files)

    def plan(stage, first, dup):
        picked = {s: [f for f in frames if dup is None or dup.keep_frame(f)] for s, frames in chosen.items()}
        return plan_kitti(src_s, picked, opts, stage=stage, first=first, parts=cut_parts if run.tail_parts else None)

    return convert("kitti", src_s, src_s.at(out), plan, opts, run,
                   _command("convert kitti", src, opts, run, splits=sorted(chosen)))


def convert_sav(src, out, opts: Options, *, split: str = DEFAULT_SPLIT, **run) -> Report:
    """SAV annotation file or folder (path or URL) -> shards at ``out``: a new version
    (see :func:`convert_kitti`)."""
    run = Run(**run)
    check_split_name(split)
    root, files = sav_source(str(src), IoBudget(run.io_timeout))

    def plan(stage, first, dup):
        return plan_sav(root, files, split, opts, stage, first=first.get(split, 0),
                        keep=None if dup is None else dup.keep_group, parts=cut_parts if run.tail_parts else None)

    return convert("sav", root, root.at(out), plan, opts, run,
                   _command("convert sav", src, opts, run, splits=[split]))

