"""Streaming reads for training: a resumable torch IterableDataset over manifest-listed shards.

``open_dataset(url)`` reads ``url/manifest.json`` (local, file://, s3://, ...) and streams
the listed tar shards through fsspec, never downloading a whole dataset first.

Items. ``front`` (224, 224, 3) uint8 RGB, ``top`` (SAV only, same shape), ``json`` (the
sample dict; fields a dataset lacks are absent), and ``__key__``, ``__pos__`` (position
in the epoch's stream) plus the stream's bookkeeping ``__stream__``, ``__streams__``,
``__workers__``. ``transform`` runs on each item; :func:`.tensors.to_tensors` makes model
tensors of it.

Integrity. Every shard is checked against what the manifest promises while it streams:
its size, its sample count and keys, every header, and (version 2) every member that is
read against the size and CRC-32 in its table row, whose own sha256 the manifest holds
(:mod:`.reader`). A short, malformed or changed shard raises :class:`InputError` naming it;
nothing unchecked is returned (``verify=False`` reads no table and checks no member, about
2% of read time, and keeps the rest; the tar is then parsed member by member).

Order. Every sample once per epoch across ``world_size * num_workers`` streams (one per
rank and DataLoader worker), shuffled by shard and in blocks of ``buffer_size`` as a pure
function of (seed, epoch) and the position, so a stream resumes exactly: ``state_dict()``
records the samples consumed per stream, and ``load_state_dict()`` skips whole shards and
blocks without decoding them. Resumed with another number of ranks or workers, none is
seen twice or skipped, in a new order. The order is :mod:`.order` (pure, torch-free); this
module is the shell that finds its stream and reads and decodes what the order names.

Consuming. ``ds.loader(batch_size, num_workers, collate_fn)`` is a
``torch.utils.data.DataLoader`` subclass (:class:`StreamLoader`: ``.dataset``,
``.num_workers``, ``set_epoch``, ``state_dict``) that counts what it delivers (any
collate), knows its exact length and moves to the next epoch after a full pass; a pass that
stops early leaves the stream where the consumer stopped, and ``persistent_workers=True``
keeps the workers across passes. The trainer, the feature cache and ``predict`` consume the
stream this way. With a plain DataLoader,
call ``ds.advance(batch)`` per batch (the collate
must keep the ``__`` fields, as :func:`.tensors.collate` does) and ``ds.set_epoch(e)``.
"""

from __future__ import annotations

import bisect
import dataclasses
import importlib
import json
from collections import OrderedDict
from collections.abc import Callable, Iterator

import fsspec
import numpy as np
import torch
from torch.utils.data import IterableDataset, get_worker_info

from ..sources.images import decode_crop, keep_freed_memory
from ..storage.files import check_document
from ..storage.cache import DEFAULT_CACHE_LIMIT, FileCache
from ..storage.store import DEFAULT_IO_TIMEOUT_S, IoBudget, Store, is_url
from .fetch import DEFAULT_PREFETCH_BYTES, Prefetcher
from .loader import StreamLoader
from .order import META_FIELDS, STATE_VERSION, Cursor, Order, Share, merge_states  # noqa: F401 (re-exported)
from .reader import Layout, Shard, read_sample, read_shard, shard_layout, shards_of
from .versions import identity_of, read_version


def register_webdataset_fsspec(schemes=("s3", "gs", "gcs", "az", "abfs", "r2", "memory")) -> None:
    """Let stock ``webdataset`` open these URLs through fsspec (instead of ``pipe:aws``)."""
    gopen = importlib.import_module("webdataset.gopen")  # the package re-exports a function of that name

    def _open(url, mode="rb", bufsize=8192, **kw):
        return fsspec.open(url, mode).open()

    for s in schemes:
        gopen.gopen_schemes[s] = _open


def _dist() -> tuple[int, int]:
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


