"""The synthetic generator: geometry-consistent labels, occlusion, SAV boxes, determinism, CLI."""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from monobev_data.pipeline.synth import render
from monobev_data.pipeline.synth import scenes as synth
from monobev_data.pipeline.synth import writers as synth_io
from monobev_data.pipeline.cli import app
from monobev_data.pipeline.sources.kitti import parse_calib, parse_label_file
from monobev_data.pipeline.geometry.targets import wrap_angle

SMALL_SAV = (640, 360)


def devkit_corners(loc, hwl, ry):
    """Independent computeBox3D (KITTI devkit), (8, 3)."""
    h, w, l = hwl
    R = np.array([[math.cos(ry), 0, math.sin(ry)], [0, 1, 0], [-math.sin(ry), 0, math.cos(ry)]])
    x = [l / 2, l / 2, -l / 2, -l / 2, l / 2, l / 2, -l / 2, -l / 2]
    y = [0, 0, 0, 0, -h, -h, -h, -h]
    z = [w / 2, -w / 2, -w / 2, w / 2, w / 2, -w / 2, -w / 2, w / 2]
    return (R @ np.array([x, y, z])).T + np.array(loc)


def reproject(P, loc, hwl, ry):
    c = np.hstack([devkit_corners(loc, hwl, ry), np.ones((8, 1))]) @ P.T
    uv = c[:, :2] / c[:, 2:]
    return np.concatenate([uv.min(0), uv.max(0)])


def tree_digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def read_kitti(root: Path):
    """[(frame, objects, P2 (3, 4))] of a written KITTI tree, parsed with the project parser."""
    out = []
    for lab in sorted((root / "training" / "label_2").glob("*.txt")):
        calib = parse_calib((root / "training" / "calib" / lab.name).read_text())
        out.append((lab.stem, parse_label_file(lab.read_text(), str(lab)), np.array(calib["P2"]).reshape(3, 4)))
    return out


@pytest.fixture(scope="module")
def kitti_tree(tmp_path_factory):
    root = tmp_path_factory.mktemp("kitti")
    summary = synth_io.write_kitti(root, 8, seed=7)
    return root, summary


@pytest.fixture(scope="module")
def sav_tree(tmp_path_factory):
    root = tmp_path_factory.mktemp("sav")
    summary = synth_io.write_sav(root, 6, seed=7, size=SMALL_SAV)
    return root, summary


# --- KITTI -----------------------------------------------------------------------------

def test_kitti_layout_and_parse(kitti_tree):
    root, summary = kitti_tree
    t = root / "training"
    ids = [f"{i:06d}" for i in range(8)]
    for sub, ext in (("image_2", "png"), ("label_2", "txt"), ("calib", "txt")):
        assert sorted(p.stem for p in (t / sub).glob(f"*.{ext}")) == ids
    assert (root / "ImageSets" / "train.txt").read_text().split() == ids[0::2]
    assert (root / "ImageSets" / "val.txt").read_text().split() == ids[1::2]
    assert not list(root.rglob("*.tmp"))
    frames = read_kitti(root)
    classes = {o.cls for _, objs, _ in frames for o in objs}
    assert {"Car", "DontCare"} <= classes
    assert sum(summary["objects"].values()) == sum(len(objs) for _, objs, _ in frames)
    calib = parse_calib((t / "calib" / "000000.txt").read_text())
    assert set(calib) == {"P0", "P1", "P2", "P3", "R0_rect", "Tr_velo_to_cam", "Tr_imu_to_velo"}
    assert calib["P2"][0] == pytest.approx(721.5377) and calib["P2"][3] == pytest.approx(44.85728)
    for lab in (t / "label_2").glob("*.txt"):
        for ln in lab.read_text().splitlines():
            f = ln.split()
            assert len(f) == 15
            if f[0] != "DontCare":  # real-file style: 2 decimals
                assert all(len(v.split(".")[1]) == 2 for i, v in enumerate(f[1:], 1) if i != 2)


