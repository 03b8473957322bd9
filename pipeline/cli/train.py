"""``monobev-data train stage1|stage2`` and ``monobev-data predict``: thin wrappers over
``monobev_data.train.trainer.train`` and ``monobev_data.train.predict.predict``.

The trainer is imported inside each command (torch loads only when a command trains)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from .common import fail

app = typer.Typer(help="Train the paper's model on shards (stage 1: top boxes; stage 2: 3D targets).",
                  no_args_is_help=True, pretty_exceptions_enable=False)

Data = Annotated[list[str], typer.Option("--data", help="Training shard dataset URL (repeatable).")]
Out = Annotated[Path, typer.Option("--out", help="RUN_DIR: checkpoints, metrics, loss curves, feature cache.")]
Epochs = Annotated[Optional[int], typer.Option(help="Epochs (default: the paper's 400 for stage 1, 120 for stage 2).")]
BatchSize = Annotated[int, typer.Option(help="Batch size per rank.")]
Lr = Annotated[float, typer.Option(help="SGD learning rate.")]
LrStep = Annotated[int, typer.Option(help="Epochs between divisions of the lr by 10.")]
Momentum = Annotated[float, typer.Option(help="SGD momentum.")]
Backbone = Annotated[str, typer.Option(help="BR-1: resnet18|resnet34|resnet50|resnet101|resnet152.")]
Weights = Annotated[Optional[Path], typer.Option(help="Local torchvision ResNet state dict (none: random init).")]
ValData = Annotated[Optional[list[str]], typer.Option("--val-data", help="Validation shard dataset URL (repeatable).")]
Cache = Annotated[bool, typer.Option(help="Cache BR-1 features once under RUN_DIR/features and train the heads on them.")]
Views = Annotated[int, typer.Option(help="Cached views per crop (view 0 un-augmented).")]
Standardize = Annotated[bool, typer.Option(help="With --cache-features: standardise features per dimension.")]
Augment = Annotated[bool, typer.Option(help="The paper's augmentation: flip, brightness, contrast, hue/saturation, noise (each p = 0.25).")]
Workers = Annotated[int, typer.Option(help="DataLoader workers per rank.")]
Resume = Annotated[bool, typer.Option("--resume", help="Continue from RUN_DIR/last.pt.")]
Seed = Annotated[int, typer.Option(help="Seed of every random choice.")]
Split = Annotated[Optional[str], typer.Option(help="Manifest split to train on (default: all).")]
ValSplit = Annotated[Optional[str], typer.Option(help="Manifest split of --val-data (default: all).")]
MaxSteps = Annotated[int, typer.Option(help="Stop after this many steps (0: no limit).")]
Device = Annotated[str, typer.Option(help="auto|cpu|cuda.")]


def _run(**kw) -> None:
    from monobev_data.train import distributed, trainer

    with fail():
        try:
            trainer.train(trainer.TrainConfig(**kw))
        finally:
            distributed.shutdown()


@app.command("stage1")
def stage1(data: Data, out: Out, epochs: Epochs = None, batch_size: BatchSize = 64, lr: Lr = 0.01,
           lr_step: LrStep = 100, momentum: Momentum = 0.9, backbone: Backbone = "resnet50",
           backbone_weights: Weights = None, val_data: ValData = None, cache_features: Cache = False,
           views: Views = 1, standardize_features: Standardize = False, augment: Augment = True,
           workers: Workers = 0, resume: Resume = False, seed: Seed = 0, split: Split = None,
           val_split: ValSplit = None, max_steps: MaxSteps = 0, device: Device = "auto",
           br3_input: Annotated[str, typer.Option(help="What BR-3 sees: feat+enc (paper) or enc (front box only, for random-init backbones).")] = "feat+enc",
           dropout: Annotated[float, typer.Option(help="Dropout after each FC layer (paper: 0.25).")] = 0.25,
           grad_clip: Annotated[float, typer.Option(help="Max global gradient norm (0: off).")] = 0.0):
    """Stage 1: BR-1 frozen; BR-2 and BR-3 learn the top-view box."""
    from monobev_data.train.model import ModelConfig

    with fail():
        model = ModelConfig(br3_input=br3_input, dropout=dropout)
    _run(stage=1, model=model, grad_clip=grad_clip, data=data, out=str(out), epochs=epochs, batch_size=batch_size, lr=lr, lr_step=lr_step,
         momentum=momentum, backbone=backbone, backbone_weights=str(backbone_weights) if backbone_weights else None,
         val_data=val_data or [], cache_features=cache_features, views=views,
         standardize_features=standardize_features, augment=augment, workers=workers, resume=resume, seed=seed,
         split=split, val_split=val_split, max_steps=max_steps, device=device)


@app.command("stage2")
def stage2(data: Data, out: Out,
           init: Annotated[Path, typer.Option("--init", help="The stage-1 checkpoint to start from.")],
           epochs: Epochs = None, batch_size: BatchSize = 64, lr: Lr = 0.01, lr_step: LrStep = 100,
           momentum: Momentum = 0.9, val_data: ValData = None, cache_features: Cache = False, views: Views = 1,
           augment: Augment = True, workers: Workers = 0, resume: Resume = False, seed: Seed = 0,
           split: Split = None, val_split: ValSplit = None, max_steps: MaxSteps = 0, device: Device = "auto",
           br4_input: Annotated[str, typer.Option(help="What BR-4 sees (model.BR4_INPUTS).")] = "feat+top",
           depth_loss_weight: Annotated[float, typer.Option(help="Weight of the depth-aware term.")] = 0.1):
    """Stage 2: BR-1..BR-3 frozen (from --init); BR-4 learns the 8 targets. The backbone comes from --init."""
    from monobev_data.train.model import ModelConfig

    with fail():
        model = ModelConfig(br4_input=br4_input, depth_loss_weight=depth_loss_weight)
    _run(stage=2, data=data, out=str(out), init=str(init), epochs=epochs, batch_size=batch_size, lr=lr,
         lr_step=lr_step, momentum=momentum, val_data=val_data or [], cache_features=cache_features, views=views,
         augment=augment, workers=workers, resume=resume, seed=seed, split=split, val_split=val_split,
         max_steps=max_steps, device=device, model=model)


def predict_cmd(checkpoint: Annotated[Path, typer.Option("--checkpoint", help="A trainer checkpoint (last.pt/best.pt).")],
                data: Data,
                out: Annotated[Path, typer.Option("--out", help="Writes predictions.parquet (and kitti/<frame>.txt).")],
                batch_size: BatchSize = 64, workers: Workers = 0, split: Split = None):
    """Predict top boxes (and, for stage-2 checkpoints, 3D boxes) for every object in the shards."""
    from monobev_data.train.predict import predict

    with fail():
        summary = predict(checkpoint, data, out, batch_size=batch_size, workers=workers, split=split)
    typer.echo(f"{summary['objects']} objects in {summary['frames']} frames -> {out}")
