"""Whole shards fetched ahead of the reader, within a byte budget, from the store or a
local cache (torch-free).

A :class:`Prefetcher` walks the shards a stream will read next, in its order, on a
background thread: it fetches the next one while the current one is decoded, and more as
long as the shards it holds fit ``budget`` bytes (a shard the consumer has taken is its
own, outside the budget: memory stays within the budget plus a shard). A large shard comes
in ``PART``-byte range reads, several at a time. The bytes are checked by the reader as
the store's would be (:class:`.reader.Fetched`); a cache keeps only what matches the
manifest's sha256. A fetch that makes no progress for the I/O budget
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
    """A shard's tar and table bytes (from ``cache`` where it holds them intact)."""
    store = shard.store()

    def get(name: str, size: int, sha256: str | None) -> bytes:
        if cache is None or sha256 is None:
            return download(store, name, size, progress)
        data = cache.fetch(sha256, size, lambda: download(store, name, size, progress))
        progress()
        return data

    table = get(shard.table["name"], shard.table["bytes"], shard.table["sha256"]) if shard.table else None
    return Fetched(get(shard.name, shard.bytes, shard.sha256), table)


class Prefetcher:
    """``get(k)``: the :class:`.reader.Fetched` of ``shards[k]``, fetched ahead on a daemon
    thread within ``budget`` bytes; ``close()`` stops it. Asked for in order, 0, 1, ..."""

    def __init__(self, shards: list[Shard], budget: int, cache: FileCache | None = None):
        self.shards, self.budget, self.cache = shards, budget, cache
        self._cv = threading.Condition()
        self._ready: dict[int, Fetched | BaseException] = {}
        self._held = 0  # bytes of fetched shards not yet taken
        self._wanted = 0  # the shard the consumer asks for next
        self._fetching = -1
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

    def _run(self) -> None:
        for k, shard in enumerate(self.shards):
            with self._cv:
                # the next one the consumer needs is always fetched; others while they fit the budget
                self._cv.wait_for(lambda: self._closed or k <= self._wanted or self._held + self.cost(shard) <= self.budget)
                if self._closed:
                    return
                self._fetching, self._progress = k, time.monotonic()
            try:
                got: Fetched | BaseException = fetch_shard(shard, self.cache, self._tick)
            except BaseException as e:  # noqa: BLE001 - handed to the consumer, which raises it
                got = e
            with self._cv:
                self._ready[k] = got
                self._held += self.cost(shard) if isinstance(got, Fetched) else 0
                self._cv.notify_all()

    def get(self, k: int) -> Fetched:
        limit = self.shards[k].io_timeout
        with self._cv:
            self._wanted = k
            self._cv.notify_all()
            while k not in self._ready:
                self._cv.wait(0.05)
                if k not in self._ready and self._fetching == k and time.monotonic() - self._progress > limit:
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
