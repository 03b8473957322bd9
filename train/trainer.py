"""Two-stage training of MonoBEVNet from streamed shards (SPEC section 6), nanoGPT-shaped.

One process (CPU or one GPU)::

    monobev-data train stage1 --data shards/sav --val-data shards/sav_val --out runs/s1 \\
        --backbone resnet18 --cache-features --epochs 50
    monobev-data train stage2 --init runs/s1/best.pt --data shards/kitti --split train \\
        --val-data shards/kitti --val-split val --out runs/s2 --cache-features

Distributed data parallel (gloo on CPU, nccl on GPU; one node, RUN_DIR shared by all ranks)::

    torchrun --nproc_per_node 2 --no-python monobev-data train stage1 --data ... --out runs/s1
    # without the console script:
    torchrun --nproc_per_node 2 --no-python .venv/bin/python -m monobev_data.train.trainer stage1 ...

What happens, in order: config -> (DDP) -> model (stage 1: BR-1 from ``--backbone-weights``
or random; stage 2: everything from ``--init``) -> freeze(stage) -> data (streamed crops, or
the BR-1 feature cache) -> SGD + StepLR -> epochs of steps -> per epoch: validation,
``last.pt``/``best.pt``, ``metrics.jsonl``, ``loss.png``.

Determinism. Every random choice is a pure function of (seed, epoch, step, rank, sample key):
the shard stream's order is a function of its position (``pipeline/stream.py``); the
augmentation of a sample is reseeded from (seed, epoch, view, key) so it does not depend on
which worker or rank sees it; dropout's RNG is reseeded from (seed, rank, step) every step.
So ``--resume`` (from an epoch end, or mid-epoch with ``max_steps``/``save_every``) gives the
same weights as an uninterrupted run, with any number of DataLoader workers.
"""

from __future__ import annotations

import dataclasses
import glob
import json
import math
import os
import shutil
import sys
import time
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader

from monobev_data.pipeline.stream import merge_states, open_dataset

from .augment import Augment, AugmentConfig, sample_to_tensors
from .features import read_feature_shard, write_feature_shard
from .model import RANDOM_INIT_WARNING, ModelConfig, MonoBEVNet, load_backbone_weights, stage1_loss, stage2_loss

CHECKPOINT_FORMAT = "monobev-checkpoint"
CHECKPOINT_VERSION = 1
RESUME_VERSION = 1
CACHE_VERSION = 1
DEFAULT_EPOCHS = {1: 400, 2: 120}  # paper: 400 epochs of stage 1 (SAV), 120 of stage 2 (KITTI)