@pytest.mark.parametrize("size", [synth.KITTI_SIZE, (621, 188)])
def test_kitti_boxes_reproject(tmp_path, size):
    """The 2D box is the projection of the (rounded) 3D box written in the same file."""
    if size == synth.KITTI_SIZE:
        root = tmp_path / "k"
        synth_io.write_kitti(root, 8, seed=7)
    else:
        root = tmp_path / "small"
        synth_io.write_kitti(root, 8, seed=11, size=size)
    W, H = size
    checked = truncated_seen = 0
    for _, objs, P in read_kitti(root):
        for o in objs:
            if o.cls == "DontCare":
                continue
            x1, y1, x2, y2 = o.bbox
            assert 0 <= x1 < x2 <= W - 1 and 0 <= y1 < y2 <= H - 1
            raw = reproject(P, o.location, o.dimensions_hwl, o.rotation_y)
            inside = raw[0] >= 0 and raw[1] >= 0 and raw[2] <= W - 1 and raw[3] <= H - 1
            if o.truncated == 0:
                assert inside, f"untruncated object {o} reprojects outside the image: {raw}"
                if o.occluded == 0:
                    assert np.abs(raw - np.array(o.bbox)).max() < 1.0, (o, raw)
                    checked += 1
            else:
                truncated_seen += not inside
            assert o.height_px >= synth.MIN_LABEL_HEIGHT_PX
            assert all(c > 1.0 for c in devkit_corners(o.location, o.dimensions_hwl, o.rotation_y)[:, 2])
    assert checked >= 10


def test_kitti_alpha_and_ranges(kitti_tree):
    root, _ = kitti_tree
    n = 0
    for _, objs, _ in read_kitti(root):
        for o in objs:
            if o.cls == "DontCare":
                assert o.location == (-1000, -1000, -1000)
                continue
            x, _, z = o.location
            assert abs(wrap_angle(o.alpha - (o.rotation_y - math.atan2(x, z)))) <= 0.0101
            assert -math.pi <= o.rotation_y < math.pi and -math.pi <= o.alpha <= math.pi
            assert 0 <= o.truncated <= 1 and o.occluded in (0, 1, 2)
            assert abs(o.location[1] - synth.KITTI_CAM_HEIGHT) < 0.2
            mean = synth.CLASS_MEANS_HWL[o.cls]
            assert all(abs(d / m - 1) <= 3 * synth.DIM_SPREAD + 0.02 for d, m in zip(o.dimensions_hwl, mean))
            n += 1
    assert n >= 15


def test_sampler_no_intersections_and_coverage():
    size = synth.KITTI_SIZE
    xs, zs, rys = [], [], []
    for i in range(120):
        scene = synth.sample_kitti_scene(np.random.default_rng([3, i]), size)
        fps = [synth.footprint(o) for o in scene.objects]
        for a in range(len(fps)):
            for b in range(a + 1, len(fps)):
                assert synth._separated(fps[a], fps[b], 0.0), (scene.objects[a], scene.objects[b])
        for o in scene.objects:
            assert synth.box_corners(o.loc, o.hwl, o.ry)[:, 2].min() > 1.0
            xs.append(o.loc[0]), zs.append(o.loc[2]), rys.append(o.ry)
    xs, zs, rys = map(np.array, (xs, zs, rys))
    assert (zs > 100).any() and (np.abs(xs) > 40).any()  # a few beyond the Eq. 1 window
    assert ((np.abs(xs) <= 40) & (zs <= 100)).mean() > 0.8
    assert rys.min() >= -math.pi and rys.max() < math.pi
    assert np.histogram(rys, bins=8, range=(-math.pi, math.pi))[0].min() > 0  # every yaw sector


def _car(x, z, ry, color=(200, 200, 200)):
    return synth.SceneObject("Car", (1.53, 1.63, 3.88), (x, 1.65, z), ry, color, 0)


def _scene(*objs):
    return synth.Scene(objects=tuple(objs), cam_height=1.65, road=(-5.0, 5.0), lanes=(-1.5, 2.0), detail_seed=1)


