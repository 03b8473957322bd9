"""The stream's order, pure: which samples each stream delivers in an epoch and in what
order, what a resume skips, and the state that records it (torch-free, no I/O).

:class:`.stream.ShardStream` is the shell around it: it finds its rank and DataLoader
worker, reads and decodes the shards this module names, and keeps one :class:`Cursor`.

Terms. A *stream* is one (rank, DataLoader worker) pair, numbered ``rank * workers +
worker``, of ``n_streams = world_size * workers``; a *layout* is ``(world_size, workers)``.
A stream's *position* counts the samples it has delivered in the epoch. Shards are indices
into the datasets' shards in manifest order, samples indices within a shard. An *excluded*
mapping (shard -> bool mask of its samples) names samples of the epoch consumed under an
earlier layout.

The order. Each epoch permutes the shards with (seed, epoch) (:meth:`Order.shard_order`);
whole rounds of them are dealt round-robin to the streams, the shards of a last, partial
round are shared sample by sample (:meth:`Order.plan`), so every sample is delivered once
per epoch and the streams are within a shard of each other. Within a stream, samples are
shuffled in blocks of ``buffer_size`` whose permutation depends only on (seed, epoch,
stream, block) (:meth:`Order.block_permutation`). The sample at a position is thus a pure
function of it (:meth:`Order.ids`): a resume skips whole shards and blocks unread
(:meth:`Order.reads`), and one under another layout works out what the old positions
consumed and leaves it out of the rest of the epoch (:meth:`Cursor.adopt`).
"""

from __future__ import annotations

import base64
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from itertools import islice
from typing import NamedTuple, TypeVar

import numpy as np

STATE_VERSION = 3
# The item fields that name the stream an item came from (what advance() counts by).
META_FIELDS = ("__stream__", "__streams__", "__workers__")

T = TypeVar("T")
Mask = np.ndarray  # (samples of one shard,) bool
Excluded = Mapping[int, Mask]
NOTHING: Excluded = {}


class Share(NamedTuple):
    """One shard of a stream's plan: the stream keeps the samples whose raw index
    (``raw`` + sample index) is ``phase`` modulo ``every`` (every = 1: all of them)."""

    shard: int
    every: int
    phase: int
    raw: int  # the raw index of the shard's first sample over the shared shards


