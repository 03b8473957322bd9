"""KITTI devkit semantics: difficulty, ignore rules, DontCare, thresholds, AP R11/R40, CLI."""

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from monobev_data.pipeline.eval import kitti_eval as ke
from monobev_data.pipeline.cli import app
from monobev_data.pipeline.sources.kitti import KittiObject, parse_label_file

SAMPLE = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "kitti_sample" / "training" / "label_2"


def obj(cls="Car", bbox=(100.0, 100.0, 200.0, 200.0), *, trunc=0.0, occ=0, alpha=0.0, hwl=(1.5, 1.6, 3.9),
        loc=(0.0, 1.6, 20.0), ry=0.0, score=None):
    return KittiObject(cls, trunc, occ, alpha, tuple(map(float, bbox)), hwl, loc, ry, score)


def det(o, score):
    return replace(o, score=float(score))


def annos(objs):
    return ke.Annos.from_objects(objs)


def run(frames_gt, frames_dt, classes=("Car",), ious=(), **kw):
    """evaluate() -> {(metric, class, iou, difficulty): (r11, r40, n_gt)}."""
    rows = ke.evaluate([annos(g) for g in frames_gt], [annos(d) for d in frames_dt], classes, ious, **kw)
    return {(r["metric"], r["class"], r["iou"], r["difficulty"]): (r["ap_r11"], r["ap_r40"], r["n_gt"]) for r in rows}


def perfect_frames(n, cls="Car", score=0.5):
    """n frames, each one easy GT of ``cls`` and its exact detection."""
    gts = [[obj(cls, loc=(0.0, 1.6, 10.0 + i))] for i in range(n)]
    return gts, [[det(g[0], score)] for g in gts]


# ------------------------------------------------------------------------ building blocks
def test_get_thresholds_one_per_tp_while_recall_steps_are_coarse():
    # 4 GT, 4 TP scores: every score becomes a threshold (recall jumps 1/4 > 1/40)
    np.testing.assert_array_equal(ke.get_thresholds(np.array([0.2, 0.9, 0.5, 0.7]), 4), [0.9, 0.7, 0.5, 0.2])
    # 400 GT, 400 scores: the devkit keeps 41 (recall ~ 0, 1/40, ..., 1)
    t = ke.get_thresholds(np.linspace(1, 0.001, 400), 400)
    assert len(t) == 41 and t[0] == 1.0 and t[-1] == pytest.approx(0.001)
    assert len(ke.get_thresholds(np.array([]), 0)) == 0


def test_ap_sampling_r11_every_4th_r40_without_zero():
    prec = np.zeros(41)
    prec[0] = 1.0
    assert ke.ap_r11(prec) == pytest.approx(100 / 11)
    assert ke.ap_r40(prec) == 0.0
    assert ke.ap_r11(np.ones(41)) == pytest.approx(100.0) and ke.ap_r40(np.ones(41)) == pytest.approx(100.0)


@pytest.mark.parametrize("protocol, flags, counts", [
    # the Python ports: exactly 40 px is not easy, exactly 25 px is ignored (height <= MIN_HEIGHT)
    ("python-port", [[1, 1, 0, 1, 1, 1, 1], [0, 0, 0, 1, 0, 1, 1], [0, 0, 0, 1, 0, 0, 1]], [1, 4, 5]),
    # the C++ devkit: both count (height < MIN_HEIGHT)
    ("devkit", [[1, 0, 0, 1, 1, 1, 1], [0, 0, 0, 0, 0, 1, 1], [0, 0, 0, 0, 0, 0, 1]], [2, 5, 6]),
])
def test_difficulty_filter_heights_and_boundaries(protocol, flags, counts):
    gt = annos([obj(bbox=(0, 0, 50, 30)),  # 30 px: moderate and hard, not easy
                obj(bbox=(0, 0, 50, 40)),  # exactly 40 px
                obj(bbox=(0, 0, 50, 40.5)),  # easy
                obj(bbox=(0, 0, 50, 25)),  # exactly 25 px
                obj(bbox=(0, 0, 50, 60), occ=1),  # moderate (occluded 1)
                obj(bbox=(0, 0, 50, 60), trunc=0.4),  # hard (truncated 0.4)
                obj(bbox=(0, 0, 50, 60), trunc=0.6)])  # ignored
    empty = annos([])
    assert [ke.clean_data(gt, empty, "Car", d, protocol)[1].tolist() for d in range(3)] == flags
    assert [ke.clean_data(gt, empty, "Car", d, protocol)[0] for d in range(3)] == counts


