"""The frozen-backbone feature cache: BR-1 features computed once, heads trained from them.

With BR-1 frozen (both stages of the paper) its output for a given crop never changes,
so the 2048-d vector (resnet50) can be stored and the heads trained at MLP speed. For
augmentation :func:`build_feature_cache` extracts K views per crop (K augment seeds) and
tags each row with its ``view``; :class:`CachedBatches` serves them, epoch e using view
e % K.

A feature shard is two files, neither of them pickle:

    PREFIX.features.npy    (N, D) float16 or float32, ``np.save(allow_pickle=False)``
    PREFIX.index.parquet   one row per feature row: key, view, dataset, class, front_box,
                           top_box, top_mask, target, target_mask, focal (the fixed-shape,
                           NaN-free arrays of ``format.tensors.annotation_arrays``), plus schema
                           metadata ``monobev.features`` = JSON {format, version, rows, dim,
                           dtype, features_sha256, meta}

Both are written to a temporary file in the same folder and ``os.replace``d into place,
features first; the index is the commit point and records the features' sha256, so a
reader never pairs an index with features from another run.
"""

from __future__ import annotations

import glob
import json
import math
import os
import time
import zlib
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from monobev_data.pipeline.format.stream import open_dataset
from monobev_data.pipeline.format.tensors import annotation_arrays, collate
from monobev_data.pipeline.storage.files import atomic_write, pretty_json, read_document, sha256_file

from .batches import STREAM_FIELDS, SampleTransform, stream_options
from .distributed import all_sum, barrier
from .model import MonoBEVNet

FORMAT = "monobev-features"
VERSION = 1
CACHE_VERSION = 3  # of the cache's fingerprint: a cache made by another version is rebuilt (3: focal)
_META_KEY = b"monobev.features"
# The annotation arrays a feature row carries, with their per-row shapes
ARRAYS = {"front_box": (4,), "top_box": (4,), "top_mask": (), "target": (8,), "target_mask": (8,), "focal": ()}


def feature_paths(path_prefix: str | os.PathLike) -> tuple[str, str]:
    """(features .npy path, index .parquet path) of a shard prefix."""
    p = os.fspath(path_prefix)
    return p + ".features.npy", p + ".index.parquet"


def write_feature_shard(path_prefix: str | os.PathLike, keys: Sequence[str], features, anns: Sequence[dict],
                        views: Sequence[int] | None = None, dtype: str = "float16",
                        meta: dict | None = None) -> tuple[str, str]:
    """Write one feature shard atomically; returns (features path, index path).

    keys: N sample keys; features: (N,D) array or tensor; anns: the N sample annotation dicts
    (shard JSON, after the augmentation that made the view: a flipped view has a flipped
    annotation); views: N view ids (default 0); dtype: "float16" (half the disk, ample for
    ReLU-pooled features) or "float32"; meta: JSON-able provenance (backbone name,
    weights file hash, augment seed, ...) stored in the index.
    """
    feats = features.detach().cpu().numpy() if isinstance(features, torch.Tensor) else np.asarray(features)
    if feats.ndim != 2:
        raise ValueError(f"features must be (N, D), got shape {feats.shape}")
    n = feats.shape[0]
    views = [0] * n if views is None else list(views)
    if not (len(keys) == len(anns) == len(views) == n):
        raise ValueError(f"{n} feature rows but {len(keys)} keys, {len(anns)} annotations, {len(views)} views")
    if dtype not in ("float16", "float32"):
        raise ValueError(f"dtype must be float16 or float32, got {dtype!r}")
    if not np.isfinite(feats).all():
        raise ValueError("features contain NaN/inf")
    if dtype == "float16" and feats.size and np.abs(feats).max() > np.finfo(np.float16).max:
        raise ValueError(f"features up to {np.abs(feats).max():.3g} overflow float16 (NaN/inf); store float32")
    feats = np.ascontiguousarray(feats.astype(dtype))

    arrays = [annotation_arrays(a) for a in anns]
    stack = {k: np.stack([a[k] for a in arrays]) if n else
             np.zeros((0,) + shape, bool if k.endswith("mask") else np.float32) for k, shape in ARRAYS.items()}

    def fixed_list(x: np.ndarray, typ: pa.DataType) -> pa.Array:
        return pa.FixedSizeListArray.from_arrays(pa.array(x.reshape(-1), type=typ), x.shape[1])

    npy_path, index_path = feature_paths(path_prefix)
    atomic_write(npy_path, write=lambda f: np.save(f, feats, allow_pickle=False))
    info = {"format": FORMAT, "version": VERSION, "rows": n, "dim": int(feats.shape[1]), "dtype": dtype,
            "features_file": os.path.basename(npy_path), "features_sha256": sha256_file(npy_path), "meta": meta or {}}
    table = pa.table({
        "row": pa.array(np.arange(n, dtype=np.int64)),
        "key": pa.array([str(k) for k in keys], type=pa.string()),
        "view": pa.array(np.asarray(views, dtype=np.int32)),
        "dataset": pa.array([a.get("dataset") for a in anns], type=pa.string()),
        "class": pa.array([a.get("class") for a in anns], type=pa.string()),
        "front_box": fixed_list(stack["front_box"], pa.float32()),
        "top_box": fixed_list(stack["top_box"], pa.float32()),
        "top_mask": pa.array(stack["top_mask"].astype(bool)),
        "target": fixed_list(stack["target"], pa.float32()),
        "target_mask": fixed_list(stack["target_mask"], pa.bool_()),
        "focal": pa.array(stack["focal"].astype(np.float32)),
    }).replace_schema_metadata({_META_KEY: json.dumps(info, sort_keys=True).encode()})
    atomic_write(index_path, write=lambda f: pq.write_table(table, f))
    return npy_path, index_path


