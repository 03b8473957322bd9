"""Streaming reads for training: a resumable torch IterableDataset over manifest-listed shards.

``open_dataset(url)`` reads ``url/manifest.json`` (local, file://, s3://, ...) and streams
the listed tar shards through fsspec, never downloading a whole dataset first.

Order. Each epoch permutes the shards with ``seed`` and ``epoch``; the shards are dealt to
``world_size * num_workers`` streams (one per rank and DataLoader worker), round-robin,
so every sample is seen once per epoch (with fewer shards than streams, every stream reads
all shards and keeps every n-th sample). Within a stream, samples are shuffled in blocks
of ``buffer_size``: the permutation of block ``b`` depends only on (seed, epoch, stream,
b). Unlike a stateful shuffle buffer, this makes the order a pure function of the
position, so a stream can be resumed exactly: ``state_dict()`` records the samples
consumed per stream, and ``load_state_dict()`` skips whole shards and blocks without
decoding and continues with the next unseen sample, in the order an uninterrupted run
uses. The consumer reports what it consumed with ``advance(batch)``.
"""

from __future__ import annotations

import importlib
import json
import tarfile
from collections.abc import Callable, Iterator

import fsspec
import numpy as np
import torch
from torch.utils.data import IterableDataset, get_worker_info

from . import manifest as S
from ..sources.images import decode_rgb
from ..storage.store import Store

STATE_VERSION = 1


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
        if ext == "json":
            out["json"] = json.loads(data)
        elif ext.endswith(("jpg", "png")):
            out[ext.split(".")[0]] = decode_rgb(data, name)
    return out