def test_devkit_truncates_detection_heights_to_integers():
    # the devkit stores a detection's height in an int32_t: 39.9 px is 39, below easy's 40
    dt = annos([obj(bbox=(0, 0, 50, 39.9), score=0.5), obj(bbox=(0, 0, 50, 40.0), score=0.5)])
    assert ke.clean_data(annos([]), dt, "Car", 0, "devkit")[2].tolist() == [1, 0]
    assert ke.clean_data(annos([]), dt, "Car", 0, "python-port")[2].tolist() == [1, 0]
    dt = annos([obj(bbox=(0, 0, 50, 24.99), score=0.5)])
    assert ke.clean_data(annos([]), dt, "Car", 1, "devkit")[2].tolist() == [1]
    dt = annos([obj(bbox=(0, 0, 50, 25.5), score=0.5)])  # 25 in the devkit, 25.5 in the port: both kept
    assert ke.clean_data(annos([]), dt, "Car", 1, "devkit")[2].tolist() == [0]


def test_aos_switch_per_protocol():
    g, d = perfect_frames(3)
    d[1] = [replace(d[1][0], alpha=-10.0)]  # one detection without orientation, not the first
    assert ke.default_compute_aos([annos(x) for x in d], "python-port") is True
    assert ke.default_compute_aos([annos(x) for x in d], "devkit") is False
    with pytest.raises(ValueError, match="protocol 'cpp' is unknown"):
        ke.default_compute_aos([], "cpp")


def test_neighbour_classes_and_other_classes():
    gt = annos([obj("Van"), obj("Person_sitting"), obj("Truck"), obj("Pedestrian"), obj("DontCare")])
    dt = annos([obj("Car", score=1.0), obj("Van", score=1.0), obj("Car", bbox=(0, 0, 10, 20), score=1.0)])
    n, ig_gt, ig_dt, dc = ke.clean_data(gt, dt, "Car", 1)
    assert n == 0 and ig_gt.tolist() == [1, -1, -1, -1, -1] and dc.shape == (1, 4)
    # a Van detection is another class for Car; any detection lower than 25 px is "ignored"
    assert ig_dt.tolist() == [0, -1, 1]
    assert ke.clean_data(gt, dt, "Pedestrian", 1)[1].tolist() == [-1, 1, -1, 0, -1]


def test_compute_statistics_reference_transcription_small_case():
    # 2 GT, 3 detections; det 0 matches GT 0, det 1 matches nothing, det 2 is another class
    ov = np.array([[0.9, 0.0], [0.0, 0.1], [0.0, 0.95]])
    args = (ov, np.zeros(2), np.zeros(3), np.array([0.8, 0.9, 0.7]), np.array([0, 0]), np.array([0, 0, -1]), None)
    tp, fp, fn, sim, thr = ke.compute_statistics(*args, min_overlap=0.7, thresh=0.0, compute_fp=True, compute_aos=True)
    assert (tp, fp, fn, sim) == (1, 1, 1, 1.0) and thr.tolist() == [0.8]
    tp, fp, fn, _, _ = ke.compute_statistics(*args, min_overlap=0.7, thresh=0.85, compute_fp=True)
    assert (tp, fp, fn) == (0, 1, 2)


# ----------------------------------------------------------------------------- AP by hand
def test_one_gt_one_perfect_detection_is_the_devkits_one_sample_point():
    # The devkit samples precision at one threshold per TP score: 1 GT gives 1 threshold,
    # i.e. only recall point 0 is filled -> R11 = 1/11 of 100, R40 = 0. (This is what the
    # official Python port and C++ devkit compute; 100 needs >= 40 GT, see below.)
    g, d = perfect_frames(1)
    r11, r40, n = run(g, d)["bbox", "Car", 0.7, "easy"]
    assert (r11, r40, n) == (pytest.approx(100 / 11), 0.0, 1)


def test_many_perfect_detections_give_100_for_every_metric():
    g, d = perfect_frames(41)
    res = run(g, d, ious=(0.5, 0.9))
    for k, v in res.items():
        assert v[:2] == (pytest.approx(100.0), pytest.approx(100.0)), k
    assert res["3d", "Car", 0.9, "hard"][2] == 41


def test_fp_above_every_tp_by_hand():
    # 40 frames, one easy Car each, detected exactly (scores 0.10 .. 0.49), plus one FP
    # with score 1.0 in an empty part of frame 0. get_thresholds keeps all 40 TP scores
    # (recall steps 1/40); at the i-th threshold tp = i + 1, fp = 1, precision (i+1)/(i+2);
    # max-to-the-right makes every filled point 40/41; point 40 stays 0.
    # R11 = 10 * (40/41) / 11 * 100, R40 = 39 * (40/41) / 40 * 100.
    gts = [[obj(loc=(0.0, 1.6, 10.0 + i))] for i in range(40)]
    dts = [[det(g[0], 0.10 + i / 100)] for i, g in enumerate(gts)]
    dts[0].append(obj(bbox=(500, 100, 600, 200), loc=(8.0, 1.6, 30.0), score=1.0))
    r11, r40, n = run(gts, dts)["bbox", "Car", 0.7, "easy"]
    assert n == 40
    assert r11 == pytest.approx(10 * (40 / 41) / 11 * 100)
    assert r40 == pytest.approx(39 * (40 / 41) / 40 * 100)


