"""BR-4's depth forms (``ModelConfig.depth_form``): exact on exact inputs, inverse of each other,
a zero loss at the target, and refusals of what they cannot use."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from monobev_data.pipeline.format.tensors import annotation_arrays, front_focal
from monobev_data.pipeline.geometry.boxes import box_corners, projected_extent
from monobev_data.pipeline.geometry.targets import encode_target, normalize_box
from monobev_data.train.model import (DEPTH_FORMS, ModelConfig, decode_depth, encode_depth, stage2_loss_terms)

# KITTI's P2 (000000), the frame the synthetic KITTI-format scenes use
P2 = [721.5377, 0.0, 609.5593, 44.85728, 0.0, 721.5377, 172.854, 0.2163791, 0.0, 0.0, 1.0, 0.002745884]
SIZE = (1242, 375)


def _sample(location, hwl, ry, P=P2) -> dict:
    """A KITTI sample whose front box is the exact projection of its 3D box."""
    corners = box_corners(location, hwl, ry)
    box_px = projected_extent(np.reshape(P, (3, 4)), corners)
    return {"P2": P, "image_size": list(SIZE), "front_box": normalize_box(box_px, *SIZE),
            "target": encode_target(location, hwl, ry), "target_mask": [True] * 8}


def _batch(samples: list[dict]) -> dict[str, torch.Tensor]:
    arrs = [annotation_arrays(s) for s in samples]
    return {k: torch.from_numpy(np.stack([a[k] for a in arrs])).double() if k != "target_mask" else
            torch.from_numpy(np.stack([a[k] for a in arrs])) for k in ("front_box", "target", "target_mask", "focal")}


def test_focal_is_the_vertical_focal_length_in_front_box_units():
    assert front_focal({"P2": P2, "image_size": list(SIZE)}) == pytest.approx(2 * 721.5377 / 375)
    assert front_focal({"P2": None, "image_size": [960, 540]}) == 0.0  # SAV: no camera matrix
    assert front_focal({"P2": P2}) == 0.0


def test_box_height_is_exact_for_an_upright_sheet_facing_the_camera():
    """A box of no depth facing the camera spans f H / z exactly: the correction is 0 and the
    decoded depth is the true one."""
    P = [721.5377, 0.0, 609.5593, 0.0, 0.0, 721.5377, 172.854, 0.0, 0.0, 0.0, 1.0, 0.0]  # no baseline offset
    for z in (5.0, 20.0, 60.0):
        s = _sample((1.0, 1.65, z), (1.5, 1e-9, 1e-9), 0.0, P)
        b = {"front_box": torch.tensor([s["front_box"]], dtype=torch.float64),  # float64: the stored box is float32
             "target": torch.tensor([s["target"]], dtype=torch.float64), "focal": torch.tensor([front_focal(s)], dtype=torch.float64)}
        enc, ok = encode_depth(b["target"], b["front_box"], b["focal"], "box_height")
        assert ok.all() and abs(float(enc[0, 2])) < 1e-9
        dec = decode_depth(enc, b["front_box"], b["focal"], "box_height")
        assert abs(float(dec[0, 2] * 50 + 50) - z) < 1e-9


@pytest.mark.parametrize("form", DEPTH_FORMS)
def test_decode_inverts_encode_on_cars(form):
    rng = np.random.default_rng(0)
    cars = [_sample((rng.uniform(-10, 10), 1.65, rng.uniform(5, 80)), (1.5, 1.6, 3.9), rng.uniform(-math.pi, math.pi))
            for _ in range(16)]
    b = _batch(cars)
    enc, ok = encode_depth(b["target"], b["front_box"], b["focal"], form)
    assert ok.all()
    dec = decode_depth(enc, b["front_box"], b["focal"], form)
    torch.testing.assert_close(dec, b["target"], rtol=0, atol=1e-12)
    if form != "linear":  # scale-aware: Z' is a ratio, within the tanh range for these cars
        assert enc[:, 2].abs().max() < 1


@pytest.mark.parametrize("form", DEPTH_FORMS)
def test_loss_is_zero_at_the_encoded_target(form):
    b = _batch([_sample((2.0, 1.65, 30.0), (1.5, 1.6, 3.9), 0.3), _sample((-4.0, 1.7, 12.0), (1.4, 1.7, 4.2), -2.0)])
    cfg = ModelConfig(backbone="resnet18", depth_form=form, depth_loss_weight=0.0)
    enc, _ = encode_depth(b["target"], b["front_box"], b["focal"], form)
    terms = stage2_loss_terms({"target": enc, "top": torch.zeros(2, 4, dtype=torch.float64)}, b, cfg)
    assert float(terms["mse"]) < 1e-24


def test_depth_term_is_in_metres_whatever_the_form():
    """The depth-aware term compares Eq. 1's X and Z with BR-3's box: the same for every form."""
    b = _batch([_sample((2.0, 1.65, 30.0), (1.5, 1.6, 3.9), 0.3)])
    top = torch.tensor([[0.0, 0.2, 0.1, 0.3]], dtype=torch.float64)
    got = []
    for form in DEPTH_FORMS:
        enc, _ = encode_depth(b["target"], b["front_box"], b["focal"], form)
        got.append(float(stage2_loss_terms({"target": enc, "top": top}, b, ModelConfig(backbone="resnet18", depth_form=form))["depth"]))
    assert got == pytest.approx([got[0]] * len(DEPTH_FORMS), rel=1e-9)


def test_rows_without_a_focal_length_get_no_box_height_depth():
    b = _batch([_sample((2.0, 1.65, 30.0), (1.5, 1.6, 3.9), 0.3)])
    b["focal"][:] = 0.0
    enc, ok = encode_depth(b["target"], b["front_box"], b["focal"], "box_height")
    assert not ok.any() and float(enc[0, 2]) == 0.0
    assert math.isnan(float(decode_depth(enc, b["front_box"], b["focal"], "box_height")[0, 2]))
    terms = stage2_loss_terms({"target": enc, "top": torch.zeros(1, 4, dtype=torch.float64)}, b,
                              ModelConfig(backbone="resnet18", depth_form="box_height"))
    assert all(math.isfinite(float(v)) for v in terms.values())


def test_bad_forms_are_refused():
    with pytest.raises(ValueError, match=r"depth_form 'inverse' is not one of \['linear', 'log', 'box_height'\]"):
        ModelConfig(depth_form="inverse")
    t, fb = torch.zeros(1, 8), torch.tensor([[-0.1, -0.1, 0.1, 0.1]])
    with pytest.raises(ValueError, match="depth form 'inverse' is not one of linear, log, box_height"):
        encode_depth(t, fb, torch.ones(1), "inverse")
    with pytest.raises(ValueError, match="depth form 'inverse'"):
        decode_depth(t, fb, torch.ones(1), "inverse")
    with pytest.raises(ValueError, match=r"box_height needs the batch's focal lengths"):
        encode_depth(t, fb, None, "box_height")