def decode_sample(members: dict[str, bytes]) -> dict:
    """Raw tar members of one sample -> {"json": dict, "front": (224,224,3) uint8 RGB, "top": ... or absent}."""
    out: dict = {}
    for name, data in members.items():
        ext = name.split(".", 1)[1]
        if ext == "json":  # UTF-8, as the writer writes it; json parses a str faster than bytes
            out["json"] = json.loads(data.decode())
        elif ext.endswith(("jpg", "png")):
            out[ext.split(".")[0]] = decode_crop(data, name)
    return out


class ShardStream(IterableDataset):
    """See the module docstring (items, integrity, order, resume). Build it with :func:`open_dataset`."""

    def __init__(self, urls: list[str], split: str | None = None, *, shuffle: bool = False, seed: int = 0,
                 buffer_size: int = 1000, transform: Callable | None = None, decode: bool = True,
                 images: tuple[str, ...] | None = None, verify: bool = True, versions: list[int | None] | None = None,
                 prefetch_bytes: int | None = None, cache_dir=None, cache_limit: int | None = DEFAULT_CACHE_LIMIT,
                 io_timeout: float = DEFAULT_IO_TIMEOUT_S):
        self.shards: list[Shard] = []
        self.manifests = []
        versions = [None] * len(urls) if versions is None else list(versions)
        if len(versions) != len(urls):
            raise ValueError(f"{len(versions)} versions for {len(urls)} datasets: give one version per URL")
        for url, version in zip(urls, versions):
            m = read_version(Store(url, IoBudget(io_timeout)), version)
            self.manifests.append(m)
            self.shards += shards_of(url, m, split, io_timeout)
        self.urls = list(urls)
        if split is not None and not self.shards:
            have = sorted({s for m in self.manifests for s in m["splits"]})
            raise ValueError(f"split {split!r} not in {', '.join(urls)} (splits: {', '.join(have)})")
        self.order = Order(tuple(s.samples for s in self.shards), shuffle, seed, buffer_size)
        self.cursor = Cursor(self.order)  # where this process is in the epoch; state_dict() encodes it
        self.transform, self.decode, self.verify = transform, decode, verify
        if prefetch_bytes is None:  # local files have the page cache; a copy in memory would only add to it
            prefetch_bytes = DEFAULT_PREFETCH_BYTES if any(is_url(u) and not u.startswith("file://") for u in urls) else 0
        if isinstance(prefetch_bytes, bool) or not isinstance(prefetch_bytes, int) or prefetch_bytes < 0:
            raise ValueError(f"prefetch_bytes must be a number of bytes >= 0, got {prefetch_bytes!r}")
        self.prefetch_bytes = prefetch_bytes
        self.cache = FileCache(cache_dir, cache_limit) if cache_dir is not None else None
        # Which image members to read ("front", "top"); the others are never extracted or decoded.
        self.images = None if images is None else tuple(images)
        self.num_workers = 0  # of the DataLoader this feeds (loader() sets it): for len()
        self._tagged = False  # set by loader(): items travel as (position, item) pairs
        self._state_file = None  # a persistent-workers loader's: the state each pass starts from
        self._starts = np.cumsum([0] + [s.samples for s in self.shards]).tolist()  # for ds[i]
        self._layouts: OrderedDict[int, Layout] = OrderedDict()  # of the shards ds[i] read last

    def identity(self) -> list[dict]:
        """What this stream reads, per dataset: URL, version and content digest (of every
        listed file's sha256: :func:`.versions.shards_digest`). A run records it; a resume on
        other content is refused."""
        return [identity_of(u, m) for u, m in zip(self.urls, self.manifests)]

    shuffle = property(lambda self: self.order.shuffle)
    seed = property(lambda self: self.order.seed)
    buffer_size = property(lambda self: self.order.buffer_size)
    epoch = property(lambda self: self.cursor.epoch)

    # --- bookkeeping (the cursor's) -------------------------------------------------
    def __len__(self) -> int:
        """Samples this rank delivers in the current epoch (all its DataLoader workers)."""
        rank, world = _dist()
        return self.rank_length(rank, world, self.num_workers)

    @staticmethod
    def rank_world() -> tuple[int, int]:
        """(rank, world size) of this process (1 process: (0, 1))."""
        return _dist()

    def set_epoch(self, epoch: int) -> None:
        """Start ``epoch`` from its beginning (positions reset)."""
        self.cursor.set_epoch(epoch)

    def advance(self, batch) -> None:
        """Record that the consumer has used ``batch`` (a batch collated with the ``__``
        fields kept, e.g. by :func:`.tensors.collate`, or one item)."""
        self.cursor.advance(batch)

    def state_dict(self) -> dict:
        return self.cursor.encode([s.id for s in self.shards], self.identity())

    def load_state_dict(self, state: dict) -> None:
        check_document(state, "stream state", versions=(1, 2, STATE_VERSION))
        self.cursor.load(state, [s.id for s in self.shards], self.identity())

    # --- the order (:mod:`.order`) --------------------------------------------------
    def stream_plan(self, stream: int, n_streams: int) -> list[Share]:
        """The shards one stream reads this epoch (:meth:`.order.Order.plan`)."""
        return self.order.plan(self.cursor.epoch, stream, n_streams)

    def stream_length(self, stream: int, n_streams: int) -> int:
        return self.cursor.length(stream, n_streams)

    def rank_length(self, rank: int, world_size: int, num_workers: int = 1) -> int:
        """Samples rank ``rank`` delivers per epoch (for equal step counts across ranks)."""
        return self.cursor.rank_length(rank, world_size, num_workers)

    # --- random access ---------------------------------------------------------------
    LAYOUTS = 8  # shards whose checked tables ds[i] keeps (a few: memory must not grow with the dataset)

    def __getitem__(self, i: int) -> dict:
        """Sample ``i`` of the datasets' shards in manifest order (0 .. the number of
        samples - 1; negative counts from the end), read alone by its table row's offsets
        and verified as the stream verifies it. The item is the stream's (``json``, images,
        ``__key__``) with ``__index__`` for the stream's position fields; ``transform`` runs on it."""
        n = self._starts[-1]
        if not isinstance(i, (int, np.integer)) or isinstance(i, bool):
            raise TypeError(f"a sample index is an int, got {type(i).__name__}")
        if not -n <= i < n:
            raise IndexError(f"sample {i} of a dataset of {n} samples")
        i = int(i) % n
        k = bisect.bisect_right(self._starts, i) - 1
        if k not in self._layouts:
            self._layouts[k] = shard_layout(self.shards[k], self.verify)
            while len(self._layouts) > self.LAYOUTS:
                self._layouts.popitem(last=False)
        self._layouts.move_to_end(k)
        key, members = read_sample(self.shards[k], self._layouts[k], i - self._starts[k], self.images)
        item = decode_sample(members) if self.decode else dict(members)
        item.update({"__key__": key, "__index__": i})
        return self.transform(item) if self.transform else item

    at = __getitem__

    def samples(self) -> int:
        """Samples the datasets list (of the split), across ranks: the range of ``ds[i]``."""
        return self._starts[-1]

    # --- reading --------------------------------------------------------------------
    def _items(self, plan: list[Share], first: int):
        """The stream's items (key, members) from item ``first`` on, in plan order; shards
        before it are skipped unopened and its samples before it unread. With a prefetch
        budget or a cache, whole shards are fetched ahead (:mod:`.fetch`), checked the same way."""
        todo = self.order.reads(plan, self.cursor.excluded, first)
        if not self.prefetch_bytes and self.cache is None:
            for i, keep in todo:
                yield from read_shard(self.shards[i], keep, self.images, verify=self.verify)
            return
        # unverified reads check no member: their tables are neither fetched nor counted in the budget
        fetched = [self.shards[i] if self.verify else dataclasses.replace(self.shards[i], table=None) for i, _ in todo]
        fetcher = Prefetcher(fetched, self.prefetch_bytes, self.cache)
        try:
            for k, (i, keep) in enumerate(todo):
                yield from read_shard(self.shards[i], keep, self.images, verify=self.verify, fetched=fetcher.get(k))
        finally:
            fetcher.close()

    def _stream(self, stream: int, n_streams: int, start: int) -> Iterator[tuple[int, str, dict]]:
        """(position, key, members) of one stream, from position ``start`` on."""
        items = self._items(self.stream_plan(stream, n_streams), self.order.first_read(start))
        for pos, (key, members) in self.order.arrange(self.cursor.epoch, stream, items, start):
            yield pos, key, members

    def __iter__(self):
        rank, world = _dist()
        info = get_worker_info()
        wid, nw = (info.id, info.num_workers) if info else (0, 1)
        if info is not None:  # a process that only loads. Not cv2.setNumThreads: a forked child may hang in it
            keep_freed_memory()
            if self._state_file:  # a persistent worker: its copy is of an earlier pass
                with open(self._state_file, "rb") as f:
                    self.load_state_dict(json.loads(f.read()))
        self.cursor.adopt((world, nw))
        self.cursor.rebase()
        stream, n_streams = self.cursor.stream_of(rank, wid, nw), world * nw
        for pos, key, members in self._stream(stream, n_streams, self.cursor.start.get(stream, 0)):
            item = decode_sample(members) if self.decode else dict(members)
            item.update({"__key__": key, "__stream__": stream, "__streams__": n_streams, "__workers__": nw, "__pos__": pos})
            out = self.transform(item) if self.transform else item
            yield ((stream, n_streams, nw), out) if self._tagged else out

    def loader(self, batch_size: int, num_workers: int = 0, collate_fn: Callable | None = None,
               drop_last: bool = False, **kwargs) -> StreamLoader:
        """A ``torch.utils.data.DataLoader`` (a :class:`StreamLoader`) over this stream that
        tracks positions itself; ``kwargs`` go to the DataLoader (pin_memory, prefetch_factor, ...)."""
        return StreamLoader(self, batch_size, num_workers, collate_fn, drop_last, **kwargs)


