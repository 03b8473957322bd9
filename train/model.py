"""The paper's four-branch model and its two stage losses.

    image (B,3,S,S)     --BR-1 ResNet, no FC, global avg pool--> feat (B,D)   D = 2048 (resnet50), 512 (resnet18/34)
    front_box (B,4)     --BR-2 4 FC---------------------------> enc  (B,256)
    concat(feat, enc)   --BR-3 8 FC, tanh---------------------> top  (B,4)    bird's-eye box u1 v1 u2 v2 in [-1,1]
    br4_input(...)      --BR-4 8 FC, tanh---------------------> target (B,8)  X Y Z W L H sin cos (Eq. 1)

Every FC layer but a head's output layer is followed by ReLU then Dropout(0.25).

Training is staged (``MonoBEVNet.freeze``): stage 1 trains BR-2 and BR-3 on the top box
(SAV, then KITTI) with BR-1 frozen; stage 2 trains BR-4 on the 8 targets (KITTI) with
BR-1..BR-3 frozen. A frozen BR-1 never changes, so its features can be cached once
(``train/features.py``) and the heads run from them: ``model(front_box=..., features=...)``.

The batch contract of the losses (what ``pipeline.format.tensors.sample_to_tensors`` and the feature cache
give, collated): ``front_box`` (B,4) float, ``top_box`` (B,4) float (zeros where absent),
``top_mask`` (B,) bool, ``target`` (B,8) float (zeros where absent), ``target_mask`` (B,8) bool,
and where ``depth_form`` is not linear ``focal`` (B,) float (``tensors.front_focal``, 0 where unknown).
"""

from __future__ import annotations

import math
import os

import torch
import torch.nn as nn
import torchvision

from monobev_data.pipeline.format.tensors import model_input
from monobev_data.pipeline.geometry.targets import NORMALIZATION

# The config and its choices live in config.py (no torch there); imported from here too.
from .config import BACKBONES, BR3_INPUTS, BR4_INPUTS, DEPTH_FORMS, POSITIONS, YAW_TARGETS, ModelConfig  # noqa: F401

RANDOM_INIT_WARNING = (
    "WARNING: BR-1 (the ResNet backbone) is RANDOMLY INITIALISED. No local ImageNet weights "
    "file was given, and nothing is downloaded on these machines. The paper's results need "
    "ImageNet weights: pass a torchvision ResNet state dict saved with torch.save(model.state_dict(), path). "
    "Results of this run say nothing about the paper's method."
)


def mlp(in_dim: int, hidden: int, out_dim: int, layers: int, dropout: float, tanh: bool) -> nn.Sequential:
    """``layers`` FC layers in -> hidden ... -> out. ReLU + Dropout after all but the last;
    the last is followed by tanh when ``tanh`` (a head), else by ReLU + Dropout too (an encoder).
    """
    dims = [in_dim] + [hidden] * (layers - 1) + [out_dim]
    mods: list[nn.Module] = []
    for i in range(layers):
        lin = nn.Linear(dims[i], dims[i + 1])
        last = i == layers - 1
        if last and tanh:
            # small output weights (pre-activation ~0.1 x input rms) keep tanh in its
            # linear range at the start of training
            nn.init.normal_(lin.weight, std=0.1 / dims[i] ** 0.5)
            nn.init.zeros_(lin.bias)
            mods += [lin, nn.Tanh()]
        else:
            # He init: PyTorch's default shrinks the signal ~x0.6 per ReLU layer, which
            # starves an 8-layer head of gradient under plain SGD
            nn.init.kaiming_normal_(lin.weight, nonlinearity="relu")
            nn.init.zeros_(lin.bias)
            mods += [lin, nn.ReLU(inplace=True), nn.Dropout(dropout)]
    return nn.Sequential(*mods)


def build_backbone(name: str) -> nn.Module:
    """torchvision ResNet ``name``, random init (weights=None: never downloads), FC removed.

    ``module(images (B,3,H,W)) -> (B,D)``: torchvision's forward already global-average-pools
    and flattens before ``fc``, so an Identity ``fc`` leaves the pooled feature.
    """
    net = getattr(torchvision.models, name)(weights=None)
    net.fc = nn.Identity()
    return net


