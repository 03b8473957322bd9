"""Whole shards fetched ahead of the reader, within a byte budget, from the store or a
local cache (torch-free).

A :class:`Prefetcher` walks the shards a stream will read next, in its order, on
background threads: it fetches the next ones while the current one is decoded, up to
``FETCHES`` at once, as long as the shards it holds and fetches fit ``budget`` bytes (a
shard the consumer has taken is its own, outside the budget: memory stays within the
budget plus a shard). A large shard comes in ``PART``-byte range reads, several at a time.
The bytes are checked by the reader as the store's would be (:class:`.reader.Fetched`); a
cache keeps only what matches the manifest's sha256. A fetch that makes no progress for the I/O budget
(the shard's ``io_timeout``, :class:`..storage.store.IoBudget`) fails the stream with an error naming the shard.
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor

from ..storage.cache import FileCache
from ..storage.store import Store
from .reader import Fetched, Shard
from .tables import at_listed

DEFAULT_PREFETCH_BYTES = 64 << 20  # per stream, remote datasets
PART = 8 << 20  # range read size for a large shard
PARTS = 4  # range reads of one shard at a time
FETCHES = 4  # shards fetched at once per stream


def download(store: Store, name: str, size: int, progress=lambda: None) -> bytes:
    """A listed file's bytes: one read, or ``PART``-byte ranges ``PARTS`` at a time. Always
    ranges of the listed size: a whole-file read first asks the store for the size (one
    more request per file on S3). Where the file is (:func:`.tables.at_listed`: a newer
    version may have moved it to the history) is looked up by the first ranges only: the
    rest read where they found it, and look again only if it has moved on since."""
    found: list[str] = []  # where a range found the file (list.append: safe across the pool's threads)

    def part(a: int) -> bytes:
        b, data = min(a + PART, size), None
        if found:
            try:
                data = store.read_range(found[-1], a, b)
            except FileNotFoundError:  # moved on since: look again
                pass
        if data is None:
            where, data = at_listed(store, name, lambda w: (w, store.read_range(w, a, b)))
            found.append(where)
        progress()
        return data

    if size <= PART:
        return part(0)
    with ThreadPoolExecutor(PARTS) as pool:
        return b"".join(pool.map(part, range(0, size, PART)))


def fetch_shard(shard: Shard, cache: FileCache | None = None, progress=lambda: None) -> Fetched:
    """A shard's tar and table bytes (from ``cache`` where it holds them intact); the table
    is fetched on a second thread while the tar comes, so a shard costs one round trip."""
    store = shard.store()

    def get(name: str, size: int, sha256: str | None) -> bytes:
        if cache is None or sha256 is None:
            return download(store, name, size, progress)
        data = cache.fetch(sha256, size, lambda: download(store, name, size, progress))
        progress()
        return data

    if not shard.table:
        return Fetched(get(shard.name, shard.bytes, shard.sha256), None)
    table = _Background(get, shard.table["name"], shard.table["bytes"], shard.table["sha256"])
    data = get(shard.name, shard.bytes, shard.sha256)
    return Fetched(data, table.result())


class _Background:
    """``fn(*args)`` on a daemon thread (a stalled read must not hold the interpreter's exit,
    as a pool's threads would); ``result()`` waits and returns or raises what it did."""

    def __init__(self, fn, *args):
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(fn, args), daemon=True, name="shard-fetch")
        self._thread.start()

    def _run(self, fn, args) -> None:
        try:
            self._value = fn(*args)
        except BaseException as e:  # noqa: BLE001 - re-raised by result()
            self._error = e
        self._done.set()

    def result(self):
        self._done.wait()
        if hasattr(self, "_error"):
            raise self._error
        return self._value


class Prefetcher:
    """``get(k)``: the :class:`.reader.Fetched` of ``shards[k]``, fetched ahead within
    ``budget`` bytes, up to ``fetches`` shards at once (a shuffle block that spans shards
    waits for the slowest, not for their sum); ``close()`` stops it. Asked for in order, 0, 1, ..."""

    def __init__(self, shards: list[Shard], budget: int, cache: FileCache | None = None, fetches: int = FETCHES):
        if fetches < 1:
            raise ValueError(f"fetches must be >= 1, got {fetches}")
        self.shards, self.budget, self.cache, self.fetches = shards, budget, cache, fetches
        self._cv = threading.Condition()
        self._ready: dict[int, Fetched | BaseException] = {}
        self._held = 0  # bytes of fetched shards not yet taken
        self._flying: dict[int, int] = {}  # shard -> its bytes, for the fetches under way
        self._wanted = 0  # the shard the consumer asks for next
        self._progress = time.monotonic()
        self._closed = False
        self._thread = threading.Thread(target=self._run, daemon=True, name="shard-prefetch")
        self._thread.start()

    @staticmethod
    def cost(shard: Shard) -> int:
        return shard.bytes + (shard.table["bytes"] if shard.table else 0)

    def _tick(self) -> None:
        with self._cv:
            self._progress = time.monotonic()

    def _may_start(self, k: int, cost: int) -> bool:
        # the next one the consumer needs always starts; others while they fit the budget
        # (what is held and what is on its way both count)
        if len(self._flying) >= self.fetches:
            return False
        return k <= self._wanted or self._held + sum(self._flying.values()) + cost <= self.budget

    def _run(self) -> None:
        for k, shard in enumerate(self.shards):
            cost = self.cost(shard)
            with self._cv:
                self._cv.wait_for(lambda: self._closed or self._may_start(k, cost))
                if self._closed:
                    return
                self._flying[k], self._progress = cost, time.monotonic()
            threading.Thread(target=self._fetch, args=(k, shard), daemon=True, name="shard-fetch").start()

    def _fetch(self, k: int, shard: Shard) -> None:
        try:
            got: Fetched | BaseException = fetch_shard(shard, self.cache, self._tick)
        except BaseException as e:  # noqa: BLE001 - handed to the consumer, which raises it
            got = e
        with self._cv:
            cost = self._flying.pop(k)
            if not self._closed:
                self._ready[k] = got
                self._held += cost if isinstance(got, Fetched) else 0
            self._cv.notify_all()

    def get(self, k: int) -> Fetched:
        limit = self.shards[k].io_timeout
        with self._cv:
            self._wanted = k
            self._cv.notify_all()
            while k not in self._ready:
                self._cv.wait(0.05)
                if k not in self._ready and k in self._flying and time.monotonic() - self._progress > limit:
                    where = self.shards[k].store().display(self.shards[k].name)
                    raise OSError(f"{where}: no data for {limit:g} s (a stalled fetch; --io-timeout sets it)")
            got = self._ready.pop(k)
            if isinstance(got, Fetched):
                self._held -= self.cost(self.shards[k])
            self._cv.notify_all()
        if isinstance(got, BaseException):
            raise got
        return got

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._ready.clear()
            self._cv.notify_all()
