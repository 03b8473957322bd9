"""The trainer, predict and their CLI on tiny synthetic shards (resnet18, random init, CPU).

One stage-1 run with cached features is shared by most tests; runs that need their own
RUN_DIR copy its feature cache (a matching fingerprint is reused), so BR-1 runs over the
crops only a few times in the whole module.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from builders import synth_shards
from monobev_data.pipeline.sources.kitti import parse_label_file
from monobev_data.train.model import ModelConfig
from monobev_data.train.predict import predict
from monobev_data.train.trainer import TrainConfig, train

pytestmark = pytest.mark.slow


SMALL = ModelConfig(backbone="resnet18", target_hidden=128, dropout=0.0)  # memorise fast


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> dict[str, str]:
    return synth_shards(tmp_path_factory.mktemp("shards"), 6, 3, sav_seed=1, kitti_seed=3)


def cfg(**kw) -> TrainConfig:
    base = dict(backbone="resnet18", model=SMALL, top_hidden=128, batch_size=4, lr=0.003, augment=False, seed=0)
    return TrainConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def stage1_run(shards, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("s1") / "run"
    # the paper's BR-3 input (learn's is enc): the features reach BR-3, and stage 2 must keep it
    train(cfg(data=[shards["sav"]], val_data=[shards["sav"]], out=str(out), cache_features=True,
              standardize_features=True, epochs=15, br3_input="feat+enc", top_layers=8))
    return out


def metrics(out: Path) -> list[dict]:
    return [json.loads(ln) for ln in (out / "metrics.jsonl").read_text().splitlines()]


def test_stage1_loss_falls_with_cached_features(stage1_run):
    m = metrics(stage1_run)
    assert [r["epoch"] for r in m] == list(range(15))
    assert m[-1]["train_loss"] < 0.3 * m[0]["train_loss"], [r["train_loss"] for r in m]
    assert all(r["stage"] == 1 and r["val_loss"] is not None and r["samples_per_s"] > 0 for r in m)


def test_run_dir_files_and_weights_only_checkpoints(stage1_run):
    assert (stage1_run / "loss.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    conf = json.loads((stage1_run / "config.json").read_text())
    assert conf["stage"] == 1 and conf["model"]["backbone"] == "resnet18" and conf["cache_features"]
    assert (stage1_run / "features" / "train.json").exists()
    for name in ("last.pt", "best.pt"):
        ck = torch.load(stage1_run / name, weights_only=True)
        assert ck["config"] == conf
        assert set(ck) >= {"model", "epoch", "step", "config", "feature_norm"}
        assert ck["feature_norm"]["mean"].shape == (512,)
        if name == "last.pt":  # the resume state; best.pt is weights only
            assert set(ck) >= {"optimizer", "scheduler", "resume"}
            assert ck["resume"]["version"] == 1 and ck["resume"]["step"] == ck["step"]
        else:
            assert not {"optimizer", "scheduler", "resume"} & set(ck)
    last = torch.load(stage1_run / "last.pt", weights_only=True)
    assert last["epoch"] == 15 and last["step"] == metrics(stage1_run)[-1]["steps"]


def _copy_cache(src: Path, dst: Path) -> None:
    dst.mkdir(parents=True)
    shutil.copytree(src / "features", dst / "features")


def test_resume_with_cache_matches_straight_run(stage1_run, shards, tmp_path):
    """2 epochs straight vs stopped mid-epoch (max_steps) + resumed to 1 epoch + resumed to 2."""
    a, b = tmp_path / "a", tmp_path / "b"
    for d in (a, b):
        _copy_cache(stage1_run, d)
    common = dict(data=[shards["sav"]], cache_features=True, standardize_features=True, views=1)
    train(cfg(out=str(a), epochs=2, **common))
    train(cfg(out=str(b), epochs=2, max_steps=3, **common))
    assert torch.load(b / "last.pt", weights_only=True)["resume"]["epoch_step"] == 3
    train(cfg(out=str(b), epochs=1, resume=True, **common))
    train(cfg(out=str(b), epochs=2, resume=True, **common))
    ka, kb = (torch.load(d / "last.pt", weights_only=True) for d in (a, b))
    assert ka["step"] == kb["step"] == metrics(a)[-1]["steps"]
    assert [r["epoch"] for r in metrics(b)] == [0, 1]
    assert metrics(a)[-1]["train_loss"] == pytest.approx(metrics(b)[-1]["train_loss"], rel=1e-6)
    for k, v in ka["model"].items():
        assert torch.equal(v, kb["model"][k]), k


def test_resume_streaming_with_augmentation(shards, tmp_path):
    """No cache: BR-1 runs each step, augmentation on, the stream resumed mid-epoch."""
    sub = [shards["kitti"]]
    common = dict(data=sub, augment=True, augment_p=0.5, batch_size=4, lr=0.001, cache_features=False)
    train(cfg(out=str(tmp_path / "a"), epochs=2, **common))
    train(cfg(out=str(tmp_path / "b"), epochs=2, max_steps=1, **common))
    st = torch.load(tmp_path / "b" / "last.pt", weights_only=True)["resume"]
    assert st["epoch_step"] == 1 and st["stream"]["consumed"]
    train(cfg(out=str(tmp_path / "b"), epochs=2, resume=True, **common))
    ka, kb = (torch.load(tmp_path / d / "last.pt", weights_only=True) for d in "ab")
    assert ka["step"] == kb["step"] > 2
    for k, v in ka["model"].items():
        assert torch.equal(v, kb["model"][k]), k


def test_resume_with_another_br3_is_refused_naming_both_values(shards, tmp_path):
    """A run started under another BR-3 size (a recipe changed since) resumes only with the
    saved values: last.pt's weights fit them."""
    run = dict(data=[shards["sav"]], out=str(tmp_path / "r"), cache_features=True, epochs=2)
    train(cfg(max_steps=1, top_layers=3, **run))
    with pytest.raises(ValueError, match=r"--resume with other settings than .*last\.pt: top_layers \(saved 3, now 4\)$"):
        train(cfg(resume=True, **run))
    train(cfg(resume=True, top_layers=3, **run))
    assert metrics(tmp_path / "r")[-1]["epoch"] == 1


