"""Training augmentation (the paper's five, each p = 0.25).

Each of five augmentations fires with p = 0.25: horizontal flip, brightness, contrast,
hue/saturation, additive Gaussian noise. The flip is the only geometric one and it must
change the annotation with the crop (``schemas/README.md``, "Flips"), so it is decided here, once per sample, by
this module's own RNG, and applied to the image (``cv2.flip``) and to the annotation
(``pipeline.targets`` helpers) together. Brightness, contrast and hue/saturation run in
an ``A.Compose`` with its own seed, the noise last, from a third stream; none touches the
annotation.

Cost: this runs once per sample in every DataLoader worker, beside a 224x224 JPEG decode,
so the noise is ``cv2.randn`` rather than albumentations' ``GaussNoise`` (numpy normals)
and the flip ``cv2.flip`` rather than ``np.fliplr`` plus a copy: the same pixels, a
fraction of the time (docs/benchmarks.md, "Behind the code").

Seeding: ``make_augment(seed)`` is deterministic for a given seed and call order. Give
every DataLoader worker (and every DDP rank, and every cached view) its own seed, e.g.
``augment.reseed(base_seed + 1000 * rank + worker_id)`` in ``worker_init_fn``; a
forked copy of one seeded augment would otherwise repeat the same sequence in every worker.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import albumentations as A
import cv2
import numpy as np

from monobev_data.pipeline.geometry.targets import flip_angle, flip_box, flip_box_px, flip_target, flip_yaw_deg

@dataclass
class AugmentConfig:
    """Probabilities and strengths. ``make_augment(seed, p)`` sets every probability to p."""

    p_flip: float = 0.25  # horizontal flip of crop and annotation
    p_brightness: float = 0.25
    p_contrast: float = 0.25
    p_hue_saturation: float = 0.25
    p_noise: float = 0.25
    brightness_limit: float = 0.2  # +- fraction of the max value (albumentations' default)
    contrast_limit: float = 0.2  # +- contrast factor
    hue_shift_limit: int = 20  # +- OpenCV hue units (0..180 scale)
    sat_shift_limit: int = 30  # +- saturation units (0..255)
    noise_std_range: tuple[float, float] = (0.02, 0.08)  # std as a fraction of 255

    def __post_init__(self):
        # the flip and the noise are drawn here, not by albumentations, which checks the rest
        for name in ("p_flip", "p_brightness", "p_contrast", "p_hue_saturation", "p_noise"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be a probability in [0, 1], got {getattr(self, name)!r}")
        lo, hi = self.noise_std_range
        if not 0.0 <= lo <= hi <= 1.0:
            raise ValueError(f"noise_std_range must be (low, high) with 0 <= low <= high <= 1 (fractions of 255), "
                             f"got {self.noise_std_range!r}")

    @classmethod
    def uniform(cls, p: float) -> AugmentConfig:
        return cls(p_flip=p, p_brightness=p, p_contrast=p, p_hue_saturation=p, p_noise=p)


_ATOMS = (str, int, float, bool, type(None))


def copy_annotation(value):
    """A deep copy of a JSON-shaped annotation (dicts, lists, scalars), several times faster
    than ``copy.deepcopy`` on a sample dict (it runs per sample in every worker);
    anything else inside is deep-copied by ``copy.deepcopy``."""
    t = type(value)
    if t is dict:
        return {k: copy_annotation(v) for k, v in value.items()}
    if t is list:
        return [v if type(v) in _ATOMS else copy_annotation(v) for v in value]
    return value if t in _ATOMS else copy.deepcopy(value)


def hflip_annotation(ann: dict) -> dict:
    """The annotation of the horizontally flipped crop (a new dict; ``ann`` is untouched).

    Normalised boxes mirror about 0 with corners swapped (``flip_box``); the target's X and
    cos change sign (``flip_target``); rotation_y and alpha become pi - angle, wrapped, SAV's yaw_deg 180 - yaw;
    location x is negated (it is the X of the target); pixel boxes mirror in the frame's
    width. Null fields stay null; fields with no left-right meaning are kept.
    """
    out = copy_annotation(ann)
    out["front_box"] = flip_box(ann["front_box"])
    if ann.get("top_box") is not None:
        out["top_box"] = flip_box(ann["top_box"])
    if ann.get("target") is not None:
        t = flip_target(ann["target"])  # None entries come back as NaN; keep them None
        out["target"] = [None if v is None else float(f) for v, f in zip(ann["target"], t)]
    for name in ("rotation_y", "alpha"):
        if ann.get(name) is not None:
            out[name] = flip_angle(ann[name])
    if ann.get("yaw_deg") is not None:
        out["yaw_deg"] = flip_yaw_deg(ann["yaw_deg"])
    if ann.get("location") is not None:
        x, y, z = ann["location"]
        out["location"] = [-x, y, z]
    if ann.get("image_size") is not None:
        width = ann["image_size"][0]
        for name in ("front_box_px", "crop_window"):
            if ann.get(name) is not None:
                out[name] = [type(v)(f) for v, f in zip(ann[name], flip_box_px(ann[name], width))]
    return out


def hflip_sample(image: np.ndarray, ann: dict) -> tuple[np.ndarray, dict]:
    """Flip an (H,W,3) crop and its annotation together; inputs are not mutated."""
    return cv2.flip(image, 1), hflip_annotation(ann)


def add_gaussian_noise(image: np.ndarray, sigma: float, seed: int) -> np.ndarray:
    """``image`` (H,W,3) uint8 + per-pixel, per-channel N(0, sigma^2) noise (sigma in pixel
    values), rounded and saturated to uint8; a new array, the same for the same ``seed``.

    Seeds OpenCV's RNG of the calling thread (``cv2.setRNGSeed``), which is what makes the
    draw reproducible; code that relies on that RNG's state should not share the thread."""
    if not 0.0 <= sigma < float("inf"):
        raise ValueError(f"noise sigma must be a finite value >= 0 (pixel values), got {sigma!r}")
    noise = np.empty(image.shape, np.float32)
    cv2.setRNGSeed(seed)
    cv2.randn(noise, (0.0,) * 3, (float(sigma),) * 3)  # one stddev per channel: a scalar is channel 0's only
    return cv2.add(image, noise, dtype=cv2.CV_8U)


