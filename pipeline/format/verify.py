"""Check a shard dataset against its manifest: hashes, sample counts, every member against
its table row, the rejects file, stray and uncommitted files."""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import pyarrow.parquet as pq

from ..errors import InputError
from ..storage.files import read_document, sha256_stream
from ..storage.store import Store
from . import manifest as M
from .reader import read_shard, shards_of

_V1_NAME = re.compile(r"^.+-\d{6}\.(tar|parquet|done\.json)$")


@dataclass
class Report:
    checked: int = 0
    missing: list[str] = field(default_factory=list)
    corrupt: list[str] = field(default_factory=list)  # "name: reason"
    extra: list[str] = field(default_factory=list)  # files in the dataset's folders that no manifest lists
    uncommitted: list[str] = field(default_factory=list)  # files of a run in progress or failed (its staging area)

    @property
    def ok(self) -> bool:
        return not (self.missing or self.corrupt or self.extra)


def _staged_names(out: Store) -> set[str]:
    """Files that finished tasks of an uncommitted run name (shards/, and its staging area)."""
    names = set()
    for side in out.listdir(f"{M.STAGING}/tasks"):
        try:
            rec = read_document(out.read_bytes(side), out.display(side), versions=(M.SIDECAR_VERSION,))["result"]["record"]
            names |= {rec["name"], M.staged(rec["table"]["name"])}
        except (ValueError, KeyError, TypeError):
            continue
    return names


def _check_file(out: Store, rep: Report, name: str, size: int, sha: str) -> bool:
    rep.checked += 1
    if not out.exists(name):
        rep.missing.append(name)
        return False
    with out.open(name, "rb") as f:
        got, n = sha256_stream(f)
    if n != size:
        rep.corrupt.append(f"{name}: {n} bytes, manifest says {size}")
    elif got != sha:
        rep.corrupt.append(f"{name}: sha256 {got[:12]}... does not match the manifest's {sha[:12]}...")
    else:
        return True
    return False


def verify(url: str, deep: bool = True) -> Report:
    """Re-hash every listed file; ``deep``: also read every shard through the checking
    reader (sample counts and keys, every member against its table row)."""
    out = Store(url)
    m = M.read_manifest(out)
    rep = Report()
    for shard, rec in zip(shards_of(url, m), m["shards"]):
        tar_ok = _check_file(out, rep, rec["name"], rec["bytes"], rec["sha256"])
        table_ok = _check_file(out, rep, rec["table"]["name"], rec["table"]["bytes"], rec["table"]["sha256"])
        if table_ok:
            with out.open(rec["table"]["name"], "rb") as f:
                rows = pq.ParquetFile(f).metadata.num_rows
            if rows != rec["samples"] or rows != rec["table"]["rows"]:
                rep.corrupt.append(f"{rec['table']['name']}: {rows} rows, manifest says {rec['samples']}")
        if deep and tar_ok and table_ok:
            try:
                for _ in read_shard(shard):
                    pass
            except InputError as e:
                rep.corrupt.append(f"{rec['name']}: {e.reason}")
    names = {n for r in m["shards"] for n in (r["name"], r["table"]["name"])}
    if m["version"] >= 2:
        rj = m["rejects"]
        _check_file(out, rep, rj["name"], rj["bytes"], rj["sha256"])
        staged = _staged_names(out)
        for name in out.listdir(M.SHARDS_DIR) + out.listdir(M.TABLES_DIR):
            if name not in names and not name.rsplit("/", 1)[-1].startswith("."):
                (rep.uncommitted if name in staged else rep.extra).append(name)
        if out.isdir(M.STAGING):
            rep.uncommitted.append(f"{M.STAGING}/")
    else:
        listed = names | {M.MANIFEST, M.REJECTS} | {f"{r['name'][:-4]}.done.json" for r in m["shards"]}
        rep.extra = [n for n in out.listdir() if _V1_NAME.match(n) and n not in listed]
    return rep