def test_dontcare_absorbs_detections_for_bbox_like_the_python_port():
    g, d = perfect_frames(41)
    fp = obj(bbox=(500, 100, 560, 160), loc=(8.0, 1.6, 30.0), score=0.9)
    g[0] = g[0] + [obj("DontCare", bbox=(490, 90, 600, 200))]
    d[0] = d[0] + [fp]
    for protocol in ke.PROTOCOLS:
        res = run(g, d, protocol=protocol)
        assert res["bbox", "Car", 0.7, "moderate"][:2] == (pytest.approx(100.0), pytest.approx(100.0))
        # bev/3d: the port skips DontCare; the devkit matches the DontCare's own 3D box,
        # which lies elsewhere (KITTI puts it at -1000 m): either way an FP above every TP
        assert res["bev", "Car", 0.7, "moderate"][0] < 100 and res["3d", "Car", 0.7, "moderate"][0] < 100
    # the devkit measures a DontCare in bev by its own 3D fields: -1 x -1 is a 1 m square
    # (its polygon), so one placed on the detection covers 1 / (l * w) of it; its height
    # -1 leaves no vertical overlap, so 3d never absorbs
    g[0][1] = replace(g[0][1], dimensions_hwl=(-1.0, -1.0, -1.0), location=fp.location, rotation_y=fp.rotation_y)
    assert ke.dontcare_overlaps(annos(g[0]), annos(d[0]), 1, "devkit")[1, 0] == pytest.approx(1 / (1.6 * 3.9))
    assert ke.dontcare_overlaps(annos(g[0]), annos(d[0]), 2, "devkit")[1, 0] == 0.0
    assert ke.dontcare_overlaps(annos(g[0]), annos(d[0]), 1, "python-port") is None
    # without the DontCare region the detection is a plain FP
    g[0] = g[0][:1]
    assert run(g, d)["bbox", "Car", 0.7, "moderate"][0] < 100


def test_van_is_a_neighbour_of_car():
    g, d = perfect_frames(41)
    van = obj("Van", bbox=(500, 100, 600, 200), loc=(8.0, 1.6, 30.0))
    g[0] = g[0] + [van]
    d[0] = d[0] + [det(replace(van, cls="Car"), 0.9)]  # a Car detection on a Van: neither TP nor FP
    res = run(g, d)
    assert res["bbox", "Car", 0.7, "easy"] == (pytest.approx(100.0), pytest.approx(100.0), 41)
    assert res["3d", "Car", 0.7, "easy"][:2] == (pytest.approx(100.0), pytest.approx(100.0))
    # the same box labelled Truck: the Car detection on it is a false positive
    g[0][1] = replace(van, cls="Truck")
    assert run(g, d)["bbox", "Car", 0.7, "easy"][0] < 100
    # a Van GT that nobody detects is not a missed Car
    g2, d2 = perfect_frames(41)
    g2[0] = g2[0] + [van]
    assert run(g2, d2)["bbox", "Car", 0.7, "easy"] == (pytest.approx(100.0), pytest.approx(100.0), 41)


def test_detection_below_min_height_is_ignored():
    g, d = perfect_frames(41)
    d[0] = d[0] + [obj(bbox=(500, 100, 560, 120), loc=(8.0, 1.6, 30.0), score=0.9)]  # 20 px tall
    res = run(g, d)
    for diff in ke.DIFFICULTIES:
        assert res["bbox", "Car", 0.7, diff][:2] == (pytest.approx(100.0), pytest.approx(100.0))
    # 30 px tall: ignored for easy (min 40 px), a false positive for moderate (min 25 px)
    d[0][1] = obj(bbox=(500, 100, 560, 130), loc=(8.0, 1.6, 30.0), score=0.9)
    res = run(g, d)
    assert res["bbox", "Car", 0.7, "easy"][0] == pytest.approx(100.0)
    assert res["bbox", "Car", 0.7, "moderate"][0] < 100


def test_aos_counts_orientation_similarity():
    g, d = perfect_frames(41)
    d = [[replace(x[0], alpha=x[0].alpha + math.pi / 2)] for x in d]  # every alpha off by 90 deg
    res = run(g, d)
    assert res["aos", "Car", 0.7, "easy"][0] == pytest.approx(50.0)  # (1 + cos 90) / 2
    assert res["bbox", "Car", 0.7, "easy"][0] == pytest.approx(100.0)
    # the devkit's switch: alpha -10 on the first detection means "no orientation"
    d[0] = [replace(d[0][0], alpha=-10.0)]
    assert ("aos", "Car", 0.7, "easy") not in run(g, d)


