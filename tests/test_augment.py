"""Augmentation: the flip keeps crop and annotation consistent; seeds make it reproducible."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from monobev_data.pipeline.geometry.targets import encode_target, wrap_angle
from monobev_data.pipeline.format.tensors import IMAGENET_MEAN, IMAGENET_STD, sample_to_tensors
from monobev_data.pipeline.format.tensors import collate, model_input, normalize_images
from monobev_data.pipeline.format.tensors import image_tensor as to_tensor
from monobev_data.train.augment import AugmentConfig, add_gaussian_noise, hflip_annotation, hflip_sample, make_augment

RED, BLUE = (255, 0, 0), (0, 0, 255)
FLIP_ONLY = AugmentConfig(p_flip=1.0, p_brightness=0, p_contrast=0, p_hue_saturation=0, p_noise=0)


def _crop(size: int = 32) -> np.ndarray:
    img = np.zeros((size, size, 3), np.uint8)
    img[:, : size // 2] = RED
    img[:, size // 2:] = BLUE
    return img


def _ann(rotation_y: float = 0.7) -> dict:
    location, hwl = [4.0, 1.6, 20.0], [1.5, 1.6, 3.9]
    return {
        "key": "kitti_000001_000", "dataset": "kitti", "class": "Car", "image_size": [1242, 375],
        "front_box_px": [700.0, 150.0, 900.0, 250.0], "crop_window": [700, 150, 900, 250],
        "front_box": [0.127, -0.2, 0.449, 0.333], "top_box": [0.05, 0.55, 0.15, 0.65],
        "top_box_frame": "kitti_bev_80x100m", "location": location, "dimensions_hwl": hwl,
        "rotation_y": rotation_y, "alpha": wrap_angle(rotation_y - math.atan2(4.0, 20.0)),
        "target": [float(v) for v in encode_target(location, hwl, rotation_y)], "target_mask": [True] * 8,
    }


def _same_angle(a: float, b: float) -> bool:
    return abs(wrap_angle(a - b)) < 1e-9


def test_forced_flip_keeps_crop_and_annotation_consistent():
    img, ann = _crop(), _ann()
    before_img, before_ann = img.copy(), copy.deepcopy(ann)
    out_img, out = make_augment(seed=0, config=FLIP_ONLY)(img, ann)
    # the crop: left half now blue, right half red
    assert (out_img[:, :16] == BLUE).all() and (out_img[:, 16:] == RED).all()
    # the annotation, by SPEC 3
    assert out["front_box"] == pytest.approx([-0.449, -0.2, -0.127, 0.333])
    assert out["top_box"] == pytest.approx([-0.15, 0.55, -0.05, 0.65])
    t0, t1 = np.array(ann["target"]), np.array(out["target"])
    assert t1[0] == pytest.approx(-t0[0]) and t1[7] == pytest.approx(-t0[7])  # X and cos negated
    assert t1[6] == pytest.approx(t0[6])  # sin kept
    np.testing.assert_allclose(t1[1:6], t0[1:6])
    assert _same_angle(out["rotation_y"], math.pi - ann["rotation_y"])
    assert -math.pi <= out["rotation_y"] < math.pi
    assert _same_angle(out["alpha"], math.pi - ann["alpha"])
    assert out["location"] == [-4.0, 1.6, 20.0]
    assert out["front_box_px"] == pytest.approx([342.0, 150.0, 542.0, 250.0])
    assert out["crop_window"] == [342, 150, 542, 250]
    # the flipped target is the target of the flipped 3D box
    np.testing.assert_allclose(t1, encode_target(out["location"], out["dimensions_hwl"], out["rotation_y"]), atol=1e-12)
    # inputs untouched
    assert (img == before_img).all() and ann == before_ann


def test_flip_with_photometric_still_mirrors():
    out_img, out = make_augment(seed=5, p=1.0)(_crop(), _ann())
    left, right = out_img[:, :16].reshape(-1, 3).mean(0), out_img[:, 16:].reshape(-1, 3).mean(0)
    assert left[2] > left[0] and right[0] > right[2]
    assert out["front_box"] == pytest.approx([-0.449, -0.2, -0.127, 0.333])


def test_null_fields_survive_flip():
    ann = {"key": "sav_x_0000001", "dataset": "sav", "front_box": [-0.5, -0.5, 0.0, 0.0], "top_box": None,
           "target": [0.0] * 8, "target_mask": [False] * 8, "rotation_y": None, "alpha": None, "location": None}
    out = hflip_annotation(ann)
    assert out["top_box"] is None and out["rotation_y"] is None and out["alpha"] is None
    assert out["front_box"] == [0.0, -0.5, 0.5, 0.0]


finite = st.floats(-2, 2, allow_nan=False)
angle = st.floats(-math.pi, math.pi, allow_nan=False, exclude_max=True)


@settings(max_examples=200, deadline=None)
@given(box=st.lists(finite, min_size=4, max_size=4), top=st.none() | st.lists(finite, min_size=4, max_size=4),
       target=st.lists(st.none() | finite, min_size=8, max_size=8), ry=st.none() | angle, alpha=st.none() | angle,
       loc=st.none() | st.lists(st.floats(-80, 80, allow_nan=False), min_size=3, max_size=3),
       width=st.integers(100, 2000))
def test_flip_twice_is_identity(box, top, target, ry, alpha, loc, width):
    ann = {"front_box": box, "top_box": top, "target": target, "rotation_y": ry, "alpha": alpha, "location": loc,
           "image_size": [width, 375], "front_box_px": [10.5, 20.0, 50.25, 90.0], "crop_window": [10, 20, 51, 90],
           "class": "Car"}
    back = hflip_annotation(hflip_annotation(ann))
    assert back.keys() == ann.keys()
    assert back["front_box"] == pytest.approx(box)
    assert back["top_box"] is None if top is None else back["top_box"] == pytest.approx(top)
    assert [v is None for v in back["target"]] == [v is None for v in target]
    assert [v for v in back["target"] if v is not None] == pytest.approx([v for v in target if v is not None])
    for name in ("rotation_y", "alpha"):
        assert (back[name] is None) if ann[name] is None else _same_angle(back[name], ann[name])
    assert back["location"] == (None if loc is None else pytest.approx(loc))
    assert back["front_box_px"] == pytest.approx(ann["front_box_px"])
    assert back["crop_window"] == ann["crop_window"] and back["class"] == "Car"


def test_image_flip_twice_is_identity():
    img = np.random.default_rng(0).integers(0, 256, (9, 7, 3), dtype=np.uint8)
    again, _ = hflip_sample(*hflip_sample(img, _ann()))
    assert (again == img).all()


def test_gaussian_noise_is_per_pixel_per_channel_rounded_and_saturated():
    gray = np.full((224, 224, 3), 128, np.uint8)
    out = add_gaussian_noise(gray, 10.0, seed=3)
    d = out.astype(np.float64) - 128
    assert out.dtype == np.uint8 and out.shape == gray.shape and (gray == 128).all()
    np.testing.assert_allclose(d.reshape(-1, 3).std(0), [10.0] * 3, rtol=0.03)  # every channel, not only the first
    np.testing.assert_allclose(d.reshape(-1, 3).mean(0), [0.0] * 3, atol=0.15)
    assert abs(np.corrcoef(d[..., 0].ravel(), d[..., 1].ravel())[0, 1]) < 0.02  # channels independent
    assert (add_gaussian_noise(gray, 10.0, seed=3) == out).all() and (add_gaussian_noise(gray, 10.0, seed=4) != out).any()
    white = add_gaussian_noise(np.full((64, 64, 3), 250, np.uint8), 20.0, seed=0)
    assert white.max() == 255 and white.min() > 150  # saturates, never wraps around


def test_noise_alone_stays_within_its_std_range():
    config = AugmentConfig(p_flip=0, p_brightness=0, p_contrast=0, p_hue_saturation=0, p_noise=1.0,
                           noise_std_range=(0.02, 0.08))
    aug, gray = make_augment(seed=2, config=config), np.full((96, 96, 3), 128, np.uint8)
    stds = [(aug(gray, _ann())[0].astype(np.float64) - 128).std() for _ in range(40)]
    assert 0.02 * 255 * 0.9 < min(stds) and max(stds) < 0.08 * 255 * 1.1
    assert max(stds) - min(stds) > 0.02 * 255  # the std itself is drawn per sample


@pytest.mark.parametrize("kw, match", [
    ({"p_flip": 1.5}, "p_flip must be a probability"),
    ({"p_noise": -0.1}, "p_noise must be a probability"),
    ({"noise_std_range": (0.08, 0.02)}, "noise_std_range must be"),
    ({"noise_std_range": (0.0, 1.5)}, "noise_std_range must be"),
])
def test_bad_augment_config(kw, match):
    with pytest.raises(ValueError, match=match):
        AugmentConfig(**kw)


@pytest.mark.parametrize("sigma", [-1.0, float("inf"), float("nan")])
def test_bad_noise_sigma(sigma):
    with pytest.raises(ValueError, match="noise sigma must be"):
        add_gaussian_noise(np.zeros((4, 4, 3), np.uint8), sigma, seed=0)


def test_p_zero_changes_nothing():
    aug = make_augment(seed=1, p=0.0)
    img, ann = _crop(), _ann()
    for _ in range(20):
        out_img, out = aug(img, ann)
        assert (out_img == img).all() and out == ann and out is not ann


def test_copy_annotation_is_deep_and_equal():
    from monobev_data.train.augment import copy_annotation

    arr = np.array([1.0, 2.0])
    ann = {**_ann(), "nested": {"xs": [[1, 2], [3]], "t": (1, [2])}, "arr": arr}
    out = copy_annotation(ann)
    assert out == {**ann, "arr": out["arr"]} and (out["arr"] == arr).all()
    out["front_box"][0] = 9.0
    out["nested"]["xs"][0].append(7)
    out["nested"]["t"][1].append(5)
    out["arr"][0] = -1.0
    assert ann == {**_ann(), "nested": {"xs": [[1, 2], [3]], "t": (1, [2])}, "arr": arr} and arr[0] == 1.0


def test_same_seed_same_result_different_seed_differs():
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 256, (24, 24, 3), dtype=np.uint8) for _ in range(24)]
    ann = _ann()

    def run(seed):
        aug = make_augment(seed)
        return [aug(im, ann) for im in images]

    a, b, c = run(7), run(7), run(8)
    assert all((x[0] == y[0]).all() and x[1] == y[1] for x, y in zip(a, b))
    assert any(not (x[0] == y[0]).all() or x[1] != y[1] for x, y in zip(a, c))
    # about a quarter flip (24 draws at p = 0.25)
    flips = sum(r[1]["front_box"][0] != ann["front_box"][0] for r in a)
    assert 1 <= flips <= 15
    aug = make_augment(7)
    first = [aug(im, ann) for im in images[:3]]
    aug.reseed(7)
    assert all((x[0] == y[0]).all() for x, y in zip(first, [aug(im, ann) for im in images[:3]]))


def test_to_tensor_normalises():
    img = np.full((224, 224, 3), 255, np.uint8)
    x = to_tensor(img)
    assert x.shape == (3, 224, 224) and x.dtype == torch.float32
    expect = [(1 - m) / s for m, s in zip(IMAGENET_MEAN, IMAGENET_STD)]
    torch.testing.assert_close(x[:, 0, 0], torch.tensor(expect))


def test_uint8_images_normalise_on_the_device_to_the_same_numbers():
    rng = np.random.default_rng(3)
    imgs = [rng.integers(0, 256, (224, 224, 3), dtype=np.uint8) for _ in range(3)]
    raw = [to_tensor(im, normalize=False) for im in imgs]
    assert raw[0].dtype == torch.uint8 and raw[0].shape == (3, 224, 224)
    assert raw[0].stride() == (1, 224 * 3, 3) and raw[0].data_ptr() == imgs[0].ctypes.data  # a view, no copy
    assert (raw[0] == torch.from_numpy(imgs[0]).permute(2, 0, 1)).all()
    batch = collate([{"image": r} for r in raw])["image"]
    assert batch.is_contiguous(memory_format=torch.channels_last) and torch.equal(batch, torch.stack(raw))
    # bit for bit what the worker-side normalisation gives, per sample and as a batch
    assert torch.equal(normalize_images(batch), torch.stack([to_tensor(im) for im in imgs]))
    assert torch.equal(normalize_images(raw[1]), to_tensor(imgs[1]))
    assert torch.equal(model_input(batch), normalize_images(batch))
    floats = normalize_images(batch)
    assert model_input(floats) is floats  # float input is taken as already normalised
    s = sample_to_tensors(imgs[0], _ann(), normalize=False)
    assert s["image"].dtype == torch.uint8 and torch.equal(s["image"], raw[0])


def test_normalize_and_image_tensor_refuse_other_images():
    with pytest.raises(ValueError, match=r"normalize_images takes \(\.\.\., 3, H, W\) uint8 images, got torch.float32"):
        normalize_images(torch.zeros(2, 3, 8, 8))
    with pytest.raises(ValueError, match=r"got torch.uint8 \(2, 4, 8, 8\)"):
        normalize_images(torch.zeros(2, 4, 8, 8, dtype=torch.uint8))
    with pytest.raises(ValueError, match=r"\(H, W, 3\) uint8 RGB image, got float32"):
        to_tensor(np.zeros((8, 8, 3), np.float32))
    with pytest.raises(ValueError, match=r"got uint8 \(8, 8\)"):
        to_tensor(np.zeros((8, 8), np.uint8), normalize=False)


def test_collate_stacks_into_shared_memory_in_a_worker(monkeypatch):
    """In a DataLoader worker the batch goes straight into shared memory (as torch's
    default_collate does), not into private memory that sending would copy again."""
    rng = np.random.default_rng(4)
    items = [sample_to_tensors(rng.integers(0, 256, (224, 224, 3), dtype=np.uint8), _ann(), normalize=False)
             for _ in range(2)]
    assert not collate(items)["image"].is_shared()  # the main process: plain memory
    monkeypatch.setattr(torch.utils.data, "get_worker_info", lambda: object())
    batch = collate(items)
    assert batch["image"].is_shared() and batch["target"].is_shared()
    assert batch["image"].shape == (2, 3, 224, 224) and batch["image"].dtype == torch.uint8
    assert batch["image"].is_contiguous(memory_format=torch.channels_last)
    assert torch.equal(batch["image"], torch.stack([it["image"] for it in items]))


def test_stack_keeps_only_dense_layouts():
    from monobev_data.pipeline.format.tensors import stack

    base = [torch.arange(2 * 5 * 6, dtype=torch.int32).reshape(6, 5, 2) + i for i in range(3)]
    views = [b.permute(2, 0, 1) for b in base]  # dense, permuted: kept
    out = stack(views)
    assert out.stride() == (60, 1, 10, 2) and torch.equal(out, torch.stack(views))
    gaps = [b[::2].permute(2, 0, 1) for b in base]  # every other row: not dense, stacked contiguous
    out = stack(gaps)
    assert out.is_contiguous() and torch.equal(out, torch.stack(gaps))
    mixed = [views[0], base[1].permute(2, 0, 1).contiguous()]  # layouts differ: contiguous
    assert stack(mixed).is_contiguous() and torch.equal(stack(mixed), torch.stack(mixed))


def test_sample_to_tensors_masks_nulls():
    ann = {"front_box": [-0.5, -0.5, 0.0, 0.0], "top_box": None,
           "target": [0.1, None, float("nan"), 0.0, 0.0, 0.0, 0.5, 0.5], "target_mask": [True] * 8}
    s = sample_to_tensors(np.zeros((224, 224, 3), np.uint8), ann)
    assert set(s) == {"image", "front_box", "top_box", "top_mask", "target", "target_mask", "focal"}
    assert s["focal"].item() == 0.0  # no P2
    assert s["image"].shape == (3, 224, 224)
    assert s["top_box"].tolist() == [0.0] * 4 and not s["top_mask"].item() and s["top_mask"].dtype == torch.bool
    assert s["target_mask"].tolist() == [True, False, False, True, True, True, True, True]
    assert torch.isfinite(s["target"]).all() and s["target"].dtype == torch.float32
    batch = torch.utils.data.default_collate([s, sample_to_tensors(np.zeros((224, 224, 3), np.uint8), _ann())])
    assert batch["image"].shape == (2, 3, 224, 224) and batch["top_mask"].tolist() == [False, True]
    assert batch["target"].shape == (2, 8) and batch["target_mask"].shape == (2, 8)