class MonoBEVNet(nn.Module):
    """BR-1..BR-4. ``forward`` returns ``dict(top=(B,4), target=(B,8))``, both in [-1, 1]."""

    def __init__(self, config: ModelConfig | None = None):
        super().__init__()
        self.config = c = config or ModelConfig()
        self.br4_parts = BR4_INPUTS[c.br4_input]
        self.backbone = build_backbone(c.backbone)  # BR-1
        self.box_encoder = mlp(4, c.box_hidden, c.box_hidden, c.box_layers, c.dropout, tanh=False)  # BR-2
        self.br3_parts = BR3_INPUTS[c.br3_input]
        self.top_head = mlp(c.br3_in_dim, c.top_hidden, 4, c.top_layers, c.dropout, tanh=True)  # BR-3
        self.target_head = mlp(c.br4_in_dim, c.target_hidden, 8, c.target_layers, c.dropout, tanh=True)  # BR-4
        self.stage: int = 0
        self._frozen: tuple[nn.Module, ...] = ()

    @property
    def branches(self) -> dict[str, nn.Module]:
        """The four branches by their paper names."""
        return {"BR-1": self.backbone, "BR-2": self.box_encoder, "BR-3": self.top_head, "BR-4": self.target_head}

    def backbone_features(self, images: torch.Tensor) -> torch.Tensor:
        """images (B,3,H,W) uint8 RGB, normalised here, or float already ImageNet-normalised
        (``pipeline.format.tensors.image_tensor``) -> (B,D)."""
        return self.backbone(model_input(images))

    def forward(self, images: torch.Tensor | None = None, front_box: torch.Tensor | None = None,
                features: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Give exactly one of ``images`` (B,3,H,W) or cached ``features`` (B,D), and
        ``front_box`` (B,4) in [-1, 1]. Returns ``top`` (B,4) and ``target`` (B,8).

        Where BR-3 does not read BR-1 (``br3_input`` ``enc``), ``front_box`` alone (or with
        features of width 0, a cache that holds none) gives ``top`` only: stage 1's loss,
        without a BR-1 forward.
        """
        if front_box is None:
            raise ValueError("front_box (B,4) is required")
        no_features = features is None or features.shape[-1] == 0
        if images is None and no_features and "feat" not in self.br3_parts:
            front_box = front_box.to(next(self.box_encoder.parameters()).dtype)
            return {"top": self.top_head(self.box_encoder(front_box))}
        if (images is None) == (features is None):
            raise ValueError("give exactly one of images or features")
        feat = self.backbone_features(images) if features is None else features
        if feat.shape[-1] != self.config.feature_dim:
            raise ValueError(f"features have width {feat.shape[-1]}, {self.config.backbone} gives {self.config.feature_dim}")
        front_box = front_box.to(feat.dtype)
        enc = self.box_encoder(front_box)
        parts = {"feat": feat, "enc": enc, "box": front_box}
        top = parts["top"] = self.top_head(torch.cat([parts[p] for p in self.br3_parts], dim=1))
        target = self.target_head(torch.cat([parts[p] for p in self.br4_parts], dim=1))
        return {"top": top, "target": target}

    def freeze(self, stage: int) -> MonoBEVNet:
        """Set which branches train.

        stage 1: BR-1 frozen (and kept in eval mode: BatchNorm statistics stay fixed),
                 BR-2 and BR-3 train; BR-4 is frozen too, as it has no stage-1 loss
                 (DDP also rejects parameters that never receive a gradient).
        stage 2: BR-1..BR-3 frozen and in eval mode (no dropout), BR-4 trains.
        stage 0: everything trains (end-to-end fine-tuning; not the paper's recipe).
        Frozen branches stay in eval mode through later ``train()`` calls.
        """
        frozen = {0: (), 1: ("BR-1", "BR-4"), 2: ("BR-1", "BR-2", "BR-3")}
        if stage not in frozen:
            raise ValueError(f"stage must be 0, 1 or 2, got {stage}")
        self.stage = stage
        self._frozen = tuple(self.branches[b] for b in frozen[stage])
        for name, branch in self.branches.items():
            for p in branch.parameters():
                p.requires_grad_(name not in frozen[stage])
        return self.train(self.training)

    def train(self, mode: bool = True) -> MonoBEVNet:
        super().train(mode)
        for branch in self._frozen:
            branch.eval()
        return self

    def trainable_parameters(self) -> list[nn.Parameter]:
        """Parameters with requires_grad, for the optimiser (after ``freeze``)."""
        return [p for p in self.parameters() if p.requires_grad]


# Residual blocks per layer of each depth, and whether they are bottlenecks (conv3 present).
_RESNET_LAYOUT = {(2, 2, 2, 2, False): "resnet18", (3, 4, 6, 3, False): "resnet34", (3, 4, 6, 3, True): "resnet50",
                  (3, 4, 23, 3, True): "resnet101", (3, 8, 36, 3, True): "resnet152"}


def _read_state(path: str) -> dict[str, torch.Tensor]:
    if not os.path.isfile(path):
        raise FileNotFoundError(f"backbone weights file not found: {path}")
    try:
        state = torch.load(path, weights_only=True, map_location="cpu")
    except Exception as e:  # corrupt file, or a pickle of something other than tensors
        raise ValueError(f"{path}: not a weights-only torch state dict ({type(e).__name__}: {e})") from e
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError(f"{path}: expected a state dict (name -> tensor), got {type(state).__name__}")
    return state


def backbone_of_file(path: str | os.PathLike) -> str:
    """The ResNet depth (a key of BACKBONES) whose state dict the file ``path`` holds."""
    path = os.fspath(path)
    state = _read_state(path)
    blocks = tuple(len({k.split(".")[1] for k in state if k.startswith(f"layer{i}.")}) for i in range(1, 5))
    name = _RESNET_LAYOUT.get((*blocks, "layer1.0.conv3.weight" in state))
    if name is None:
        raise ValueError(f"{path}: not a torchvision ResNet state dict (blocks per layer {blocks}); give --backbone")
    return name


def load_backbone_weights(model: nn.Module, path: str | os.PathLike) -> None:
    """Load a torchvision ResNet state dict from the local file ``path`` into BR-1.

    ``model`` is a ``MonoBEVNet`` (its ``backbone`` is filled) or a bare backbone. The file is
    what ``torch.save(torchvision.models.resnet50().state_dict(), path)`` writes; it is
    opened with ``weights_only=True`` (no pickle code runs). ``fc.*`` keys are ignored.
    Raises FileNotFoundError if absent, ValueError naming the file for anything else wrong.
    """
    path = os.fspath(path)
    backbone = getattr(model, "backbone", model)
    state = {k: v for k, v in _read_state(path).items() if not k.startswith("fc.")}
    own = backbone.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    if missing or unexpected:
        raise ValueError(
            f"{path}: does not match the {type(backbone).__name__} backbone: "
            f"{len(missing)} missing keys {missing[:5]}, {len(unexpected)} unexpected keys {unexpected[:5]} "
            "(is it a state dict of the same ResNet depth?)")
    bad = [f"{k} {tuple(state[k].shape)} vs {tuple(v.shape)}" for k, v in own.items() if state[k].shape != v.shape]
    if bad:
        raise ValueError(f"{path}: shape mismatch for {len(bad)} tensors, e.g. {bad[:3]}")
    backbone.load_state_dict(state, strict=True)


# --- losses -------------------------------------------------------------------------


def _masked_mse(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of (pred - target)^2 over the entries where mask is True; 0 (with a graph) if none."""
    mask = mask.to(pred.dtype)
    se = (pred - target.to(pred.dtype)) ** 2 * mask
    return se.sum() / mask.sum().clamp(min=1.0)


def stage1_loss(out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor]) -> torch.Tensor:
    """MSE of BR-3's top box (B,4) against ``batch['top_box']`` over samples with ``top_mask``.

    Mean over the 4 coordinates of every masked sample; a scalar.
    """
    mask = batch["top_mask"].reshape(-1, 1).expand_as(out["top"])
    return _masked_mse(out["top"], batch["top_box"], mask)


def bev_implied_xz(top: torch.Tensor) -> torch.Tensor:
    """(B,4) KITTI top box (u1, v1, u2, v2) -> (B,2) the (X, Z) of Eq. 1 it implies.

    The box centre (u_c, v_c) is the footprint centre (a rectangle's axis-aligned extent
    shares its centre), and u = x/40, v = 1 - z/50 give x = 40 u_c, z = 50 (1 - v_c),
    so X = x/40 = u_c and Z = (z - 50)/50 = -v_c.
    """
    u_c = (top[:, 0] + top[:, 2]) / 2
    v_c = (top[:, 1] + top[:, 3]) / 2
    return torch.stack([u_c, -v_c], dim=1)


def _xz_metres(target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(x, z) in metres of (B,8) Eq. 1 targets: x = 40 X, z = 50 Z + 50 (``NORMALIZATION``)."""
    nx, nz = NORMALIZATION["X"], NORMALIZATION["Z"]
    return nx["scale"] * target[:, 0] + nx["offset"], nz["scale"] * target[:, 2] + nz["offset"]


def _with_angle(target: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    out = target.clone()
    out[:, 6], out[:, 7] = torch.sin(angle), torch.cos(angle)
    return out


def yaw_to_alpha(target: torch.Tensor) -> torch.Tensor:
    """(B,8) targets with sin/cos of rotation_y -> sin/cos of alpha = rotation_y - atan2(x, z)."""
    x, z = _xz_metres(target)
    return _with_angle(target, torch.atan2(target[:, 6], target[:, 7]) - torch.atan2(x, z))


def alpha_to_yaw(target: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`yaw_to_alpha`, with the (predicted) X and Z of the same rows."""
    x, z = _xz_metres(target)
    return _with_angle(target, torch.atan2(target[:, 6], target[:, 7]) + torch.atan2(x, z))


# depth_form "log": Z' = (ln z - ln 20) / ln 5 puts z in [4, 100] m at [-1, 1]
LOG_DEPTH_CENTRE, LOG_DEPTH_SCALE = math.log(20.0), math.log(5.0)
# depth_form "box_height": Z' = ln(z h / (f H)) / 0.5; the correction is within +-0.5 for
# whole objects, larger for those cut by the image's top or bottom edge
BOX_HEIGHT_SCALE = 0.5
_MIN_SPAN = 1e-4  # front-box units: a degenerate box or size yields no finite depth


def _pinhole_depth(front_box: torch.Tensor, focal: torch.Tensor, height_eq1: torch.Tensor) -> torch.Tensor:
    """(B,) f H / h in metres: the depth at which an upright object of height H m (Eq. 1's H
    column) spans the front box's height h (front-box units, focal ``tensors.front_focal``)."""
    h = (front_box[:, 3] - front_box[:, 1]).to(height_eq1.dtype).clamp(min=_MIN_SPAN)
    nh = NORMALIZATION["H"]
    height = (nh["scale"] * height_eq1 + nh["offset"]).clamp(min=_MIN_SPAN)
    return focal.to(height_eq1.dtype) * height / h


def _check_form(form: str, focal) -> None:
    if form not in DEPTH_FORMS:
        raise ValueError(f"depth form {form!r} is not one of {', '.join(DEPTH_FORMS)}")
    if form == "box_height" and focal is None:
        raise ValueError("depth form box_height needs the batch's focal lengths (batch['focal'])")


def encode_depth(target: torch.Tensor, front_box: torch.Tensor, focal: torch.Tensor | None,
                 form: str) -> tuple[torch.Tensor, torch.Tensor]:
    """(B,8) Eq. 1 targets -> (targets with column Z in ``form``, (B,) bool: Z is defined).

    linear: unchanged. log: (ln z - ln 20) / ln 5. box_height: ln(z / (f H / h)) / 0.5 with the
    target's own H (BR-4 learns the correction to the pinhole depth; :func:`decode_depth`
    applies it to BR-4's H). Not defined where z <= 0, or (box_height) without a focal length.
    """
    _check_form(form, focal)
    ok = torch.ones(len(target), dtype=torch.bool, device=target.device)
    if form == "linear":
        return target, ok
    nz = NORMALIZATION["Z"]
    z = nz["scale"] * target[:, 2] + nz["offset"]
    ok &= z > 0
    z = z.clamp(min=_MIN_SPAN)
    if form == "log":
        col = (torch.log(z) - LOG_DEPTH_CENTRE) / LOG_DEPTH_SCALE
    else:
        ok &= (focal > 0) & (front_box[:, 3] - front_box[:, 1] > _MIN_SPAN)
        col = torch.log(z / _pinhole_depth(front_box, focal.clamp(min=_MIN_SPAN), target[:, 5])) / BOX_HEIGHT_SCALE
    out = target.clone()
    out[:, 2] = torch.where(ok, col, torch.zeros_like(col))
    return out, ok


def decode_depth(target: torch.Tensor, front_box: torch.Tensor, focal: torch.Tensor | None,
                 form: str) -> torch.Tensor:
    """Inverse of :func:`encode_depth` on BR-4's outputs: (B,8) with Z in ``form`` -> Eq. 1.

    box_height uses the row's own (predicted) H; a row without a focal length gets Z NaN (it
    has no metric depth). Differentiable (the depth-aware term of the loss goes through it)."""
    _check_form(form, focal)
    if form == "linear":
        return target
    if form == "log":
        z = torch.exp(target[:, 2] * LOG_DEPTH_SCALE + LOG_DEPTH_CENTRE)
    else:
        z = _pinhole_depth(front_box, focal, target[:, 5]) * torch.exp(target[:, 2] * BOX_HEIGHT_SCALE)
        z = torch.where(focal > 0, z, torch.full_like(z, math.nan))
    nz = NORMALIZATION["Z"]
    out = target.clone()
    out[:, 2] = (z - nz["offset"]) / nz["scale"]
    return out


def stage2_loss_terms(out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor],
                      config: ModelConfig) -> dict[str, torch.Tensor]:
    """The parts of :func:`stage2_loss`, for logging: ``mse``, ``depth``, ``total`` (scalars).

    mse   = masked MSE of BR-4's 8 targets over the entries of ``target_mask`` (with
            ``config.yaw == "alpha"``, sin/cos of alpha, :func:`yaw_to_alpha`; with another
            ``config.depth_form`` than linear, Z in that form, :func:`encode_depth`).
    depth = mean over samples with X and Z labelled (KITTI: the only top-box frame that is
            metric) of (X_hat - u_c)^2 + (Z_hat + v_c)^2 (Eq. 1's X and Z: BR-4's Z decoded by
            :func:`decode_depth`, its H detached there), where (u_c, v_c) is the centre of
            BR-3's *estimated* top box (``bev_implied_xz``), detached: it pulls BR-4 toward
            the bird's-eye estimate, never BR-3 toward BR-4.
    total = mse + config.depth_loss_weight * depth.
    """
    target, mask = batch["target"], batch["target_mask"]
    if config.yaw == "alpha":  # alpha needs the object's x and z: mask sin/cos where they are unknown
        target = yaw_to_alpha(target.to(out["target"].dtype))
        mask = mask.clone()
        mask[:, 6:] &= mask[:, [0, 2]].all(dim=1, keepdim=True)
    pred = out["target"]
    if config.depth_form != "linear":
        target, ok = encode_depth(target.to(pred.dtype), batch["front_box"], batch.get("focal"), config.depth_form)
        mask = mask.clone()
        mask[:, 2] &= ok
        if config.depth_form == "box_height":  # f H / h needs the label's H
            mask[:, 2] &= mask[:, 5]
    mse = _masked_mse(pred, target, mask)
    if config.depth_form != "linear":  # the depth term in metres' terms, moving Z, not H
        pred = decode_depth(torch.cat([pred[:, :5], pred[:, 5:6].detach(), pred[:, 6:]], dim=1),
                            batch["front_box"], batch.get("focal"), config.depth_form)
    xz_hat = pred[:, [0, 2]]
    xz_bev = bev_implied_xz(out["top"].detach())
    has_xz = batch["target_mask"][:, [0, 2]].all(dim=1, keepdim=True).expand_as(xz_hat)
    if config.depth_form != "linear":  # a row without a metric depth (no focal length) has none to pull
        has_xz = has_xz & torch.isfinite(xz_hat)
        xz_hat = torch.where(has_xz, xz_hat, torch.zeros_like(xz_hat))
    depth = _masked_mse(xz_hat, xz_bev, has_xz) * 2  # x2: a sum over X and Z, mean over samples
    total = mse + config.depth_loss_weight * depth if config.depth_loss_weight > 0 else mse
    return {"mse": mse, "depth": depth, "total": total}


def stage2_loss(out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor], config: ModelConfig) -> torch.Tensor:
    """Stage-2 loss, a scalar: masked 8-target MSE + ``depth_loss_weight`` x the depth-aware
    term (see :func:`stage2_loss_terms` for the formula)."""
    return stage2_loss_terms(out, batch, config)["total"]