def test_occlusion_car_behind_car():
    size = synth.KITTI_SIZE
    P = synth.kitti_calib(size)["P2"]
    scene = _scene(_car(0.0, 16.0, -1.57), _car(0.0, 10.0, -1.57))  # index 0 is the far one
    img, ids, vis = render.render_frontal(scene, P, size)
    assert vis[1] == pytest.approx(1.0) and vis[0] < 0.5
    assert (ids == 2).sum() > (ids == 1).sum() > 0
    # Directly behind and almost hidden: only a DontCare region is left of it.
    lines = synth_io.kitti_frame(scene, P, size)[1]
    assert [ln.split()[0] for ln in lines] == ["Car", "DontCare"]
    # Sliding the back car sideways uncovers it step by step: occluded 2 -> 1 -> 0.
    levels, shares = [], []
    for dx in (0.8, 1.6, 3.0):
        scene = _scene(_car(dx, 16.0, -1.57), _car(0.0, 10.0, -1.57))
        shares.append(render.render_frontal(scene, P, size)[2][0])
        by_z = {o.location[2]: o for o in parse_label_file("\n".join(synth_io.kitti_frame(scene, P, size)[1]))}
        assert by_z[10.0].occluded == 0
        levels.append(by_z[16.0].occluded)
    assert levels == [2, 1, 0] and shares == sorted(shares)
    # Side by side: nobody occludes anybody.
    objs = parse_label_file("\n".join(synth_io.kitti_frame(_scene(_car(-3.0, 12.0, -1.57), _car(3.0, 12.0, -1.57)), P, size)[1]))
    assert [o.occluded for o in objs] == [0, 0]


def test_near_car_cut_by_the_edge_is_labelled_with_its_truncation():
    """KITTI labels the near cars the image edge cuts (with their truncation); DontCare is
    for what is too small or hidden. Frame 000059 of a default run (seed 0) once wrote its
    nearest car, 191 px tall, as `DontCare ... 0.00 183.13 313.08 374.00`."""
    size = synth.KITTI_SIZE
    P = synth.kitti_calib(size)["P2"]
    scene = synth.sample_kitti_scene(np.random.default_rng([0, 59]), size)
    objs = parse_label_file("\n".join(synth_io.kitti_frame(scene, P, size)[1]))
    (near,) = [o for o in objs if o.bbox[0] == 0.0 and o.bbox[3] == 374.0]
    assert near.cls == "Car" and near.truncated > 0.5 and near.location == (-3.26, 1.6, 3.7), near
    assert near.bbox == pytest.approx((0.0, 183.13, 313.08, 374.0))
    # the same car alone, and one left of the image more and more: labelled while its part
    # inside is tall enough, whatever the share outside
    for x in (-3.26, -4.5, -5.5):
        lines = synth_io.kitti_frame(_scene(_car(x, 3.7, 1.64)), P, size)[1]
        (o,) = parse_label_file("\n".join(lines))
        assert o.cls == "Car" and o.truncated > 0.85 and o.bbox[0] == 0.0, (x, lines)
    # too small to label is still DontCare: a car 120 m ahead is about 9 px tall
    lines = synth_io.kitti_frame(_scene(_car(0.0, 120.0, -1.57)), P, size)[1]
    assert [ln.split()[0] for ln in lines] == ["DontCare"]


def test_front_and_back_look_different():
    """Facing the camera: bright headlights and no red; driving away: red tail lights."""
    size = synth.KITTI_SIZE
    P = synth.kitti_calib(size)["P2"]

    def crop(ry):
        o = _car(0.0, 8.0, ry, color=(120, 120, 120))
        img, _, _ = render.render_frontal(_scene(o), P, size)
        x1, y1, x2, y2 = synth.clip_box(synth.projected_box(P, o.loc, o.hwl, o.ry), size).astype(int)
        c = img[y1:y2, x1:x2].astype(int)
        red = ((c[..., 2] > 150) & (c[..., 1] < 80) & (c[..., 0] < 80)).sum()
        bright = (c.min(axis=2) > 190).sum()
        return red, bright

    red_back, bright_back = crop(-math.pi / 2)
    red_front, bright_front = crop(math.pi / 2)
    assert red_back > 100 and red_front < 10
    assert bright_front > 100 and bright_front > 3 * bright_back


