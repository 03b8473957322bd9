"""BR-1 pretraining (``train backbone``), its targets and masks, the alpha switch, recipes."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
import torchvision

from builders import synth_shards
from monobev_data.pipeline.geometry.targets import alpha_from_rotation, flip_angle, sav_alpha, wrap_angle
from monobev_data.pipeline.synth import scenes
from monobev_data.train.augment import hflip_annotation
from monobev_data.train.backbone import APPEARANCE_CLASSES, appearance_arrays, backbone_loss, backbone_loss_terms
from monobev_data.train.model import (ModelConfig, MonoBEVNet, alpha_to_yaw, backbone_of_file, load_backbone_weights,
                                      stage2_loss, yaw_to_alpha)
from monobev_data.train.trainer import TrainConfig, train



@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> dict[str, str]:
    return synth_shards(tmp_path_factory.mktemp("bb"), 4, 3, sav_seed=11, kitti_seed=12)


def bb_cfg(shards, out, **kw) -> TrainConfig:
    base = dict(stage=0, data=[shards["kitti"], shards["sav"]], out=str(out), backbone="resnet18", image_size=32,
                batch_size=4, epochs=1, seed=0)
    return TrainConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def backbone_run(shards, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("bbrun") / "run"
    train(bb_cfg(shards, out, epochs=2))
    return out


# --- targets and masks -----------------------------------------------------------------------

KITTI_ANN = {"class": "Car", "alpha": -1.2, "target": [0.1, 0.0, -0.5, 0.05, 0.1, 0.02, 0.3, 0.9],
             "target_mask": [True] * 8, "front_box": [-0.5, -0.2, -0.3, 0.2]}
SAV_ANN = {"class": "Vehicle", "yaw_deg": 270.0, "top_box": [-0.1, -0.5, 0.1, -0.3], "top_box_frame": "sav_birdseye",
           "image_size": [960, 540], "target": [None] * 8, "target_mask": [False] * 8, "front_box": [-0.1, 0, 0.1, 0.2]}


def test_appearance_targets_and_masks():
    k = appearance_arrays(KITTI_ANN)
    assert k["appearance_mask"].all() and k["class_index"] == APPEARANCE_CLASSES.index("Car")
    assert k["appearance"][:2] == pytest.approx([math.sin(-1.2), math.cos(-1.2)])
    assert k["appearance"][2:] == pytest.approx([0.05, 0.1, 0.02])
    s = appearance_arrays(SAV_ANN)
    assert s["appearance_mask"].tolist() == [True, True, False, False, False]  # SAV: no dimensions
    assert s["class_index"] == -1  # "Vehicle" is no KITTI class
    # straight ahead (bearing 0), driving away (yaw 270): alpha = -pi/2
    assert math.atan2(s["appearance"][0], s["appearance"][1]) == pytest.approx(-math.pi / 2)
    none = appearance_arrays({"class": "Misc", "front_box": [0, 0, 0.1, 0.1]})
    assert not none["appearance_mask"].any() and none["class_index"] == APPEARANCE_CLASSES.index("Misc")


def test_backbone_loss_ignores_masked_entries():
    torch.manual_seed(0)
    out = {"appearance": torch.randn(3, 5, requires_grad=True), "logits": torch.randn(3, len(APPEARANCE_CLASSES), requires_grad=True)}
    arrays = [appearance_arrays(a) for a in (KITTI_ANN, SAV_ANN, SAV_ANN)]
    batch = {k: torch.stack([torch.as_tensor(a[k]) for a in arrays]) for k in arrays[0]}
    loss = backbone_loss(out, batch)
    loss.backward()
    assert out["appearance"].grad[1:, 2:].abs().sum() == 0  # SAV rows: no dimension gradient
    assert out["logits"].grad[1:].abs().sum() == 0  # SAV rows: no class gradient
    assert out["appearance"].grad[1:, :2].abs().sum() > 0  # but their alpha does pull
    changed = {k: v.clone() for k, v in batch.items()}
    changed["appearance"][1:, 2:] = 99.0  # values under a False mask never matter
    assert float(backbone_loss(out, changed)) == pytest.approx(float(loss))
    terms = backbone_loss_terms(out, batch)
    assert set(terms) == {"alpha", "dims", "class", "total"}
    nothing = {**batch, "class_index": torch.full((3,), -1), "appearance_mask": torch.zeros(3, 5, dtype=torch.bool)}
    assert float(backbone_loss(out, nothing)) == 0.0


def test_sav_alpha_matches_the_scene_geometry():
    """A synthetic SAV object's alpha from its annotation equals KITTI's alpha of its pose."""
    size = (960, 540)
    P = scenes.sav_projection(size)
    for ry, x, z in ((0.3, -4.0, 12.0), (-2.9, 6.0, 8.0), (3.1, 0.5, 18.0), (-0.01, -7.0, 5.0)):
        obj = scenes.SceneObject("Car", (1.5, 1.8, 4.4), (x, scenes.SAV_CAM_HEIGHT, z), ry)
        _, bev = scenes.sav_boxes(obj, P, size)
        top = [2 * v - 1 for v in bev]
        got = sav_alpha(scenes.sav_yaw_deg(ry), top, size)
        assert abs(wrap_angle(got - alpha_from_rotation(ry, x, z))) < 1e-4  # yaw is written to 0.001 deg
        # a flipped sample's alpha is the flipped alpha
        ann = {"yaw_deg": scenes.sav_yaw_deg(ry), "top_box": top, "front_box": [-0.1, 0, 0.1, 0.1], "image_size": list(size)}
        f = hflip_annotation(ann)
        assert abs(wrap_angle(sav_alpha(f["yaw_deg"], f["top_box"], size) - flip_angle(got))) < 1e-6


@pytest.mark.parametrize("ry", [-math.pi, -3.1, -1.0, 0.0, 1.5, 3.1, math.pi - 1e-9])
@pytest.mark.parametrize("xz", [(-30.0, 4.0), (0.0, 20.0), (12.0, 60.0), (-1.0, 0.5)])
def test_alpha_rotation_round_trip_with_wrap(ry, xz):
    x, z = xz
    a = alpha_from_rotation(ry, x, z)
    assert -math.pi <= a < math.pi
    t = torch.tensor([[x / 40, 0.0, (z - 50) / 50, 0, 0, 0, math.sin(ry), math.cos(ry)]], dtype=torch.float64)
    ta = yaw_to_alpha(t)
    assert abs(wrap_angle(math.atan2(ta[0, 6], ta[0, 7]) - a)) < 1e-9
    back = alpha_to_yaw(ta)
    assert abs(wrap_angle(math.atan2(back[0, 6], back[0, 7]) - ry)) < 1e-9
    assert torch.equal(back[:, :6], t[:, :6])


def test_stage2_alpha_loss_uses_alpha_targets():
    cfg_a, cfg_r = ModelConfig(backbone="resnet18", yaw="alpha"), ModelConfig(backbone="resnet18", yaw="rotation_y")
    ry, x, z = 0.4, 10.0, 20.0
    t = torch.tensor([[x / 40, 0.0, (z - 50) / 50, 0, 0, 0, math.sin(ry), math.cos(ry)]])
    a = alpha_from_rotation(ry, x, z)
    exact_alpha = t.clone()
    exact_alpha[0, 6:] = torch.tensor([math.sin(a), math.cos(a)])
    batch = {"target": t, "target_mask": torch.ones(1, 8, dtype=torch.bool)}
    out = {"target": exact_alpha, "top": torch.zeros(1, 4)}
    both = dict(depth_loss_weight=0.0)
    assert float(stage2_loss(out, batch, ModelConfig(**{**cfg_a.__dict__, **both}))) < 1e-10
    assert float(stage2_loss(out, batch, ModelConfig(**{**cfg_r.__dict__, **both}))) > 1e-3
    with pytest.raises(ValueError, match="yaw 'heading' is not one of"):
        ModelConfig(yaw="heading")
    assert ModelConfig.from_saved({"backbone": "resnet18"}).yaw == "rotation_y"  # checkpoints before the switch


# --- train backbone --------------------------------------------------------------------------

@pytest.mark.slow
def test_backbone_pt_loads_strictly_into_torchvision_and_changes_features(backbone_run):
    sd = torch.load(backbone_run / "backbone.pt", weights_only=True)
    net = torchvision.models.resnet18(num_classes=sd["fc.weight"].shape[0])
    net.load_state_dict(sd, strict=True)
    assert backbone_of_file(backbone_run / "backbone.pt") == "resnet18"
    model = MonoBEVNet(ModelConfig(backbone="resnet18"))
    torch.manual_seed(0)
    x = torch.randn(2, 3, 32, 32)
    model.eval()
    before = model.backbone_features(x)
    load_backbone_weights(model, backbone_run / "backbone.pt")  # exactly as an ImageNet file
    after = model.backbone_features(x)
    assert not torch.allclose(before, after)
    best = torch.load(backbone_run / "best.pt", weights_only=True)
    assert all(torch.equal(v, best["model"][f"resnet.{k}"]) for k, v in sd.items())  # backbone.pt is best.pt's BR-1
    assert best["config"]["stage"] == 0 and best["config"]["image_size"] == 32
    files = {p.name for p in backbone_run.iterdir()}
    assert {"config.json", "metrics.jsonl", "loss.png", "last.pt", "best.pt", "backbone.pt"} <= files
    m = [json.loads(ln) for ln in (backbone_run / "metrics.jsonl").read_text().splitlines()]
    assert [r["stage"] for r in m] == [0, 0] and all(r["train_loss"] > 0 for r in m)
    # a streamed second epoch runs in full (it once started from the first epoch's end state)
    assert m[1]["steps"] == 2 * m[0]["epoch_steps"] == 2 * m[0]["steps"] > 0


@pytest.mark.slow
def test_backbone_resume_is_exact(shards, tmp_path, backbone_run):
    train(bb_cfg(shards, tmp_path / "b", epochs=2, max_steps=3))
    assert torch.load(tmp_path / "b" / "last.pt", weights_only=True)["resume"]["epoch_step"] == 3
    train(bb_cfg(shards, tmp_path / "b", epochs=2, resume=True))
    ka = torch.load(backbone_run / "last.pt", weights_only=True)
    kb = torch.load(tmp_path / "b" / "last.pt", weights_only=True)
    assert ka["step"] == kb["step"] > 3
    for k, v in ka["model"].items():
        assert torch.equal(v, kb["model"][k]), k


@pytest.mark.slow
def test_stage1_on_the_pretrained_backbone_then_predict_refuses_stage0(shards, backbone_run, tmp_path):
    from monobev_data.train.predict import predict

    out = tmp_path / "s1"
    train(TrainConfig(stage=1, data=[shards["sav"]], out=str(out), backbone_weights=str(backbone_run / "backbone.pt"),
                      image_size=32, batch_size=4, epochs=1))
    saved = json.loads((out / "config.json").read_text())
    assert saved["backbone"] == "resnet18"  # read from the weights file
    assert saved["model"]["br3_input"] == saved["br3_input"] == "enc" and saved["cache_features"] is True  # learn's
    cache = json.loads((out / "features" / "train.json").read_text())
    assert cache["fingerprint"]["image_size"] == 32
    with pytest.raises(ValueError, match="stage-0"):
        predict(backbone_run / "best.pt", [shards["sav"]], tmp_path / "p")


# --- recipes ---------------------------------------------------------------------------------

def test_recipes_fill_only_unset_options():
    learn = TrainConfig(stage=1, data=["x"])
    assert (learn.optimizer, learn.schedule, learn.dropout, learn.cache_features, learn.grad_clip) == ("adamw", "cosine", 0.0, True, 1.0)
    assert learn.model.dropout == 0.0 and not learn.standardize_features and learn.epochs == 200
    paper = TrainConfig(stage=1, data=["x"], recipe="paper")
    assert (paper.optimizer, paper.lr, paper.schedule, paper.lr_step, paper.augment, paper.cache_features) == \
        ("sgd", 0.01, "step", 100, True, False)
    assert paper.model.dropout == 0.25 and paper.grad_clip == 0.0 and paper.backbone == "resnet50"
    mine = TrainConfig(stage=1, data=["x"], recipe="paper", lr=0.5, dropout=0.1, cache_features=True)
    assert (mine.lr, mine.model.dropout, mine.optimizer) == (0.5, 0.1, "sgd")
    assert TrainConfig(stage=1, data=["x"], cache_features=False).standardize_features is False
    bb = TrainConfig(stage=0, data=["x"])
    assert bb.backbone == "resnet18" and bb.augment and bb.epochs == 30 and not bb.cache_features


@pytest.mark.parametrize("kw, match", [
    (dict(recipe="fast"), "recipe 'fast' is not one of"),
    (dict(optimizer="adam"), "optimizer 'adam' is not one of"),
    (dict(schedule="linear"), "schedule 'linear' is not one of"),
    (dict(image_size=8), "image_size must be 32..1024"),
    (dict(stage=0, cache_features=True), "stage 0 trains BR-1 itself"),
    (dict(stage=3), "stage must be 0, 1 or 2"),
])
def test_bad_train_config(kw, match):
    with pytest.raises(ValueError, match=match):
        TrainConfig(**{"stage": 1, "data": ["x"], **kw})


def test_backbone_of_file_refuses_other_files(tmp_path):
    p = tmp_path / "w.pt"
    torch.save({"conv.weight": torch.zeros(1)}, p)
    with pytest.raises(ValueError, match="not a torchvision ResNet state dict"):
        backbone_of_file(p)
    torch.save(torchvision.models.resnet34().state_dict(), p)
    assert backbone_of_file(p) == "resnet34"
    with pytest.raises(FileNotFoundError, match="not found"):
        backbone_of_file(tmp_path / "none.pt")


@pytest.mark.slow
def test_cli_backbone(shards, tmp_path):
    from typer.testing import CliRunner

    from monobev_data.pipeline.cli import app

    runner = CliRunner()
    r = runner.invoke(app, ["train", "backbone", "--data", shards["sav"], "--out", str(tmp_path / "o"), "--image-size", "8"])
    assert r.exit_code == 2 and "image-size" in r.output
    r = runner.invoke(app, ["train", "backbone", "--data", shards["sav"], "--out", str(tmp_path / "o"), "--recipe", "fast"])
    assert r.exit_code == 2 and "recipe" in r.output
    r = runner.invoke(app, ["train", "stage1", "--data", shards["sav"], "--out", str(tmp_path / "o"),
                            "--backbone-weights", str(tmp_path / "none.pt")])
    assert r.exit_code == 1 and r.output.startswith("error:") and "not found" in r.output
    r = runner.invoke(app, ["train", "backbone", "--data", shards["sav"], "--out", str(tmp_path / "cli"), "--image-size", "32",
                            "--epochs", "1", "--batch-size", "4", "-q"])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "cli" / "backbone.pt").is_file()
    r = runner.invoke(app, ["predict", "--checkpoint", str(tmp_path / "cli" / "best.pt"), "--data", shards["sav"],
                            "--out", str(tmp_path / "p")])
    assert r.exit_code == 1 and "stage-0" in r.output and "Traceback" not in r.output
