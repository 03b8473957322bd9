"""The paper's metrics from predictions: hand-computed top-view rows, errors, and `eval` end to end."""

import json
import math

import pytest
from typer.testing import CliRunner

from monobev_data.pipeline.eval import top_view as E
from monobev_data.pipeline.cli import app


def row(iou, cls="Car", diff=0, **kw):
    return {"top_iou": iou, "class": cls, "difficulty": diff, **kw}


def test_single_point_ap_hand_computed():
    assert E.single_point_ap(1.0, E.R11) == 100.0 and E.single_point_ap(1.0, E.R40) == 100.0
    assert E.single_point_ap(0.9, E.R11) == pytest.approx(100 * 0.9 * 10 / 11)  # r = 0, .1, .., .9
    assert E.single_point_ap(0.5, E.R40) == pytest.approx(100 * 0.5 * 20 / 40)
    assert E.single_point_ap(0.0, E.R11) == 0.0


def test_top_rows_hit_rate_and_cumulative_difficulty():
    rows = [row(0.95, diff=0), row(0.6, diff=1), row(0.4, diff=2), row(0.8, cls="Van", diff=-1), row(None)]
    out = {(r["class"], r["iou"], r["difficulty"]): r for r in E.top_rows(rows)}
    assert out["Car", 0.5, "easy"]["hit_rate"] == 1.0 and out["Car", 0.5, "easy"]["n_gt"] == 1
    assert out["Car", 0.5, "moderate"]["hit_rate"] == 1.0 and out["Car", 0.5, "moderate"]["n_gt"] == 2
    assert out["Car", 0.5, "hard"]["hit_rate"] == pytest.approx(2 / 3)
    assert out["Car", 0.9, "hard"]["hit_rate"] == pytest.approx(1 / 3)
    assert out["all", 0.75, "hard"]["n_gt"] == 3  # the Van is ignored (difficulty -1), the None has no GT
    assert math.isnan(out["Van", 0.5, "easy"]["hit_rate"]) and out["Van", 0.5, "easy"]["ap_r11"] is None
    sav = E.top_rows([row(0.7, cls="Vehicle", diff=-1), row(0.2, cls="Vehicle", diff=-1)])
    assert {r["difficulty"] for r in sav} == {"all"} and sav[0]["hit_rate"] == 0.5


def test_error_summary_wraps_yaw():
    r = {"location": [1.0, 1.6, 20.0], "pred_location": [1.5, 1.6, 22.0], "dimensions_hwl": [1.5, 1.6, 4.0],
         "pred_dimensions_hwl": [1.4, 1.6, 4.5], "rotation_y": 3.1, "pred_rotation_y": -3.1}
    e = E.error_summary([r])
    assert e["depth_m"]["mean"] == pytest.approx(2.0) and e["lateral_m"]["mean"] == pytest.approx(0.5)
    assert e["length_m"]["mean"] == pytest.approx(0.5) and e["yaw_deg"]["mean"] == pytest.approx(math.degrees(2 * math.pi - 6.2))


@pytest.mark.slow
def test_eval_end_to_end_stage1_and_stage2(tmp_path):
    from builders import car, kitti_tree
    from monobev_data.pipeline import convert as C

    frames = {f"{i:06d}": [car(5 + 3 * i, 5, 60 + 2 * i, 50, z=20.0 + i), car(70, 10, 120, 60, z=35.0)] for i in range(4)}
    src = kitti_tree(tmp_path / "k", frames)
    C.convert_kitti(src, tmp_path / "shards", C.Options("kitti"), workers=1, progress=False)
    runner = CliRunner()
    base = ["--data", str(tmp_path / "shards"), "--backbone", "resnet18", "--epochs", "1", "--batch-size", "4", "--no-augment"]
    r = runner.invoke(app, ["train", "stage1", *base, "--out", str(tmp_path / "s1"), "--cache-features"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["eval", "--checkpoint", str(tmp_path / "s1/last.pt"), "--data", str(tmp_path / "shards"), "--out", str(tmp_path / "e1")])
    assert r.exit_code == 0, r.output
    res = json.loads((tmp_path / "e1/results.json").read_text())
    assert res["stage"] == 1 and res["objects"] == 8 and not res["errors"]
    assert {r["metric"] for r in res["rows"]} == {"top"} and all(0 <= r["hit_rate"] <= 1 for r in res["rows"] if r["n_gt"])
    r = runner.invoke(app, ["train", "stage2", "--init", str(tmp_path / "s1/last.pt"), "--data", str(tmp_path / "shards"),
                            "--epochs", "1", "--batch-size", "4", "--no-augment", "--depth-form", "box_height",
                            "--out", str(tmp_path / "s2")])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["eval", "--checkpoint", str(tmp_path / "s2/last.pt"), "--data", str(tmp_path / "shards"),
                            "--out", str(tmp_path / "e2"), "--kitti-gt", str(src)])
    assert r.exit_code == 0, r.output
    res = json.loads((tmp_path / "e2/results.json").read_text())
    metrics = {r["metric"] for r in res["rows"]}
    assert {"top", "bbox", "bev", "3d"} <= metrics and res["errors"]["depth_m"]["n"] == 8
    assert "| top | all | 0.5 |" in (tmp_path / "e2/results.md").read_text()
    assert json.loads((tmp_path / "s2/config.json").read_text())["model"]["depth_form"] == "box_height"
    assert all(math.isfinite(v) for r in res["rows"] if r["metric"] == "bev" for v in (r["ap_r40"],) if v == v)
    # the ground truth rebuilt from the shards: also by distance band (the cars are 20-23 m and 35 m away)
    r = runner.invoke(app, ["eval", "--checkpoint", str(tmp_path / "s2/last.pt"), "--data", str(tmp_path / "shards"),
                            "--out", str(tmp_path / "e3"), "--position", "fit2d"])
    assert r.exit_code == 0, r.output
    bands = json.loads((tmp_path / "e3/results.json").read_text())["bands"]
    assert [(b["band"], b["objects"]) for b in bands] == [("0-20", 0), ("20-40", 8), ("40+", 0)]
    mid = bands[1]
    assert {r["metric"] for r in mid["rows"]} == {"bev", "3d"} and mid["errors"]["Car"]["depth_m"]["n"] == 8
    assert bands[0]["rows"] == [] and bands[0]["errors"] == {}