class Augment:
    """``augment(image (H,W,3) uint8 RGB, ann) -> (image, ann)``, new objects every call."""

    def __init__(self, seed: int | None, config: AugmentConfig | None = None):
        self.config = config or AugmentConfig()
        self.reseed(seed)

    def reseed(self, seed: int | None) -> None:
        """Restart the flip, photometric and noise streams from ``seed`` (None: fresh OS entropy)."""
        c = self.config
        flip_ss, photo_ss, noise_ss = np.random.SeedSequence(seed).spawn(3)  # the first two as spawn(2)'s
        self._rng = np.random.default_rng(flip_ss)
        self._noise_rng = np.random.default_rng(noise_ss)
        self._photometric = A.Compose([
            A.RandomBrightnessContrast(brightness_limit=c.brightness_limit, contrast_limit=0.0, p=c.p_brightness),
            A.RandomBrightnessContrast(brightness_limit=0.0, contrast_limit=c.contrast_limit, p=c.p_contrast),
            A.HueSaturationValue(hue_shift_limit=c.hue_shift_limit, sat_shift_limit=c.sat_shift_limit,
                                 val_shift_limit=0, p=c.p_hue_saturation),
        ], seed=int(photo_ss.generate_state(1)[0]))

    def __call__(self, image: np.ndarray, ann: dict) -> tuple[np.ndarray, dict]:
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f"expected an (H,W,3) uint8 RGB image, got {image.shape} {image.dtype}")
        # draw the flip first and always, so the stream does not depend on p
        flip = self._rng.random() < self.config.p_flip
        if flip:
            image, ann = hflip_sample(image, ann)
        else:
            ann = copy_annotation(ann)
        image = self._photometric(image=image)["image"]
        # all three drawn always, for the same reason
        r = self._noise_rng
        fire, std, seed = r.random() < self.config.p_noise, r.uniform(*self.config.noise_std_range), int(r.integers(1 << 31))
        if fire:
            image = add_gaussian_noise(image, std * 255.0, seed)
        return image, ann


def make_augment(seed: int | None, p: float = 0.25, config: AugmentConfig | None = None) -> Augment:
    """The paper's augmentation, every transform with probability ``p`` (or ``config``)."""
    return Augment(seed, config if config is not None else AugmentConfig.uniform(p))
