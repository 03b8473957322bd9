"""Reading one shard while checking it against what the manifest promises (torch-free).

Version 2 rows in a shard's table hold each member's size and CRC-32; the
manifest holds the table's own sha256. :func:`read_shard` reads the tar once and checks
its size and its table against the manifest, every header, every sample's key against the
table's order, every member it returns against the row, and the sample count. Anything
else raises :class:`InputError` naming the shard. Version 1 shards (no member digests), and
reads with ``verify=False``, get the count and size checks.

Random reads (:func:`read_sample`) fetch one sample's members by the offsets of its table row.

Two readers, the same results. A verified shard whose table describes it exactly (what the
writer makes of every table) is read in windows at the offsets its table gives, each
window's headers compared with the writer's bytes at once: 15 instead of 21 us a SAV
sample, front crops only (README, "Benchmarks"). Any other tar, or a window that differs,
goes member by member through :class:`TarStream`, which parses every header and names
what is wrong.
"""

from __future__ import annotations

import io
import itertools
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..storage.store import DEFAULT_IO_TIMEOUT_S, IoBudget, Store
from .tar import BLOCK, header_checksum, member_digest, tar_end, tar_headers
from .tables import checked_table, open_listed, read_listed_range, size_listed


@dataclass(frozen=True)
class Shard:
    """One manifest-listed shard: where it is and what the manifest promises about it."""

    url: str  # the dataset folder or URL
    name: str  # relative to it
    samples: int
    bytes: int
    table: dict | None  # version 2: the table record (name, bytes, sha256), for member checks
    sha256: str | None = None  # of the whole file (names it in a cache)
    io_timeout: float = DEFAULT_IO_TIMEOUT_S  # the storage budget of each read of it

    def store(self) -> Store:
        return Store(self.url, IoBudget(self.io_timeout))

    @property
    def id(self) -> str:
        return f"{self.url}|{self.name}"


def shards_of(url: str, manifest: dict, split: str | None = None, io_timeout: float = DEFAULT_IO_TIMEOUT_S) -> list[Shard]:
    """The shards a manifest lists (of one split), in manifest order."""
    return [Shard(url, s["name"], s["samples"], s["bytes"], s["table"] if manifest["version"] >= 2 else None, s.get("sha256"),
                  io_timeout)
            for s in manifest["shards"] if split is None or s["split"] == split]


@dataclass(frozen=True)
class Fetched:
    """A shard's bytes, and its table's, already in memory (a prefetch, a cache):
    :func:`read_shard` checks them exactly as it checks what it reads from the store."""

    data: bytes
    table: bytes | None


def expected_members(shard: Shard, table: bytes | None = None) -> dict[str, list] | None:
    """The shard's table columns key, members, member_bytes, member_crc32 (lists in shard
    order), from its table once that matches the manifest; None for a version 1 shard.
    ``table``: the table's bytes, fetched already."""
    if shard.table is None:
        return None
    return checked_table(shard.store(), shard.table, ["key", "members", "member_bytes", "member_crc32"], table).to_pydict()


class MalformedTar(ValueError):
    """Bytes that are not a tar as this format writes it."""


_ZERO = bytes(BLOCK)


def _octal(field: bytes) -> int:
    text = field.split(b"\0", 1)[0].strip()
    try:
        return int(text, 8) if text else 0
    except ValueError:
        raise MalformedTar(f"header field {field!r} is not octal") from None


class TarStream:
    """Sequential reads of a tar shard as the writer makes them: ustar headers (PAX ``x``
    records for long names), regular files only, every header's checksum checked.
    Python's tarfile accepts far more and costs a large share of a crop's decode per sample; this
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
            hdr = self._read(BLOCK)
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
        pad = -size % BLOCK
        return self._read(size + pad)[:size] if pad else self._read(size)

    def skip(self, size: int) -> None:
        n = size + (-size % BLOCK)
        if self._seek:
            self.f.seek(n, 1)
            self.pos += n
        else:
            while n:
                n -= len(self._read(min(n, 1 << 20)))


# Bytes the planned reader reads at a time: a few samples (larger windows were no faster,
# docs/benchmarks.md).
WINDOW = 1 << 18
HEADERS = 1024  # members whose expected headers are built at once (512 KB; a shard's could be 100s of MB)


@dataclass(frozen=True)
class _Plan:
    """Where each member lies if a shard is, byte for byte, what the writer makes of its
    table's rows: plain ustar headers, each followed by the member's padded data."""

    names: list[str]  # (M,) member names, sample after sample
    sizes: np.ndarray  # (M,) int64 bytes of each member's data
    at: list[int]  # (M,) byte offset of each member's header
    first: list[int]  # (N + 1,) index of each sample's first member (and M)
    end: int  # byte offset after the last member: zeros from here to the end of the file

    def headers(self, m0: int, m1: int) -> bytes:
        """((m1 - m0) * 512,) the writer's headers of members m0..m1-1."""
        return tar_headers(self.names[m0:m1], self.sizes[m0:m1])


