"""Reading one shard while checking it against what the manifest promises (torch-free).

Version 2 rows in a shard's table hold each member's size and sha256 (first 32 hex); the
manifest holds the table's own sha256. :func:`read_shard` streams the tar once and checks,
as it goes: the table against the manifest, every sample's key against the table's order,
every member it reads against the row, and at the end the sample count and the byte
count against the manifest. Anything else raises :class:`InputError` naming the shard.
Version 1 shards (no member digests) get the count and size checks.
"""

from __future__ import annotations

import hashlib
import tarfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ..errors import InputError
from ..storage.store import Store
from .shards import member_digest


@dataclass(frozen=True)
class Shard:
    """One manifest-listed shard: where it is and what the manifest promises about it."""

    url: str  # the dataset folder or URL
    name: str  # relative to it
    samples: int
    bytes: int
    table: dict | None  # version 2: the table record (name, bytes, sha256), for member checks

    @property
    def id(self) -> str:
        return f"{self.url}|{self.name}"


class _Counting:
    """A read-only file wrapper that counts the bytes read through it."""

    def __init__(self, f):
        self._f, self.n = f, 0

    def read(self, size=-1):
        b = self._f.read(size)
        self.n += len(b)
        return b


def shards_of(url: str, manifest: dict, split: str | None = None) -> list[Shard]:
    """The shards a manifest lists (of one split), in manifest order."""
    return [Shard(url, s["name"], s["samples"], s["bytes"], s["table"] if manifest["version"] >= 2 else None)
            for s in manifest["shards"] if split is None or s["split"] == split]


def expected_members(shard: Shard) -> dict[str, dict[str, tuple[int, str]]] | None:
    """{key: {member ext: (bytes, sha256[:32])}} in shard order, from its (checked) table;
    None for a version 1 shard."""
    if shard.table is None:
        return None
    store = Store(shard.url)
    data = store.read_bytes(shard.table["name"])
    if len(data) != shard.table["bytes"] or hashlib.sha256(data).hexdigest() != shard.table["sha256"]:
        raise InputError(store.display(shard.table["name"]), None, "table does not match the manifest (changed or torn)")
    t = pq.read_table(pa.BufferReader(data), columns=["key", "members", "member_bytes", "member_sha256"]).to_pydict()
    return {k: dict(zip(m, zip(b, h))) for k, m, b, h in zip(t["key"], t["members"], t["member_bytes"], t["member_sha256"])}


def read_shard(shard: Shard, keep: np.ndarray | None = None, wanted: Callable[[str], bool] | None = None, *,
               verify: bool = True) -> Iterator[tuple[str, dict[str, bytes]]]:
    """(key, {member name: bytes}) of the shard's samples where ``keep`` (a bool mask over
    its samples; default all), with only the members ``wanted(name)`` accepts read (default
    all); the rest is passed over unread. ``verify``: check members against the table."""
    store = Store(shard.url)
    where = store.display(shard.name)
    keep = np.ones(shard.samples, bool) if keep is None else keep
    expected = expected_members(shard) if verify else None
    order = list(expected) if expected is not None else None
    if order is not None and len(order) != shard.samples:
        raise InputError(where, None, f"its table has {len(order)} rows, the manifest lists {shard.samples} samples")

    def bad(reason: str) -> InputError:
        return InputError(where, None, reason)

    index, key, members = -1, None, {}
    try:
        with store.open(shard.name, "rb", block_size=1 << 22) as raw:
            size = getattr(raw, "size", None)
            size = store.size(shard.name) if size is None else size
            if size != shard.bytes:
                raise bad(f"{size} bytes, the manifest lists {shard.bytes}")
            f = _Counting(raw)
            with tarfile.open(fileobj=f, mode="r|") as tf:
                for m in tf:
                    if not m.isfile() or "." not in m.name or "/" in m.name:
                        raise bad(f"unexpected tar member {m.name!r}")
                    k, ext = m.name.split(".", 1)
                    if k != key:
                        if key is not None and keep[index]:
                            yield key, members
                        index, key, members = index + 1, k, {}
                        if index >= shard.samples:
                            raise bad(f"more than the {shard.samples} samples the manifest lists")
                        if order is not None and order[index] != k:
                            raise bad(f"sample {index} is {k!r}, its table says {order[index]!r}")
                    if not keep[index] or (wanted is not None and not wanted(m.name)):
                        continue
                    data = tf.extractfile(m).read()
                    if expected is not None:
                        size_sha = expected[k].get(ext)
                        if size_sha is None:
                            raise bad(f"member {m.name!r} is not in its table row")
                        if len(data) != size_sha[0] or member_digest(data) != size_sha[1]:
                            raise bad(f"member {m.name!r} does not match its table row (changed or corrupt)")
                    members[m.name] = data
            if key is not None and keep[index]:
                yield key, members
            while f.read(1 << 20):  # the tar's end padding
                pass
            if f.n != shard.bytes:
                raise bad(f"{f.n} bytes read, the manifest lists {shard.bytes}")
    except (tarfile.TarError, EOFError) as e:
        raise bad(f"truncated or malformed tar ({e})") from None
    if index + 1 != shard.samples:
        raise bad(f"{index + 1} samples, the manifest lists {shard.samples}")
