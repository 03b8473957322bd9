"""Trainer checkpoints: torch files of tensors and plain data, opened with ``weights_only=True``.

A checkpoint is a dict ``{"format": "monobev-checkpoint", "version", "model" (state dict),
"epoch", "step", "config" (the run's TrainConfig as a dict, with the URL, version and
digest of every dataset read and the top-view frame BR-3 learned in), "best_loss",
"feature_norm" (mean/std tensors or None)}``; ``last.pt`` adds "optimizer", "scheduler" and
"resume" (the versioned resume state of ``trainer.Progress``), ``best.pt`` is weights only. Nothing in it is pickled code, so a stranger's
checkpoint is safe to open.
"""

from __future__ import annotations

import os

import torch

from monobev_data.pipeline.storage.files import atomic_write, check_document

from .model import ModelConfig, MonoBEVNet

CHECKPOINT_FORMAT = "monobev-checkpoint"
CHECKPOINT_VERSION = 1
BODY = ("model", "config", "epoch", "step")  # what every checkpoint holds beside its format tag


def save_checkpoint(payload: dict, path: str | os.PathLike) -> None:
    """Write ``payload`` (with format and version added) atomically: never a torn checkpoint."""
    payload = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, **payload}
    atomic_write(path, write=lambda f: torch.save(payload, f))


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
    ck = check_document(ck, path, format=CHECKPOINT_FORMAT, versions=(CHECKPOINT_VERSION,))
    missing = [k for k in BODY if k not in ck]
    if missing or not isinstance(ck["config"], dict) or not isinstance(ck["model"], dict) \
            or not {"stage", "model"} <= set(ck["config"]):
        what = f"no {', '.join(missing)}" if missing else "a config or weights of the wrong shape"
        raise ValueError(f"{path}: a {CHECKPOINT_FORMAT} file with {what}: not a complete checkpoint "
                         "(a torn or hand-made file? use the run's best.pt or last.pt)")
    return ck


def model_from_checkpoint(ck: dict) -> MonoBEVNet:
    """The MonoBEVNet a checkpoint describes, with its weights."""
    model = MonoBEVNet(ModelConfig.from_saved(ck["config"]["model"]))
    model.load_state_dict(ck["model"])
    return model