def _plan(exp: dict, total: int) -> _Plan | None:
    """The layout :class:`_Plan` describes, from the table columns of :func:`expected_members`,
    or None where the writer would have written something else (a long or non-ASCII name:
    a PAX record; a key holding "." or "/"; a size past the octal field; another file size
    than ``total``): such a shard is read member by member, as is an empty one (no samples:
    nothing to plan)."""
    keys = "\n".join(exp["key"])
    if not exp["key"] or "." in keys or not all(exp["members"]):
        return None
    names = [f"{k}.{ext}" for k, exts in zip(exp["key"], exp["members"]) for ext in exts]
    joined = "".join(names)
    if not joined.isascii() or "/" in joined or max(map(len, names)) > 100:
        return None
    sizes = np.fromiter(itertools.chain.from_iterable(exp["member_bytes"]), np.int64, len(names))
    if sizes.min() < 0 or sizes.max() >= 8 ** 11:
        return None
    step = BLOCK + sizes + (-sizes % BLOCK)
    at = np.concatenate(([0], np.cumsum(step)[:-1]))
    end = int(at[-1] + step[-1])
    if tar_end(end) != total:
        return None
    first = [0, *itertools.accumulate(len(m) for m in exp["members"])]
    return _Plan(names, sizes, at.tolist(), first, end)


def read_shard(shard: Shard, keep: np.ndarray | None = None, images: tuple[str, ...] | None = None, *,
               verify: bool = True, fetched: Fetched | None = None) -> Iterator[tuple[str, dict[str, bytes]]]:
    """(key, {member name: bytes}) of the shard's samples where ``keep`` (a bool mask over
    its samples; default all), with only the image members named in ``images`` (e.g.
    ``("front",)``; default all) read, besides the JSON; the rest is passed over unread.
    ``verify``: check every member read against its table row (and read by the table's
    plan where it matches: see the module docstring). ``fetched``: the shard's bytes in
    memory, read instead of the store's file, with the same checks."""
    keep = np.ones(shard.samples, bool) if keep is None else keep
    exp = _checked_rows(shard, fetched.table if fetched else None) if verify else None
    plan = _plan(exp, shard.bytes) if exp is not None else None
    if plan is None:
        yield from _read_members(shard, keep, images, exp, fetched)
    else:
        yield from _read_planned(shard, keep, images, exp, plan, fetched)


def _checked_rows(shard: Shard, table: bytes | None = None) -> dict | None:
    """:func:`expected_members`, once the table has a row for each sample the manifest lists."""
    exp = expected_members(shard, table)
    if exp is not None and len(exp["key"]) != shard.samples:
        raise InputError(shard.store().display(shard.name), None,
                         f"its table has {len(exp['key'])} rows, the manifest lists {shard.samples} samples")
    return exp


def _check_size(store: Store, shard: Shard, size: int) -> None:
    if size != shard.bytes:
        raise InputError(store.display(shard.name), None, f"{size} bytes, the manifest lists {shard.bytes}")


def _as_planned(data: bytes, a: int, b: int, offsets: list[int], headers: bytes) -> bool:
    """Whether ``data``, read for file bytes a..b, is all there and holds the writer's
    ``headers`` at the member ``offsets`` (file offsets, in order)."""
    return len(data) == b - a and b"".join([data[o - a:o - a + BLOCK] for o in offsets]) == headers


def _checked_member(store: Store, shard: Shard, name: str, piece: bytes, crc: int) -> bytes:
    """``piece``, once its CRC-32 is its table row's."""
    if member_digest(piece) != crc:
        raise InputError(store.display(shard.name), None, f"member {name!r} does not match its table row (changed or corrupt)")
    return piece


def _wanted(ext: str, images: tuple[str, ...] | None) -> bool:
    """Whether read_shard returns a member with extension ``ext`` ("json", "front.jpg", ...):
    the JSON always, an image if ``images`` names it (None: every image)."""
    return ext == "json" or images is None or ext.split(".", 1)[0] in images


def _open_checked(store: Store, shard: Shard, fetched: Fetched | None = None):
    """The shard's file (or its fetched bytes), open, once its size is the manifest's."""
    if fetched is not None:
        f = io.BytesIO(fetched.data)
        f.size = len(fetched.data)
    else:
        f = open_listed(store, shard.name, block_size=1 << 22)
    size = getattr(f, "size", None)
    if size is None:  # the open file's own size: its name may have moved to the history since
        size = f.seek(0, io.SEEK_END)
        f.seek(0)
    try:
        _check_size(store, shard, size)
    except InputError:
        f.close()
        raise
    return f


