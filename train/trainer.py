"""Training of MonoBEVNet from streamed shards: BR-1 pretraining, then the paper's two stages, nanoGPT-shaped.

One process (CPU or one GPU)::

    monobev-data train backbone --data shards/kitti --data shards/sav --out runs/bb --image-size 64
    monobev-data train stage1 --data shards/sav --backbone-weights runs/bb/backbone.pt --image-size 64 --out runs/s1
    monobev-data train stage2 --init runs/s1/best.pt --data shards/kitti --split train \\
        --val-data shards/kitti --val-split val --out runs/s2

Stage 0 (``train backbone``, ``backbone.py``) trains BR-1 end to end on what a crop's
appearance determines and writes ``RUN_DIR/backbone.pt``; stages 1 and 2 are the paper's,
with BR-1 frozen. The run's options are ``config.TrainConfig``; every option left unset
whose default is the recipe's takes the value of the run's recipe (``recipes/learn.toml``,
what learns here, the default; ``recipes/paper.toml``, the paper's exact recipe; or a file).

Distributed data parallel (gloo on CPU, nccl on GPU; one node, RUN_DIR shared by all ranks)::

    torchrun --nproc_per_node 2 --no-python monobev-data train stage1 --data ... --out runs/s1
    # without the console script:
    torchrun --nproc_per_node 2 -m monobev_data train stage1 ...

What :func:`train` does, top to bottom: :func:`setup` (process group, RUN_DIR) ->
:func:`build` (the model: stage 0 a ResNet with the appearance head, stage 1 BR-1 from
``--backbone-weights`` or random, stage 2 everything from ``--init``; freeze; SGD or AdamW,
step or cosine schedule) -> :func:`restore` (``--resume`` from ``last.pt``) ->
:func:`make_data` (streamed crops, or the BR-1 feature cache) -> per epoch
:func:`train_epoch`, :func:`validate`, :func:`end_epoch` (``metrics.jsonl``; at save points
``last.pt``/``best.pt``/``backbone.pt`` and ``loss.png``). Logging and checkpoints happen on
rank 0 only.

Determinism. Every random choice is a pure function of (seed, epoch, step, rank, sample key):
the shard stream's order is a function of its position (``pipeline/format/stream.py``); the
augmentation of a sample is reseeded from (seed, epoch, view, key) so it does not depend on
which worker or rank sees it (``batches.py``); dropout's RNG is reseeded from (seed, rank,
step) every step, so it depends on the step and not on the run's history. So ``--resume``
(from an epoch end, or mid-epoch with ``max_steps``/``save_every``) gives the same weights
as an uninterrupted run, with any number of DataLoader workers.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from monobev_data.pipeline import progress
from monobev_data.pipeline.format.stream import merge_states
from monobev_data.pipeline.format.versions import public_url
from monobev_data.pipeline.storage.files import atomic_write, pretty_json
from monobev_data.pipeline.viz.plots import loss_curves

from . import distributed as D
from .batches import StreamBatches
from .checkpoint import load_checkpoint, save_checkpoint
from .backbone import BackboneNet, backbone_loss, resnet_state
from .features import CachedBatches, build_feature_cache, feature_stats, model_features, normalize_features
from .provenance import check_frame, data_records, frame_of, label_of, versions_for
from .config import BR3_KEYS, ModelConfig, TrainConfig
from .options import options
from .model import RANDOM_INIT_WARNING, MonoBEVNet, load_backbone_weights, stage1_loss, stage2_loss

RESUME_VERSION = 1
# settings a --resume must share with the run it continues (BR-3's: what last.pt's weights fit)
RESUME_KEYS = ("stage", "data", "split", "batch_size", "seed", "backbone", "cache_features", "views", "augment",
               "standardize_features", "image_size", "recipe", "optimizer", "schedule") + BR3_KEYS

@dataclass
class Progress:
    """Where a run stands; saved in ``last.pt`` as the versioned resume state."""

    epoch: int = 0  # the epoch being trained (or the next one, at an epoch end)
    epoch_step: int = 0  # steps done in that epoch
    step: int = 0  # steps done in all
    loss_sum: float = 0.0  # sum of sample losses this epoch so far (for its mean)
    seen: int = 0  # samples this epoch so far
    best_loss: float = math.inf  # of best.pt: validation loss, or train loss without --val-data
    stream: dict | None = None  # the shard stream's state at epoch_step (mid-epoch resume)

    def resume_state(self) -> dict:
        return {"version": RESUME_VERSION, "epoch": self.epoch, "epoch_step": self.epoch_step, "step": self.step,
                "partial": [self.loss_sum, self.seen, self.epoch_step], "stream": self.stream}


@dataclass
class Run:
    """What the steps share: the resolved config, the model and its optimiser, the process."""

    cfg: TrainConfig  # as resolved by build() (stage 2: the architecture of --init)
    model: MonoBEVNet | BackboneNet  # BackboneNet in stage 0
    net: torch.nn.Module  # model, or its DDP wrapper
    opt: torch.optim.Optimizer
    sched: torch.optim.lr_scheduler.LRScheduler
    feature_norm: dict | None
    rank: int
    world: int
    device: torch.device
    out: Path
    best: dict | None = None  # rank 0: weights of the best epoch since the last save point

    @property
    def master(self) -> bool:
        return self.rank == 0

    def loss(self, o: dict, b: dict) -> torch.Tensor:
        if self.cfg.stage == 0:
            return backbone_loss(o, b)
        return stage1_loss(o, b) if self.cfg.stage == 1 else stage2_loss(o, b, self.cfg.model)


def log(run: Run, text: str) -> None:
    if run.master:
        print(text, flush=True)


def step_seed(seed: int, rank: int, step: int) -> int:
    return int(np.random.SeedSequence([seed, rank, step]).generate_state(1)[0])


# --- setup and model ------------------------------------------------------------------------

def setup(cfg: TrainConfig) -> tuple[int, int, torch.device, Path]:
    """(rank, world_size, device, RUN_DIR): the process group, and RUN_DIR made by rank 0."""
    rank, world, device = D.setup(cfg.device)
    out = Path(cfg.out)
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    D.barrier()
    return rank, world, device, out


def resume_checkpoint(cfg: TrainConfig, out: Path) -> dict | None:
    """RUN_DIR/last.pt of a ``--resume``, loaded once for :func:`resolve_data` and
    :func:`restore`; None without ``--resume`` or before the run's first save point."""
    path = out / "last.pt"
    return load_checkpoint(path) if cfg.resume and path.exists() else None


