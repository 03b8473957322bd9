"""Pictures and statistics: `show`, `stats`, the demo, and the range report's arithmetic."""

import cv2
import pytest
from typer.testing import CliRunner

from builders import car, kitti_tree
from monobev_data.pipeline.viz import plots
from monobev_data.pipeline.cli import app

runner = CliRunner()


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    d = tmp_path_factory.mktemp("viz")
    src = kitti_tree(d / "k", {"000000": [car(5, 5, 50, 50), car(60, 10, 120, 60, z=120.0)], "000001": [car(10, 10, 40, 40)]})
    assert run("convert", "kitti", src, d / "out", "--workers", 1).exit_code == 0
    return src, d / "out"


def test_stats_range_report_and_histograms(shards, tmp_path):
    _, out = shards
    r = run("stats", out, "--plots", tmp_path / "p")
    assert r.exit_code == 0, r.output
    # z = 120 m: Z = (120 - 50) / 50 = 1.4 is outside; its top box too (v = 1 - 121.95/50 < -1)
    z_line = next(ln for ln in r.output.splitlines() if ln.startswith("Z "))
    assert z_line.split()[1:3] == ["3", "1"]
    top_line = next(ln for ln in r.output.splitlines() if ln.startswith("top_box"))
    assert top_line.split()[1:3] == ["3", "1"]
    img = cv2.imread(str(tmp_path / "p" / "histograms.png"))
    assert img is not None and img.shape[1] > 800


def test_show_from_shards_and_from_source(shards, tmp_path):
    src, out = shards
    for args in ((out,), (out, "--src", src), (src,)):
        png = tmp_path / f"show{len(args)}.png"
        r = run("show", *args, "--frame", "000000", "--out", png)
        assert r.exit_code == 0 and "(2 objects)" in r.output, r.output
        assert cv2.imread(str(png)).shape[0] > 300
    r = run("show", out, "--frame", "999999", "--out", tmp_path / "x.png")
    assert r.exit_code == 1 and "no samples of frame '999999'" in r.output


def test_show_from_an_sav_source(tmp_path, sav_root):
    r = run("show", sav_root, "--frame", "004190.jpg", "--out", tmp_path / "s.png")
    assert r.exit_code == 0 and "(1 objects)" in r.output, r.output
    assert cv2.imread(str(tmp_path / "s.png")) is not None


def test_range_report_counts_only_known_values():
    rows = [{"target": [2.0] * 8, "target_mask": [False] * 8, "top_box": None},
            {"target": [0.5, 0, 1.5, 0, 0, 0, 0, 1], "target_mask": [True] * 8, "top_box": [-1.2, 0, 0, 0]}]
    rep = {r["field"]: r for r in plots.range_report(rows)}
    assert rep["X"]["known"] == 1 and rep["X"]["outside"] == 0
    assert rep["Z"]["outside"] == 1 and rep["Z"]["share"] == 1.0
    assert rep["top_box"] == {"field": "top_box", "known": 1, "outside": 1, "share": 1.0}


def test_demo_end_to_end(tmp_path):
    r = run("demo", "--out", tmp_path / "d", "--kitti-frames", 6, "--sav-frames", 4, "--workers", 1, "--epochs", 2)
    assert r.exit_code == 0, r.output
    assert r.output.count("rejected 0") == 3
    assert "evaluation, sav held-out" in r.output and "evaluation, kitti held-out" in r.output
    pics = sorted(p.name for p in (tmp_path / "d/pictures").iterdir())
    assert pics == ["crops_contact_sheet.png", "kitti_frame_and_bev.png", "kitti_frames_2d_boxes.png", "kitti_histograms.png",
                    "kitti_val_predictions_bev.png", "loss_kitti_stage1.png", "loss_kitti_stage2.png", "loss_sav_stage1.png",
                    "sav_front_and_birdseye.png"]
    res = __import__("json").loads((tmp_path / "d/eval/kitti/results.json").read_text())
    assert res["stage"] == 2 and {"top", "bev", "3d"} <= {r["metric"] for r in res["rows"]}
    for p in (tmp_path / "d/pictures").iterdir():
        assert cv2.imread(str(p)) is not None