def test_stage1_on_the_front_box_alone_never_runs_br1(shards, tmp_path, monkeypatch):
    """br3_input enc: the cache holds annotations only (no crop decoded, BR-1 never run) and
    trains BR-2/BR-3 to the same weights as a cache with BR-1's features (which BR-3 ignores);
    then the stage-1 checkpoint still predicts from images and feeds a stage 2."""
    from monobev_data.train import features as F

    common = dict(data=[shards["kitti"]], val_data=[shards["kitti"]], cache_features=True, epochs=3, br3_input="enc")
    train(cfg(out=str(tmp_path / "with"), standardize_features=True, **common))  # statistics need the features
    real = F.model_features
    monkeypatch.setattr(F, "model_features", lambda *a: pytest.fail("BR-1 ran for a stage 1 on the front box alone"))
    train(cfg(out=str(tmp_path / "without"), **common))
    monkeypatch.setattr(F, "model_features", real)
    dims = {d: {F.read_feature_meta(p[: -len(".index.parquet")])["dim"]
                for p in map(str, (tmp_path / d / "features").glob("*.index.parquet"))} for d in ("with", "without")}
    assert dims == {"with": {512}, "without": {0}}
    a, b = (torch.load(tmp_path / d / "last.pt", weights_only=True)["model"] for d in ("with", "without"))
    for k in a:
        if k.startswith(("box_encoder.", "top_head.")):
            assert torch.equal(a[k], b[k]), k
    summary = predict(tmp_path / "without" / "best.pt", [shards["kitti"]], tmp_path / "pred", batch_size=8)
    assert summary["objects"] > 0 and summary["stage"] == 1
    train(cfg(stage=2, init=str(tmp_path / "without" / "best.pt"), data=[shards["kitti"]], out=str(tmp_path / "s2"),
              cache_features=True, epochs=1))
    assert metrics(tmp_path / "s2")[-1]["stage"] == 2


