"""What a run trained on: datasets by content (cache, resume, records), the top-view frame
(stage 2 / predict refuse a stage 1 of another frame, stage 1 --init fine-tunes into it),
checkpoints that are not complete. Tiny runs: resnet18 random init at 32 px, small heads."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from typer.testing import CliRunner

from builders import synth_shards
from monobev_data.pipeline.cli import app
from monobev_data.pipeline.convert import Options, convert_kitti
from monobev_data.pipeline.format import tables
from monobev_data.pipeline.geometry.fit import fit_translation
from monobev_data.pipeline.geometry.targets import KITTI_TOP_FRAME, SAV_TOP_FRAME
from monobev_data.train.checkpoint import load_checkpoint
from monobev_data.train.model import ModelConfig
from monobev_data.train.predict import predict
from monobev_data.train.trainer import TrainConfig, train

SMALL = ModelConfig(backbone="resnet18", target_hidden=64, target_layers=3, dropout=0.0)


def cfg(**kw) -> TrainConfig:
    base = dict(backbone="resnet18", model=SMALL, top_hidden=64, top_layers=3, batch_size=4, lr=0.003, augment=False,
                seed=0, image_size=32,
                cache_features=True, epochs=1)
    return TrainConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> dict[str, str]:
    return synth_shards(tmp_path_factory.mktemp("prov"), 6, 3, sav_seed=1, kitti_seed=3)


@pytest.fixture(scope="module")
def sav_stage1(shards, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sav_s1") / "run"
    train(cfg(data=[shards["sav"]], out=str(out), epochs=2))
    return out


def _relabel(src: Path) -> None:
    """Move every labelled object of the first frame 1 m further away (other labels, same frames)."""
    label = sorted((src / "training" / "label_2").glob("*.txt"))[0]
    lines = []
    for ln in label.read_text().splitlines():
        f = ln.split()
        if f[0] != "DontCare":
            f[13] = f"{float(f[13]) + 1.0:.2f}"
        lines.append(" ".join(f))
    label.write_text("\n".join(lines) + "\n")


@pytest.mark.slow  # trains three runs
def test_reconverted_data_rebuilds_the_cache_and_resume_keeps_its_version(shards, tmp_path, capsys):
    src, data = tmp_path / "kitti", tmp_path / "kitti_sh"
    shutil.copytree(Path(shards["root"]) / "kitti", src)
    convert_kitti(src, data, Options("kitti", shard_size=8), progress=False)
    run_a, run_b = tmp_path / "a", tmp_path / "b"
    train(cfg(data=[str(data)], out=str(run_a)))
    train(cfg(data=[str(data)], out=str(run_b)))
    first = json.loads((run_a / "config.json").read_text())["datasets"]["train"][0]
    assert first["version"] == 1 and first["dataset"] == "kitti" and len(first["digest"]) == 64
    capsys.readouterr()

    _relabel(src)
    convert_kitti(src, data, Options("kitti", shard_size=8), progress=False)  # version 2, other labels
    train(cfg(data=[str(data)], out=str(run_a)))
    out = capsys.readouterr().out
    assert "reusing" not in out and "feature cache train:" in out, out
    conf = json.loads((run_a / "config.json").read_text())
    now = conf["datasets"]["train"][0]
    assert now["version"] == 2 and now["digest"] != first["digest"]
    for name in ("best.pt", "last.pt"):
        assert torch.load(run_a / name, weights_only=True)["config"]["datasets"] == conf["datasets"]

    # --resume reads the version it started on; naming another one with other content is refused
    train(cfg(data=[str(data)], out=str(run_b), epochs=2, resume=True))
    assert json.loads((run_b / "config.json").read_text())["datasets"]["train"][0] == first
    with pytest.raises(ValueError, match=r"--resume with other data than .*version 1 digest .*now version 2"):
        train(cfg(data=[str(data)], out=str(run_b), epochs=3, resume=True, version=2))


def test_best_is_weights_only_and_keep_one_drops_last(shards, tmp_path):
    train(cfg(data=[shards["kitti"]], out=str(tmp_path / "r"), keep_checkpoints=1))
    best = torch.load(tmp_path / "r" / "best.pt", weights_only=True)
    assert not {"optimizer", "scheduler", "resume"} & set(best) and best["config"]["top_frame"] == KITTI_TOP_FRAME
    assert not (tmp_path / "r" / "last.pt").exists()


def test_stage2_and_predict_refuse_a_stage1_of_another_frame(sav_stage1, shards, tmp_path):
    ck = sav_stage1 / "best.pt"
    assert load_checkpoint(ck)["config"]["top_frame"] == SAV_TOP_FRAME
    with pytest.raises(ValueError, match=r"sav_birdseye frame, the data is in the kitti_bev_80x100m frame.*"
                                         r"train stage1 --init .*best.pt --data"):
        train(cfg(stage=2, init=str(ck), data=[shards["kitti"]], out=str(tmp_path / "s2")))
    assert not (tmp_path / "s2" / "last.pt").exists()
    with pytest.raises(ValueError, match="fine-tune stage 1 into it first"):
        predict(ck, [shards["kitti"]], tmp_path / "p")
    r = CliRunner().invoke(app, ["eval", "--checkpoint", str(ck), "--data", shards["kitti"], "--out", str(tmp_path / "e")])
    assert r.exit_code == 1 and r.output.startswith("error:") and len(r.output.strip().splitlines()) == 1, r.output
    assert "train stage1 --init" in r.output


@pytest.mark.slow  # trains stage 1 and stage 2
def test_stage1_init_fine_tunes_into_the_data_frame_then_stage2_runs(sav_stage1, shards, tmp_path):
    init = sav_stage1 / "best.pt"
    ft = tmp_path / "ft"
    train(cfg(stage=1, init=str(init), data=[shards["kitti"]], out=str(ft), lr=1e-12))
    tuned, start = (torch.load(p, weights_only=True) for p in (ft / "best.pt", init))
    assert tuned["config"]["top_frame"] == KITTI_TOP_FRAME and tuned["config"]["init"] == str(init)
    heads = [k for k in start["model"] if k.startswith("top_head.")]
    assert heads and all(torch.allclose(tuned["model"][k], start["model"][k], atol=1e-6) for k in heads)
    fresh = tmp_path / "fresh"
    train(cfg(stage=1, data=[shards["kitti"]], out=str(fresh), lr=1e-12))
    other = torch.load(fresh / "best.pt", weights_only=True)["model"]
    assert not all(torch.allclose(other[k], start["model"][k], atol=1e-6) for k in heads)
    train(cfg(stage=2, init=str(ft / "best.pt"), data=[shards["kitti"]], out=str(tmp_path / "s2")))
    assert torch.load(tmp_path / "s2" / "best.pt", weights_only=True)["config"]["top_frame"] == KITTI_TOP_FRAME

    # the geometry refinement: an untruncated object's location is the fit of its 2D box
    for position in ("br4", "fit2d", "br3"):
        predict(tmp_path / "s2" / "best.pt", [shards["kitti"]], tmp_path / position, position=position)
    br4, fit, br3 = (pq.read_table(tmp_path / p / "predictions.parquet").to_pylist() for p in ("br4", "fit2d", "br3"))
    for a, c in zip(br4, br3):  # br3: x and z the centre of BR-3's top box, the rest BR-4's
        xmin, zmin, xmax, zmax = c["pred_top_box_m"]
        assert c["pred_location"] == pytest.approx([(xmin + xmax) / 2, a["pred_location"][1], (zmin + zmax) / 2])
        assert a["pred_dimensions_hwl"] == c["pred_dimensions_hwl"] and a["pred_rotation_y"] == c["pred_rotation_y"]
    samples = {r["key"]: r for r in tables.read_table(shards["kitti"]).to_pylist()}
    checked = 0
    for a, b in zip(br4, fit):
        s = samples[a["key"]]
        assert a["pred_dimensions_hwl"] == b["pred_dimensions_hwl"] and a["pred_rotation_y"] == b["pred_rotation_y"]
        if s["truncated"] > 0:
            assert a["pred_location"] == b["pred_location"]
            continue
        want, _ = fit_translation(s["front_box_px"], b["pred_dimensions_hwl"], b["pred_rotation_y"], s["P2"])
        assert np.allclose(b["pred_location"], want) and not np.allclose(a["pred_location"], want)
        checked += 1
    assert checked > 0


def test_predict_and_eval_print_the_digest_and_read_a_pinned_version(sav_stage1, shards, tmp_path):
    digest = json.loads((Path(shards["sav"]) / "manifest.json").read_text())
    runner = CliRunner()
    r = runner.invoke(app, ["predict", "--checkpoint", str(sav_stage1 / "best.pt"), "--data", shards["sav"],
                            "--out", str(tmp_path / "p"), "--version", "1", "--workers", "0"])
    assert r.exit_code == 0, r.output
    line = next(ln for ln in r.output.splitlines() if ln.startswith("data: "))
    from monobev_data.pipeline.format.versions import shards_digest
    assert f"version 1 digest {shards_digest(digest)[:16]}" in line
    r = runner.invoke(app, ["predict", "--checkpoint", str(sav_stage1 / "best.pt"), "--data", shards["sav"],
                            "--out", str(tmp_path / "q"), "--version", "7", "--workers", "0"])
    assert r.exit_code == 1 and "no version 7" in r.output
    r = runner.invoke(app, ["eval", "--checkpoint", str(sav_stage1 / "best.pt"), "--data", shards["sav"],
                            "--out", str(tmp_path / "e"), "--workers", "0"])
    assert r.exit_code == 0 and r.output.startswith(f"data: {shards['sav']} version 1 digest"), r.output


def test_a_checkpoint_with_its_tag_and_no_body_is_one_line(shards, tmp_path):
    bad = tmp_path / "empty.pt"
    torch.save({"format": "monobev-checkpoint", "version": 1}, bad)
    with pytest.raises(ValueError, match="with no model, config, epoch, step: not a complete checkpoint"):
        load_checkpoint(bad)
    r = CliRunner().invoke(app, ["predict", "--checkpoint", str(bad), "--data", shards["sav"], "--out", str(tmp_path / "p")])
    assert r.exit_code == 1 and "KeyError" not in r.output and "not a complete checkpoint" in r.output
    assert len(r.output.strip().splitlines()) == 1


def test_training_streams_through_the_shard_cache(shards, tmp_path):
    """--cache-dir: the run keeps every shard and table it read, by sha256, and a second
    run reads them from there (here with the dataset's shards and tables gone)."""
    data = tmp_path / "sav"
    shutil.copytree(shards["sav"], data)
    cache = tmp_path / "cache"
    train(cfg(data=[str(data)], out=str(tmp_path / "a"), cache_features=False, cache_dir=str(cache)))
    manifest = json.loads((data / "manifest.json").read_text())
    want = {s["sha256"] for s in manifest["shards"]} | {s["table"]["sha256"] for s in manifest["shards"]}
    assert want <= {p.name for p in cache.iterdir()}
    shutil.rmtree(data / "shards")
    shutil.rmtree(data / "tables")
    train(cfg(data=[str(data)], out=str(tmp_path / "b"), cache_features=False, cache_dir=str(cache)))
    assert (tmp_path / "b" / "best.pt").is_file()


def test_cache_options_are_checked(tmp_path):
    r = CliRunner().invoke(app, ["train", "stage1", "--data", str(tmp_path), "--out", str(tmp_path / "r"),
                                 "--cache-limit", "0"])
    assert r.exit_code == 2 and "--cache-limit" in r.output


def test_predict_reads_each_manifest_once(sav_stage1, shards, tmp_path, monkeypatch):
    """The records come from the stream predict opens (its identity), not from a read of
    the manifest before it (the stream then read the pinned version's record again)."""
    from monobev_data.pipeline.storage.store import Store
    reads, real = [], Store.read_bytes
    monkeypatch.setattr(Store, "read_bytes", lambda self, name, *a: reads.append(name) or real(self, name, *a))
    r = predict(sav_stage1 / "best.pt", [shards["sav"]], tmp_path / "p", progress=False)
    assert [n for n in reads if n == "manifest.json" or n.startswith("_versions")] == ["manifest.json"]
    assert r["datasets"][0]["dataset"] == "sav"


def test_data_records_read_within_one_io_budget(shards, monkeypatch):
    from monobev_data.train import provenance
    budgets, real = [], provenance.Store
    monkeypatch.setattr(provenance, "Store", lambda url, budget=None: budgets.append(budget) or real(url, budget))
    records = provenance.data_records([shards["sav"], shards["kitti"]], None, io_timeout=7.0)
    assert [r["dataset"] for r in records] == ["sav", "kitti"]
    assert len(budgets) == 2 and budgets[0] is budgets[1] and budgets[0].seconds == 7.0


def test_resume_loads_last_pt_once(shards, tmp_path, monkeypatch):
    """resolve_data (the versions it started on) and restore (the state) share one load."""
    from monobev_data.train import trainer
    out = tmp_path / "run"
    train(cfg(data=[shards["sav"]], out=str(out), epochs=2, max_steps=1))
    loads, real = [], trainer.load_checkpoint
    monkeypatch.setattr(trainer, "load_checkpoint", lambda p: loads.append(Path(p).name) or real(p))
    r = train(cfg(data=[shards["sav"]], out=str(out), epochs=2, resume=True))
    assert loads == ["last.pt"] and r["epochs"] == 2