class ShardStream(IterableDataset):
    """See the module docstring. Items: ``transform(decoded)`` where ``decoded`` has
    "__key__", "__stream__" (of "__streams__", with "__workers__" per rank), "__pos__",
    "json", "front" and (SAV) "top". Keep the "__" fields through ``transform`` (and
    collation) so that ``advance`` can count them."""

    def __init__(self, urls: list[str], split: str | None = None, *, shuffle: bool = False, seed: int = 0,
                 buffer_size: int = 1000, transform: Callable | None = None, decode: bool = True,
                 images: tuple[str, ...] | None = None):
        self.shards: list[tuple[str, str, int]] = []  # (dataset url, shard name, samples)
        self.manifests = []
        for url in urls:
            m = S.read_manifest(Store(url))
            self.manifests.append(m)
            self.shards += [(url, s["name"], s["samples"]) for s in m["shards"] if split is None or s["split"] == split]
        if split is not None and not self.shards:
            have = sorted({s for m in self.manifests for s in m["splits"]})
            raise ValueError(f"split {split!r} not in {', '.join(urls)} (splits: {', '.join(have)})")
        self.shuffle, self.seed, self.buffer_size = shuffle, seed, max(1, buffer_size)
        self.transform, self.decode = transform, decode
        # Which image members to read ("front", "top"); the others are never extracted or decoded.
        self.images = None if images is None else tuple(images)
        self.epoch = 0
        self._start: dict[int, int] = {}  # stream -> samples already consumed this epoch
        self._consumed: dict[int, int] = {}
        self._layout: tuple[int, int] | None = None  # (world_size, num_workers) the state refers to
        # DataLoader serves workers round-robin from worker 0; on resume, worker 0 must be
        # the stream whose batch was next, so the global batch order is unchanged.
        self._rotation: dict[int, int] = {}  # rank -> local stream served by worker 0
        self._next: dict[int, int] = {}

    # --- bookkeeping ----------------------------------------------------------------
    def __len__(self) -> int:
        return sum(n for _, _, n in self.shards)

    def set_epoch(self, epoch: int) -> None:
        """Start ``epoch`` from its beginning (positions reset)."""
        self.epoch, self._start, self._consumed = epoch, {}, {}
        self._rotation, self._next = {}, {}

    def advance(self, batch) -> None:
        """Record that the consumer has used ``batch`` (a collated batch or one sample)."""
        streams = batch["__stream__"]
        streams = streams.tolist() if hasattr(streams, "tolist") else streams
        streams = [streams] if isinstance(streams, int) else streams
        for s in streams:
            self._consumed[s] = self._consumed.get(s, 0) + 1
        nw = batch["__workers__"]
        nw = int(nw[0] if hasattr(nw, "__len__") else nw)
        world = int(batch["__streams__"][0] if hasattr(batch["__streams__"], "__len__") else batch["__streams__"]) // nw
        self._layout = (world, nw)
        if streams:
            self._next[streams[-1] // nw] = (streams[-1] % nw + 1) % nw
    def state_dict(self) -> dict:
        pos = {**self._start}
        for s, n in self._consumed.items():
            pos[s] = pos.get(s, 0) + n
        return {"version": STATE_VERSION, "epoch": self.epoch, "seed": self.seed, "shuffle": self.shuffle,
                "buffer_size": self.buffer_size, "layout": list(self._layout) if self._layout else None,
                "consumed": {str(k): v for k, v in sorted(pos.items())},
                "next_worker": {str(k): v for k, v in sorted({**self._rotation, **self._next}.items())}}

    def load_state_dict(self, state: dict) -> None:
        if state.get("version") != STATE_VERSION:
            raise ValueError(f"stream state version {state.get('version')!r} not supported (expected {STATE_VERSION})")
        for k in ("seed", "shuffle", "buffer_size"):
            if state[k] != getattr(self, k):
                raise ValueError(f"stream state has {k}={state[k]!r}, this dataset {getattr(self, k)!r}: resume with the same settings")
        self.epoch = state["epoch"]
        self._layout = tuple(state["layout"]) if state["layout"] else None
        self._start = {int(k): v for k, v in state["consumed"].items()}
        self._rotation = {int(k): v for k, v in state.get("next_worker", {}).items()}
        self._consumed, self._next = {}, {}

    # --- the order ------------------------------------------------------------------
    def _shard_order(self) -> list[int]:
        idx = list(range(len(self.shards)))
        if self.shuffle:
            np.random.default_rng([self.seed, self.epoch]).shuffle(idx)
        return idx

    def stream_plan(self, stream: int, n_streams: int) -> tuple[list[int], int, int]:
        """(shard indices, keep every k-th sample, offset) of one stream."""
        order = self._shard_order()
        if len(order) >= n_streams:
            return order[stream::n_streams], 1, 0
        return order, n_streams, stream

    def stream_length(self, stream: int, n_streams: int) -> int:
        shards, every, offset = self.stream_plan(stream, n_streams)
        total = sum(self.shards[i][2] for i in shards)
        return len(range(offset, total, every))

    def rank_length(self, rank: int, world_size: int, num_workers: int = 1) -> int:
        """Samples rank ``rank`` delivers per epoch (for equal step counts across ranks)."""
        w = max(1, num_workers)
        return sum(self.stream_length(rank * w + i, world_size * w) for i in range(w))

    def _raw(self, shard_ids: list[int], skip: int) -> Iterator[tuple[str, dict[str, bytes]]]:
        """(key, members) of the given shards in order, after skipping ``skip`` samples.
        Whole shards are skipped without being opened; skipped samples are not extracted."""
        for i in shard_ids:
            url, name, n = self.shards[i]
            if skip >= n:
                skip -= n
                continue
            with Store(url).open(name, "rb", block_size=1 << 22) as f, tarfile.open(fileobj=f, mode="r|") as tf:
                key, members = None, {}
                for m in tf:
                    k = m.name.split(".", 1)[0]
                    if k != key:
                        if key is not None:
                            if skip:
                                skip -= 1
                            else:
                                yield key, members
                        key, members = k, {}
                    if not skip and self._wanted(m.name):
                        members[m.name] = tf.extractfile(m).read()
                if key is not None:
                    if skip:
                        skip -= 1
                    else:
                        yield key, members

    def _wanted(self, name: str) -> bool:
        if self.images is None:
            return True
        ext = name.split(".", 1)[1]
        return not ext.endswith(("jpg", "png")) or ext.split(".")[0] in self.images

    def _items(self, shard_ids: list[int], every: int, offset: int, first: int):
        """Stream items from position ``first``: raw sample j is position j // every when
        j % every == offset (every = 1 when the stream owns its shards)."""
        for j, item in enumerate(self._raw(shard_ids, first * every), start=first * every):
            if j % every == offset:
                yield item

    def _stream(self, stream: int, n_streams: int, start: int) -> Iterator[tuple[int, str, dict]]:
        """(position, key, members) of one stream, from position ``start`` on."""
        shard_ids, every, offset = self.stream_plan(stream, n_streams)
        if not self.shuffle:
            for pos, (key, members) in enumerate(self._items(shard_ids, every, offset, start), start=start):
                yield pos, key, members
            return
        B = self.buffer_size
        block = start // B
        it = self._items(shard_ids, every, offset, block * B)
        while items := [x for _, x in zip(range(B), it)]:
            perm = np.random.default_rng([self.seed, self.epoch, stream, block]).permutation(len(items))
            for j, p in enumerate(perm):
                if block * B + j >= start:
                    yield block * B + j, *items[p]
            block += 1

    def __iter__(self):
        rank, world = _dist()
        info = get_worker_info()
        wid, nw = (info.id, info.num_workers) if info else (0, 1)
        layout = (world, nw)
        if self._start and self._layout and tuple(self._layout) != layout:
            raise ValueError(f"stream state was saved with world_size, num_workers = {tuple(self._layout)}, "
                             f"now {layout}: resume with the same layout")
        self._layout = layout
        stream, n_streams = rank * nw + (wid + self._rotation.get(rank, 0)) % nw, world * nw
        for pos, key, members in self._stream(stream, n_streams, self._start.get(stream, 0)):
            item = decode_sample(members) if self.decode else dict(members)
            item.update({"__key__": key, "__stream__": stream, "__streams__": n_streams, "__workers__": nw, "__pos__": pos})
            yield self.transform(item) if self.transform else item


def merge_states(states: list[dict]) -> dict:
    """One state from every rank's ``state_dict()`` (each rank knows only its own streams)."""
    out = {**states[0], "consumed": {}, "next_worker": {}}
    for st in states:
        out["consumed"].update(st["consumed"])
        out["next_worker"].update(st["next_worker"])
    return out


def open_dataset(url, split: str | None = None, shuffle: bool = False, seed: int = 0, *,
                 buffer_size: int = 1000, transform: Callable | None = None, decode: bool = True,
                 images: tuple[str, ...] | None = None) -> ShardStream:
    """A torch IterableDataset over the samples the manifest(s) at ``url`` list.

    ``url``: a dataset folder or URL (``s3://bucket/prefix``), or a list of them.
    ``images``: the image members to read, e.g. ``("front",)`` for training (default: all).
    """
    urls = [str(u) for u in url] if isinstance(url, (list, tuple)) else [str(url)]
    return ShardStream(urls, split, shuffle=shuffle, seed=seed, buffer_size=buffer_size, transform=transform,
                       decode=decode, images=images)