def test_stage2_trains_only_br4_then_predict(stage1_run, shards, tmp_path):
    out, ft = tmp_path / "s2", tmp_path / "ft"
    # the SAV stage 1 fine-tuned into KITTI's top-view frame first (the paper's path)
    # BR-3's size left to the recipe (learn: 256 x 4): the fine-tune and stage 2 keep --init's 128 x 8
    lean = dict(top_hidden=None, top_layers=None)
    train(cfg(init=str(stage1_run / "best.pt"), data=[shards["kitti"]], out=str(ft), cache_features=True, epochs=1,
              **lean))
    train(cfg(stage=2, init=str(ft / "best.pt"), data=[shards["kitti"]], out=str(out),
              cache_features=True, epochs=2, model=ModelConfig(), **lean))
    s1 = torch.load(ft / "best.pt", weights_only=True)
    s2 = torch.load(out / "last.pt", weights_only=True)
    for c in (s1["config"], s2["config"]):  # architecture from --init
        assert (c["top_hidden"], c["top_layers"], c["model"]["top_hidden"], c["model"]["top_layers"]) == (128, 8, 128, 8)
    assert s2["config"]["stage"] == 2
    s1 = s1["model"]
    # BR-3's input too, though this run's recipe (learn) says enc
    assert s2["config"]["model"]["br3_input"] == s2["config"]["br3_input"] == "feat+enc"
    changed = {k.split(".")[0] for k, v in s2["model"].items() if not torch.equal(v, s1[k])}
    assert changed == {"target_head"}
    assert metrics(out)[-1]["stage"] == 2

    pred = tmp_path / "pred"
    summary = predict(out / "last.pt", [shards["kitti"]], pred, batch_size=8, kitti_frames=["999999"])
    t = pq.read_table(pred / "predictions.parquet").to_pylist()
    assert len(t) == summary["objects"] > 0
    for r in t:
        assert len(r["pred_top_box"]) == 4 and len(r["pred_target"]) == 8
        assert r["top_box_frame"] == "kitti_bev_80x100m" and len(r["pred_top_box_m"]) == 4
        assert (r["top_iou"] is None) == (r["gt_top_box"] is None)
        assert -np.pi <= r["pred_alpha"] < np.pi and r["pred_location"][2] > 0
    frames = {r["frame"] for r in t}
    files = {p.stem: p for p in (pred / "kitti").glob("*.txt")}
    assert set(files) == frames | {"999999"} and files["999999"].read_text() == ""
    for f in frames:
        text = files[f].read_text()
        objs = parse_label_file(text, str(files[f]), result=True)
        rows = sorted((r for r in t if r["frame"] == f), key=lambda r: r["object_index"])
        assert [o.cls for o in objs] == [r["class"] for r in rows]
        assert all(len(ln.split()) == 16 and o.score == 1.0 for ln, o in zip(text.splitlines(), objs))
        assert objs[0].rotation_y == pytest.approx(rows[0]["pred_rotation_y"], abs=1e-4)


def test_predict_stage1_has_no_3d_columns(stage1_run, shards, tmp_path):
    s = predict(stage1_run / "best.pt", shards["sav"], tmp_path / "p", batch_size=16)
    t = pq.read_table(tmp_path / "p" / "predictions.parquet")
    assert "pred_location" not in t.column_names and s["kitti_dir"] is None
    assert t.column("pred_top_box_m").null_count == len(t)  # the SAV frame has no metric mapping
    assert t.column("top_iou").null_count == 0


