"""Annotation rows read back from the Parquet tables a manifest lists."""

from __future__ import annotations

import hashlib

import pyarrow as pa
import pyarrow.parquet as pq

from ..errors import InputError
from ..storage.store import Store
from . import manifest as S


def is_dataset(url: str) -> bool:
    return Store(url).exists(S.MANIFEST)


def checked_table(store: Store, record: dict, columns: list[str] | None = None) -> pa.Table:
    """A shard's table as its manifest ``record`` (name, bytes, sha256) lists it; a changed
    or torn one raises InputError naming it."""
    data = store.read_bytes(record["name"])
    if len(data) != record["bytes"] or hashlib.sha256(data).hexdigest() != record["sha256"]:
        raise InputError(store.display(record["name"]), None, "table does not match the manifest (changed or torn)")
    # ParquetFile.read, not pq.read_table: the latter's dataset layer costs ~1.3 ms a call,
    # 4x the read itself for a 64-row table (measured), paid by every verified shard read
    return pq.ParquetFile(pa.BufferReader(data), pre_buffer=False).read(columns=columns, use_threads=False)


def read_table(url: str, split: str | None = None, columns: list[str] | None = None) -> pa.Table:
    """Every listed shard's table, concatenated in manifest order (only what the manifest
    lists, each checked against its sha256 there: a changed table raises InputError)."""
    store = Store(url)
    m = S.read_manifest(store)
    parts = [checked_table(store, s["table"], columns) for s in m["shards"] if split is None or s["split"] == split]
    if not parts:
        raise ValueError(f"{url}: no shards" + (f" in split {split!r}" if split else ""))
    return pa.concat_tables(parts)