def resolve_data(cfg: TrainConfig, out: Path, last: dict | None = None) -> TrainConfig:
    """``cfg`` with ``datasets`` (URL, version, digest of what this run reads) and, for stage 1,
    ``top_frame`` filled in. A ``--resume`` (``last``: its :func:`resume_checkpoint`) reads the
    versions it started on (unless ``--version`` names others) and is refused if their
    content is not what it trained on."""
    train_v, val_v = versions_for(cfg.data, cfg.version), versions_for(cfg.val_data, cfg.val_version)
    saved = last["config"].get("datasets") or None if last is not None else None
    if saved:  # the versions it started on, where this run names none and the URLs are the same
        same = lambda part, urls: [d["url"] for d in saved.get(part, [])] == [public_url(u) for u in urls]  # noqa: E731
        if cfg.version is None and same("train", cfg.data):
            train_v = [d["version"] for d in saved["train"]]
        if cfg.val_version is None and same("val", cfg.val_data):
            val_v = [d["version"] for d in saved["val"]]
    datasets = {"train": data_records(cfg.data, train_v, cfg.io_timeout),
                "val": data_records(cfg.val_data, val_v, cfg.io_timeout)}
    if saved:
        changed = [f"{d['url']} (version {s['version']} digest {s['digest'][:12]}, now version {d['version']} "
                   f"digest {d['digest'][:12]})" for part in ("train", "val")
                   for s, d in zip(saved.get(part, []), datasets[part]) if s["digest"] != d["digest"]]
        if changed:
            raise ValueError(f"--resume with other data than {out / 'last.pt'}: {'; '.join(changed)}; resume on the "
                             "version it started on (no --version) or start a new RUN_DIR")
    frame = frame_of(datasets["train"]) if cfg.stage == 1 else cfg.top_frame
    return dataclasses.replace(cfg, datasets=datasets, top_frame=frame)


