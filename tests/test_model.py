"""MonoBEVNet: shapes, staged freezing, cached-feature equivalence, losses, weight loading."""

from __future__ import annotations

import pytest
import torch
import torchvision

from monobev_data.train.model import (BR4_INPUTS, RANDOM_INIT_WARNING, ModelConfig, MonoBEVNet, bev_implied_xz,
                                      load_backbone_weights, stage1_loss, stage2_loss, stage2_loss_terms)

SMALL = dict(backbone="resnet18", top_hidden=128, target_hidden=128)


def _batch(b: int, gen: torch.Generator) -> dict[str, torch.Tensor]:
    return {
        "front_box": torch.rand(b, 4, generator=gen) * 2 - 1,
        "top_box": torch.rand(b, 4, generator=gen) * 2 - 1,
        "top_mask": torch.tensor([True, False] * (b // 2)),
        "target": torch.rand(b, 8, generator=gen) * 2 - 1,
        "target_mask": torch.ones(b, 8, dtype=torch.bool),
    }


@pytest.fixture(scope="module")
def model() -> MonoBEVNet:
    torch.manual_seed(0)
    return MonoBEVNet(ModelConfig(backbone="resnet18"))


def test_shapes_resnet18_batch2(model):
    model.eval()
    images = torch.randn(2, 3, 224, 224)
    fb = torch.tensor([[-0.5, -0.2, 0.1, 0.4], [0.0, 0.0, 0.5, 0.5]])
    out = model(images, fb)
    assert out["top"].shape == (2, 4) and out["target"].shape == (2, 8)
    assert out["top"].abs().max() <= 1 and out["target"].abs().max() <= 1
    assert model.backbone_features(images).shape == (2, 512)
    assert model.config.feature_dim == 512


def test_models_normalise_uint8_images_themselves(model):
    from monobev_data.pipeline.format.tensors import normalize_images
    from monobev_data.train.backbone import BackboneNet

    model.eval()
    u8 = torch.randint(0, 256, (2, 3, 64, 64), dtype=torch.uint8, generator=torch.Generator().manual_seed(2))
    fb = torch.zeros(2, 4)
    with torch.no_grad():
        torch.testing.assert_close(model(u8, fb)["target"], model(normalize_images(u8), fb)["target"], rtol=0, atol=0)
        assert not torch.equal(model.backbone_features(u8), model.backbone_features(u8.float()))  # not read as float
        net = BackboneNet("resnet18").eval()
        torch.testing.assert_close(net(u8)["logits"], net(normalize_images(u8))["logits"], rtol=0, atol=0)


def test_forward_needs_exactly_one_input(model):
    fb = torch.zeros(1, 4)
    with pytest.raises(ValueError):
        model(front_box=fb)
    with pytest.raises(ValueError):
        model(torch.zeros(1, 3, 32, 32), fb, features=torch.zeros(1, 512))
    with pytest.raises(ValueError):
        model(front_box=fb, features=torch.zeros(1, 2048))


def test_freeze_stage1(model):
    model.freeze(1).train()
    assert not any(p.requires_grad for p in model.backbone.parameters())
    assert all(p.requires_grad for p in model.box_encoder.parameters())
    assert all(p.requires_grad for p in model.top_head.parameters())
    assert not any(p.requires_grad for p in model.target_head.parameters())
    # train() must not put the frozen backbone's BatchNorm back into batch-statistics mode
    assert not model.backbone.training and model.top_head.training
    ids = {id(p) for p in model.trainable_parameters()}
    assert ids == {id(p) for m in (model.box_encoder, model.top_head) for p in m.parameters()}


def test_freeze_stage2(model):
    model.freeze(2).train()
    trainable = {id(p) for p in model.trainable_parameters()}
    assert trainable == {id(p) for p in model.target_head.parameters()}
    assert not model.backbone.training and not model.box_encoder.training and not model.top_head.training
    assert model.target_head.training
    model.freeze(0)
    assert all(p.requires_grad for p in model.parameters())


def test_forward_from_features_equals_images(model):
    model.freeze(1).eval()
    images = torch.randn(2, 3, 224, 224, generator=torch.Generator().manual_seed(1))
    fb = torch.tensor([[-0.5, -0.2, 0.1, 0.4], [0.0, 0.0, 0.5, 0.5]])
    with torch.no_grad():
        a = model(images, fb)
        b = model(front_box=fb, features=model.backbone_features(images))
    for k in ("top", "target"):
        torch.testing.assert_close(a[k], b[k])


@pytest.mark.parametrize("stage", [1, 2])
def test_loss_falls_on_cached_features(stage):
    torch.manual_seed(0)
    cfg = ModelConfig(**SMALL, yaw="rotation_y")  # the labels below are no real angles: regress them as given
    net = MonoBEVNet(cfg).freeze(stage)
    gen = torch.Generator().manual_seed(0)
    n = 32
    feats = torch.rand(n, 512, generator=gen)
    batch = _batch(n, gen)
    # a learnable problem: the labels are a fixed smooth function of the inputs
    proj = torch.randn(512, 12, generator=gen) / 512 ** 0.5
    y = torch.tanh(feats @ proj * 3 + torch.cat([batch["front_box"]] * 3, dim=1))
    batch["top_box"], batch["target"] = y[:, :4], y[:, 4:]
    batch["top_mask"] = torch.ones(n, dtype=torch.bool)

    def loss() -> torch.Tensor:
        out = net(front_box=batch["front_box"], features=feats)
        return stage1_loss(out, batch) if stage == 1 else stage2_loss(out, batch, cfg)

    net.eval()
    with torch.no_grad():
        before = loss().item()
    opt = torch.optim.SGD(net.trainable_parameters(), lr=0.01, momentum=0.9)
    net.train()
    for _ in range(40):
        opt.zero_grad()
        loss().backward()
        opt.step()
    net.eval()
    with torch.no_grad():
        after = loss().item()
    assert after < 0.6 * before, (before, after)


def test_stage1_loss_masks_missing_top_boxes():
    out = {"top": torch.zeros(2, 4), "target": torch.zeros(2, 8)}
    batch = {"top_box": torch.tensor([[0.5] * 4, [100.0] * 4]), "top_mask": torch.tensor([True, False])}
    assert stage1_loss(out, batch).item() == pytest.approx(0.25)
    batch["top_mask"] = torch.tensor([False, False])
    assert stage1_loss(out, batch).item() == 0.0


def test_stage2_masked_mse_and_depth_term():
    # top box centred at u_c = 0.2, v_c = 0.4 -> X = 0.2, Z = -0.4
    top = torch.tensor([[0.1, 0.3, 0.3, 0.5], [0.1, 0.3, 0.3, 0.5]])
    torch.testing.assert_close(bev_implied_xz(top), torch.tensor([[0.2, -0.4], [0.2, -0.4]]))
    out = {"top": top, "target": torch.zeros(2, 8)}
    batch = {"target": torch.full((2, 8), 0.5), "target_mask": torch.tensor([[True] * 8, [False] * 8])}
    off = stage2_loss(out, batch, ModelConfig(depth_loss_weight=0.0, yaw="rotation_y"))  # targets as given
    assert off.item() == pytest.approx(0.25)  # only the labelled (KITTI) row counts
    terms = stage2_loss_terms(out, batch, ModelConfig(depth_loss_weight=0.5, yaw="rotation_y"))
    # depth: only row 0 has X and Z: (0 - 0.2)^2 + (0 + 0.4)^2 = 0.2
    assert terms["depth"].item() == pytest.approx(0.2)
    assert terms["total"].item() == pytest.approx(0.25 + 0.5 * 0.2)
    assert terms["total"].item() != off.item()


def test_depth_weight_changes_loss_and_gradient():
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(3)
    net = MonoBEVNet(ModelConfig(**SMALL)).freeze(2).eval()
    batch = _batch(4, gen)
    out = net(front_box=batch["front_box"], features=torch.rand(4, 512, generator=gen))
    l0 = stage2_loss(out, batch, ModelConfig(**SMALL, depth_loss_weight=0.0))
    l1 = stage2_loss(out, batch, ModelConfig(**SMALL, depth_loss_weight=0.1))
    assert l1.item() > l0.item()
    l1.backward()
    assert all(p.grad is None for p in net.top_head.parameters())  # frozen BR-3 is never pulled


@pytest.mark.parametrize("name", sorted(BR4_INPUTS))
def test_br4_input_choices(name):
    cfg = ModelConfig(**SMALL, br4_input=name)
    net = MonoBEVNet(cfg).eval()
    assert net.target_head[0].in_features == cfg.br4_in_dim
    out = net(front_box=torch.zeros(3, 4), features=torch.rand(3, 512))
    assert out["target"].shape == (3, 8)


def test_bad_config():
    with pytest.raises(ValueError, match="br4_input"):
        ModelConfig(br4_input="nonsense")
    with pytest.raises(ValueError, match="backbone"):
        ModelConfig(backbone="vgg16")


def test_load_backbone_weights_round_trip(tmp_path):
    torch.manual_seed(1)
    ref = torchvision.models.resnet18(weights=None)  # with its fc: a stock torchvision state dict
    path = tmp_path / "resnet18.pth"
    torch.save(ref.state_dict(), path)
    net = MonoBEVNet(ModelConfig(**SMALL))
    load_backbone_weights(net, path)
    got = net.backbone.state_dict()
    for k, v in ref.state_dict().items():
        if not k.startswith("fc."):
            torch.testing.assert_close(got[k], v, rtol=0, atol=0)
    assert "RANDOMLY" in RANDOM_INIT_WARNING


def test_load_backbone_weights_errors(tmp_path):
    net = MonoBEVNet(ModelConfig(**SMALL))
    sd = torchvision.models.resnet18(weights=None).state_dict()
    missing = tmp_path / "missing_key.pth"
    torch.save({k: v for k, v in sd.items() if k != "layer1.0.conv1.weight"}, missing)
    with pytest.raises(ValueError, match="missing_key.pth.*layer1.0.conv1.weight"):
        load_backbone_weights(net, missing)
    extra = tmp_path / "extra_key.pth"
    torch.save({**sd, "layer5.weight": torch.zeros(1)}, extra)
    with pytest.raises(ValueError, match="extra_key.pth.*unexpected"):
        load_backbone_weights(net, extra)
    garbage = tmp_path / "garbage.pth"
    garbage.write_bytes(b"this is not a torch file")
    with pytest.raises(ValueError, match="garbage.pth"):
        load_backbone_weights(net, garbage)
    not_dict = tmp_path / "list.pth"
    torch.save([torch.zeros(1)], not_dict)
    with pytest.raises(ValueError, match="list.pth"):
        load_backbone_weights(net, not_dict)
    with pytest.raises(FileNotFoundError, match="nope.pth"):
        load_backbone_weights(net, tmp_path / "nope.pth")


def test_br3_input_enc_ignores_backbone_features():
    import torch

    from monobev_data.train.model import ModelConfig, MonoBEVNet

    torch.manual_seed(0)
    m = MonoBEVNet(ModelConfig(backbone="resnet18", br3_input="enc", dropout=0.0)).eval()
    box = torch.tensor([[-0.2, 0.1, 0.3, 0.4]])
    a = m(front_box=box, features=torch.randn(1, 512))["top"]
    b = m(front_box=box, features=torch.randn(1, 512))["top"]
    assert torch.equal(a, b)
    paper = MonoBEVNet(ModelConfig(backbone="resnet18", dropout=0.0)).eval()
    assert not torch.equal(paper(front_box=box, features=torch.randn(1, 512))["top"], paper(front_box=box, features=torch.randn(1, 512))["top"])
    with pytest.raises(ValueError, match="br3_input 'box' is not one of"):
        ModelConfig(br3_input="box")
