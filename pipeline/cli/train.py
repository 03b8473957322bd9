"""``monobev-data train backbone|stage1|stage2`` and ``monobev-data predict``: thin wrappers over
``monobev_data.train.trainer.train`` and ``monobev_data.train.predict.predict``.

Options left unset take the value of ``--recipe`` (``learn``: what learns here; ``paper``:
the paper's recipe; ``train/recipes/*.toml``; or a file). The trainer is imported inside each
command (torch loads only when a command trains)."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer

from monobev_data.train.config import TrainConfig
from monobev_data.train.options import read_recipe

from ..defaults import DEFAULT_IO_TIMEOUT_S
from .common import IoTimeout, Quiet, choices, default_loader_workers, fail, new_app, quiet

app = new_app("Train the paper's model on shards (backbone: BR-1 pretraining; stage 1: top boxes; stage 2: 3D targets).")


BackboneChoice = choices("BackboneChoice", "resnet18", "resnet34", "resnet50", "resnet101", "resnet152")
OptimizerChoice = choices("OptimizerChoice", "sgd", "adamw")
ScheduleChoice = choices("ScheduleChoice", "step", "cosine")
Br3Choice = choices("Br3Choice", "feat+enc", "enc")
Br4Choice = choices("Br4Choice", "feat+top", "feat", "feat+enc", "feat+top+box")
YawChoice = choices("YawChoice", "alpha", "rotation_y")
PositionChoice = choices("PositionChoice", "br4", "fit2d")
POSITION_HELP = "Where a KITTI object's location comes from: br4 (BR-4's X, Y, Z) or fit2d (the 3D box of BR-4's size and yaw fitted to the 2D box, Deep3DBox)."


Data = Annotated[list[str], typer.Option("--data", help="Shard dataset URL to train on (repeatable; folder, file://, s3://).")]
Out = Annotated[Path, typer.Option("--out", help="RUN_DIR: checkpoints, metrics, loss curves, feature cache.")]


def _recipe(value: str) -> str:
    """--recipe read at once: a bad name or file is a usage error naming the file and key."""
    try:
        read_recipe(value, TrainConfig)
    except (ValueError, OSError) as e:
        raise typer.BadParameter(str(e)) from None
    return value


Recipe = Annotated[str, typer.Option(metavar="NAME|FILE", callback=_recipe, help=(
    "Defaults of every option left unset: learn (learns here), paper, or a .toml file (docs/training.md, Recipes)."))]
Epochs = Annotated[Optional[int], typer.Option(min=1, help="Epochs (default: the recipe's; learn: 30 backbone, 60 stage 1, 40 stage 2; paper: 400 stage 1, 120 stage 2).")]
BatchSize = Annotated[int, typer.Option(min=1, help="Batch size per rank.")]
Optimizer = Annotated[Optional[OptimizerChoice], typer.Option(help="Optimiser (default: the recipe's; paper: sgd).")]
Lr = Annotated[Optional[float], typer.Option(min=1e-12, help="Learning rate (default: the recipe's; paper: 0.01).")]
Schedule = Annotated[Optional[ScheduleChoice], typer.Option(help="lr schedule: step (/10 every --lr-step epochs) or cosine.")]
LrStep = Annotated[Optional[int], typer.Option(min=1, help="Epochs between divisions of the lr by 10 (paper: 100).")]
Momentum = Annotated[float, typer.Option(min=0.0, max=0.999, help="SGD momentum.")]
WeightDecay = Annotated[Optional[float], typer.Option(min=0.0, help="Weight decay (default: the recipe's).")]
GradClip = Annotated[Optional[float], typer.Option(min=0.0, help="Max global gradient norm, 0 off (default: the recipe's).")]
Dropout = Annotated[Optional[float], typer.Option(min=0.0, max=0.95, help="Dropout after each FC layer (paper: 0.25).")]
Backbone = Annotated[Optional[BackboneChoice], typer.Option(help="BR-1 (default: read from --backbone-weights, else resnet50).")]
Weights = Annotated[Optional[Path], typer.Option(help="Local torchvision ResNet state dict: ImageNet's, or a `train backbone` RUN_DIR/backbone.pt (none: random init).")]
ImageSize = Annotated[int, typer.Option(min=32, max=1024, help="BR-1 input side in px (crops are 224; smaller is faster on CPU). Use the backbone's.")]
ValData = Annotated[Optional[list[str]], typer.Option("--val-data", help="Validation shard dataset URL (repeatable).")]
Cache = Annotated[Optional[bool], typer.Option(help="Cache BR-1 features once under RUN_DIR/features and train the heads on them (default: the recipe's).")]
Views = Annotated[int, typer.Option(min=1, help="Cached views per crop (view 0 un-augmented).")]
Standardize = Annotated[Optional[bool], typer.Option(help="With the feature cache: standardise features per dimension (default: the recipe's).")]
Augment = Annotated[Optional[bool], typer.Option(help="The paper's augmentation: flip, brightness, contrast, hue/saturation, noise, each p = 0.25 (default: the recipe's).")]
Workers = Annotated[Optional[int], typer.Option(min=0, help="DataLoader worker processes per rank (default: the CPU cores, shared among torchrun's ranks; 0: load in the training process).")]
Resume = Annotated[bool, typer.Option("--resume", help="Continue from RUN_DIR/last.pt.")]
Seed = Annotated[int, typer.Option(help="Seed of every random choice.")]
Split = Annotated[Optional[str], typer.Option(help="Manifest split to use (default: all).")]
ValSplit = Annotated[Optional[str], typer.Option(help="Manifest split of --val-data (default: all).")]
MaxSteps = Annotated[int, typer.Option(min=0, help="Stop after this many steps (0: no limit).")]
Device = Annotated[str, typer.Option(help="auto|cpu|cuda.")]
Version = Annotated[Optional[int], typer.Option("--version", min=0, help="Dataset version of every --data to read (default: the current one; --resume: the one it started on).")]
ValVersion = Annotated[Optional[int], typer.Option("--val-version", min=0, help="Dataset version of every --val-data to read (default: as --version).")]
CacheDir = Annotated[Optional[Path], typer.Option(file_okay=False, help="Keep verified shards of --data/--val-data on local disk here (shared by the node's workers and ranks): epoch 2 and --resume read no object storage.")]
CacheLimit = Annotated[Optional[int], typer.Option(min=1, help="Bytes --cache-dir may hold, least recently used evicted (default: 16 GiB).")]
PrefetchBytes = Annotated[Optional[int], typer.Option(min=0, help="Per stream, bytes of shards fetched ahead (default: 64 MiB from object stores, 0 from local folders).")]
Keep = Annotated[int, typer.Option("--keep-checkpoints", min=1, max=2, help="2: best.pt (weights) and last.pt (resume state); 1: best.pt only (last.pt removed when the run ends).")]


# What the commands pass to the model's config; every other option is a TrainConfig field of
# the same name (train/trainer.py), so a command's signature is the one place it is spelled.
MODEL_FIELDS = ("br3_input", "br4_input", "yaw", "depth_loss_weight", "position")


def _run(stage: int, options: dict) -> None:
    """Train with a command's options (its ``locals()``): paths as strings, choices as their
    values, the model's fields into ModelConfig, the rest into TrainConfig."""
    from monobev_data.train import distributed, trainer
    from monobev_data.train.model import ModelConfig

    kw = {k: (v.value if isinstance(v, Enum) else str(v) if isinstance(v, Path) else v) for k, v in options.items()}
    q = kw.pop("quiet_")
    model = {k: kw.pop(k) for k in MODEL_FIELDS if k in kw}
    kw["val_data"] = kw["val_data"] or []
    kw["workers"] = default_loader_workers() if kw["workers"] is None else kw["workers"]
    with fail(), quiet(q):
        cfg = trainer.TrainConfig(stage=stage, model=ModelConfig(**model), **kw)
        try:
            trainer.train(cfg)
        finally:
            distributed.shutdown()