def resolve_config(cfg: TrainConfig) -> tuple[TrainConfig, dict | None]:
    """(the config this run trains with, the --init checkpoint or None); ``cfg`` is not changed.

    Stage 2 takes BR-1..BR-3 from stage 1, so the checkpoint's architecture, backbone
    weights and feature standardisation win; BR-4's choices (br4_input, depth_loss_weight, yaw,
    depth_form, position: the model options of stage 2 alone) are trained now and may be set
    anew. Its stage 1 must have learned its top boxes in the
    data's top-view frame (``provenance.check_frame``). Stage 1 with ``--init`` fine-tunes
    a stage 1 (the paper's SAV -> KITTI path): all of it from the checkpoint, dropout and the
    top-view frame (the data's) anew.
    """
    if cfg.init is None or cfg.stage == 0:
        return cfg, None
    ck = load_checkpoint(cfg.init)
    if ck["config"]["stage"] != 1:
        raise ValueError(f"{cfg.init}: a stage-{ck['config']['stage']} checkpoint; stage {cfg.stage} starts from stage 1")
    saved = ModelConfig.from_saved(ck["config"]["model"])
    if cfg.stage == 1:
        m = {**asdict(saved), "dropout": cfg.model.dropout}
    else:
        check_frame(cfg.init, ck["config"].get("top_frame"), cfg.datasets.get("train", []), "stage 2")
        # BR-4's options (those only stage 2 takes) come from this run
        m = {**asdict(saved), **{k: getattr(cfg.model, k) for k, f in options(ModelConfig).items()
                                 if f.metadata["stages"] == (2,)}}
        if cfg.model.br4_input != saved.br4_input:
            m["target_hidden"], m["target_layers"] = cfg.model.target_hidden, cfg.model.target_layers
    # BR-3 as --init built it (what its weights fit), whatever this run's recipe says
    resolved = dataclasses.replace(cfg, model=ModelConfig(**m), backbone=m["backbone"], **{k: m[k] for k in BR3_KEYS},
                                   backbone_weights=ck["config"]["backbone_weights"],
                                   image_size=ck["config"].get("image_size", 224),
                                   standardize_features=ck.get("feature_norm") is not None,
                                   top_frame=cfg.top_frame if cfg.stage == 1 else ck["config"].get("top_frame"))
    return resolved, ck


