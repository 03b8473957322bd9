"""Check a shard dataset against its manifest: the manifest's own digest and totals, every
listed file's sha256 (read at most to its listed size), the rejects files against the shard
records, every member against its table row, the version records, and what lies in the
dataset's folders that the current version does not list."""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass, field

import pyarrow as pa
import pyarrow.parquet as pq

from ..errors import InputError
from ..storage.files import RefusedFile, sha256_stream
from ..storage.store import IoBudget, Store
from . import commit as K
from .lock import writer_lock
from . import layout as L
from . import manifest as M
from . import versions as V
from .reader import read_shard, shards_of
from .tables import read_listed


@dataclass
class Report:
    version: int = 0  # the version checked
    checked: int = 0
    missing: list[str] = field(default_factory=list)
    corrupt: list[str] = field(default_factory=list)  # "name: reason"
    extra: list[str] = field(default_factory=list)  # files in the dataset's folders that the version does not list
    uncommitted: list[str] = field(default_factory=list)  # files of a run in progress or failed (its staging area)
    unpublished: int | None = None  # a committed version whose publish a killed run left unfinished
    repaired: int | None = None  # the version ``repair`` finished publishing

    @property
    def ok(self) -> bool:
        return not (self.missing or self.corrupt or self.extra or self.unpublished is not None)


def _check_file(out: Store, rep: Report, name: str, size: int, sha: str, where: tuple[str, ...]) -> str | None:
    """Hash a listed file (at most ``size`` + 1 bytes: a longer one is corrupt); where it is, if whole."""
    rep.checked += 1
    at = next((w for w in where if out.exists(w)), None)
    if at is None:
        rep.missing.append(name)
        return None
    try:
        with out.open(at, "rb") as f:
            got, n = sha256_stream(f, limit=size + 1)
    except RefusedFile as e:  # a FIFO or a device in place of a shard
        rep.corrupt.append(f"{name}: {e.reason}")
        return None
    if n != size:
        rep.corrupt.append(f"{name}: {'more than ' if n > size else ''}{n} bytes, manifest says {size}")
    elif got != sha:
        rep.corrupt.append(f"{name}: sha256 {got[:12]}... does not match the manifest's {sha[:12]}...")
    else:
        return at
    return None


def _check_rejects(out: Store, rep: Report, m: dict, files: list[dict], at: dict[str, str]) -> None:
    """Every rejects line names a listed shard, and each shard's count is its lines' count."""
    if m["version"] < 3:
        return
    lines: Counter = Counter()
    for r in files:
        if r["name"] not in at:
            continue
        data = out.read_bytes(at[r["name"]])
        n = data.count(b"\n")
        if n != r["lines"]:
            rep.corrupt.append(f"{r['name']}: {n} lines, manifest says {r['lines']}")
        for line in data.splitlines():
            doc = json.loads(line)
            lines[(doc.get("shard"), doc.get("line") is None)] += 1
    stems = {L.shard_stem(s["split"], s["index"]) for s in m["shards"]}
    for (stem, _), _n in sorted(lines.items(), key=str):
        if stem not in stems:
            rep.corrupt.append(f"rejects: lines name shard {stem!r}, which the manifest does not list")
    for s in m["shards"]:
        stem = L.shard_stem(s["split"], s["index"])
        got = {"objects": lines[(stem, False)], "files": lines[(stem, True)]}
        if got != s["rejected"] and all(r["name"] in at for r in files):
            rep.corrupt.append(f"{s['name']}: the manifest counts {s['rejected']} rejects, its rejects lines {got}")


def _check_records(out: Store, rep: Report) -> None:
    for n in V.numbers(out):
        rep.checked += 1
        try:
            V.read_record(out, n)
        except ValueError as e:
            rep.corrupt.append(f"{L.version_name(n)}: {str(e).split(': ', 1)[-1]}")


def _strays(out: Store, rep: Report, m: dict) -> None:
    """Files in shards/, tables/, rejects/ that the current version does not list."""
    names = {f["name"] for f in M.listed_files(m)}
    staged = set(K.uploads(out))
    for folder in L.DATA_DIRS:
        for name in out.find(folder) if out.isdir(folder) else []:
            if name not in names:
                (rep.uncommitted if name in staged else rep.extra).append(name)
    if K.staged_files(out):
        rep.uncommitted.append(f"{L.STAGING}/")


def verify(url: str, deep: bool = True, version: int | None = None, repair: bool = False,
           budget: IoBudget | None = None) -> Report:
    """Check ``version`` (None: the current one) of the dataset at ``url``; ``deep``: also
    read every shard through the checking reader (sample counts and keys, every member
    against its table row). ``repair``: first finish publishing a commit a killed run left
    unfinished (under the writer's lock). ``budget``: the storage wait allowed (:class:`IoBudget`)."""
    out = Store(url, budget)
    rep = Report()
    if repair:
        with writer_lock(out):
            before = V.read_version(out) if out.exists(L.MANIFEST) else None
            after = K.roll_forward(out, before)
            if after is not None and (before is None or V.version_of(after) != V.version_of(before)):
                rep.repaired = V.version_of(after)
    m = V.read_version(out, version)
    rep.version = V.version_of(m)
    current = version is None or (out.exists(L.MANIFEST) and V.version_of(V.read_version(out)) == rep.version)
    if version is None:
        rep.unpublished = K.pending(out, m)
    where = (lambda n: (n,)) if current and rep.unpublished is None else L.locations
    at: dict[str, str] = {}
    for f in M.listed_files(m):
        got = _check_file(out, rep, f["name"], f["bytes"], f["sha256"], where(f["name"]))
        if got is not None:
            at[f["name"]] = got
    for s in m["shards"]:
        table = s["table"]["name"]
        if table in at:
            rows = pq.ParquetFile(pa.BufferReader(read_listed(out, table))).metadata.num_rows
            if rows != s["samples"]:
                rep.corrupt.append(f"{table}: {rows} rows, manifest says {s['samples']}")
    _check_rejects(out, rep, m, M.rejects_files(m), at)
    if deep:
        for shard, s in zip(shards_of(url, m, io_timeout=out.budget.seconds), m["shards"]):
            if s["name"] in at and s["table"]["name"] in at:
                try:
                    for _ in read_shard(shard):
                        pass
                except InputError as e:
                    rep.corrupt.append(f"{s['name']}: {e.reason}")
    if m["version"] >= 2:
        _check_records(out, rep)
        if current:
            _strays(out, rep, m)
    return rep
