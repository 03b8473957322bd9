"""The DataLoader of a stream: :class:`StreamLoader` counts what it delivers, whatever the
collate, so a stream's ``state_dict()`` is exact (see :mod:`.stream`, "Consuming"). It
knows the stream by its methods and its cursor (:class:`.order.Cursor`) only: :mod:`.stream`
imports this module."""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import weakref
from collections.abc import Callable

from torch.utils.data import DataLoader

from ..storage.files import atomic_write
from .tensors import collate


def _remove(folder: str, pid: int) -> None:
    if os.getpid() == pid:  # a forked worker holds a copy of the loader: the folder is its parent's
        shutil.rmtree(folder, ignore_errors=True)


class _TaggedCollate:
    """Runs in the worker: splits each item's (stream, n_streams, workers) tag off, collates
    the items with the user's collate, returns (tag, count, batch)."""

    def __init__(self, collate_fn):
        self.collate_fn = collate_fn

    def __call__(self, pairs):
        tag = pairs[0][0]
        return tag, len(pairs), self.collate_fn([item for _, item in pairs])


class StreamLoader(DataLoader):
    """A ``torch.utils.data.DataLoader`` over a :class:`ShardStream` (``.dataset``) that
    counts what it delivers, whatever the collate, so ``state_dict()`` is exact; ``len()``
    is the exact number of batches of this rank's epoch; a full pass moves the stream to
    the next epoch (``set_epoch(e)`` chooses one). As with torchdata's StatefulDataLoader,
    a batch counts as consumed once the loader has yielded it.

    ``collate_fn`` gets the transformed items of one batch (default :func:`.tensors.collate`);
    ``.collate_fn`` wraps it (it also returns the batch's stream and count); a StreamLoader
    built again from its attributes, as some libraries do, unwraps it. Every batch comes
    from one worker's stream, as with any IterableDataset DataLoader.

    A pass that stops early (``break``) leaves the stream where the consumer stopped:
    iterating again continues the epoch, as a resume from ``state_dict()`` would.
    ``persistent_workers=True`` keeps the workers from one pass to the next (no new
    processes, S3 clients and page copies each epoch): each pass's state (epoch, positions)
    reaches them through a small JSON file in a temporary folder of this loader's.
    """

    def __init__(self, dataset, batch_size: int = 1, num_workers: int = 0, collate_fn: Callable | None = None,
                 drop_last: bool = False, **kwargs):
        if not hasattr(dataset, "stream_length"):
            raise ValueError(f"StreamLoader reads a ShardStream (open_dataset(...)), got {type(dataset).__name__}")
        if batch_size is None or batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        for k in ("sampler", "batch_sampler", "shuffle"):
            if kwargs.get(k) not in (None, False):
                raise ValueError(f"{k}= does not apply to a stream: open_dataset(..., shuffle=True, seed=...) orders it")
            kwargs.pop(k, None)
        # persistent workers keep their copy of the stream: each pass tells them its state
        self._state_file = None
        if kwargs.get("persistent_workers") and num_workers > 0:
            folder = tempfile.mkdtemp(prefix="monobev-stream-")
            weakref.finalize(self, _remove, folder, os.getpid())
            self._state_file = os.path.join(folder, "state.json")
        user = collate_fn.collate_fn if isinstance(collate_fn, _TaggedCollate) else collate_fn or collate
        dataset.num_workers = num_workers
        dataset._tagged = True
        super().__init__(dataset, batch_size=batch_size, num_workers=num_workers, collate_fn=_TaggedCollate(user),
                         drop_last=drop_last, **kwargs)

    def __len__(self) -> int:
        rank, world = self.dataset.rank_world()
        w = max(1, self.num_workers)
        lengths = [self.dataset.stream_length(rank * w + i, world * w) for i in range(w)]
        if self.drop_last:
            return sum(n // self.batch_size for n in lengths)
        return sum(-(-n // self.batch_size) for n in lengths)

    def __iter__(self):
        ds = self.dataset
        rank, world = self.dataset.rank_world()
        ds.cursor.adopt((world, max(1, self.num_workers)))
        if self._state_file:  # written before the workers hear of the pass (super().__iter__ tells them)
            atomic_write(self._state_file, json.dumps(ds.state_dict()).encode())
        ds._state_file = self._state_file  # what workers started in this pass copy
        try:
            for (stream, n_streams, workers), count, batch in super().__iter__():
                ds.cursor.record(stream, count, n_streams, workers)
                yield batch
        finally:  # not for another loader's (or a plain DataLoader's) workers of the same stream
            ds._state_file = None
        ds.set_epoch(ds.epoch + 1)

    def set_epoch(self, epoch: int) -> None:
        """Start ``epoch`` from its beginning (as :meth:`ShardStream.set_epoch`)."""
        self.dataset.set_epoch(epoch)

    def state_dict(self) -> dict:
        return self.dataset.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.dataset.load_state_dict(state)