def build(cfg: TrainConfig, rank: int, world: int, device: torch.device, out: Path) -> Run:
    """The model (frozen as its stage trains it), its DDP wrapper, the optimiser and schedule."""
    cfg, init = resolve_config(cfg)
    # Seeded first: every rank (and a rerun) builds the same random init, so a random-init
    # BR-1 has the same weights fingerprint and its feature cache can be reused.
    torch.manual_seed(cfg.seed)
    if cfg.stage == 0:
        model = BackboneNet(cfg.backbone)
        if cfg.backbone_weights:  # continue from another file (ImageNet's, or an earlier backbone.pt)
            load_backbone_weights(model.resnet, cfg.backbone_weights)
    else:
        model = MonoBEVNet(cfg.model)
        if init is not None:
            keep_br4 = cfg.model.br4_input == init["config"]["model"]["br4_input"]
            model.load_state_dict({k: v for k, v in init["model"].items() if keep_br4 or not k.startswith("target_head.")},
                                  strict=False)
        elif cfg.backbone_weights:
            load_backbone_weights(model, cfg.backbone_weights)
        if cfg.backbone_weights is None and rank == 0:
            print(f"\n{'!' * 100}\n{RANDOM_INIT_WARNING}\n{'!' * 100}\n", file=sys.stderr, flush=True)
        model.freeze(cfg.stage)
    model.to(device)
    net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None) \
        if D.is_ddp() else model
    params = list(model.trainable_parameters())
    if cfg.optimizer == "sgd":
        opt = torch.optim.SGD(params, lr=cfg.lr, momentum=cfg.momentum, weight_decay=cfg.weight_decay)
    else:
        opt = adamw(params, cfg.lr, cfg.weight_decay)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=cfg.lr_step, gamma=cfg.lr_gamma) if cfg.schedule == "step" \
        else torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(1, cfg.epochs))
    return Run(cfg, model, net, opt, sched, init.get("feature_norm") if init else None, rank, world, device, out)


def adamw(params: list, lr: float, weight_decay: float) -> torch.optim.AdamW:
    """AdamW, fused where this torch has the kernel for the parameters' device (CPU from torch
    2.4): one pass over all parameters instead of a loop of small ops per tensor, most of a
    cached head step (docs/benchmarks.md, "Behind the code")."""
    try:
        return torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay, fused=True)
    except RuntimeError:  # no fused kernel for this device in this torch
        return torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay)


def restore(run: Run, resume: bool, ck: dict | None) -> Progress:
    """Weights, optimiser, schedule and position from RUN_DIR/last.pt (``--resume``; ``ck``:
    its :func:`resume_checkpoint`), or a fresh start."""
    path = run.out / "last.pt"
    if not resume:
        return Progress()
    if ck is None:
        log(run, f"--resume: no {path} yet, starting fresh")
        return Progress()
    if "recipe" not in ck["config"]:  # its optimiser and schedule were SGD/step whatever the options said
        raise ValueError(f"--resume: {path} has no recipe (its optimiser and schedule cannot be restored); start that run afresh")
    saved = TrainConfig(**ck["config"])
    changed = [f"{k} (saved {getattr(saved, k)!r}, now {getattr(run.cfg, k)!r})" for k in RESUME_KEYS
               if getattr(saved, k) != getattr(run.cfg, k)]
    if changed:  # e.g. a run started before a recipe changed: --set the saved values to resume it
        raise ValueError(f"--resume with other settings than {path}: {', '.join(changed)}")
    r = ck["resume"]
    if r.get("version") != RESUME_VERSION:
        raise ValueError(f"{path}: resume state version {r.get('version')!r} not supported (this trainer reads {RESUME_VERSION})")
    run.model.load_state_dict(ck["model"])
    run.opt.load_state_dict(ck["optimizer"])
    run.sched.load_state_dict(ck["scheduler"])
    run.feature_norm = ck.get("feature_norm")
    loss_sum, seen = r["partial"][:2]
    log(run, f"resuming {path} at epoch {r['epoch']} step {r['step']} (epoch step {r['epoch_step']})")
    return Progress(epoch=r["epoch"], epoch_step=r["epoch_step"], step=r["step"], loss_sum=loss_sum, seen=seen,
                    best_loss=ck["best_loss"], stream=r["stream"] if r["epoch_step"] > 0 else None)


# --- data -----------------------------------------------------------------------------------

