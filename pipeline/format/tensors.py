"""Shard samples as tensors: the public conversion for trainer authors, and its collate.

``to_tensors(item)`` turns one item of :func:`.stream.open_dataset` (or an image and its
annotation) into fixed-shape, NaN-free tensors; ``collate`` stacks them. Both are what the
project's own trainer uses (with ``normalize=False``, below)::

    ds = open_dataset("out/kitti", transform=to_tensors)
    loader = ds.loader(batch_size=64, num_workers=4)       # collate is the default
    for batch in loader:
        batch["image"]        # (B, 3, 224, 224) float32, ImageNet mean/std normalised
        batch["front_box"]    # (B, 4) float32 in [-1, 1]
        batch["top_box"], batch["top_mask"]          # (B, 4) float32 (zeros where unknown), (B,) bool
        batch["target"], batch["target_mask"]        # (B, 8) float32 (zeros where unknown), (B, 8) bool
        batch["focal"]        # (B,) float32: 2 f_y / image height (0 where unknown)
        batch["key"]          # list of B sample keys

``normalize=False`` keeps the image uint8, (3, H, W) RGB (channels-last strides; call
``.contiguous()`` where a view needs the default layout), and leaves the normalisation to
the device: ``normalize_images(batch["image"].to(device))`` gives exactly the float32 that
``normalize=True`` gives, and the models (``train.model``, ``train.backbone``) do it
themselves on uint8 input. This is how the trainer runs: its DataLoader workers do less
per crop and each batch crosses processes (in freshly allocated shared memory) and onto a
GPU at a quarter of the bytes, while the normalisation is one elementwise pass on the
device. Where the device is the same CPU, that pass costs the main process about what it
saves the workers (README, "Benchmarks").
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import torch
from torch.utils.data import default_collate

# ImageNet statistics of torchvision's ResNet weights (RGB, on [0, 1] pixels).
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


_SCALE = (1.0 / (255.0 * np.array(IMAGENET_STD, np.float32)))[:, None, None]
_OFFSET = (np.array(IMAGENET_MEAN, np.float32) / np.array(IMAGENET_STD, np.float32))[:, None, None]


def image_tensor(image: np.ndarray, normalize: bool = True) -> torch.Tensor:
    """(H,W,3) uint8 RGB -> (3,H,W) float32, ImageNet mean/std normalised (BR-1's input);
    ``normalize=False``: (3,H,W) uint8, for :func:`normalize_images` on the device: a view
    of ``image``'s memory, channels-last strides (:func:`collate` keeps them, so each crop
    is one contiguous copy into the batch, where a CHW copy here would be a second pass).

    Crops in the shards are 224x224; no resizing happens here.
    """
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image_tensor takes an (H, W, 3) uint8 RGB image, got {image.dtype} {image.shape}")
    if not normalize:
        return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)
    # Runs per sample in every loader: cv2's blob does the HWC -> CHW float conversion in one
    # pass (several times torch's permute + float), then one multiply-subtract in place.
    x = cv2.dnn.blobFromImage(np.ascontiguousarray(image))[0]
    x *= _SCALE
    x -= _OFFSET
    return torch.from_numpy(x)


def normalize_images(images: torch.Tensor) -> torch.Tensor:
    """(..., 3, H, W) uint8 RGB on any device -> float32 there, ImageNet mean/std normalised:
    the same numbers as ``image_tensor(image)`` (one float32 multiply, then one subtract)."""
    if images.dtype != torch.uint8 or images.ndim < 3 or images.shape[-3] != 3:
        raise ValueError(f"normalize_images takes (..., 3, H, W) uint8 images, got {images.dtype} {tuple(images.shape)}")
    scale = torch.from_numpy(_SCALE).to(images.device)
    offset = torch.from_numpy(_OFFSET).to(images.device)
    return images.float().mul_(scale).sub_(offset)


def model_input(images: torch.Tensor) -> torch.Tensor:
    """What the models call on their images: uint8 batches are normalised here (on their
    device); float batches are taken as already normalised."""
    return normalize_images(images) if images.dtype == torch.uint8 else images


def annotation_arrays(ann: dict) -> dict[str, np.ndarray]:
    """The model's view of one annotation, as fixed-shape, NaN-free numpy arrays.

    front_box (4,) f32; top_box (4,) f32, zeros where null; top_mask () bool;
    target (8,) f32, zeros where null/non-finite; target_mask (8,) bool, False there too;
    focal () f32, :func:`front_focal` (0 where the sample has no camera matrix).
    """
    front = np.asarray(ann["front_box"], dtype=np.float32)
    top = ann.get("top_box")
    top_mask = top is not None
    top = np.asarray(top, dtype=np.float32) if top_mask else np.zeros(4, np.float32)
    raw = ann.get("target")
    t = np.full(8, np.nan) if raw is None else np.array([math.nan if v is None else v for v in raw], dtype=np.float64)
    m = np.asarray(ann.get("target_mask") or [False] * 8, dtype=bool) & np.isfinite(t)
    if front.shape != (4,) or top.shape != (4,) or t.shape != (8,) or m.shape != (8,):
        raise ValueError(f"sample {ann.get('key')!r}: bad box/target shapes")
    if top_mask and not np.isfinite(top).all():
        top, top_mask = np.zeros(4, np.float32), False
    return {
        "front_box": front,
        "top_box": top,
        "top_mask": np.bool_(top_mask),
        "target": np.where(m, t, 0.0).astype(np.float32),
        "target_mask": m,
        "focal": np.float32(front_focal(ann)),
    }


def front_focal(ann: dict) -> float:
    """The camera's vertical focal length in front-box units, ``2 f_y / image height``: an
    object of height H m at depth z m spans about ``focal H / z`` of the front box's
    [-1, 1] range. 0 where the sample has no P2 (SAV) or no frame size."""
    P, size = ann.get("P2"), ann.get("image_size")
    if not P or not size or len(P) != 12 or not size[1]:
        return 0.0
    f = 2.0 * float(P[5]) / float(size[1])
    return f if math.isfinite(f) and f > 0 else 0.0


def sample_to_tensors(image: np.ndarray, ann: dict, normalize: bool = True) -> dict[str, torch.Tensor]:
    """One decoded (optionally augmented) sample -> the tensors the model and losses use.

    image (3,224,224) f32 normalised (``normalize=False``: uint8, see :func:`image_tensor`);
    front_box (4,); top_box (4,) (zeros where null);
    top_mask () bool; target (8,) (zeros where unlabelled); target_mask (8,) bool; focal ().
    ``collate`` (or ``torch.utils.data.default_collate``) stacks these into a batch.
    """
    out = {k: torch.from_numpy(np.asarray(v)) for k, v in annotation_arrays(ann).items()}
    return {"image": image_tensor(image, normalize), **out}


def to_tensors(item: dict, normalize: bool = True) -> dict:
    """One :func:`.stream.open_dataset` item -> :func:`sample_to_tensors` of its front crop and
    JSON, plus ``key`` and the stream's bookkeeping fields (``__key__`` ...), which
    :func:`collate` keeps as lists. Use it as ``open_dataset(..., transform=to_tensors)``, or
    ``functools.partial(to_tensors, normalize=False)`` for uint8 images."""
    out = sample_to_tensors(item["front"], item["json"], normalize)
    out["key"] = item["__key__"]
    out.update({k: v for k, v in item.items() if k.startswith("__")})
    return out


def stack(tensors: list[torch.Tensor]) -> torch.Tensor:
    """(B, ...) of equal tensors; in a DataLoader worker straight into shared memory (a plain
    torch.stack there is copied into shared memory again when the batch is sent), as torch's
    default_collate does. Items that are all one dense permuted layout (the channels-last
    views of ``image_tensor(..., normalize=False)``) keep it: one contiguous copy per item,
    where a contiguous batch would copy them element by element."""
    e = tensors[0]
    if e.is_contiguous() or not _dense(e) or any(t.shape != e.shape or t.stride() != e.stride() for t in tensors):
        return default_collate(tensors)
    n = e.numel() * len(tensors)
    if torch.utils.data.get_worker_info() is not None:
        out = e.new(e._typed_storage()._new_shared(n, device=e.device))  # what default_collate allocates
    else:
        out = e.new_empty(n)
    return torch.stack(tensors, 0, out=out.as_strided((len(tensors), *e.shape), (e.numel(), *e.stride())))


def _dense(t: torch.Tensor) -> bool:
    """Whether ``t``'s elements fill ``t.numel()`` consecutive slots in some dimension order."""
    order = sorted(range(t.dim()), key=lambda d: -t.stride(d))
    return t.permute(order).is_contiguous()


def collate(items: list[dict]) -> dict:
    """Stack tensors to (B, ...) (:func:`stack`); keep everything else (keys, annotation
    dicts, ints) as lists."""
    return {k: stack([it[k] for it in items]) if isinstance(items[0][k], torch.Tensor)
            else [it[k] for it in items] for k in items[0]}