def test_cli(stage1_run, shards, tmp_path):
    from typer.testing import CliRunner

    from monobev_data.pipeline.cli import app

    runner = CliRunner()
    r = runner.invoke(app, ["train", "stage1", "--data", str(tmp_path / "nope"), "--out", str(tmp_path / "o")])
    assert r.exit_code == 1 and "error:" in r.output and "Traceback" not in r.output
    r = runner.invoke(app, ["train", "stage2", "--data", shards["kitti"], "--out", str(tmp_path / "o"),
                            "--init", str(tmp_path / "missing.pt")])
    assert r.exit_code == 1 and "checkpoint not found" in r.output
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    r = runner.invoke(app, ["predict", "--checkpoint", str(bad), "--data", shards["sav"], "--out", str(tmp_path / "p")])
    assert r.exit_code == 1 and r.output.startswith("error:") and "Traceback" not in r.output
    # a real (cached) run through the command line
    _copy_cache(stage1_run, tmp_path / "cli")
    r = runner.invoke(app, ["train", "stage1", "--data", shards["sav"], "--out", str(tmp_path / "cli"),
                                      "--backbone", "resnet18", "--cache-features", "--standardize-features",
                                      "--epochs", "1", "--batch-size", "4", "--lr", "0.001", "--no-augment"])
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "cli" / "config.json").read_text())["lr"] == 0.001
    assert "reusing" in r.output


def test_progress_lines_in_predict_and_training_epochs(stage1_run, shards, tmp_path, capsys, monkeypatch):
    """Off a terminal: plain lines (no carriage returns) for predict and the steps of an epoch; none when quiet."""
    from monobev_data.pipeline import progress

    monkeypatch.setattr(progress, "INTERVAL_S", 0.0)
    predict(stage1_run / "best.pt", shards["sav"], tmp_path / "p", batch_size=4)
    _copy_cache(stage1_run, tmp_path / "r")
    train(cfg(data=[shards["sav"]], out=str(tmp_path / "r"), cache_features=True, standardize_features=True, epochs=1))
    err = capsys.readouterr().err
    assert "\r" not in err
    assert any(ln.startswith("predict: ") and " obj" in ln for ln in err.splitlines()), err
    assert any(ln.startswith("stage 1 (SAV) epoch 1/1: ") and " step" in ln for ln in err.splitlines()), err
    predict(stage1_run / "best.pt", shards["sav"], tmp_path / "q", batch_size=4, progress=False)
    _copy_cache(stage1_run, tmp_path / "r2")
    train(cfg(data=[shards["sav"]], out=str(tmp_path / "r2"), cache_features=True, standardize_features=True, epochs=1,
              progress=False))
    err = capsys.readouterr().err
    assert "predict:" not in err and not any(ln.startswith("stage 1 (SAV) epoch 1/1: ") for ln in err.splitlines()), err


def test_training_batches_carry_uint8_images_the_model_normalises(shards):
    """The workers hand over uint8 crops (a quarter of the float bytes); normalised on the
    device they are exactly the float images of the public to_tensors."""
    from monobev_data.pipeline.format.stream import open_dataset
    from monobev_data.pipeline.format.tensors import normalize_images, to_tensors
    from monobev_data.train.batches import StreamBatches

    c = cfg(data=[shards["sav"]], workers=1)
    batch = next(StreamBatches(c, c.data, None, 1, False).batches(0, 0, None))
    assert batch["image"].dtype == torch.uint8 and batch["image"].shape == (4, 3, 224, 224)
    floats = [to_tensors(it)["image"] for it, _ in zip(open_dataset(shards["sav"], images=("front",)), range(4))]
    assert torch.equal(normalize_images(batch["image"]), torch.stack(floats))


def test_adamw_is_fused_where_torch_has_the_kernel_and_steps_like_the_plain_one():
    from monobev_data.train.trainer import adamw

    torch.manual_seed(0)
    w = [torch.nn.Parameter(torch.randn(5, 3)), torch.nn.Parameter(torch.randn(3))]
    ref = [torch.nn.Parameter(p.detach().clone()) for p in w]
    opt, plain = adamw(w, 0.01, 0.1), torch.optim.AdamW(ref, lr=0.01, weight_decay=0.1)
    cpu_kernel = tuple(int(x) for x in torch.__version__.split(".")[:2]) >= (2, 4)
    assert bool(opt.param_groups[0]["fused"]) is cpu_kernel  # older torch: the plain loop, no error
    for step in range(5):
        for o, ps in ((opt, w), (plain, ref)):
            o.zero_grad()
            sum((p * (step + 1.0)).square().sum() for p in ps).backward()
            o.step()
    for a, b in zip(w, ref):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