def make_data(run: Run):
    """(train batches, validation batches or None): the feature cache, or crops streamed from
    the shards. With --standardize-features and no saved statistics, they come from the cache."""
    cfg = run.cfg
    # the versions resolve_data identified: a commit after it does not change what this run reads
    tv, vv = ([d["version"] for d in cfg.datasets[k]] for k in ("train", "val"))
    if not cfg.cache_features:
        return (StreamBatches(cfg, cfg.data, cfg.split, run.world, True, tv),
                StreamBatches(cfg, cfg.val_data, cfg.val_split, run.world, False, vv) if cfg.val_data else None)
    # a stage 1 whose BR-3 reads the front box alone needs no BR-1 feature, unless augmented
    # views (their flips change the annotation with the crop) or standardisation statistics
    # (saved for stage 2) are asked for
    feats = cfg.stage == 2 or "feat" in run.model.br3_parts or (cfg.augment and cfg.views > 1) \
        or cfg.standardize_features
    prefixes = build_feature_cache(cfg, run.model, run.device, cfg.data, cfg.split, "train", cfg.views, run.rank, run.world,
                                   records=cfg.datasets["train"], features=feats)
    train_data = CachedBatches(prefixes, cfg, run.rank, run.world, True, None)
    if cfg.standardize_features and run.feature_norm is None:
        run.feature_norm = feature_stats(train_data.features.float())
    val_data = None
    if cfg.val_data:
        vp = build_feature_cache(cfg, run.model, run.device, cfg.val_data, cfg.val_split, "val", 1, run.rank, run.world,
                                 records=cfg.datasets["val"], features=feats)
        val_data = CachedBatches(vp, cfg, run.rank, run.world, False, None)
    return train_data, val_data


def forward(run: Run, module: torch.nn.Module, batch: dict) -> tuple[dict, dict]:
    """(model outputs, the batch's tensors on the device): from cached features or images
    (stage 0: through BR-1, with its graph)."""
    if run.cfg.stage == 0:
        b = {k: v.to(run.device) for k, v in batch.items() if isinstance(v, torch.Tensor) and k != "image"}
        return module(batch["image"].to(run.device)), b
    feat = batch.get("features")
    b = {k: v.to(run.device) for k, v in batch.items() if isinstance(v, torch.Tensor) and k not in ("image", "features")}
    feat = model_features(run.model, batch["image"].to(run.device)) if feat is None else feat.to(run.device)
    return module(front_box=b["front_box"], features=normalize_features(feat, run.feature_norm)), b


# --- one epoch, validation, saving ------------------------------------------------------------

def save(run: Run, prog: Progress, path: Path, best: dict | None = None) -> None:
    """A checkpoint of the run at ``prog`` (rank 0 calls this): the full resume state
    (``last.pt``), or with ``best`` (a snapshot of model, epoch, step) the snapshot's weights
    and position only (``best.pt``: what predict, eval and --init read, without the optimiser's
    moments)."""
    common = {"config": asdict(run.cfg), "best_loss": prog.best_loss, "feature_norm": run.feature_norm}
    if best is not None:
        save_checkpoint({"model": best["model"], "epoch": best["epoch"], "step": best["step"], **common}, path)
        return
    save_checkpoint({"model": run.model.state_dict(), "optimizer": run.opt.state_dict(),
                     "scheduler": run.sched.state_dict(), "epoch": prog.epoch, "step": prog.step, **common,
                     "resume": prog.resume_state()}, path)


def stage_label(cfg: TrainConfig) -> str:
    """``stage 1 (SAV)``, ``stage 2 (KITTI)``: the stage and the datasets it trains on."""
    return f"stage {cfg.stage} ({label_of(cfg.datasets['train'])})" if cfg.datasets.get("train") else f"stage {cfg.stage}"


def stream_state(data) -> dict | None:
    """Every rank's stream position merged into one (a collective: every rank calls it)."""
    st = data.state()
    states = D.all_gather_json(st) if st is not None else None
    return merge_states(states) if states else None