@app.command("backbone")
def backbone(data: Data, out: Out, recipe: Recipe = "learn",
             backbone: Annotated[BackboneChoice, typer.Option(help="BR-1 to pretrain.")] = BackboneChoice["resnet18"],
             backbone_weights: Weights = None, image_size: ImageSize = 224, epochs: Epochs = None,
             batch_size: BatchSize = 64, optimizer: Optimizer = None, lr: Lr = None, schedule: Schedule = None,
             lr_step: LrStep = None, momentum: Momentum = 0.9, weight_decay: WeightDecay = None,
             grad_clip: GradClip = None, val_data: ValData = None, augment: Augment = None, workers: Workers = None,
             resume: Resume = False, seed: Seed = 0, split: Split = None, val_split: ValSplit = None,
             max_steps: MaxSteps = 0, device: Device = "auto", version: Version = None, val_version: ValVersion = None,
             keep_checkpoints: Keep = 2, cache_dir: CacheDir = None,
             cache_limit: CacheLimit = None, prefetch_bytes: PrefetchBytes = None,
             io_timeout: IoTimeout = DEFAULT_IO_TIMEOUT_S, quiet_: Quiet = False):
    """Pretrain BR-1 end to end on the crops (alpha, dimensions, class); writes RUN_DIR/backbone.pt."""
    _run(0, locals())