# --- SAV -------------------------------------------------------------------------------

def read_sav(path: Path):
    rows = []
    for ln in path.read_text().splitlines():
        f = [s.strip() for s in ln.split(",")]
        assert len(f) == 14, ln
        rows.append(f)
    return rows


def test_sav_lines_and_birdseye_geometry(sav_tree):
    root, summary = sav_tree
    rows = read_sav(root / "annotations.txt")
    assert len(rows) == summary["vehicles"] >= 6
    W, H = SMALL_SAV
    mpp = synth.sav_bev_m_per_px(SMALL_SAV)
    assert mpp * H == pytest.approx(synth.SAV_BEV_M_PER_PX * 1080)
    for f in rows:
        assert (root / f[0]).is_file() and (root / f[1]).is_file() and f[1] == f[0].replace(".jpg", "_b.jpg")
        assert len(f[2]) == 9 and f[2].isdigit() and len(f[3]) == 12 and f[3].isdigit()
        dist, yaw = float(f[4]), float(f[5])
        fb, bb = np.array(f[6:10], float), np.array(f[10:14], float)
        assert 0 <= yaw < 360 and all(len(v.split(".")[1]) == 3 for v in f[4:])
        assert fb.min() >= 0 and fb.max() <= 1 and (fb[2:] > fb[:2]).all()
        assert bb.min() >= 0 and bb.max() <= 1 and (bb[2:] > bb[:2]).all()
        cu, cv = (bb[0] + bb[2]) / 2, (bb[1] + bb[3]) / 2
        x, z = (cu - 0.5) * W * mpp, (1 - cv) * H * mpp  # ego at the bottom centre, far up
        assert math.hypot(x, z) == pytest.approx(dist, rel=0.03)
        # Same world in both views: the BEV centre, projected by the frontal camera, falls in the frontal box.
        u = 0.5 + synth.sav_projection(SMALL_SAV)[0, 0] * x / z / W
        assert fb[0] - 0.002 <= u <= fb[2] + 0.002
    assert np.std([float(f[4]) for f in rows]) > 1.0


def test_sav_yaw_matches_scene():
    size = SMALL_SAV
    P = synth.sav_projection(size)
    o = synth.SceneObject("Car", (1.5, 1.8, 4.6), (2.0, 1.5, 15.0), -1.2, (90, 90, 200), 0, 123, synth.sav_model_hash("sedan"))
    f = [s.strip() for s in synth.sav_line("a.jpg", "a_b.jpg", o, P, size).split(",")]
    assert float(f[5]) == pytest.approx(math.degrees(-1.2) % 360, abs=1e-3)
    assert float(f[4]) == pytest.approx(math.hypot(2.0, 15.0), abs=1e-3)
    bb = np.array(f[10:14], float)
    ext_x, ext_z = (bb[2] - bb[0]) * size[0], (bb[3] - bb[1]) * size[1]
    mpp = synth.sav_bev_m_per_px(size)
    c, s = abs(math.cos(-1.2)), abs(math.sin(-1.2))
    assert ext_x * mpp == pytest.approx(4.6 * c + 1.8 * s, abs=0.02)
    assert ext_z * mpp == pytest.approx(4.6 * s + 1.8 * c, abs=0.02)


def test_sav_parts_for_large_runs(tmp_path, monkeypatch):
    monkeypatch.setattr(synth_io, "SAV_PART_SIZE", 3)
    s = synth_io.write_sav(tmp_path, 7, seed=1, size=(128, 72))
    parts = sorted(p.name for p in tmp_path.iterdir())
    assert parts == ["part-0000", "part-0001", "part-0002"]
    assert len(s["annotation_files"]) == 3
    for k, part in enumerate(parts):
        jpgs = sorted(p.name for p in (tmp_path / part).glob("*.jpg"))
        ids = range(3 * k, min(3 * k + 3, 7))
        assert jpgs == sorted([f"{i:06d}.jpg" for i in ids] + [f"{i:06d}_b.jpg" for i in ids])
        for f in read_sav(tmp_path / part / "annotations.txt"):
            assert (tmp_path / part / f[0]).is_file()