def train_epoch(run: Run, data, prog: Progress, n_steps: int) -> bool:
    """Train ``prog.epoch`` from ``prog.epoch_step`` on; True if ``max_steps`` stopped it mid-epoch
    (``last.pt`` then holds the position)."""
    cfg = run.cfg
    run.net.train()
    # steps inside an epoch: a bar on a terminal, a line every 10 s in a log (stage 0 epochs take minutes on CPU)
    with progress.bar(f"{stage_label(cfg)} epoch {prog.epoch + 1}/{cfg.epochs}", n_steps, "step", enabled=run.master and cfg.progress,
                      initial=prog.epoch_step) as bar:
        return _train_steps(run, data, prog, n_steps, bar)


def _train_steps(run: Run, data, prog: Progress, n_steps: int, bar) -> bool:
    cfg = run.cfg
    for batch in data.batches(prog.epoch, prog.epoch_step, prog.stream):
        torch.manual_seed(step_seed(cfg.seed, run.rank, prog.step))
        o, b = forward(run, run.net, batch)
        loss = run.loss(o, b)
        run.opt.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(run.model.trainable_parameters(), cfg.grad_clip)
        run.opt.step()
        n = len(b["front_box"])
        prog.step, prog.epoch_step = prog.step + 1, prog.epoch_step + 1
        prog.loss_sum, prog.seen = prog.loss_sum + loss.item() * n, prog.seen + n
        bar.update(1)
        stop = bool(cfg.max_steps and prog.step >= cfg.max_steps)
        if (cfg.save_every and prog.step % cfg.save_every == 0 or stop) and prog.epoch_step < n_steps:
            prog.stream = stream_state(data)
            if run.master:
                save(run, prog, run.out / "last.pt")
            if stop:
                return True
    return False


def validate(run: Run, data, epoch: int) -> float | None:
    """Mean loss over every validation sample (all ranks), or None without validation data."""
    if data is None:
        return None
    run.model.eval()
    total, count = 0.0, 0
    with torch.no_grad():
        for batch in data.batches(epoch, 0, None):
            o, b = forward(run, run.model, batch)
            n = len(b["front_box"])
            total, count = total + float(run.loss(o, b)) * n, count + n
    total, count = D.all_sum([total, count])
    return total / count if count else None


def end_epoch(run: Run, prog: Progress, train_loss: float, val_loss: float | None, record: dict,
              metrics: list[dict]) -> None:
    """Save ``last.pt`` (and ``best.pt`` when the score improved), log the epoch's record."""
    score = val_loss if val_loss is not None else train_loss
    improved = score < prog.best_loss
    prog.best_loss = min(prog.best_loss, score)
    prog.epoch, prog.epoch_step, prog.loss_sum, prog.seen = prog.epoch + 1, 0, 0.0, 0
    # the next epoch starts at its beginning: a mid-epoch position (save_every) must not carry over
    prog.stream = None
    if not run.master:
        return
    cfg = run.cfg
    if improved:  # kept in memory until the next save point
        run.best = {"model": {k: v.detach().cpu().clone() for k, v in run.model.state_dict().items()},
                    "epoch": prog.epoch, "step": prog.step}
    metrics.append(record)
    with open(run.out / "metrics.jsonl", "a") as f:
        f.write(json.dumps(record) + "\n")
    last = prog.epoch == cfg.epochs or bool(cfg.max_steps and prog.step >= cfg.max_steps)
    # A stage-1 checkpoint is large next to a cached head epoch: saving every epoch of a
    # 400-epoch head run cost more than training it. Save points: every_epochs (default ~20 per run) and the last
    # epoch; a resume continues from the latest and replays the rest exactly.
    if last or prog.epoch % cfg.every_epochs == 0:
        save(run, prog, run.out / "last.pt")
        if run.best is not None:
            save(run, prog, run.out / "best.pt", best=run.best)
            if cfg.stage == 0:  # the plain torchvision ResNet of best.pt, for --backbone-weights
                state = resnet_state(run.best["model"])
                atomic_write(run.out / "backbone.pt", write=lambda f: torch.save(state, f))
            run.best = None
        loss_curves(metrics, cfg.data, cfg.split, cfg.val_data, cfg.val_split).savefig(run.out / "loss.png")
    if not (last or prog.epoch % cfg.log_epochs == 0 or prog.epoch == 1):
        return
    vl = f"{val_loss:.5f}" if val_loss is not None else "-"
    print(f"{stage_label(cfg)} epoch {prog.epoch}/{cfg.epochs} step {prog.step} train {train_loss:.5f} val {vl} "
          f"lr {record['lr']:.2g} {record['samples_per_s']} samples/s", flush=True)