def read_feature_meta(path_prefix: str | os.PathLike) -> dict:
    """The index's JSON metadata (format, version, rows, dim, dtype, features_sha256, meta)."""
    _, index_path = feature_paths(path_prefix)
    md = pq.read_schema(index_path).metadata or {}
    if _META_KEY not in md:
        raise ValueError(f"{index_path}: not a {FORMAT} index (no {_META_KEY.decode()} metadata)")
    return read_document(md[_META_KEY], index_path, format=FORMAT, versions=(VERSION,))


def read_feature_shard(path_prefix: str | os.PathLike, mmap: bool = False,
                       verify: bool = True) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Read a shard: ``(features (N,D) float16/32, table)``. ``np.load(allow_pickle=False)``.

    table: column name -> numpy array: ``key`` (N,) str object, ``view`` (N,) int32,
    ``dataset``/``class`` (N,) object, ``front_box`` (N,4) f32, ``top_box`` (N,4) f32,
    ``top_mask`` (N,) bool, ``target`` (N,8) f32, ``target_mask`` (N,8) bool, ``focal`` (N,) f32
    (zeros in a shard written before it existed).
    mmap: memory-map the features (large shards, memory independent of N).
    verify: check the features file's sha256 against the index.
    """
    npy_path, index_path = feature_paths(path_prefix)
    info = read_feature_meta(path_prefix)
    if verify and sha256_file(npy_path) != info["features_sha256"]:
        raise ValueError(f"{npy_path}: sha256 does not match {index_path} (torn or mixed write)")
    feats = np.load(npy_path, allow_pickle=False, mmap_mode="r" if mmap else None)
    if feats.shape != (info["rows"], info["dim"]):
        raise ValueError(f"{npy_path}: shape {feats.shape}, index says ({info['rows']}, {info['dim']})")
    t = pq.read_table(index_path)
    table: dict[str, np.ndarray] = {}
    for name in ("key", "dataset", "class"):
        table[name] = np.array(t.column(name).to_pylist(), dtype=object)
    table["view"] = t.column("view").to_numpy()
    table["top_mask"] = t.column("top_mask").to_numpy(zero_copy_only=False).astype(bool)
    table["focal"] = (t.column("focal").to_numpy(zero_copy_only=False).astype(np.float32)
                      if "focal" in t.column_names else np.zeros(len(t), np.float32))
    for name in ("front_box", "top_box", "target", "target_mask"):
        col = t.column(name).combine_chunks()
        flat = col.flatten().to_numpy(zero_copy_only=False)
        table[name] = flat.reshape((len(t),) + ARRAYS[name])
    return feats, table


# --- the cache of one run ------------------------------------------------------------

def feature_stats(features: torch.Tensor) -> dict[str, torch.Tensor]:
    """Per-dimension mean and std (D,) of (N, D) features; std floored so constant dims stay finite."""
    f = features.double()
    mean, std = f.mean(0), f.std(0, unbiased=False)
    return {"mean": mean.float(), "std": std.clamp_min(1e-6 + 1e-3 * float(std.mean())).float()}


def normalize_features(feat: torch.Tensor, norm: dict | None) -> torch.Tensor:
    """(B, D) -> (B, D) standardised with ``norm`` (mean/std (D,)); unchanged when None."""
    if norm is None:
        return feat
    return (feat - norm["mean"].to(feat.device)) / norm["std"].to(feat.device)


# --- the feature cache --------------------------------------------------------------------

def backbone_fingerprint(model: MonoBEVNet) -> str:
    """crc32 of BR-1's weights: a cache made with other weights is never reused."""
    crc = 0
    for k, v in sorted(model.backbone.state_dict().items()):
        crc = zlib.crc32(k.encode(), crc)
        crc = zlib.crc32(v.detach().cpu().contiguous().view(-1).view(torch.uint8).numpy().tobytes(), crc)
    return f"{crc:08x}"