@dataclass
class TrainConfig:
    """Everything a run depends on; saved as ``RUN_DIR/config.json`` and in every checkpoint."""

    stage: int = 1  # 1: BR-2 + BR-3 on top boxes; 2: BR-4 on the 8 targets (needs init)
    data: list[str] = field(default_factory=list)  # shard dataset URLs (folders, file://, s3://)
    split: str | None = None  # manifest split to train on (None: every split)
    val_data: list[str] = field(default_factory=list)  # validation URLs; empty: best.pt by train loss
    val_split: str | None = None
    out: str = "runs/train"  # RUN_DIR
    epochs: int | None = None  # None: the paper's 400 (stage 1) / 120 (stage 2)
    batch_size: int = 64  # per rank (paper: unstated; 64 is a common V100 choice)
    lr: float = 0.01  # paper
    lr_step: int = 100  # epochs between divisions of the lr by 10 (paper: 100)
    lr_gamma: float = 0.1  # paper: divided by 10
    momentum: float = 0.9  # paper
    weight_decay: float = 0.0  # paper: unstated
    grad_clip: float = 0.0  # max global grad norm (0: off; paper: none). Deep tanh heads can blow up at lr 0.01
    backbone: str = "resnet50"  # BR-1 (paper); "resnet18" for CPU work. Overrides model.backbone
    backbone_weights: str | None = None  # local torchvision state dict; None: random init (warned)
    init: str | None = None  # stage 2: the stage-1 checkpoint to start from
    cache_features: bool = False  # compute BR-1 features once into RUN_DIR/features/, train heads on them
    views: int = 1  # K cached views per crop: view 0 un-augmented, 1..K-1 augmented; epoch e uses view e % K
    standardize_features: bool = False  # cache only: (f - mean) / std per dimension, stats from the
    # training cache, saved in the checkpoint and applied at predict time. A random-init ResNet's
    # pooled features are huge and saturate BR-3's tanh; ImageNet features do not need it.
    augment: bool = True  # SPEC 6: flip, brightness, contrast, hue/saturation, noise
    augment_p: float = 0.25  # probability of each augmentation (paper)
    shuffle_buffer: int = 1000  # block size of the stream's shuffle
    workers: int = 0  # DataLoader workers per rank
    seed: int = 0
    resume: bool = False  # continue from RUN_DIR/last.pt at its epoch and step
    max_steps: int = 0  # stop (and save last.pt) after this many steps in all; 0: no limit
    save_every: int = 0  # also save last.pt every N steps (mid-epoch resume); 0: epoch ends only
    device: str = "auto"  # auto: cuda if available, else cpu
    model: ModelConfig = field(default_factory=ModelConfig)

    def __post_init__(self):
        if isinstance(self.model, dict):
            self.model = ModelConfig(**self.model)
        self.data, self.val_data = [str(u) for u in self.data], [str(u) for u in self.val_data]
        if self.stage not in (1, 2):
            raise ValueError(f"stage must be 1 or 2, got {self.stage}")
        if self.epochs is None:
            self.epochs = DEFAULT_EPOCHS[self.stage]
        if not self.data:
            raise ValueError("no training data: give at least one --data URL")
        if self.stage == 2 and not self.init:
            raise ValueError("stage 2 needs --init CHECKPOINT (a stage-1 checkpoint)")
        for name in ("epochs", "batch_size", "lr_step", "views"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.lr <= 0 or not 0 <= self.momentum < 1:
            raise ValueError(f"need lr > 0 and momentum in [0, 1), got lr={self.lr} momentum={self.momentum}")
        if self.workers < 0:
            raise ValueError(f"workers must be >= 0, got {self.workers}")
        if self.standardize_features and not self.cache_features:
            raise ValueError("standardize_features needs cache_features (its statistics come from the cache)")
        self.model = dataclasses.replace(self.model, backbone=self.backbone)


# --- distributed plumbing ----------------------------------------------------------------

def setup_distributed(device: str) -> tuple[int, int, torch.device]:
    """(rank, world_size, device). Initialises the process group when torchrun set RANK/WORLD_SIZE."""
    use_cuda = torch.cuda.is_available() if device == "auto" else device.startswith("cuda")
    if "RANK" in os.environ and "WORLD_SIZE" in os.environ:
        if not dist.is_initialized():
            dist.init_process_group(backend="nccl" if use_cuda else "gloo")
        rank, world = dist.get_rank(), dist.get_world_size()
        if use_cuda:
            local = int(os.environ.get("LOCAL_RANK", 0))
            torch.cuda.set_device(local)
            return rank, world, torch.device("cuda", local)
        # CPU ranks on one node share its cores: more threads than cores makes OpenMP spin
        # (measured here: 9 ms vs 530 ms per head step with two 2-thread processes on 2 cores).
        torch.set_num_threads(max(1, (os.cpu_count() or 1) // int(os.environ.get("LOCAL_WORLD_SIZE", world))))
        return rank, world, torch.device("cpu")
    return 0, 1, torch.device("cuda" if use_cuda and device == "auto" else (device if device != "auto" else "cpu"))


def _ddp() -> bool:
    return dist.is_available() and dist.is_initialized()


def barrier() -> None:
    if _ddp():
        dist.barrier()


def all_sum(values: list[float]) -> list[float]:
    """Element-wise sum over ranks (identity in one process)."""
    if not _ddp():
        return list(values)
    t = torch.tensor(values, dtype=torch.float64)
    if dist.get_backend() == "nccl":
        t = t.cuda()
    dist.all_reduce(t)
    return t.cpu().tolist()


def all_gather_json(obj) -> list:
    """Every rank's JSON-able ``obj``, as UTF-8 bytes in tensors (all_gather_object would pickle)."""
    if not _ddp():
        return [obj]
    dev = torch.device("cuda") if dist.get_backend() == "nccl" else torch.device("cpu")
    data = torch.tensor(list(json.dumps(obj).encode()), dtype=torch.uint8, device=dev)
    sizes = [torch.zeros(1, dtype=torch.int64, device=dev) for _ in range(dist.get_world_size())]
    dist.all_gather(sizes, torch.tensor([len(data)], dtype=torch.int64, device=dev))
    n = max(int(s) for s in sizes)
    bufs = [torch.zeros(n, dtype=torch.uint8, device=dev) for _ in sizes]
    dist.all_gather(bufs, torch.cat([data, torch.zeros(n - len(data), dtype=torch.uint8, device=dev)]))
    return [json.loads(bytes(b[: int(s)].cpu().tolist()).decode()) for b, s in zip(bufs, sizes)]


def _seed_of(*parts) -> list[int]:
    """SeedSequence entropy from ints and strings (crc32: stable across processes, unlike hash())."""
    return [p if isinstance(p, int) else zlib.crc32(str(p).encode()) for p in parts]


def _step_seed(seed: int, rank: int, step: int) -> int:
    return int(np.random.SeedSequence([seed, rank, step]).generate_state(1)[0])


# --- samples and batches ------------------------------------------------------------------

class SampleTransform:
    """Decoded stream item -> ``sample_to_tensors`` dict (+ the stream's "__" fields).

    The augmentation is reseeded per sample from (seed, epoch, view, key): a sample's views
    then do not depend on the worker, rank or position that delivers it, which keeps resume
    and DDP exact. (1.7 ms per reseed; a ResNet forward costs far more.)
    ``keep_ann``: also return the (augmented) annotation dict, for the feature cache.
    """

    def __init__(self, seed: int, augment: bool, p: float, keep_ann: bool = False):
        self.seed, self.augment, self.keep_ann = seed, augment, keep_ann
        self.epoch, self.view = 0, 0
        self._aug = Augment(0, AugmentConfig.uniform(p)) if augment else None

    def __call__(self, item: dict) -> dict:
        image, ann = item["front"], item["json"]
        if self.augment:
            self._aug.reseed(_seed_of(self.seed, self.epoch, self.view, item["__key__"]))
            image, ann = self._aug(image, ann)
        out = sample_to_tensors(image, ann)
        if self.keep_ann:
            out["ann"] = ann
        out.update({k: item[k] for k in ("__key__", "__stream__", "__streams__", "__workers__")})
        return out


def collate(items: list[dict]) -> dict:
    """Stack tensors to (B, ...); keep everything else (keys, annotation dicts, ints) as lists."""
    return {k: torch.stack([it[k] for it in items]) if isinstance(items[0][k], torch.Tensor)
            else [it[k] for it in items] for k in items[0]}


def steps_per_epoch(ds, world: int, workers: int, batch_size: int) -> int:
    """Full batches every rank can deliver this epoch: the min over ranks, computed alike on
    every rank from the manifest (no communication). Each DataLoader worker batches its own
    stream, so a rank's full batches are the sum over its workers' streams."""
    w = max(1, workers)
    return min(sum(ds.stream_length(r * w + i, world * w) // batch_size for i in range(w)) for r in range(world))


class StreamBatches:
    """Batches of decoded crops straight from the shards (BR-1 runs every step)."""

    def __init__(self, cfg: TrainConfig, urls: list[str], split: str | None, world: int, train: bool):
        self.cfg, self.world, self.train = cfg, world, train
        self.transform = SampleTransform(cfg.seed, cfg.augment and train, cfg.augment_p)
        self.ds = open_dataset(urls, split=split, shuffle=train, seed=cfg.seed, buffer_size=cfg.shuffle_buffer,
                               transform=self.transform, images=("front",))

    def steps(self, epoch: int) -> int:
        self.ds.set_epoch(epoch)
        return steps_per_epoch(self.ds, self.world, self.cfg.workers, self.cfg.batch_size)

    def batches(self, epoch: int, start: int, stream_state: dict | None):
        """Training batches ``start .. steps(epoch) - 1`` of ``epoch``; validation: all of this rank's."""
        n = self.steps(epoch)  # also resets the stream to the epoch's beginning
        if stream_state is not None:
            self.ds.load_state_dict(stream_state)
        self.transform.epoch = epoch  # read by the workers, which fork when the loader iterates
        loader = DataLoader(self.ds, batch_size=self.cfg.batch_size, num_workers=self.cfg.workers,
                            collate_fn=collate, drop_last=self.train)
        for i, batch in enumerate(loader, start=start):
            if self.train and i >= n:
                break
            self.ds.advance(batch)
            yield batch

    def state(self) -> dict:
        return self.ds.state_dict()


class CachedBatches:
    """Batches of cached BR-1 features (all views in memory; epoch e uses view e % K).

    Every rank holds the whole cache and takes rows ``perm[rank::world]`` of the epoch's
    permutation, so every rank has the same number of steps by construction.
    """

    def __init__(self, prefixes: list[str], cfg: TrainConfig, rank: int, world: int, train: bool,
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
        self.arrays = {k: torch.from_numpy(np.ascontiguousarray(table[k][order]))
                       for k in ("front_box", "top_box", "top_mask", "target", "target_mask")}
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


def build_feature_cache(cfg: TrainConfig, model: MonoBEVNet, device: torch.device, urls: list[str],
                        split: str | None, name: str, views: int, rank: int, world: int,
                        rows_per_shard: int = 4096) -> list[str]:
    """Extract BR-1 features of every crop (``views`` views each) into RUN_DIR/features/NAME-*.

    Each rank extracts the share of shards its stream owns; rank 0 then writes
    ``NAME.json`` (the commit point: fingerprint and shard list). An existing cache with the
    same fingerprint is reused. Returns the feature shard prefixes (of all ranks).
    """
    folder = Path(cfg.out) / "features"
    marker = folder / f"{name}.json"
    fingerprint = {"version": CACHE_VERSION, "backbone": cfg.model.backbone, "weights": backbone_fingerprint(model),
                   "data": list(urls), "split": split, "views": views, "seed": cfg.seed,
                   "augment": cfg.augment and views > 1, "augment_p": cfg.augment_p}
    if marker.exists():
        done = json.loads(marker.read_text())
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
    tf = SampleTransform(cfg.seed, cfg.augment and views > 1, cfg.augment_p, keep_ann=True)
    ds = open_dataset(urls, split=split, transform=tf, images=("front",))
    n_rows = 0
    for view in range(views):
        # view 0 is the crop as stored; later views are augmented (seeded by view and key)
        tf.augment, tf.view, tf.epoch = cfg.augment and view > 0, view, 0
        loader = DataLoader(ds, batch_size=cfg.batch_size, num_workers=cfg.workers, collate_fn=collate)
        buf: dict[str, list] = {"keys": [], "feats": [], "anns": []}
        part = 0

        def flush():
            nonlocal part
            if not buf["keys"]:
                return
            feats = torch.cat(buf["feats"])
            dtype = "float16" if float(feats.abs().max()) < 6e4 else "float32"  # random-init features can be huge
            write_feature_shard(folder / f"{name}-r{rank:03d}-v{view:02d}-{part:05d}", buf["keys"], feats,
                                buf["anns"], views=[view] * len(buf["keys"]), dtype=dtype, meta=fingerprint)
            part += 1
            for v in buf.values():
                v.clear()

        for batch in loader:
            buf["feats"].append(model_features(model, batch["image"].to(device)))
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
        tmp = marker.with_suffix(".json.tmp")
        tmp.write_text(json.dumps({"fingerprint": fingerprint, "rows": int(total),
                                   "prefixes": [os.path.basename(p) for p in prefixes],
                                   "seconds": round(time.time() - t0, 2)}, indent=1))
        os.replace(tmp, marker)
        print(f"feature cache {name}: {int(total)} rows ({views} view(s)) in {time.time() - t0:.1f}s -> {folder}",
              flush=True)
    barrier()
    return prefixes


def model_features(model: MonoBEVNet, images: torch.Tensor) -> torch.Tensor:
    """BR-1 features (B, D) of images (B,3,224,224); no graph (BR-1 is frozen in both stages)."""
    with torch.no_grad():
        return model.backbone_features(images).float()


# --- checkpoints --------------------------------------------------------------------------

def save_atomic(payload: dict, path: Path) -> None:
    """torch.save to a temporary file beside ``path``, then rename: never a torn checkpoint."""
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str | os.PathLike) -> dict:
    """A checkpoint written by this trainer, opened with ``weights_only=True`` (no pickle code).

    Raises FileNotFoundError if absent and ValueError for anything that is not one.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated file, foreign pickle, ...
        raise ValueError(f"{path}: not a weights-only torch checkpoint ({type(e).__name__}: {str(e).splitlines()[0]})") from None
    if not isinstance(ck, dict) or ck.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not a {CHECKPOINT_FORMAT} file")
    if ck.get("version") != CHECKPOINT_VERSION:
        raise ValueError(f"{path}: checkpoint version {ck.get('version')}, expected {CHECKPOINT_VERSION}")
    return ck


def model_from_checkpoint(ck: dict) -> MonoBEVNet:
    """The MonoBEVNet a checkpoint describes, with its weights, frozen as its stage trained it."""
    model = MonoBEVNet(ModelConfig(**ck["config"]["model"]))
    model.load_state_dict(ck["model"])
    return model


def plot_losses(metrics: list[dict], path: Path) -> None:
    """Train and validation loss per epoch (log scale), like the paper's figures."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    ep = [m["epoch"] for m in metrics]
    ax.plot(ep, [m["train_loss"] for m in metrics], label="train")
    val = [(m["epoch"], m["val_loss"]) for m in metrics if m.get("val_loss") is not None]
    if val:
        ax.plot(*zip(*val), label="validation")
    stage = metrics[-1]["stage"] if metrics else "?"
    ax.set(xlabel="epoch", ylabel="MSE loss", title=f"stage {stage}")
    if all(m["train_loss"] > 0 for m in metrics) and all(v > 0 for _, v in val):
        ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    os.replace(tmp, path)


# --- the training run ---------------------------------------------------------------------

def train(cfg: TrainConfig) -> dict:
    """Run (or resume) one stage. Returns a summary: epochs, steps, best_loss, last, best (paths)."""
    rank, world, device = setup_distributed(cfg.device)
    master = rank == 0
    out = Path(cfg.out)
    if master:
        out.mkdir(parents=True, exist_ok=True)
    barrier()

    # model: stage 1 from a backbone weights file (or random), stage 2 from a stage-1 checkpoint.
    # Seeded first: every rank (and a rerun) builds the same random init, so a random-init
    # BR-1 has the same weights fingerprint and its feature cache can be reused.
    torch.manual_seed(cfg.seed)
    feature_norm = None
    init_weights = cfg.backbone_weights
    if cfg.stage == 2:
        ck = load_checkpoint(cfg.init)
        if ck["config"]["stage"] != 1:
            raise ValueError(f"{cfg.init}: a stage-{ck['config']['stage']} checkpoint; stage 2 starts from stage 1")
        # BR-1..BR-3 come from stage 1, so its architecture (and feature standardisation) wins;
        # BR-4's choices (br4_input, depth_loss_weight) are trained now and may be set anew.
        m = {**ck["config"]["model"], "br4_input": cfg.model.br4_input, "depth_loss_weight": cfg.model.depth_loss_weight}
        if cfg.model.br4_input != ck["config"]["model"]["br4_input"]:
            m["target_hidden"], m["target_layers"] = cfg.model.target_hidden, cfg.model.target_layers
        cfg.model, cfg.backbone = ModelConfig(**m), m["backbone"]
        cfg.standardize_features = ck.get("feature_norm") is not None
        model = MonoBEVNet(cfg.model)
        state = {k: v for k, v in ck["model"].items() if not k.startswith("target_head.")
                 or m["br4_input"] == ck["config"]["model"]["br4_input"]}
        model.load_state_dict(state, strict=False)
        feature_norm = ck.get("feature_norm")
        init_weights = ck["config"]["backbone_weights"]
    else:
        model = MonoBEVNet(cfg.model)
        if cfg.backbone_weights:
            load_backbone_weights(model, cfg.backbone_weights)
    if init_weights is None and master:
        print(f"\n{'!' * 100}\n{RANDOM_INIT_WARNING}\n{'!' * 100}\n", file=sys.stderr, flush=True)
    model.freeze(cfg.stage).to(device)
    raw = model
    net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None) \
        if _ddp() else model
    loss_fn = stage1_loss if cfg.stage == 1 else (lambda o, b: stage2_loss(o, b, cfg.model))
    opt = torch.optim.SGD(raw.trainable_parameters(), lr=cfg.lr, momentum=cfg.momentum, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=cfg.lr_step, gamma=cfg.lr_gamma)

    # resume: weights, optimiser, schedule and position from last.pt
    start_epoch, epoch_step, step, best_loss, partial = 0, 0, 0, math.inf, [0.0, 0.0, 0.0]
    stream_state = None
    if cfg.resume and (out / "last.pt").exists():
        ck = load_checkpoint(out / "last.pt")
        saved = TrainConfig(**{**ck["config"], "model": ck["config"]["model"]})
        changed = [k for k in ("stage", "data", "split", "batch_size", "seed", "backbone", "cache_features", "views",
                               "augment", "standardize_features") if getattr(saved, k) != getattr(cfg, k)]
        if changed:
            raise ValueError(f"--resume with other settings than {out / 'last.pt'}: {', '.join(changed)}")
        raw.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        sched.load_state_dict(ck["scheduler"])
        r = ck["resume"]
        if r.get("version") != RESUME_VERSION:
            raise ValueError(f"{out / 'last.pt'}: resume state version {r.get('version')}, expected {RESUME_VERSION}")
        start_epoch, epoch_step, step = r["epoch"], r["epoch_step"], r["step"]
        partial = list(r["partial"])
        stream_state = r["stream"] if epoch_step > 0 else None
        best_loss = ck["best_loss"]
        feature_norm = ck.get("feature_norm")
        if master:
            print(f"resuming {out / 'last.pt'} at epoch {start_epoch} step {step} (epoch step {epoch_step})", flush=True)
    elif cfg.resume and master:
        print(f"--resume: no {out / 'last.pt'} yet, starting fresh", flush=True)

    if master:
        (out / "config.json").write_text(json.dumps(asdict(cfg), indent=1, sort_keys=True) + "\n")

    # data: the feature cache, or crops streamed from the shards
    if cfg.cache_features:
        prefixes = build_feature_cache(cfg, raw, device, cfg.data, cfg.split, "train", cfg.views, rank, world)
        train_data = CachedBatches(prefixes, cfg, rank, world, True, None)
        if cfg.standardize_features and feature_norm is None:
            feature_norm = feature_stats(train_data.features.float())
        val_data = None
        if cfg.val_data:
            vp = build_feature_cache(cfg, raw, device, cfg.val_data, cfg.val_split, "val", 1, rank, world)
            val_data = CachedBatches(vp, cfg, rank, world, False, None)
    else:
        train_data = StreamBatches(cfg, cfg.data, cfg.split, world, True)
        val_data = StreamBatches(cfg, cfg.val_data, cfg.val_split, world, False) if cfg.val_data else None
    if train_data.steps(start_epoch) == 0:
        raise ValueError(f"fewer samples per rank than one batch of {cfg.batch_size}: lower --batch-size")

    def forward(module, batch):
        feat = batch.get("features")
        feat = model_features(raw, batch["image"].to(device)) if feat is None else feat.to(device)
        b = {k: v.to(device) for k, v in batch.items() if isinstance(v, torch.Tensor) and k not in ("image", "features")}
        return module(front_box=b["front_box"], features=normalize_features(feat, feature_norm)), b

    def save(path: Path, epoch: int, epoch_step: int, stream) -> None:
        payload = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "model": raw.state_dict(),
                   "optimizer": opt.state_dict(), "scheduler": sched.state_dict(), "epoch": epoch, "step": step,
                   "config": asdict(cfg), "best_loss": best_loss, "feature_norm": feature_norm,
                   "resume": {"version": RESUME_VERSION, "epoch": epoch, "epoch_step": epoch_step, "step": step,
                              "partial": list(partial), "stream": stream}}
        save_atomic(payload, path)

    def merged_stream():
        st = train_data.state()
        states = all_gather_json(st) if st is not None else None
        return merge_states(states) if states else None

    metrics_path = out / "metrics.jsonl"
    metrics = []
    if master and metrics_path.exists():
        # drop lines of epochs that will be rerun (written after the checkpoint we resume from)
        metrics = [json.loads(ln) for ln in metrics_path.read_text().splitlines() if ln.strip()]
        metrics = [m for m in metrics if cfg.resume and m["epoch"] < start_epoch]
    if master:
        metrics_path.write_text("".join(json.dumps(m) + "\n" for m in metrics))

    for epoch in range(start_epoch, cfg.epochs):
        n_steps = train_data.steps(epoch)
        net.train()
        t0 = time.time()
        loss_sum, seen, steps_run = partial  # this epoch so far (non-zero only after a mid-epoch resume)
        for batch in train_data.batches(epoch, epoch_step, stream_state):
            torch.manual_seed(_step_seed(cfg.seed, rank, step))  # dropout depends on the step, not on history
            o, b = forward(net, batch)
            loss = loss_fn(o, b)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(raw.trainable_parameters(), cfg.grad_clip)
            opt.step()
            step, epoch_step = step + 1, epoch_step + 1
            n = len(b["front_box"])
            loss_sum, seen, steps_run = loss_sum + loss.item() * n, seen + n, steps_run + 1
            partial = [loss_sum, seen, steps_run]
            stop = cfg.max_steps and step >= cfg.max_steps
            if (cfg.save_every and step % cfg.save_every == 0 or stop) and epoch_step < n_steps:
                st = merged_stream()
                if master:
                    save(out / "last.pt", epoch, epoch_step, st)
            if stop and epoch_step < n_steps:
                barrier()
                return {"epochs": epoch, "steps": step, "best_loss": best_loss, "stopped": "max_steps",
                        "last": str(out / "last.pt"), "best": str(out / "best.pt")}
        stream_state, epoch_step = None, 0
        dt = time.time() - t0
        lr = opt.param_groups[0]["lr"]
        sched.step()
        total, count, _ = all_sum([loss_sum, seen, steps_run])
        train_loss = total / max(count, 1)
        partial = [0.0, 0.0, 0.0]

        val_loss = None
        if val_data is not None:
            raw.eval()
            vs, vn = 0.0, 0
            with torch.no_grad():
                for batch in val_data.batches(epoch, 0, None):
                    o, b = forward(raw, batch)
                    n = len(b["front_box"])
                    vs, vn = vs + float(loss_fn(o, b)) * n, vn + n
            vs, vn = all_sum([vs, vn])
            val_loss = vs / vn if vn else None
        score = val_loss if val_loss is not None else train_loss
        improved = score < best_loss
        best_loss = min(best_loss, score)
        st = merged_stream()
        if master:
            save(out / "last.pt", epoch + 1, 0, st)
            if improved:
                shutil.copyfile(out / "last.pt", out / "best.pt.tmp")
                os.replace(out / "best.pt.tmp", out / "best.pt")
            rec = {"epoch": epoch, "stage": cfg.stage, "train_loss": train_loss, "val_loss": val_loss, "lr": lr,
                   "samples_per_s": round(count / dt, 1) if dt > 0 else None, "steps": step,
                   "epoch_steps": int(n_steps), "world_size": world, "seconds": round(dt, 3)}
            metrics.append(rec)
            with open(metrics_path, "a") as f:
                f.write(json.dumps(rec) + "\n")
            last = epoch + 1 == cfg.epochs or bool(cfg.max_steps and step >= cfg.max_steps)
            if last or (epoch + 1) % max(1, cfg.epochs // 20) == 0:  # a plot costs ~0.5 s: ~20 per run
                plot_losses(metrics, out / "loss.png")
            vl = f"{val_loss:.5f}" if val_loss is not None else "-"
            print(f"stage {cfg.stage} epoch {epoch + 1}/{cfg.epochs} step {step} train {train_loss:.5f} val {vl} "
                  f"lr {lr:.2g} {rec['samples_per_s']} samples/s", flush=True)
        if cfg.max_steps and step >= cfg.max_steps:
            break
    barrier()
    return {"epochs": cfg.epochs, "steps": step, "best_loss": best_loss, "last": str(out / "last.pt"),
            "best": str(out / "best.pt"), "rank": rank, "world_size": world}


def shutdown() -> None:
    """Tear down the process group (torchrun runs) so the process exits cleanly."""
    if _ddp():
        dist.destroy_process_group()


if __name__ == "__main__":
    from monobev_data.pipeline.cli_train import app

    app()