@dataclass(frozen=True)
class Order:
    """The order of a stream over shards of ``samples`` samples each (manifest order)."""

    samples: tuple[int, ...]
    shuffle: bool = False
    seed: int = 0
    buffer_size: int = 1000  # samples per shuffle block

    def __post_init__(self):
        if self.buffer_size < 1:
            raise ValueError(f"buffer_size must be >= 1, got {self.buffer_size}")

    def shard_order(self, epoch: int) -> list[int]:
        """The shards (indices) in the order they are dealt in ``epoch``."""
        idx = list(range(len(self.samples)))
        if self.shuffle:
            np.random.default_rng([self.seed, epoch]).shuffle(idx)
        return idx

    def plan(self, epoch: int, stream: int, n_streams: int) -> list[Share]:
        """The shards one stream reads in ``epoch``, in reading order.

        Whole rounds of shards are dealt round-robin (every = 1: the stream keeps all of a
        shard); the shards of the last, partial round are shared: every stream reads them
        and keeps the samples whose raw index over those shards is its own modulo the
        number of streams. So every stream delivers within a shard's worth of the others.
        """
        order = self.shard_order(epoch)
        full = len(order) // n_streams * n_streams
        plan = [Share(i, 1, 0, 0) for i in order[:full][stream::n_streams]]
        raw = 0
        for i in order[full:]:
            plan.append(Share(i, n_streams, stream, raw))
            raw += self.samples[i]
        return plan

    def kept(self, plan: Iterable[Share], excluded: Excluded = NOTHING) -> Iterator[tuple[int, Mask]]:
        """(shard, mask) per share of a plan: the samples of the shard the stream delivers."""
        for i, every, phase, raw in plan:
            n = self.samples[i]
            keep = np.ones(n, bool) if every == 1 else (np.arange(raw, raw + n) % every) == phase
            if i in excluded:
                keep &= ~excluded[i]
            yield i, keep

    def block_permutation(self, epoch: int, stream: int, block: int, n: int) -> np.ndarray:
        """(n,) int: the delivery order of the ``n`` samples (n <= buffer_size; fewer in a
        stream's last block) of shuffle block ``block`` of a stream."""
        return np.random.default_rng([self.seed, epoch, stream, block]).permutation(n)

    def ids(self, epoch: int, stream: int, n_streams: int, excluded: Excluded = NOTHING) -> tuple[np.ndarray, np.ndarray]:
        """(shard, sample), two (stream length,) int arrays: what each position of a stream delivers."""
        parts = [(np.full(int(k.sum()), i), np.flatnonzero(k)) for i, k in self.kept(self.plan(epoch, stream, n_streams), excluded)]
        shard = np.concatenate([p[0] for p in parts]) if parts else np.zeros(0, int)
        j = np.concatenate([p[1] for p in parts]) if parts else np.zeros(0, int)
        if self.shuffle:
            B = self.buffer_size
            order = np.concatenate([b * B + self.block_permutation(epoch, stream, b, min(B, len(shard) - b * B))
                                    for b in range((len(shard) + B - 1) // B)] or [np.zeros(0, int)])
            shard, j = shard[order], j[order]
        return shard, j

    def length(self, epoch: int, stream: int, n_streams: int, excluded: Excluded = NOTHING) -> int:
        """Samples one stream delivers in ``epoch``."""
        return int(sum(k.sum() for _, k in self.kept(self.plan(epoch, stream, n_streams), excluded)))

    def first_read(self, start: int) -> int:
        """The position reading must begin at to deliver from ``start`` on: its block's first."""
        return start // self.buffer_size * self.buffer_size if self.shuffle else start

    def reads(self, plan: Iterable[Share], excluded: Excluded, first: int) -> list[tuple[int, Mask]]:
        """(shard, mask) of what to read for the stream's samples in plan order from the
        ``first`` on: shards before it are left out, its samples before it unmarked."""
        todo, skip = [], first
        for i, keep in self.kept(plan, excluded):
            n = int(keep.sum())
            if skip >= n:
                skip -= n
                continue
            if skip:
                keep = keep.copy()
                keep[np.flatnonzero(keep)[:skip]] = False
                skip = 0
            todo.append((i, keep))
        return todo

    def arrange(self, epoch: int, stream: int, items: Iterable[T], start: int) -> Iterator[tuple[int, T]]:
        """(position, item) from position ``start`` on, given the stream's items in plan
        order from position ``first_read(start)`` on; reads ``items`` a block at a time."""
        if not self.shuffle:
            yield from enumerate(items, start=start)
            return
        B, it = self.buffer_size, iter(items)
        block = start // B
        while chunk := list(islice(it, B)):
            for j, p in enumerate(self.block_permutation(epoch, stream, block, len(chunk))):
                if block * B + j >= start:
                    yield block * B + j, chunk[p]
            block += 1


@dataclass
class Cursor:
    """Where one process is in an epoch of ``order``: the positions it knows, under which
    layout, and what earlier layouts consumed. :meth:`encode` is its state (JSON)."""

    order: Order
    epoch: int = 0
    layout: tuple[int, int] | None = None  # the (world_size, workers) the positions refer to
    start: dict[int, int] = field(default_factory=dict)  # stream -> position when this (re)start began
    consumed: dict[int, int] = field(default_factory=dict)  # stream -> samples delivered since
    excluded: dict[int, Mask] = field(default_factory=dict)  # consumed under an earlier layout
    # DataLoader serves workers round-robin from worker 0; on resume, worker 0 must be the
    # stream whose batch was next, so the global batch order is unchanged.
    rotation: dict[int, int] = field(default_factory=dict)  # rank -> local stream served by worker 0 (loaded)
    next: dict[int, int] = field(default_factory=dict)  # rank -> local stream whose batch is next (counted)

    def set_epoch(self, epoch: int) -> None:
        """Start ``epoch`` from its beginning (positions reset; the layout stays)."""
        self.epoch, self.start, self.consumed = epoch, {}, {}
        self.rotation, self.next, self.excluded = {}, {}, {}

    def rebase(self) -> None:
        """Begin a pass where the consumer is: what it consumed becomes the start, as a
        resume from :meth:`encode` would have it, so iterating again after a pass that
        stopped early continues the epoch (and ``encode`` stays exact)."""
        self.start, self.consumed = self.positions(), {}
        self.rotation, self.next = {**self.rotation, **self.next}, {}

    def positions(self) -> dict[int, int]:
        """stream -> its position (samples delivered in the epoch), for the streams known here."""
        pos = {**self.start}
        for s, n in self.consumed.items():
            pos[s] = pos.get(s, 0) + n
        return pos

    def stream_of(self, rank: int, worker: int, workers: int) -> int:
        """The stream DataLoader worker ``worker`` of ``workers`` of ``rank`` delivers."""
        return rank * workers + (worker + self.rotation.get(rank, 0)) % workers

    def length(self, stream: int, n_streams: int) -> int:
        """Samples one stream delivers in the current epoch (from its beginning)."""
        return self.order.length(self.epoch, stream, n_streams, self.excluded)

    def rank_length(self, rank: int, world_size: int, workers: int = 1) -> int:
        """Samples rank ``rank`` delivers in the current epoch, all its workers together."""
        w = max(1, workers)
        return sum(self.length(rank * w + i, world_size * w) for i in range(w))

    def adopt(self, layout: tuple[int, int]) -> None:
        """Continue under ``layout``: if positions refer to another one, what they consumed
        becomes excluded for the rest of the epoch and the new layout starts at zero."""
        if self.layout is not None and tuple(self.layout) != layout:
            n_old = self.layout[0] * self.layout[1]
            for s, c in self.positions().items():
                if c:
                    shard, j = self.order.ids(self.epoch, s, n_old, self.excluded)
                    for i in np.unique(shard[:c]):
                        mask = self.excluded.setdefault(int(i), np.zeros(self.order.samples[i], bool))
                        mask[j[:c][shard[:c] == i]] = True
            self.start, self.consumed, self.rotation, self.next = {}, {}, {}, {}
        self.layout = layout

    def record(self, stream: int, count: int, n_streams: int, workers: int) -> None:
        """Count ``count`` samples the consumer used of ``stream`` (of ``n_streams``, with
        ``workers`` DataLoader workers per rank)."""
        self.adopt((n_streams // workers, workers))
        self.consumed[stream] = self.consumed.get(stream, 0) + count
        self.next[stream // workers] = (stream % workers + 1) % workers

    def advance(self, batch: Mapping) -> None:
        """Count a batch collated with the :data:`META_FIELDS` kept (lists, arrays or
        tensors of one value per item), or one item."""
        missing = [k for k in META_FIELDS if k not in batch]
        if missing:
            raise ValueError(f"advance() needs the batch's {', '.join(missing)} fields (the collate dropped them): "
                             "iterate ds.loader(...) instead, which counts batches with any collate")
        streams = batch["__stream__"]
        streams = streams.tolist() if hasattr(streams, "tolist") else streams
        streams = [streams] if isinstance(streams, int) else streams
        nw = batch["__workers__"]
        nw = int(nw[0] if hasattr(nw, "__len__") else nw)
        n = batch["__streams__"]
        n = int(n[0] if hasattr(n, "__len__") else n)
        for s in streams:
            self.record(s, 1, n, nw)

    def encode(self, shard_ids: Sequence[str], datasets: list[dict]) -> dict:
        """The state (JSON-ready): ``shard_ids`` name the shards (one per shard of the order),
        ``datasets`` what is read (the stream's identity, checked on load)."""
        o = self.order
        excluded = {shard_ids[i]: base64.b64encode(np.packbits(m).tobytes()).decode()
                    for i, m in sorted(self.excluded.items()) if m.any()}
        return {"version": STATE_VERSION, "datasets": datasets, "epoch": self.epoch, "seed": o.seed, "shuffle": o.shuffle,
                "buffer_size": o.buffer_size, "layout": list(self.layout) if self.layout else None,
                "consumed": {str(k): v for k, v in sorted(self.positions().items())},
                "next_worker": {str(k): v for k, v in sorted({**self.rotation, **self.next}.items())},
                "excluded": excluded}

    def load(self, state: dict, shard_ids: Sequence[str], datasets: list[dict]) -> None:
        """Continue from ``state`` (of :meth:`encode`, its version checked by the caller);
        ValueError if it is of other content (``datasets``' digests) or other settings."""
        if "datasets" in state and [d["digest"] for d in state["datasets"]] != [d["digest"] for d in datasets]:
            was = ", ".join(f"{d['url']} version {d['version']}" for d in state["datasets"])
            raise ValueError(f"stream state is of {was} (digests {', '.join(d['digest'][:12] for d in state['datasets'])}), "
                             "this dataset's content differs: resume on the version the state was saved on")
        for k in ("seed", "shuffle", "buffer_size"):
            if state[k] != getattr(self.order, k):
                raise ValueError(f"stream state has {k}={state[k]!r}, this dataset {getattr(self.order, k)!r}: "
                                 "resume with the same settings")
        ids = {sid: i for i, sid in enumerate(shard_ids)}
        excluded = {}
        for sid, bits in state.get("excluded", {}).items():
            if sid not in ids:
                raise ValueError(f"stream state names shard {sid!r}, which this dataset does not list")
            i = ids[sid]
            excluded[i] = np.unpackbits(np.frombuffer(base64.b64decode(bits), np.uint8))[: self.order.samples[i]].astype(bool)
        self.epoch = state["epoch"]
        self.layout = tuple(state["layout"]) if state["layout"] else None
        self.start = {int(k): v for k, v in state["consumed"].items()}
        self.rotation = {int(k): v for k, v in state.get("next_worker", {}).items()}
        self.consumed, self.next, self.excluded = {}, {}, excluded


def merge_states(states: list[dict]) -> dict:
    """One state from every rank's ``state_dict()`` (each rank knows only its own streams)."""
    out = {**states[0], "consumed": {}, "next_worker": {}, "excluded": dict(states[0].get("excluded", {}))}
    for st in states:
        out["consumed"].update(st["consumed"])
        out["next_worker"].update(st["next_worker"])
    return out
