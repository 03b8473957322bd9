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


def read_table(url: str, split: str | None = None, columns: list[str] | None = None) -> pa.Table:
    """Every listed shard's table, concatenated in manifest order (only what the manifest
    lists, each checked against its sha256 there: a changed table raises InputError)."""
    store = Store(url)
    m = S.read_manifest(store)
    parts = []
    for s in m["shards"]:
        if split is None or s["split"] == split:
            t = s["table"]
            data = store.read_bytes(t["name"])
            if len(data) != t["bytes"] or hashlib.sha256(data).hexdigest() != t["sha256"]:
                raise InputError(store.display(t["name"]), None, "table does not match the manifest (changed or torn)")
            parts.append(pq.read_table(pa.BufferReader(data), columns=columns))
    if not parts:
        raise ValueError(f"{url}: no shards" + (f" in split {split!r}" if split else ""))
    return pa.concat_tables(parts)