def open_metrics(run: Run, prog: Progress) -> list[dict]:
    """The records of epochs before ``prog.epoch`` (a resumed run drops those it reruns);
    rank 0 rewrites ``metrics.jsonl`` with them."""
    path = run.out / "metrics.jsonl"
    if not run.master:
        return []
    kept = []
    if run.cfg.resume and path.exists():
        kept = [m for ln in path.read_text().splitlines() if ln.strip() and (m := json.loads(ln))["epoch"] < prog.epoch]
    atomic_write(path, "".join(json.dumps(m) + "\n" for m in kept).encode())
    return kept


# --- the run --------------------------------------------------------------------------------

def train(cfg: TrainConfig) -> dict:
    """Run (or resume) one stage. Returns a summary: epochs, steps, best_loss, last, best (paths)."""
    rank, world, device, out = setup(cfg)
    last = resume_checkpoint(cfg, out)
    run = build(resolve_data(cfg, out, last), rank, world, device, out)
    prog = restore(run, cfg.resume, last)
    del last  # a second copy of the weights and optimiser moments, not to be held through the run
    if run.master:
        atomic_write(out / "config.json", pretty_json(asdict(run.cfg)))
    train_data, val_data = make_data(run)
    if train_data.steps(prog.epoch) == 0:
        raise ValueError(f"fewer samples per rank than one batch of {run.cfg.batch_size}: lower --batch-size")
    metrics = open_metrics(run, prog)
    summary = {"last": str(out / "last.pt"), "best": str(out / "best.pt"), "rank": rank, "world_size": world}
    if run.cfg.stage == 0:
        summary["backbone"] = str(out / "backbone.pt")
    while prog.epoch < run.cfg.epochs:
        n_steps = train_data.steps(prog.epoch)
        t0 = time.time()
        if train_epoch(run, train_data, prog, n_steps):
            D.barrier()
            return {**summary, "epochs": prog.epoch, "steps": prog.step, "best_loss": prog.best_loss, "stopped": "max_steps"}
        dt = time.time() - t0
        lr = run.opt.param_groups[0]["lr"]
        run.sched.step()
        total, count = D.all_sum([prog.loss_sum, prog.seen])
        train_loss = total / max(count, 1)
        val_loss = validate(run, val_data, prog.epoch)
        record = {"epoch": prog.epoch, "stage": run.cfg.stage, "train_loss": train_loss, "val_loss": val_loss, "lr": lr,
                  "samples_per_s": round(count / dt, 1) if dt > 0 else None, "steps": prog.step,
                  "epoch_steps": int(n_steps), "world_size": world, "seconds": round(dt, 3)}
        end_epoch(run, prog, train_loss, val_loss, record, metrics)
        if run.cfg.max_steps and prog.step >= run.cfg.max_steps:
            break
    D.barrier()
    if run.cfg.keep_checkpoints == 1 and run.master and prog.epoch >= run.cfg.epochs:
        (out / "last.pt").unlink(missing_ok=True)  # finished: its resume state has no more use
        summary["last"] = None
        if run.cfg.stage == 0:  # its product is backbone.pt; best.pt adds only the appearance head
            (out / "best.pt").unlink(missing_ok=True)
            summary["best"] = None
    return {**summary, "epochs": run.cfg.epochs, "steps": prog.step, "best_loss": prog.best_loss}