def build_feature_cache(cfg, model: MonoBEVNet, device: torch.device, urls: list[str],
                        split: str | None, name: str, views: int, rank: int, world: int,
                        rows_per_shard: int = 4096, records: list[dict] = (), features: bool = True) -> list[str]:
    """Extract BR-1 features of every crop (``views`` views each) into RUN_DIR/features/NAME-*.

    ``features=False`` (a stage 1 whose BR-3 reads the front box alone, views un-augmented):
    the annotations only, features of width 0; no crop is read or decoded, BR-1 never runs.

    Each rank extracts the share of shards its stream owns; rank 0 then writes
    ``NAME.json`` (the commit point: fingerprint and shard list). An existing cache with the
    same fingerprint is reused: it holds the content digest of each dataset version read
    (``records``: ``provenance.data_records`` of ``urls``), not its URL, so a dataset
    re-converted in place is extracted anew. Returns the feature shard prefixes (of all ranks).
    """
    folder = Path(cfg.out) / "features"
    marker = folder / f"{name}.json"
    fingerprint = {"version": CACHE_VERSION, "backbone": cfg.model.backbone, "weights": backbone_fingerprint(model),
                   "data": [r["digest"] for r in records], "split": split, "views": views, "seed": cfg.seed,
                   "augment": cfg.augment and views > 1, "augment_p": cfg.augment_p, "image_size": cfg.image_size,
                   "features": features}
    if marker.exists():
        try:
            done = read_document(marker.read_bytes(), str(marker), versions=(CACHE_VERSION,))
        except ValueError:
            done = {}  # torn or foreign: rebuilt below
        prefixes = [str(folder / p) for p in done.get("prefixes", [])]
        if done.get("fingerprint") == fingerprint and all(os.path.exists(p + ".index.parquet") for p in prefixes):
            if rank == 0:
                print(f"feature cache {name}: reusing {done['rows']} rows in {folder}", flush=True)
            return prefixes
    barrier()  # every rank has decided before rank 0 removes anything
    if rank == 0:
        folder.mkdir(parents=True, exist_ok=True)
        marker.unlink(missing_ok=True)
        for old in glob.glob(str(folder / f"{name}-r*")):
            os.remove(old)
    barrier()
    t0 = time.time()
    assert features or not (cfg.augment and views > 1), "an augmented view changes the annotation with the crop"
    tf = SampleTransform(cfg.seed, cfg.augment and views > 1, cfg.augment_p, keep_ann=True, image_size=cfg.image_size)
    ds = open_dataset(urls, split=split, transform=tf if features else annotation_only,
                      images=("front",) if features else (), version=[r["version"] for r in records],
                      **stream_options(cfg))
    n_rows = 0
    for view in range(views):
        # view 0 is the crop as stored; later views are augmented (seeded by view and key)
        tf.augment, tf.view, tf.epoch = cfg.augment and view > 0, view, 0
        loader = ds.loader(cfg.batch_size, cfg.workers, collate)
        buf: dict[str, list] = {"keys": [], "feats": [], "anns": []}
        part = 0

        def flush():
            nonlocal part
            if not buf["keys"]:
                return
            feats = torch.cat(buf["feats"])
            # random-init features can be huge
            dtype = "float16" if not feats.numel() or float(feats.abs().max()) < 6e4 else "float32"
            write_feature_shard(folder / f"{name}-r{rank:03d}-v{view:02d}-{part:05d}", buf["keys"], feats,
                                buf["anns"], views=[view] * len(buf["keys"]), dtype=dtype, meta=fingerprint)
            part += 1
            for v in buf.values():
                v.clear()

        for batch in loader:
            buf["feats"].append(model_features(model, batch["image"].to(device)) if features
                                else torch.zeros(len(batch["__key__"]), 0))
            buf["keys"] += batch["__key__"]
            buf["anns"] += batch["ann"]
            n_rows += len(batch["__key__"])
            if len(buf["keys"]) >= rows_per_shard:
                flush()
        flush()
    barrier()
    prefixes = sorted(p[: -len(".index.parquet")] for p in glob.glob(str(folder / f"{name}-r*.index.parquet")))
    total = all_sum([n_rows])[0]
    if rank == 0:
        atomic_write(marker, pretty_json({"version": CACHE_VERSION, "fingerprint": fingerprint, "rows": int(total),
                                          "prefixes": [os.path.basename(p) for p in prefixes],
                                          "seconds": round(time.time() - t0, 2)}))
        print(f"feature cache {name}: {int(total)} rows ({views} view(s)) in {time.time() - t0:.1f}s -> {folder}",
              flush=True)
    barrier()
    return prefixes