def test_rows_sorted_and_official_thresholds_included():
    g, d = perfect_frames(3)
    rows = ke.evaluate([annos(x) for x in g], [annos(x) for x in d], ("Car", "Pedestrian"), (0.5, 0.9))
    keys = [(r["metric"], r["class"], r["iou"], r["difficulty"]) for r in rows]
    assert len(keys) == len(set(keys))
    assert {k[2] for k in keys if k[1] == "Car"} == {0.5, 0.7, 0.9}
    assert {k[2] for k in keys if k[1] == "Pedestrian"} == {0.5, 0.9}
    assert list(dict.fromkeys(k[0] for k in keys)) == ["bbox", "aos", "bev", "3d"]
    assert keys == sorted(keys, key=lambda k: (["bbox", "aos", "bev", "3d"].index(k[0]), ["Car", "Pedestrian"].index(k[1]),
                                               k[2], ke.DIFFICULTIES.index(k[3])))
    with pytest.raises(ValueError, match="Bus"):
        ke.evaluate([], [], ("Bus",))
    with pytest.raises(ValueError, match="1.5"):
        ke.evaluate([], [], ("Car",), (1.5,))


# ------------------------------------------------------------- agreement with the devkit
def synthetic_case(seed, n_frames=12):
    """Random frames: GT of every class incl. DontCare, jittered detections + clutter."""
    rng = np.random.default_rng(seed)
    names = ["Car", "Car", "Car", "Van", "Pedestrian", "Pedestrian", "Person_sitting", "Cyclist", "DontCare"]
    gts, dts = [], []
    for _ in range(n_frames):
        g = []
        for _ in range(rng.integers(0, 8)):
            x1, y1 = rng.uniform(0, 1000), rng.uniform(100, 300)
            g.append(obj(str(rng.choice(names)), (x1, y1, x1 + rng.uniform(10, 200), y1 + rng.uniform(15, 150)),
                          trunc=float(rng.choice([0, 0, 0, 0.1, 0.2, 0.4, 0.6])), occ=int(rng.choice([0, 0, 0, 1, 1, 2, 3])),
                          alpha=rng.uniform(-3, 3), hwl=tuple(rng.uniform([1, 0.5, 0.5], [2, 2, 5])),
                          loc=(rng.uniform(-15, 15), rng.uniform(1, 2), rng.uniform(5, 60)), ry=rng.uniform(-3, 3)))
        d = []
        for o in g:
            if o.cls == "DontCare" or rng.random() < 0.15:
                continue
            j = lambda s: rng.normal(0, s)  # noqa: E731
            x1, y1, x2, y2 = o.bbox
            cls = o.cls if rng.random() < 0.85 else str(rng.choice(names[:8]))
            d.append(replace(o, cls=cls, bbox=(x1 + j(3), y1 + j(3), x2 + 3 + j(1), y2 + 3 + j(1)),
                             dimensions_hwl=tuple(np.maximum(0.2, np.array(o.dimensions_hwl) + rng.normal(0, 0.1, 3))),
                             location=tuple(np.array(o.location) + rng.normal(0, 0.15, 3)),
                             rotation_y=o.rotation_y + j(0.2), alpha=o.alpha + j(0.2), score=float(rng.random())))
        for _ in range(rng.integers(0, 3)):
            x1, y1 = rng.uniform(0, 1000), rng.uniform(100, 300)
            d.append(obj(str(rng.choice(names[:8])), (x1, y1, x1 + rng.uniform(10, 200), y1 + rng.uniform(15, 150)),
                         loc=(rng.uniform(-15, 15), 1.6, rng.uniform(5, 60)), score=float(rng.random())))
        gts.append(annos(g))
        dts.append(annos(d))
    return gts, dts


