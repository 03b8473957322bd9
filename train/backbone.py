"""BR-1 pretraining ("train backbone"): a ResNet learns from the crops what their appearance determines.

No ImageNet weights can be downloaded on these machines, and a random BR-1 gives features
the heads can only memorise. The synthetic scenes are geometry-exact and a vehicle's front
and back look different, so BR-1 is trained end to end on the crops of any shard datasets
(KITTI and SAV formats, mixed) against the appearance targets below, then frozen for the
paper's two stages like an ImageNet backbone.

The network is a plain torchvision ResNet whose ``fc`` is the appearance head::

    crop (B,3,S,S) --ResNet, global avg pool--> feat (B,D) --fc--> (B, 5 + C)
        [:, 0:2]  sin, cos of the observation angle alpha (rad)
        [:, 2:5]  W, L, H of Eq. 1 ((w-1.5)/1.5, (l-3.5)/3.5, (h-1.5)/1.5)
        [:, 5:]   class logits over APPEARANCE_CLASSES (C = 8)

Targets per sample (:func:`appearance_arrays`, masked where a dataset has no value):
``alpha`` is KITTI's label; for SAV it is radians(yaw) minus the bearing of the bird's-eye
box centre (``geometry.targets.sav_alpha``); W, L, H come from the Eq. 1 target where its
mask holds (KITTI; SAV has no dimensions); the class is KITTI's type (SAV's "Vehicle" is no
KITTI class, so it is masked). Why alpha and not rotation_y: the crop is cut around the
front box and resized, so where the object stands in the frame is not in the crop; what
the crop shows is the object's angle to the viewing ray, alpha.

``RUN_DIR/backbone.pt`` is the state dict of that ResNet (``fc`` included, with 5 + C
outputs): ``--backbone-weights`` loads it into BR-1 with ``strict=True`` and ignores
``fc.*``, exactly as an ImageNet file; ``torchvision.models.resnet18(num_classes=13)``
loads it whole.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import torchvision

from monobev_data.pipeline.format.tensors import model_input
from monobev_data.pipeline.geometry.targets import SAV_TOP_FRAME, sav_alpha

APPEARANCE_CLASSES = ("Car", "Van", "Truck", "Pedestrian", "Person_sitting", "Cyclist", "Tram", "Misc")
N_REGRESSION = 5  # sin alpha, cos alpha, W, L, H
CLASS_LOSS_WEIGHT = 0.2  # cross-entropy is ~2 at the start, the MSE terms ~0.5


def sample_alpha(ann: dict) -> float | None:
    """The observation angle of one sample annotation (radians), or None where undefined."""
    if ann.get("alpha") is not None:
        return float(ann["alpha"])
    if ann.get("top_box_frame") == SAV_TOP_FRAME:
        return sav_alpha(ann.get("yaw_deg"), ann.get("top_box"), ann.get("image_size"))
    return None


def appearance_arrays(ann: dict) -> dict[str, np.ndarray]:
    """``appearance`` (5,) f32 (zeros where unknown), ``appearance_mask`` (5,) bool,
    ``class_index`` () int64 (-1: not one of APPEARANCE_CLASSES)."""
    values = np.zeros(N_REGRESSION, np.float32)
    mask = np.zeros(N_REGRESSION, bool)
    alpha = sample_alpha(ann)
    if alpha is not None and math.isfinite(alpha):
        values[:2], mask[:2] = (math.sin(alpha), math.cos(alpha)), True
    target, tmask = ann.get("target"), ann.get("target_mask")
    if target is not None and tmask is not None:
        for i, j in enumerate(range(3, 6)):
            if tmask[j] and target[j] is not None and math.isfinite(target[j]):
                values[2 + i], mask[2 + i] = target[j], True
    cls = ann.get("class")
    index = APPEARANCE_CLASSES.index(cls) if cls in APPEARANCE_CLASSES else -1
    return {"appearance": values, "appearance_mask": mask, "class_index": np.int64(index)}


def appearance_tensors(ann: dict) -> dict[str, torch.Tensor]:
    return {k: torch.from_numpy(np.asarray(v)) for k, v in appearance_arrays(ann).items()}


def build_backbone_net(name: str) -> nn.Module:
    """torchvision ResNet ``name`` (random init, never downloads) with the appearance head as ``fc``."""
    return getattr(torchvision.models, name)(weights=None, num_classes=N_REGRESSION + len(APPEARANCE_CLASSES))


class BackboneNet(nn.Module):
    """``forward(images (B,3,S,S)) -> {appearance (B,5), logits (B,C)}``; ``resnet`` is BR-1 with its head.
    Images as for ``MonoBEVNet.backbone_features``: uint8 (normalised here) or normalised float."""

    def __init__(self, name: str):
        super().__init__()
        self.resnet = build_backbone_net(name)

    def forward(self, images: torch.Tensor) -> dict[str, torch.Tensor]:
        out = self.resnet(model_input(images))
        return {"appearance": out[:, :N_REGRESSION], "logits": out[:, N_REGRESSION:]}

    def trainable_parameters(self) -> list[nn.Parameter]:
        return list(self.parameters())



def resnet_state(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """A BackboneNet state dict -> the plain torchvision state dict written as ``backbone.pt``."""
    return {k[len("resnet."):]: v for k, v in state.items() if k.startswith("resnet.")}


def backbone_loss_terms(out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """``alpha`` and ``dims`` (masked MSE), ``class`` (cross-entropy over known classes), ``total``."""
    pred, target = out["appearance"], batch["appearance"].to(out["appearance"].dtype)
    mask = batch["appearance_mask"].to(pred.dtype)

    def mse(cols: slice) -> torch.Tensor:
        m = mask[:, cols]
        return ((pred[:, cols] - target[:, cols]) ** 2 * m).sum() / m.sum().clamp(min=1.0)

    idx = batch["class_index"].long()
    known = idx >= 0
    ce = F.cross_entropy(out["logits"][known], idx[known]) if bool(known.any()) else out["logits"].sum() * 0.0
    alpha, dims = mse(slice(0, 2)), mse(slice(2, 5))
    return {"alpha": alpha, "dims": dims, "class": ce, "total": alpha + dims + CLASS_LOSS_WEIGHT * ce}


def backbone_loss(out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor]) -> torch.Tensor:
    """The stage-0 loss, a scalar: see :func:`backbone_loss_terms`."""
    return backbone_loss_terms(out, batch)["total"]