def annotation_only(item: dict) -> dict:
    """A stream item read without images -> its annotation and the stream's fields (the
    feature cache of a stage 1 that needs no BR-1 features)."""
    return {"ann": item["json"], **{k: item[k] for k in STREAM_FIELDS}}


def model_features(model: MonoBEVNet, images: torch.Tensor) -> torch.Tensor:
    """BR-1 features (B, D) of images (B,3,S,S); no graph (BR-1 is frozen in both stages)."""
    with torch.no_grad():
        return model.backbone_features(images).float()


class CachedBatches:
    """Batches of cached BR-1 features (all views in memory; epoch e uses view e % K).

    Every rank holds the whole cache and takes rows ``perm[rank::world]`` of the epoch's
    permutation, so every rank has the same number of steps by construction.
    """

    def __init__(self, prefixes: list[str], cfg, rank: int, world: int, train: bool,
                 norm: dict | None):
        self.cfg, self.rank, self.world, self.train, self.norm = cfg, rank, world, train, norm
        feats, tables = zip(*(read_feature_shard(p) for p in prefixes)) if prefixes else ((), ())
        if not feats:
            raise ValueError("the feature cache is empty: no samples in the data?")
        table = {k: np.concatenate([t[k] for t in tables]) for k in tables[0]}
        feats = np.concatenate(feats)
        # order rows by (view, key): independent of the rank/worker layout that extracted them
        order = np.lexsort((table["key"].astype(str), table["view"]))
        self.features = torch.from_numpy(np.ascontiguousarray(feats[order]))
        self.arrays = {k: torch.from_numpy(np.ascontiguousarray(table[k][order])) for k in ARRAYS}
        self.view = table["view"][order]
        self.keys = table["key"][order]

    def rows(self, epoch: int) -> np.ndarray:
        rows = np.flatnonzero(self.view == (epoch % self.cfg.views if self.train else 0))
        if not self.train:
            return rows[self.rank::self.world]
        perm = np.random.default_rng([self.cfg.seed, epoch]).permutation(len(rows))
        return rows[perm[self.rank::self.world]]

    def steps(self, epoch: int) -> int:
        n = int((self.view == epoch % self.cfg.views).sum())
        return (n // self.world) // self.cfg.batch_size

    def batches(self, epoch: int, start: int, stream_state: dict | None = None):
        rows, bs = self.rows(epoch), self.cfg.batch_size
        n = self.steps(epoch) if self.train else math.ceil(len(rows) / bs)
        for i in range(start, n):
            idx = torch.from_numpy(rows[i * bs:(i + 1) * bs])
            batch = {k: v[idx] for k, v in self.arrays.items()}
            batch["features"] = self.features[idx].float()
            yield batch

    def state(self) -> None:
        return None