# Precision curves of synthetic_case(seed) for Car/Pedestrian/Cyclist at overlaps
# (0.3, 0.5, 0.7): [class][metric][difficulty][overlap] = (R11, R40), computed by running
# mmdetection3d 1.4.0 mmdet3d/evaluation/functional/kitti_utils/eval.py ``eval_class`` (numba
# decorators stubbed to plain Python, rotate_iou's device functions on the CPU) on this
# very case. Reference numbers, not reference code.
GOLDEN = {
    0: [
        [  # Car: bbox, bev, 3d
            [[[9.09090909, 0.0], [9.09090909, 0.0], [9.09090909, 0.0]], [[9.09090909, 2.14285714], [9.09090909, 2.14285714], [9.09090909, 2.14285714]], [[15.58441558, 13.78571429], [15.58441558, 13.78571429], [15.58441558, 13.78571429]]],
            [[[9.09090909, 0.0], [9.09090909, 0.0], [0.0, 0.0]], [[9.09090909, 1.875], [9.09090909, 0.55555556], [0.75757576, 0.0]], [[14.39393939, 9.83333333], [13.63636364, 7.40384615], [1.3986014, 0.38461538]]],
            [[[9.09090909, 0.0], [9.09090909, 0.0], [0.0, 0.0]], [[9.09090909, 1.875], [9.09090909, 0.45454545], [0.0, 0.0]], [[14.39393939, 9.83333333], [9.09090909, 4.03846154], [0.0, 0.0]]],
        ],
        [  # Pedestrian: bbox, bev, 3d
            [[[9.09090909, 2.5], [9.09090909, 2.5], [9.09090909, 2.5]], [[6.81818182, 3.75], [6.81818182, 3.75], [6.81818182, 3.75]], [[15.15151515, 8.33333333], [15.15151515, 8.33333333], [15.15151515, 8.33333333]]],
            [[[9.09090909, 2.5], [9.09090909, 2.5], [0.0, 0.0]], [[6.81818182, 3.75], [6.81818182, 3.75], [0.0, 0.0]], [[15.15151515, 8.33333333], [15.15151515, 8.33333333], [3.63636364, 1.0]]],
            [[[9.09090909, 2.5], [6.06060606, 1.66666667], [0.0, 0.0]], [[6.81818182, 3.75], [5.45454545, 3.0], [0.0, 0.0]], [[15.15151515, 8.33333333], [6.06060606, 5.0], [2.27272727, 0.0]]],
        ],
        [  # Cyclist: bbox, bev, 3d
            [[[9.09090909, 0.0], [9.09090909, 0.0], [9.09090909, 0.0]], [[9.09090909, 2.5], [9.09090909, 2.5], [9.09090909, 2.5]], [[9.09090909, 5.0], [9.09090909, 5.0], [9.09090909, 5.0]]],
            [[[9.09090909, 0.0], [9.09090909, 0.0], [9.09090909, 0.0]], [[9.09090909, 2.5], [9.09090909, 2.5], [9.09090909, 2.5]], [[9.09090909, 5.0], [9.09090909, 5.0], [9.09090909, 5.0]]],
            [[[9.09090909, 0.0], [9.09090909, 0.0], [0.0, 0.0]], [[9.09090909, 2.5], [9.09090909, 2.5], [0.0, 0.0]], [[9.09090909, 5.0], [9.09090909, 5.0], [0.0, 0.0]]],
        ],
    ],
    1: [
        [  # Car: bbox, bev, 3d
            [[[1.2987013, 0.0], [1.2987013, 0.0], [1.2987013, 0.0]], [[3.03030303, 1.66666667], [3.03030303, 1.66666667], [3.03030303, 1.66666667]], [[13.2231405, 4.54545455], [13.2231405, 4.54545455], [13.2231405, 4.54545455]]],
            [[[1.2987013, 0.0], [1.13636364, 0.0], [0.0, 0.0]], [[3.03030303, 1.66666667], [2.72727273, 1.5], [1.65289256, 0.45454545]], [[13.2231405, 4.54545455], [12.58741259, 3.84615385], [1.65289256, 0.45454545]]],
            [[[1.13636364, 0.0], [0.0, 0.0], [0.0, 0.0]], [[2.72727273, 1.5], [2.27272727, 0.625], [0.0, 0.0]], [[12.58741259, 3.84615385], [2.27272727, 1.20192308], [0.0, 0.0]]],
        ],
        [  # Pedestrian: bbox, bev, 3d
            [[[0.0, 0.0], [0.0, 0.0], [0.0, 0.0]], [[9.09090909, 2.32142857], [9.09090909, 2.32142857], [9.09090909, 2.1875]], [[14.14141414, 7.14141414], [14.14141414, 7.14141414], [13.2231405, 5.27272727]]],
            [[[0.0, 0.0], [0.0, 0.0], [0.0, 0.0]], [[9.09090909, 2.32142857], [9.09090909, 1.9375], [9.09090909, 0.55555556]], [[14.14141414, 7.14141414], [13.2231405, 4.54545455], [9.09090909, 0.55555556]]],
            [[[0.0, 0.0], [0.0, 0.0], [0.0, 0.0]], [[9.09090909, 2.32142857], [9.09090909, 1.9375], [9.09090909, 0.0]], [[14.14141414, 7.14141414], [9.09090909, 3.33333333], [9.09090909, 0.0]]],
        ],
        [  # Cyclist: bbox, bev, 3d
            [[[1.51515152, 0.0], [1.51515152, 0.0], [0.0, 0.0]], [[1.51515152, 0.0], [1.51515152, 0.0], [0.0, 0.0]], [[3.03030303, 0.71428571], [3.03030303, 0.71428571], [3.03030303, 0.0]]],
            [[[1.51515152, 0.0], [1.51515152, 0.0], [0.0, 0.0]], [[1.51515152, 0.0], [1.51515152, 0.0], [0.0, 0.0]], [[3.03030303, 0.71428571], [3.03030303, 0.71428571], [3.03030303, 0.0]]],
            [[[1.51515152, 0.0], [1.51515152, 0.0], [0.0, 0.0]], [[1.51515152, 0.0], [1.51515152, 0.0], [0.0, 0.0]], [[3.03030303, 0.71428571], [3.03030303, 0.71428571], [0.0, 0.0]]],
        ],
    ],
    2: [
        [  # Car: bbox, bev, 3d
            [[[9.09090909, 0.0], [9.09090909, 0.0], [9.09090909, 0.0]], [[9.09090909, 3.75], [9.09090909, 3.75], [9.09090909, 3.75]], [[14.14141414, 7.88888889], [14.14141414, 7.88888889], [14.14141414, 7.88888889]]],
            [[[9.09090909, 0.0], [9.09090909, 0.0], [9.09090909, 0.0]], [[9.09090909, 3.75], [9.09090909, 1.66666667], [9.09090909, 0.0]], [[14.14141414, 7.88888889], [9.09090909, 5.48611111], [9.09090909, 2.5]]],
            [[[9.09090909, 0.0], [4.54545455, 0.0], [0.0, 0.0]], [[9.09090909, 3.75], [4.54545455, 0.0], [0.0, 0.0]], [[14.14141414, 7.88888889], [6.06060606, 2.41666667], [3.03030303, 0.0]]],
        ],
        [  # Pedestrian: bbox, bev, 3d
            [[[9.09090909, 0.0], [9.09090909, 0.0], [9.09090909, 0.0]], [[9.09090909, 1.66666667], [9.09090909, 1.66666667], [9.09090909, 1.66666667]], [[9.09090909, 1.66666667], [9.09090909, 1.66666667], [9.09090909, 1.66666667]]],
            [[[9.09090909, 0.0], [9.09090909, 0.0], [9.09090909, 0.0]], [[9.09090909, 1.66666667], [9.09090909, 1.66666667], [9.09090909, 0.0]], [[9.09090909, 1.66666667], [9.09090909, 1.66666667], [9.09090909, 0.0]]],
            [[[9.09090909, 0.0], [9.09090909, 0.0], [9.09090909, 0.0]], [[9.09090909, 1.66666667], [9.09090909, 1.66666667], [9.09090909, 0.0]], [[9.09090909, 1.66666667], [9.09090909, 1.66666667], [9.09090909, 0.0]]],
        ],
        [  # Cyclist: bbox, bev, 3d
            [[[9.09090909, 2.5], [9.09090909, 2.5], [9.09090909, 2.5]], [[9.09090909, 5.0], [9.09090909, 5.0], [9.09090909, 5.0]], [[18.18181818, 12.14285714], [18.18181818, 12.14285714], [18.18181818, 12.14285714]]],
            [[[9.09090909, 2.5], [9.09090909, 2.5], [4.54545455, 0.0]], [[9.09090909, 5.0], [9.09090909, 4.375], [4.54545455, 1.25]], [[18.18181818, 12.14285714], [15.58441558, 8.28571429], [5.45454545, 4.42857143]]],
            [[[9.09090909, 2.5], [9.09090909, 2.5], [0.0, 0.0]], [[9.09090909, 4.375], [9.09090909, 4.0], [0.0, 0.0]], [[15.58441558, 8.28571429], [14.77272727, 7.60416667], [0.0, 0.0]]],
        ],
    ],
}


