"""Reading one shard while checking it against what the manifest promises (torch-free).

Version 2 rows in a shard's table hold each member's size and CRC-32; the
manifest holds the table's own sha256. :func:`read_shard` streams the tar once and checks,
as it goes: its size and its table against the manifest, every header's checksum, every
sample's key against the table's order, every member it reads against the row, and at the
end the sample count. Anything else raises :class:`InputError` naming the shard.
Version 1 shards (no member digests) get the count and size checks.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..storage.store import Store
from .shards import header_checksum, member_digest
from .tables import checked_table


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


def shards_of(url: str, manifest: dict, split: str | None = None) -> list[Shard]:
    """The shards a manifest lists (of one split), in manifest order."""
    return [Shard(url, s["name"], s["samples"], s["bytes"], s["table"] if manifest["version"] >= 2 else None)
            for s in manifest["shards"] if split is None or s["split"] == split]


def expected_members(shard: Shard) -> dict[str, list] | None:
    """The shard's table columns key, members, member_bytes, member_crc32 (lists in shard
    order), from its table once that matches the manifest; None for a version 1 shard."""
    if shard.table is None:
        return None
    return checked_table(Store(shard.url), shard.table, ["key", "members", "member_bytes", "member_crc32"]).to_pydict()


class MalformedTar(ValueError):
    """Bytes that are not a tar as this format writes it."""


_BLOCK = 512
_ZERO = bytes(_BLOCK)


def _octal(field: bytes) -> int:
    text = field.split(b"\0", 1)[0].strip()
    try:
        return int(text, 8) if text else 0
    except ValueError:
        raise MalformedTar(f"header field {field!r} is not octal") from None


class TarStream:
    """Sequential reads of a tar shard as the writer makes them: ustar headers (PAX ``x``
    records for long names), regular files only, every header's checksum checked.
    Python's tarfile accepts far more and costs ~40% of a crop's decode per sample; this
    reads only what the format writes and refuses the rest as :class:`MalformedTar`."""

    def __init__(self, f):
        self.f, self.pos = f, 0
        self._seek = getattr(f, "seekable", lambda: False)()

    def _read(self, n: int) -> bytes:
        b = self.f.read(n)
        if len(b) != n:
            raise MalformedTar(f"unexpected end of data at byte {self.pos + len(b)}")
        self.pos += n
        return b

    def next(self) -> tuple[str, int] | None:
        """(name, size) of the next member, or None at the end-of-archive block."""
        name = None
        while True:
            at = self.pos
            hdr = self._read(_BLOCK)
            if hdr == _ZERO:
                return None
            if _octal(hdr[148:156]) != header_checksum(hdr):
                raise MalformedTar(f"header checksum mismatch at byte {at}")
            size, kind = _octal(hdr[124:136]), hdr[156:157]
            if kind == b"x":  # PAX extended header: "<len> <key>=<value>\n" records
                for rec in self.data(size).decode("utf-8", "replace").splitlines():
                    key, _, value = rec.partition(" ")[2].partition("=")
                    if key == "path":
                        name = value
                continue
            if kind not in (b"0", b"\0"):
                raise MalformedTar(f"member of type {kind!r} at byte {at}: only regular files belong in a shard")
            if name is None:
                name = hdr[:100].split(b"\0", 1)[0].decode("utf-8", "replace")
                prefix = hdr[345:500].split(b"\0", 1)[0]
                if prefix:
                    name = prefix.decode("utf-8", "replace") + "/" + name
            return name, size

    def data(self, size: int) -> bytes:
        """The member's ``size`` bytes (its padding read with them, in one call)."""
        pad = -size % _BLOCK
        return self._read(size + pad)[:size] if pad else self._read(size)

    def skip(self, size: int) -> None:
        n = size + (-size % _BLOCK)
        if self._seek:
            self.f.seek(n, 1)
            self.pos += n
        else:
            while n:
                n -= len(self._read(min(n, 1 << 20)))


def read_shard(shard: Shard, keep: np.ndarray | None = None, images: tuple[str, ...] | None = None, *,
               verify: bool = True) -> Iterator[tuple[str, dict[str, bytes]]]:
    """(key, {member name: bytes}) of the shard's samples where ``keep`` (a bool mask over
    its samples; default all), with only the image members named in ``images`` (e.g.
    ``("front",)``; default all) read, besides the JSON; the rest is passed over unread.
    ``verify``: check every member read against its table row."""
    store = Store(shard.url)
    where = store.display(shard.name)
    keep = [True] * shard.samples if keep is None else keep.tolist()
    exp = expected_members(shard) if verify else None
    if exp is not None and len(exp["key"]) != shard.samples:
        raise InputError(where, None, f"its table has {len(exp['key'])} rows, the manifest lists {shard.samples} samples")
    skip_exts = set()  # image members not wanted: known from the first sample's names

    def bad(reason: str) -> InputError:
        return InputError(where, None, reason)

    index, key, members, take = -1, None, {}, False
    try:
        with store.open(shard.name, "rb", block_size=1 << 22) as f:
            size = getattr(f, "size", None)
            size = store.size(shard.name) if size is None else size
            if size != shard.bytes:
                raise bad(f"{size} bytes, the manifest lists {shard.bytes}")
            tar = TarStream(f)
            while (member := tar.next()) is not None:
                name, n = member
                k, dot, ext = name.partition(".")
                if not dot or "/" in name:
                    raise bad(f"unexpected tar member {name!r}")
                if k != key:
                    if take:
                        yield key, members
                    index, key, members = index + 1, k, {}
                    if index >= shard.samples:
                        raise bad(f"more than the {shard.samples} samples the manifest lists")
                    if exp is not None and exp["key"][index] != k:
                        raise bad(f"sample {index} is {k!r}, its table says {exp['key'][index]!r}")
                    take = keep[index]
                if not take or ext in skip_exts:
                    tar.skip(n)
                    continue
                if images is not None and ext != "json" and ext.split(".", 1)[0] not in images:
                    skip_exts.add(ext)
                    tar.skip(n)
                    continue
                data = tar.data(n)
                if exp is not None:
                    try:
                        j = exp["members"][index].index(ext)
                    except ValueError:
                        raise bad(f"member {name!r} is not in its table row") from None
                    if n != exp["member_bytes"][index][j] or member_digest(data) != exp["member_crc32"][index][j]:
                        raise bad(f"member {name!r} does not match its table row (changed or corrupt)")
                members[name] = data
            if take:
                yield key, members
            if tar.pos > shard.bytes:
                raise bad(f"{tar.pos} bytes read, the manifest lists {shard.bytes}")
    except MalformedTar as e:
        raise bad(f"truncated or malformed tar ({e})") from None
    if index + 1 != shard.samples:
        raise bad(f"{index + 1} samples, the manifest lists {shard.samples}")
