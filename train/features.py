"""The frozen-backbone feature cache: BR-1 features computed once, heads trained from them.

With BR-1 frozen (both stages of the paper) its output for a given crop never changes,
so the 2048-d vector (resnet50) can be stored and the heads trained at MLP speed. For
augmentation the caller extracts K views per crop (K augment seeds) and tags each row
with its ``view``.

A feature shard is two files, neither of them pickle:

    PREFIX.features.npy    (N, D) float16 or float32, ``np.save(allow_pickle=False)``
    PREFIX.index.parquet   one row per feature row: key, view, dataset, class, front_box,
                           top_box, top_mask, target, target_mask (the fixed-shape,
                           NaN-free arrays of ``augment.annotation_arrays``), plus schema
                           metadata ``monobev.features`` = JSON {format, version, rows, dim,
                           dtype, features_sha256, meta}

Both are written to a temporary file in the same folder and ``os.replace``d into place,
features first; the index is the commit point and records the features' sha256, so a
reader never pairs an index with features from another run.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from collections.abc import Sequence

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch
from torch.utils.data import Dataset

from .augment import annotation_arrays

FORMAT = "monobev-features"
VERSION = 1
_META_KEY = b"monobev.features"


def extract_features(model: torch.nn.Module, images: torch.Tensor) -> torch.Tensor:
    """BR-1 features of a batch: images (B,3,H,W), ImageNet-normalised -> (B,D) float32 on CPU.

    ``model`` is a ``MonoBEVNet`` (or a bare backbone). Runs under inference_mode with the
    backbone in eval mode (BatchNorm running statistics, as when frozen), then restores
    the backbone's mode.
    """
    backbone = getattr(model, "backbone", model)
    device = next(backbone.parameters()).device
    was_training = backbone.training
    backbone.eval()
    try:
        with torch.inference_mode():
            feats = backbone(images.to(device, non_blocking=True))
    finally:
        backbone.train(was_training)
    return feats.float().cpu()


def feature_paths(path_prefix: str | os.PathLike) -> tuple[str, str]:
    """(features .npy path, index .parquet path) of a shard prefix."""
    p = os.fspath(path_prefix)
    return p + ".features.npy", p + ".index.parquet"


def _atomic_write(path: str, write) -> None:
    """Call ``write(file)`` on a temp file beside ``path``, fsync, then rename onto ``path``."""
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=os.path.basename(path) + ".tmp-")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def _sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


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
             np.zeros((0,) + arrays_shape(k), bool if k.endswith("mask") else np.float32)
             for k in ("front_box", "top_box", "top_mask", "target", "target_mask")}

    def fixed_list(x: np.ndarray, typ: pa.DataType) -> pa.Array:
        return pa.FixedSizeListArray.from_arrays(pa.array(x.reshape(-1), type=typ), x.shape[1])

    npy_path, index_path = feature_paths(path_prefix)
    _atomic_write(npy_path, lambda f: np.save(f, feats, allow_pickle=False))
    info = {"format": FORMAT, "version": VERSION, "rows": n, "dim": int(feats.shape[1]), "dtype": dtype,
            "features_file": os.path.basename(npy_path), "features_sha256": _sha256(npy_path), "meta": meta or {}}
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
    }).replace_schema_metadata({_META_KEY: json.dumps(info, sort_keys=True).encode()})
    _atomic_write(index_path, lambda f: pq.write_table(table, f))
    return npy_path, index_path


def arrays_shape(column: str) -> tuple[int, ...]:
    """Per-row shape of an annotation array column."""
    return {"front_box": (4,), "top_box": (4,), "top_mask": (), "target": (8,), "target_mask": (8,)}[column]


def read_feature_meta(path_prefix: str | os.PathLike) -> dict:
    """The index's JSON metadata (format, version, rows, dim, dtype, features_sha256, meta)."""
    _, index_path = feature_paths(path_prefix)
    md = pq.read_schema(index_path).metadata or {}
    if _META_KEY not in md:
        raise ValueError(f"{index_path}: not a {FORMAT} index (no {_META_KEY.decode()} metadata)")
    info = json.loads(md[_META_KEY])
    if info.get("format") != FORMAT or info.get("version") != VERSION:
        raise ValueError(f"{index_path}: format {info.get('format')} v{info.get('version')}, expected {FORMAT} v{VERSION}")
    return info


def read_feature_shard(path_prefix: str | os.PathLike, mmap: bool = False,
                       verify: bool = True) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Read a shard: ``(features (N,D) float16/32, table)``. ``np.load(allow_pickle=False)``.

    table: column name -> numpy array: ``key`` (N,) str object, ``view`` (N,) int32,
    ``dataset``/``class`` (N,) object, ``front_box`` (N,4) f32, ``top_box`` (N,4) f32,
    ``top_mask`` (N,) bool, ``target`` (N,8) f32, ``target_mask`` (N,8) bool.
    mmap: memory-map the features (large shards, memory independent of N).
    verify: check the features file's sha256 against the index.
    """
    npy_path, index_path = feature_paths(path_prefix)
    info = read_feature_meta(path_prefix)
    if verify and _sha256(npy_path) != info["features_sha256"]:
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
    for name in ("front_box", "top_box", "target", "target_mask"):
        col = t.column(name).combine_chunks()
        flat = col.flatten().to_numpy(zero_copy_only=False)
        table[name] = flat.reshape((len(t),) + arrays_shape(name))
    return feats, table


class FeatureDataset(Dataset):
    """Map-style dataset over feature shards: item i -> the ``sample_to_tensors`` dict with
    ``features`` (D,) float32 in place of ``image``.

    prefixes: shard path prefixes (as given to ``write_feature_shard``); views: keep only
    rows of these view ids (e.g. ``{epoch % K}`` for one augmented view per epoch).
    Features are memory-mapped, so memory grows with the index only, not with N x D.
    """

    def __init__(self, prefixes: Sequence[str | os.PathLike], views: Sequence[int] | None = None,
                 verify: bool = False):
        self.prefixes = [os.fspath(p) for p in prefixes]
        self._feats: list[np.ndarray] = []
        self._tables: list[dict[str, np.ndarray]] = []
        rows: list[np.ndarray] = []
        dims = set()
        for s, prefix in enumerate(self.prefixes):
            feats, table = read_feature_shard(prefix, mmap=True, verify=verify)
            self._feats.append(feats)
            self._tables.append(table)
            dims.add(feats.shape[1])
            keep = np.arange(len(table["key"])) if views is None else np.flatnonzero(np.isin(table["view"], list(views)))
            rows.append(np.stack([np.full(len(keep), s), keep], axis=1))
        if len(dims) > 1:
            raise ValueError(f"feature shards of different widths {sorted(dims)}: mixed backbones?")
        self._index = np.concatenate(rows) if rows else np.zeros((0, 2), np.int64)

    def __len__(self) -> int:
        return len(self._index)

    def key(self, i: int) -> str:
        s, r = self._index[i]
        return self._tables[s]["key"][r]

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        s, r = self._index[i]
        t = self._tables[s]
        return {
            "features": torch.from_numpy(np.array(self._feats[s][r], dtype=np.float32)),
            "front_box": torch.from_numpy(t["front_box"][r].copy()),
            "top_box": torch.from_numpy(t["top_box"][r].copy()),
            "top_mask": torch.tensor(bool(t["top_mask"][r])),
            "target": torch.from_numpy(t["target"][r].copy()),
            "target_mask": torch.from_numpy(t["target_mask"][r].copy()),
        }