@pytest.mark.parametrize("seed", sorted(GOLDEN))
def test_matches_reference_devkit_numbers(seed):
    gts, dts = synthetic_case(seed)
    for ci, cls in enumerate(("Car", "Pedestrian", "Cyclist")):
        for metric in range(3):
            r = ke.eval_class(gts, dts, cls, metric, (0.3, 0.5, 0.7), compute_aos=(metric == 0), protocol="python-port")
            got = np.stack([ke.ap_r11(r["precision"]), ke.ap_r40(r["precision"])], -1)
            np.testing.assert_allclose(got, np.array(GOLDEN[seed][ci][metric]), atol=1e-6, err_msg=f"{cls} m{metric}")


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_vectorised_engine_equals_reference_control_flow(seed):
    gts, dts = synthetic_case(100 + seed, n_frames=8)
    for cls in ("Car", "Pedestrian", "Cyclist"):
        for metric in range(3):
            kw = dict(compute_aos=True, protocol=ke.PROTOCOLS[seed % 2])
            a = ke.eval_class(gts, dts, cls, metric, (0.1, 0.5, 0.7), **kw)
            b = ke.eval_class(gts, dts, cls, metric, (0.1, 0.5, 0.7), vectorised=False, **kw)
            np.testing.assert_allclose(a["precision"], b["precision"], atol=1e-12)
            np.testing.assert_array_equal(a["n_gt"], b["n_gt"])
            if metric == 0:
                np.testing.assert_allclose(a["aos"], b["aos"], atol=1e-12)


# ------------------------------------------- the devkit's own C++ evaluator (real curves)
DEVKIT_CASE = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "kitti_devkit_case"
_CURVE = {"bbox": "detection", "aos": "orientation", "bev": "detection_ground", "3d": "detection_3d"}