# --- determinism -----------------------------------------------------------------------

def test_deterministic_across_runs_and_workers(tmp_path):
    size = (310, 94)
    a = tree_digest(Path(synth_io.write_kitti(tmp_path / "a", 6, seed=5, size=size)["out"]))
    b = tree_digest(Path(synth_io.write_kitti(tmp_path / "b", 6, seed=5, size=size, workers=2)["out"]))
    c = tree_digest(Path(synth_io.write_kitti(tmp_path / "c", 6, seed=6, size=size)["out"]))
    assert a == b and len(a) == 6 * 3 + 3
    assert a != c and any(a[k] != c[k] for k in a if k.startswith("training/image_2"))
    sa = tree_digest(Path(synth_io.write_sav(tmp_path / "sa", 5, seed=5, size=(192, 108))["out"]))
    sb = tree_digest(Path(synth_io.write_sav(tmp_path / "sb", 5, seed=5, size=(192, 108), workers=2)["out"]))
    sc = tree_digest(Path(synth_io.write_sav(tmp_path / "sc", 5, seed=9, size=(192, 108))["out"]))
    assert sa == sb and len(sa) == 5 * 2 + 1
    assert sa != sc


def test_same_seed_same_bytes_default_size(tmp_path, kitti_tree):
    root, _ = kitti_tree
    again = tmp_path / "again"
    synth_io.write_kitti(again, 8, seed=7)
    assert tree_digest(root) == tree_digest(again)


# --- CLI -------------------------------------------------------------------------------

def test_cli_writes_and_rejects_bad_options(tmp_path):
    runner = CliRunner()
    r = runner.invoke(app, ["synth", "kitti", str(tmp_path / "k"), "--frames", "2", "--seed", "1", "--size", "320x96"])
    assert r.exit_code == 0, r.output
    assert len(list((tmp_path / "k" / "training" / "image_2").glob("*.png"))) == 2
    r = runner.invoke(app, ["synth", "sav", str(tmp_path / "s"), "--frames", "2", "--size", "160x90"])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "s" / "annotations.txt").is_file()
    for args in (["kitti", str(tmp_path / "x"), "--size", "12x"], ["sav", str(tmp_path / "x"), "--frames", "0"],
                 ["kitti", str(tmp_path / "x"), "--workers", "0"], ["kitti", str(tmp_path / "x"), "--size", "8x8"]):
        r = runner.invoke(app, ["synth", *args])
        assert r.exit_code == 2, (args, r.output)
        assert r.exception is None or isinstance(r.exception, SystemExit)
        # a usage error is Typer's: exit 2, the option named, no traceback
        assert "Traceback" not in r.output and args[2] in r.output, r.output
    assert not (tmp_path / "x").exists() or not list((tmp_path / "x").rglob("*.png"))


@pytest.mark.slow  # spawns interpreters
def test_a_script_without_a_main_guard_fails_instead_of_hanging(tmp_path):
    """Spawned workers re-import the calling script; without the guard each dies while
    starting. mp.Pool replaced them forever; the run must stop with a line that says why."""
    import subprocess
    import sys

    script = tmp_path / "noguard.py"
    script.write_text("from monobev_data.pipeline.synth import writers\n"
                      f"writers.write_kitti({str(tmp_path / 'src')!r}, 6, 0, workers=2)\n")
    r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=180)
    assert r.returncode != 0
    said = [ln for ln in r.stderr.splitlines() if ln.startswith("RuntimeError: a synth worker process died")]
    assert said and 'if __name__ == "__main__":' in said[-1], r.stderr[-2000:]  # not the last line: warnings may follow
