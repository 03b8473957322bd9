"""`monobev-data demo` at a tiny setting, end to end: what it prints, the pictures it leaves,
what it keeps on disk (one weights-only checkpoint)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import pytest
import torch
from typer.testing import CliRunner

from monobev_data.pipeline.cli import app
from test_viz import count_rgb


def run(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


def _du(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


@pytest.mark.slow
def test_demo_end_to_end_small_and_says_where_it_ended(tmp_path):
    out = tmp_path / "d"
    r = run("demo", "--out", out, "--kitti-frames", 6, "--sav-frames", 4, "--workers", 1, "--epochs", 2)
    assert r.exit_code == 0, r.output
    lines = r.output.strip().splitlines()
    assert lines[-1].startswith("done in ") and lines[-1].endswith(f" s, pictures in {out / 'pictures'}"), lines[-1]
    for label in ("stage 0 (KITTI+SAV)", "stage 1 (SAV)", "stage 1 (KITTI)", "stage 2 (KITTI)"):
        assert f"{label}: " in r.output, label
    # per-epoch lines condensed to each run's first and last epoch
    assert sum(" epoch " in ln and " train " in ln for ln in lines) == 2 * 4, r.output
    assert len(lines) < 75, len(lines)
    # one checkpoint left, the demo's model, weights only; nothing else of that size
    kept = sorted(p.relative_to(out).as_posix() for p in out.rglob("*.pt"))
    assert kept == ["runs/kitti_stage2/best.pt"], kept
    assert not {"optimizer", "resume"} & set(torch.load(out / kept[0], weights_only=True))
    assert _du(out) < 70e6, _du(out)
    assert r.output.count("rejected 0") == 3
    assert "evaluation, sav held-out" in r.output and "evaluation, kitti held-out" in r.output
    pics = sorted(p.name for p in (tmp_path / "d/pictures").iterdir())
    assert pics == ["crops_contact_sheet.png", "kitti_frame_and_bev.png", "kitti_frames_2d_boxes.png", "kitti_histograms.png",
                    "kitti_val_predictions_bev.png", "loss_backbone.png", "loss_kitti_stage1.png", "loss_kitti_stage2.png",
                    "loss_sav_stage1.png", "sav_front_and_birdseye.png", "sav_histograms.png"]
    res = json.loads((tmp_path / "d/eval/kitti/results.json").read_text())
    assert res["stage"] == 2 and {"top", "aos", "bev", "3d"} <= {r["metric"] for r in res["rows"]}
    assert "pretraining BR-1" in r.output and "| yaw_deg |" in r.output and "| aos |" in r.output
    # the stages ran on the pretrained BR-1 with the learn recipe's BR-3 input
    s1 = json.loads((tmp_path / "d/runs/sav_stage1/config.json").read_text())
    assert s1["backbone_weights"].endswith("backbone.pt") and s1["model"]["br3_input"] == "enc"
    for p in (tmp_path / "d/pictures").iterdir():
        assert cv2.imread(str(p)) is not None
    # the SAV pair is `show`'s figure over the real (rendered) bird's-eye frame; predictions are blue
    sav = cv2.imread(str(tmp_path / "d/pictures/sav_front_and_birdseye.png"))[:, 820:]
    assert (sav.min(axis=-1) < 200).mean() > 0.5
    val = cv2.imread(str(tmp_path / "d/pictures/kitti_val_predictions_bev.png"))
    assert count_rgb(val[:, val.shape[1] // 2:], (0, 0, 255), tol=40) > 50