def _devkit_case():
    if not DEVKIT_CASE.is_dir():
        pytest.skip("devkit reference case not present (../shared/data/kitti_devkit_case)")
    return DEVKIT_CASE


def _devkit_ap(case, metric, cls, difficulty):
    """(R11, R40) from the precision curve the devkit wrote: 41 lines 'recall easy moderate hard'."""
    curve = np.loadtxt(case / "devkit_curves" / f"{cls.lower()}_{_CURVE[metric]}.txt")
    col = curve[:, 1 + ke.DIFFICULTIES.index(difficulty)]
    return ke.ap_r11(col), ke.ap_r40(col)


def _eval_case(tmp_path, protocol):
    case = _devkit_case()
    out = tmp_path / protocol / "results.json"
    r = CliRunner().invoke(app, ["eval-kitti", str(case / "label_2"), str(case / "results"), "--out", str(out),
                                 "--iou", "0.5", "--protocol", protocol])
    assert r.exit_code == 0, r.output
    res = json.loads(out.read_text())
    assert res["protocol"] == protocol and res["n_frames"] == 100
    return case, {(x["metric"], x["class"], x["difficulty"]): x for x in res["rows"] if x["iou"] == ke.OFFICIAL_OVERLAP[x["class"]]}


def test_devkit_protocol_reproduces_the_cpp_evaluator(tmp_path):
    # every class, metric (incl. AOS), difficulty, R11 and R40, at the devkit's overlaps;
    # the result files carry "-1 -1" truncation/occlusion, as detectors write them
    case, rows = _eval_case(tmp_path, "devkit")
    assert len(rows) == 3 * 4 * 3
    for (metric, cls, diff), row in sorted(rows.items()):
        r11, r40 = _devkit_ap(case, metric, cls, diff)
        assert abs(row["ap_r11"] - r11) < 0.01 and abs(row["ap_r40"] - r40) < 0.01, (metric, cls, diff, row, r11, r40)
    # the devkit's printout agrees with its curves (R11, 6 decimals)
    for line in (case / "devkit_stdout_ap.txt").read_text().splitlines():
        name, _, values = line.partition(" AP: ")
        cls, _, kind = name.partition("_")
        metric = {v: k for k, v in _CURVE.items()}[kind]
        for diff, v in zip(ke.DIFFICULTIES, map(float, values.split())):
            assert abs(rows[metric, cls.capitalize(), diff]["ap_r11"] - v) < 0.01, line


def test_python_port_protocol_differs_where_boxes_are_exactly_min_height(tmp_path):
    # four Car GT boxes of exactly 40.00 / 25.00 px: counted by the devkit, ignored by the ports
    case, port = _eval_case(tmp_path, "python-port")
    assert port["bbox", "Car", "moderate"]["ap_r11"] == pytest.approx(82.59, abs=0.01)
    assert _devkit_ap(case, "bbox", "Car", "moderate")[0] == pytest.approx(75.41, abs=0.01)
    _, devkit = _eval_case(tmp_path, "devkit")
    assert port["bbox", "Car", "easy"]["n_gt"] < devkit["bbox", "Car", "easy"]["n_gt"]
    assert port["bbox", "Car", "moderate"]["n_gt"] < devkit["bbox", "Car", "moderate"]["n_gt"]
    # Pedestrian and Cyclist have no box at either limit: the protocols agree there
    for k in port:
        if k[1] != "Car":
            assert port[k]["ap_r11"] == pytest.approx(devkit[k]["ap_r11"]) and port[k]["ap_r40"] == pytest.approx(devkit[k]["ap_r40"]), k


# ---------------------------------------------------------------- real sample labels
def _sample():
    if not SAMPLE.is_dir():
        pytest.skip("real KITTI sample labels not present (../shared/data/kitti_sample)")
    return [parse_label_file(p.read_text(), str(p)) for p in sorted(SAMPLE.glob("*.txt"))]


def test_sample_labels_against_themselves():
    frames = _sample()
    # 41 copies of the 6 real frames (41 easy Cars): enough TPs for the 41 recall samples
    gts = [g for _ in range(41) for g in frames]
    dts = [[det(o, 1.0) for o in g if o.cls != "DontCare"] for g in gts]
    res = run(gts, dts, classes=("Car", "Pedestrian", "Cyclist"), ious=(0.5, 0.75, 0.9))
    present = [k for k, v in res.items() if v[2] > 0]
    assert {k[1] for k in present} == {"Car", "Pedestrian"}  # the one Cyclist is occluded 3
    for k in present:
        assert res[k][:2] == (pytest.approx(100.0), pytest.approx(100.0)), k
    # one copy: precision 1 at every filled point, as few points as TPs (devkit sampling)
    one = run(frames, [[det(o, 1.0) for o in g if o.cls != "DontCare"] for g in frames])
    r11, r40, n = one["3d", "Car", 0.7, "moderate"]
    assert n == 3 and r11 == pytest.approx(100 / 11) and r40 == pytest.approx(200 / 40)