def _read_planned(shard: Shard, keep: np.ndarray, images, exp: dict, plan: _Plan, fetched: Fetched | None):
    """:func:`read_shard` by the plan, window by window; from a window that differs from
    it, :func:`_read_members` (which re-reads the shard and yields only what is left)."""
    store = shard.store()
    wanted = [_wanted(ext, images) for exts in exp["members"] for ext in exts]
    crc = list(itertools.chain.from_iterable(exp["member_crc32"]))
    at, sizes, first, take = plan.at, plan.sizes.tolist(), plan.first, keep.tolist()
    # a window: the samples whose first header lies in one WINDOW-byte span of the file
    span = [at[m] // WINDOW for m in first[:-1]]
    bounds = [0, *(j for j in range(1, shard.samples) if span[j] != span[j - 1]), shard.samples]
    fault = None  # the first sample of a window that is not as planned
    h0, headers = 0, b""  # the writer's headers of members h0.., built HEADERS at a time
    with _open_checked(store, shard, fetched) as f:
        for j0, j1 in zip(bounds, bounds[1:]):
            m0, m1 = first[j0], first[j1]
            if m1 > h0 + len(headers) // BLOCK:
                h0, headers = m0, plan.headers(m0, min(len(at), max(m1, m0 + HEADERS)))
            a, b = at[m0], at[m1] if j1 < shard.samples else shard.bytes
            f.seek(a)
            data = f.read(b - a)
            tail = data[plan.end - a:] if j1 == shard.samples else b""
            if not _as_planned(data, a, b, at[m0:m1], headers[(m0 - h0) * BLOCK:(m1 - h0) * BLOCK]) \
                    or tail.count(0) != len(tail):
                fault = j0
                break
            for j in range(j0, j1):
                if not take[j]:
                    continue
                members = {}
                for m in range(first[j], first[j + 1]):
                    if wanted[m]:
                        o = at[m] + BLOCK - a
                        members[plan.names[m]] = _checked_member(store, shard, plan.names[m], data[o:o + sizes[m]], crc[m])
                yield exp["key"][j], members
    if fault is not None:  # the member-by-member reader names what differs, or reads the rest
        rest = keep.copy()
        rest[:fault] = False  # yielded already
        yield from _read_members(shard, rest, images, exp, fetched)


def _read_members(shard: Shard, keep: np.ndarray, images, exp: dict | None, fetched: Fetched | None = None):
    """The member-by-member reader: any tar :class:`TarStream` reads, every header parsed."""
    store = shard.store()
    where = store.display(shard.name)
    keep = keep.tolist()
    skip_exts = set()  # image members not wanted: known from the first sample's names

    def bad(reason: str) -> InputError:
        return InputError(where, None, reason)

    index, key, members, take = -1, None, {}, False
    try:
        with _open_checked(store, shard, fetched) as f:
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
                if not _wanted(ext, images):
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


@dataclass(frozen=True)
class Layout:
    """What one shard's random reads need, read and checked once: its table columns
    (:func:`expected_members`) and where its members lie (None: not as the writer lays them out)."""

    exp: dict | None
    plan: _Plan | None


def shard_layout(shard: Shard, verify: bool = True) -> Layout:
    """The :class:`Layout` of ``shard``, its size checked against the manifest's."""
    store = shard.store()
    _check_size(store, shard, size_listed(store, shard.name))
    exp = _checked_rows(shard) if verify else None
    return Layout(exp, _plan(exp, shard.bytes) if exp is not None else None)


def read_sample(shard: Shard, layout: Layout, j: int, images: tuple[str, ...] | None = None) -> tuple[str, dict[str, bytes]]:
    """(key, members) of sample ``j`` of ``shard``: one ranged read of its members at the
    offsets its table gives, each header compared with the writer's and each member
    returned checked against its row, as :func:`read_shard` checks them. A shard whose
    table does not give its layout (or ``verify=False``: no table) is read up to ``j``."""
    plan, exp = layout.plan, layout.exp
    if plan is None:
        keep = np.zeros(shard.samples, bool)
        keep[j] = True
        return next(iter(_read_members(shard, keep, images, exp)))  # exp: the layout's, read once
    store = shard.store()
    m0, m1 = plan.first[j], plan.first[j + 1]
    a, b = plan.at[m0], plan.at[m1] if m1 < len(plan.at) else plan.end
    data = read_listed_range(store, shard.name, a, b)
    if not _as_planned(data, a, b, plan.at[m0:m1], plan.headers(m0, m1)):
        raise InputError(store.display(shard.name), None, f"sample {j}'s tar headers differ from its table row (changed or corrupt)")
    members = {}
    for m in range(m0, m1):
        if _wanted(plan.names[m].split(".", 1)[1], images):
            o = plan.at[m] + BLOCK - a
            members[plan.names[m]] = _checked_member(store, shard, plan.names[m], data[o:o + int(plan.sizes[m])],
                                                     exp["member_crc32"][j][m - m0])
    return exp["key"][j], members