def open_dataset(url, split: str | None = None, shuffle: bool = False, seed: int = 0, *,
                 buffer_size: int = 1000, transform: Callable | None = None, decode: bool = True,
                 images: tuple[str, ...] | None = None, verify: bool = True, version=None,
                 prefetch_bytes: int | None = None, cache_dir=None, cache_limit: int | None = DEFAULT_CACHE_LIMIT,
                 io_timeout: float = DEFAULT_IO_TIMEOUT_S) -> ShardStream:
    """A torch IterableDataset over the samples the manifest(s) at ``url`` list.

    ``url``: a dataset folder or URL (``s3://bucket/prefix``), or a list of them.
    ``version``: the version to read (an int, or one per URL; default: the current one),
    verified as strictly; a stream keeps reading the version it opened while newer ones are committed.
    ``images``: the image members to read, e.g. ``("front",)`` for training (default: all).
    ``verify``: check every member read against its table row (default; see the module docstring).
    ``prefetch_bytes``: per stream, whole shards fetched ahead while the current one is
    decoded (default 64 MiB for object stores, 0 for local folders; :mod:`.fetch`).
    ``cache_dir``: keep verified shards and tables there, by sha256, for the next epoch,
    a resume and other workers of the node; ``cache_limit`` bytes (default 16 GiB, None: no
    limit), least recently used evicted (:mod:`..storage.cache`).
    ``io_timeout``: seconds a read may wait on storage without progress (a stalled store fails it).
    """
    urls = [str(u) for u in url] if isinstance(url, (list, tuple)) else [str(url)]
    versions = version if isinstance(version, (list, tuple)) else [version] * len(urls)
    return ShardStream(urls, split, shuffle=shuffle, seed=seed, buffer_size=buffer_size, transform=transform,
                       decode=decode, images=images, verify=verify, versions=versions,
                       prefetch_bytes=prefetch_bytes, cache_dir=cache_dir, cache_limit=cache_limit, io_timeout=io_timeout)