# --------------------------------------------------------------------------------- CLI
def _line(o, score=None):
    f = [o.cls, o.truncated, o.occluded, o.alpha, *o.bbox, *o.dimensions_hwl, *o.location, o.rotation_y]
    if score is not None:
        f.append(score)
    return " ".join(str(v) for v in f)


def _write_case(tmp_path, n=41):
    gt, pred = tmp_path / "label_2", tmp_path / "pred"
    gt.mkdir()
    pred.mkdir()
    for i in range(n):
        o = obj(loc=(0.0, 1.6, 10.0 + i))
        (gt / f"{i:06d}.txt").write_text(_line(o) + "\nDontCare -1 -1 -10 0 0 10 10 -1 -1 -1 -1000 -1000 -1000 -10\n")
        if i < n - 1:  # the last frame has no prediction file: a missed GT
            (pred / f"{i:06d}.txt").write_text(_line(o, 0.9) + "\n")
    return gt, pred


def test_cli_end_to_end(tmp_path):
    gt, pred = _write_case(tmp_path)
    out = tmp_path / "res" / "results.json"
    r = CliRunner().invoke(app, ["eval-kitti", str(gt), str(pred), "--out", str(out), "--iou", "0.5", "--classes", "Car"])
    assert r.exit_code == 0, r.output
    rows = json.loads(out.read_text())["rows"]
    assert {tuple(sorted(x)) for x in rows} == {("ap_r11", "ap_r40", "class", "difficulty", "iou", "metric", "n_gt")}
    easy = {(x["metric"], x["iou"]): x for x in rows if x["difficulty"] == "easy"}
    assert set(easy) == {(m, t) for m in ("bbox", "aos", "bev", "3d") for t in (0.5, 0.7)}
    # 40 of 41 found at one score: 40 thresholds... precision 1 up to recall 40/41
    assert easy["3d", 0.7]["n_gt"] == 41 and easy["3d", 0.7]["ap_r40"] == pytest.approx(100 * 39 / 40)
    md = (tmp_path / "res" / "results.md").read_text()
    assert "| 3d | Car | 0.7 |" in md and md in r.output


def test_cli_accepts_a_kitti_root(tmp_path):
    root = tmp_path / "kitti" / "training"
    root.mkdir(parents=True)
    gt, pred = _write_case(tmp_path, n=3)
    gt.rename(root / "label_2")
    r = CliRunner().invoke(app, ["eval-kitti", str(tmp_path / "kitti"), str(pred), "--out", str(tmp_path / "r.json")])
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "r.json").read_text())["n_frames"] == 3


def test_cli_bad_input_is_one_line_error(tmp_path):
    gt, pred = _write_case(tmp_path, n=2)
    (pred / "000001.txt").write_text("Car 0 0 0 1 2 3 4 1.5 1.6 3.9 0 1.6 10 0 notascore\n")
    r = CliRunner().invoke(app, ["eval-kitti", str(gt), str(pred), "--out", str(tmp_path / "r.json")])
    assert r.exit_code == 1
    assert "Traceback" not in r.output
    assert f"error: {pred / '000001.txt'}:1: field 'score' is not a number" in r.output
    (pred / "000001.txt").write_text(_line(obj(), 0.5) + "\n")
    (gt / "000000.txt").write_text("Car 0 0 0 1 2 3\n")
    r = CliRunner().invoke(app, ["eval-kitti", str(gt), str(pred), "--out", str(tmp_path / "r.json")])
    assert r.exit_code == 1 and f"{gt / '000000.txt'}:1: expected 15 or 16 fields" in r.output
    r = CliRunner().invoke(app, ["eval-kitti", str(tmp_path / "nope"), str(pred), "--out", str(tmp_path / "r.json")])
    assert r.exit_code == 1 and "GT_DIR" in r.output and "no such folder" in r.output
    r = CliRunner().invoke(app, ["eval-kitti", str(gt), str(pred), "--out", str(tmp_path / "r.json"), "--classes", "Bus"])
    assert r.exit_code == 2 and "Bus" in r.output
    r = CliRunner().invoke(app, ["eval-kitti", str(gt), str(pred), "--out", str(tmp_path / "r.json"), "--iou", "0.5,x"])
    assert r.exit_code == 2 and "--iou" in r.output
    r = CliRunner().invoke(app, ["eval-kitti", str(gt), str(pred), "--out", str(tmp_path / "r.json"), "--protocol", "cpp"])
    assert r.exit_code == 2 and "--protocol" in r.output
    (tmp_path / "r.md").mkdir()
    r = CliRunner().invoke(app, ["eval-kitti", str(gt), str(pred), "--out", str(tmp_path / "r.json")])
    assert r.exit_code == 1 and r.output.strip() == f"error: {tmp_path / 'r.md'} is a folder: results.md cannot be written beside --out {tmp_path / 'r.json'}"