@app.command("stage1")
def stage1(data: Data, out: Out, recipe: Recipe = "learn", backbone: Backbone = None,
           backbone_weights: Weights = None, image_size: ImageSize = 224, epochs: Epochs = None,
           batch_size: BatchSize = 64, optimizer: Optimizer = None, lr: Lr = None, schedule: Schedule = None,
           lr_step: LrStep = None, momentum: Momentum = 0.9, weight_decay: WeightDecay = None,
           grad_clip: GradClip = None, dropout: Dropout = None, val_data: ValData = None, cache_features: Cache = None,
           views: Views = 1, standardize_features: Standardize = None, augment: Augment = None, workers: Workers = None,
           resume: Resume = False, seed: Seed = 0, split: Split = None, val_split: ValSplit = None,
           max_steps: MaxSteps = 0, device: Device = "auto",
           br3_input: Annotated[Br3Choice, typer.Option(help="What BR-3 sees: feat+enc (paper) or enc (front box only; an ablation).")] = Br3Choice["feat+enc"],
           init: Annotated[Optional[Path], typer.Option("--init", help="A stage-1 checkpoint to fine-tune (e.g. SAV's, into KITTI's top-view frame); its BR-1, architecture and image size win.")] = None,
           version: Version = None, val_version: ValVersion = None, keep_checkpoints: Keep = 2, cache_dir: CacheDir = None,
           cache_limit: CacheLimit = None, prefetch_bytes: PrefetchBytes = None,
           io_timeout: IoTimeout = DEFAULT_IO_TIMEOUT_S, quiet_: Quiet = False):
    """Stage 1: BR-1 frozen; BR-2 and BR-3 learn the top-view box."""
    _run(1, locals())


@app.command("stage2")
def stage2(data: Data, out: Out,
           init: Annotated[Path, typer.Option("--init", help="The stage-1 checkpoint to start from.")],
           recipe: Recipe = "learn", epochs: Epochs = None, batch_size: BatchSize = 64,
           optimizer: Optimizer = None, lr: Lr = None, schedule: Schedule = None, lr_step: LrStep = None,
           momentum: Momentum = 0.9, weight_decay: WeightDecay = None, grad_clip: GradClip = None,
           dropout: Dropout = None, val_data: ValData = None, cache_features: Cache = None, views: Views = 1,
           augment: Augment = None, workers: Workers = None, resume: Resume = False, seed: Seed = 0, split: Split = None,
           val_split: ValSplit = None, max_steps: MaxSteps = 0, device: Device = "auto",
           br4_input: Annotated[Br4Choice, typer.Option(help="What BR-4 sees (train/model.py, BR4_INPUTS).")] = Br4Choice["feat+top"],
           yaw: Annotated[YawChoice, typer.Option(help="What BR-4's sin/cos regress: rotation_y (paper) or alpha (converted with BR-4's own position).")] = YawChoice["rotation_y"],
           depth_loss_weight: Annotated[float, typer.Option(min=0.0, help="Weight of the depth-aware term (0: off).")] = 0.1,
           version: Version = None, val_version: ValVersion = None, keep_checkpoints: Keep = 2, cache_dir: CacheDir = None,
           cache_limit: CacheLimit = None, prefetch_bytes: PrefetchBytes = None,
           position: Annotated[PositionChoice, typer.Option(help=POSITION_HELP + " Saved for predict/eval.")] = PositionChoice["br4"],
           io_timeout: IoTimeout = DEFAULT_IO_TIMEOUT_S, quiet_: Quiet = False):
    """Stage 2: BR-1..BR-3 frozen (from --init); BR-4 learns the 8 targets. BR-1 and the image size come from --init."""
    _run(2, locals())


def predict_cmd(checkpoint: Annotated[Path, typer.Option("--checkpoint", help="A stage-1 or stage-2 checkpoint (last.pt/best.pt).")],
                data: Annotated[list[str], typer.Option("--data", help="Shard dataset URL to predict on (repeatable).")],
                out: Annotated[Path, typer.Option("--out", file_okay=False, help="Writes predictions.parquet (and kitti/<frame>.txt).")],
                batch_size: BatchSize = 64, workers: Workers = None, split: Split = None,
                version: Annotated[Optional[int], typer.Option("--version", min=0, help="Dataset version to read (default: the current one).")] = None,
                position: Annotated[Optional[PositionChoice], typer.Option(help=POSITION_HELP + " Default: the checkpoint's.")] = None,
                io_timeout: IoTimeout = DEFAULT_IO_TIMEOUT_S, quiet_: Quiet = False):
    """Predict top boxes (and, for stage-2 checkpoints, 3D boxes) for every object in the shards."""
    from monobev_data.train.predict import predict
    from monobev_data.train.provenance import describe

    with fail(), quiet(quiet_):
        summary = predict(checkpoint, data, out, batch_size=batch_size, split=split, version=version,
                          position=position.value if position else None,
                          workers=default_loader_workers() if workers is None else workers, io_timeout=io_timeout)
    for line in describe(summary["datasets"]):
        typer.echo(line)
    typer.echo(f"{summary['objects']} objects in {summary['frames']} frames -> {out}")
