"""Batches of decoded crops streamed from the shards, for the trainer and predict.

The augmentation of a sample is reseeded from (seed, epoch, view, key), so a sample's
augmented views do not depend on the worker, rank or position that delivers it; that
keeps resume and DDP exact (a reseed costs far less than a ResNet forward).
"""

from __future__ import annotations

import zlib

import cv2
import numpy as np

from monobev_data.pipeline.format.stream import open_dataset
from monobev_data.pipeline.format.tensors import collate, sample_to_tensors

from .augment import Augment, AugmentConfig
from .backbone import appearance_tensors

STREAM_FIELDS = ("__key__", "__stream__", "__streams__", "__workers__")


def seed_of(*parts) -> list[int]:
    """SeedSequence entropy from ints and strings (crc32: stable across processes, unlike hash())."""
    return [p if isinstance(p, int) else zlib.crc32(str(p).encode()) for p in parts]


def resize_crop(image: np.ndarray, size: int) -> np.ndarray:
    """(H,W,3) uint8 crop -> (size,size,3); unchanged when it already has that size.

    INTER_AREA: the stored crops are 224 px and BR-1 may run smaller on CPU (``--image-size``).
    """
    if image.shape[0] == size and image.shape[1] == size:
        return image
    return cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA)


class SampleTransform:
    """Decoded stream item -> ``sample_to_tensors`` dict, image uint8 (+ the stream's "__" fields).

    ``keep_ann``: also return the (augmented) annotation dict, for the feature cache.
    ``appearance``: also the BR-1 pretraining targets (``backbone.appearance_arrays``).
    ``image_size``: BR-1's input side in px; the crop is resized before augmentation.
    ``epoch`` and ``view`` are set by the caller before the loader forks its workers.
    """

    def __init__(self, seed: int, augment: bool, p: float, keep_ann: bool = False, image_size: int = 224,
                 appearance: bool = False):
        self.seed, self.augment, self.keep_ann = seed, augment, keep_ann
        self.image_size, self.appearance = image_size, appearance
        self.epoch, self.view = 0, 0
        self._aug = Augment(0, AugmentConfig.uniform(p)) if augment else None

    def __call__(self, item: dict) -> dict:
        image, ann = resize_crop(item["front"], self.image_size), item["json"]
        if self.augment:
            self._aug.reseed(seed_of(self.seed, self.epoch, self.view, item["__key__"]))
            image, ann = self._aug(image, ann)
        out = sample_to_tensors(image, ann, normalize=False)  # normalised on the device, by the model
        if self.appearance:
            out.update(appearance_tensors(ann))
        if self.keep_ann:
            out["ann"] = ann
        out.update({k: item[k] for k in STREAM_FIELDS})
        return out


def stream_options(cfg) -> dict:
    """The trainer config's storage settings, as :func:`open_dataset` takes them."""
    kw = {"cache_dir": cfg.cache_dir, "prefetch_bytes": cfg.prefetch_bytes, "io_timeout": cfg.io_timeout}
    if cfg.cache_limit is not None:
        kw["cache_limit"] = cfg.cache_limit
    return kw


def steps_per_epoch(ds, world: int, workers: int, batch_size: int) -> int:
    """Full batches every rank can deliver this epoch: the min over ranks, computed alike on
    every rank from the manifest (no communication). Each DataLoader worker batches its own
    stream, so a rank's full batches are the sum over its workers' streams."""
    w = max(1, workers)
    return min(sum(ds.stream_length(r * w + i, world * w) // batch_size for i in range(w)) for r in range(world))


class StreamBatches:
    """Batches of decoded crops straight from the shards (BR-1 runs every step).

    ``cfg`` is the trainer's TrainConfig (seed, augment, augment_p, shuffle_buffer,
    workers, batch_size are read).
    """

    def __init__(self, cfg, urls: list[str], split: str | None, world: int, train: bool, versions=None):
        self.cfg, self.world, self.train = cfg, world, train
        self.transform = SampleTransform(cfg.seed, cfg.augment and train, cfg.augment_p, image_size=cfg.image_size,
                                         appearance=cfg.stage == 0)
        self.ds = open_dataset(urls, split=split, shuffle=train, seed=cfg.seed, buffer_size=cfg.shuffle_buffer,
                               transform=self.transform, images=("front",), version=versions,
                               **stream_options(cfg))

    def steps(self, epoch: int) -> int:
        self.ds.set_epoch(epoch)
        return steps_per_epoch(self.ds, self.world, self.cfg.workers, self.cfg.batch_size)

    def batches(self, epoch: int, start: int, stream_state: dict | None):
        """Training batches ``start .. steps(epoch) - 1`` of ``epoch``; validation: all of this rank's."""
        n = self.steps(epoch)  # also resets the stream to the epoch's beginning
        if stream_state is not None:
            self.ds.load_state_dict(stream_state)
        self.transform.epoch = epoch  # read by the workers, which fork when the loader iterates
        loader = self.ds.loader(self.cfg.batch_size, self.cfg.workers, collate, drop_last=self.train)
        for i, batch in enumerate(loader, start=start):
            if self.train and i >= n:  # every rank stops at the shortest rank's count (steps_per_epoch)
                break
            yield batch

    def state(self) -> dict:
        return self.ds.state_dict()
