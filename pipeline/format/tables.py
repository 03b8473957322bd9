"""Reading the files a manifest lists: wherever they are (:func:`open_listed`), the
tables checked against their records, and the committed keys an append must not repeat."""

from __future__ import annotations

import hashlib
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ..errors import InputError
from ..storage.store import IoBudget, Store
from .layout import locations
from .versions import read_version


def at_listed(store: Store, name: str, op):
    """``op(where)`` at the first of a listed file's :func:`.layout.locations` that has it (a
    newer version may have moved an older one's files to the history since it was listed)."""
    for where in locations(name):
        try:
            return op(where)
        except FileNotFoundError:
            continue
    raise FileNotFoundError(f"{store.display(name)}: not found (nor in the dataset's history: was its version vacuumed?)")


def open_listed(store: Store, name: str, **kw):
    """``store.open`` of a listed file, wherever it is (:func:`at_listed`)."""
    return at_listed(store, name, lambda where: store.open(where, "rb", **kw))


def read_listed_range(store: Store, name: str, start: int, end: int) -> bytes:
    """Bytes ``start:end`` of a listed file, wherever it is."""
    return at_listed(store, name, lambda where: store.read_range(where, start, end))


def size_listed(store: Store, name: str) -> int:
    """The size of a listed file, wherever it is."""
    return at_listed(store, name, store.size)


def read_listed(store: Store, name: str) -> bytes:
    """The bytes of a listed file, wherever it is."""
    return at_listed(store, name, store.read_bytes)


def is_dataset(url: str, budget: IoBudget | None = None) -> bool:
    return Store(url, budget).exists("manifest.json")


def checked_table(store: Store, record: dict, columns: list[str] | None = None, data: bytes | None = None) -> pa.Table:
    """A shard's table as its manifest ``record`` (name, bytes, sha256) lists it; a changed
    or torn one raises InputError naming it. ``data``: its bytes, fetched already (a
    prefetch, a cache), checked the same way."""
    data = read_listed(store, record["name"]) if data is None else data
    if len(data) != record["bytes"] or hashlib.sha256(data).hexdigest() != record["sha256"]:
        raise InputError(store.display(record["name"]), None, "table does not match the manifest (changed or torn)")
    # ParquetFile.read, not pq.read_table: the latter's dataset layer costs several times
    # the read itself for a small table, paid by every verified shard read (docs/benchmarks.md)
    return pq.ParquetFile(pa.BufferReader(data), pre_buffer=False).read(columns=columns, use_threads=False)


def read_table(url: str, split: str | None = None, columns: list[str] | None = None, *,
               version: int | None = None, budget: IoBudget | None = None) -> pa.Table:
    """Every listed shard's table of ``version`` (default: the current one), concatenated
    in manifest order (each checked against its sha256 there: a changed table raises InputError)."""
    store = Store(url, budget)
    m = read_version(store, version)
    parts = [checked_table(store, s["table"], columns) for s in m["shards"] if split is None or s["split"] == split]
    if not parts:
        raise ValueError(f"{url}: no shards" + (f" in split {split!r}" if split else ""))
    return pa.concat_tables(parts)


class CommittedKeys:
    """The sample keys a manifest lists, by unit: a key ``<prefix>_<line>`` (KITTI: the
    frame, SAV: the annotation file) is held as its line under its prefix, with the
    version that committed it. Built with Arrow's kernels and numpy, never a Python loop
    over the keys: a few bytes and well under a microsecond a key."""

    def __init__(self, prefixes: list[str], bounds: np.ndarray, lines: np.ndarray, commits: np.ndarray):
        self._index = {p: i for i, p in enumerate(prefixes)}
        self._bounds, self._lines, self._commits = bounds, lines, commits

    @classmethod
    def of(cls, store: Store, manifest: dict | None, threads: int = 8) -> CommittedKeys:
        """Read the ``key`` column of every table ``manifest`` lists (in parallel: one or
        two range reads each on an object store)."""
        if manifest is None or not manifest["shards"]:
            return cls([], np.zeros(1, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64))

        def keys(s: dict) -> tuple[pa.Array, int]:
            with open_listed(store, s["table"]["name"]) as f:
                return pq.ParquetFile(f).read(columns=["key"]).column("key").combine_chunks(), s.get("commit", 0)

        with ThreadPoolExecutor(min(threads, len(manifest["shards"]))) as pool:
            got = list(pool.map(keys, manifest["shards"]))
        import pyarrow.compute as pc  # only an append on committed keys needs Arrow's kernels: a create starts without them

        key = pa.concat_arrays([k for k, _ in got])
        commits = np.repeat([c for _, c in got], [len(k) for k, _ in got]).astype(np.int64)
        parts = pc.extract_regex(key, r"^(?P<prefix>.*)_(?P<line>[0-9]+)$")  # the writer's keys all match
        coded = pc.dictionary_encode(parts.field("prefix"))
        unit = coded.indices.to_numpy(zero_copy_only=False).astype(np.int64)
        lines = pc.cast(parts.field("line"), pa.int64()).to_numpy(zero_copy_only=False)
        order = np.lexsort((lines, unit))
        bounds = np.searchsorted(unit[order], np.arange(len(coded.dictionary) + 1))
        return cls(coded.dictionary.to_pylist(), bounds, lines[order], commits[order])

    def __len__(self) -> int:
        return len(self._lines)

    def first_in(self, prefix: str, lo: int = 0, hi: int | None = None) -> tuple[int, int] | None:
        """(line, version) of the first committed key ``<prefix>_<line>`` with lo <= line < hi, if any."""
        i = self._index.get(prefix)
        if i is None:
            return None
        a, b = int(self._bounds[i]), int(self._bounds[i + 1])
        j = a + int(np.searchsorted(self._lines[a:b], lo))
        if j < b and (hi is None or self._lines[j] < hi):
            return int(self._lines[j]), int(self._commits[j])
        return None
