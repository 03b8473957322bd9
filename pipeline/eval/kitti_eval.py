"""KITTI object evaluation (AP R11 / R40, AOS) with the official devkit's semantics.

Pure: annotations in, rows of numbers out. A faithful numpy port (no numba) of
OpenPCDet ``pcdet/datasets/kitti/kitti_object_eval_python/eval.py`` (identical logic in
mmdetection3d ``mmdet3d/evaluation/functional/kitti_utils/eval.py``; both port the C++
devkit ``cpp/evaluate_object.cpp``). Each function names the reference it follows.

Two engines compute the same statistics:

- ``compute_statistics`` is a line-by-line transcription of ``compute_statistics_jit``
  (one frame, one threshold); ``eval_class(..., vectorised=False)`` drives it exactly as
  ``eval_class`` / ``fused_compute_statistics`` do. Slow; kept as the readable reference
  and for tests.
- the default engine runs the same greedy matching for every difficulty, overlap
  threshold and score threshold of a frame at once (numpy over ``(3, K, T, D)``), so the
  3769-frame val split takes seconds.

Conventions (as the devkit): difficulty 0 easy, 1 moderate, 2 hard; metric 0 bbox,
1 bev, 2 3d; AP in percent; overlaps strictly greater than the threshold match.

Two protocols (``protocol=``), which differ only in the rules below; the matching is shared:

- ``"devkit"`` (the default): the C++ evaluator ``evaluate_object_3d_offline.cpp``
  (github.com/prclibo/kitti_eval 955c04c, the official devkit's evaluation). A GT box is
  too small only when ``height < MIN_HEIGHT``; a detection's height is truncated to an
  integer (``int32_t height = fabs(y1 - y2)``) before ``height < MIN_HEIGHT``; DontCare
  regions are matched with each metric's own overlap (for bev/3d the DontCare's 3D box,
  which KITTI labels give as -1 dimensions at -1000 m, so it absorbs nothing there); AOS
  is skipped when any detection has alpha -10.
- ``"python-port"``: OpenPCDet / mmdetection3d (what most papers report): GT ignored when
  ``height <= MIN_HEIGHT``; float detection heights; DontCare regions for bbox only; AOS
  skipped when the first detection has alpha -10.

Reproduced on the KITTI devkit's reference case (tests/test_kitti_eval.py).
"""

from __future__ import annotations

from array import array
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from ..geometry import iou as _iou
from ..sources.kitti import CLASSES, DIFFICULTY_LEVELS, DIFFICULTY_NAMES, KittiObject

EVAL_CLASSES = ("Car", "Pedestrian", "Cyclist", "Van", "Person_sitting", "Truck")
# The devkit's first ("official") overlap set, same for bbox, bev and 3d
# (``overlap_0_7`` in get_official_eval_result).
OFFICIAL_OVERLAP = {"Car": 0.7, "Pedestrian": 0.5, "Cyclist": 0.5, "Van": 0.7, "Person_sitting": 0.5, "Truck": 0.7}
METRICS = ("bbox", "bev", "3d")
DIFFICULTIES = DIFFICULTY_NAMES
MIN_HEIGHT, MAX_OCCLUSION, MAX_TRUNCATION = zip(*DIFFICULTY_LEVELS)
N_SAMPLE_PTS = 41
NO_DETECTION = -10000000
# GT of a neighbouring class is "ignored" (neither TP nor FN) for the evaluated class.
_NEIGHBOUR = {"car": "van", "pedestrian": "person_sitting"}
PROTOCOLS = ("devkit", "python-port")
from ..defaults import DEFAULT_PROTOCOL  # noqa: E402 (re-exported)


def check_protocol(protocol: str) -> None:
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol {protocol!r} is unknown (allowed: {', '.join(PROTOCOLS)})")


_CLASS_NAMES = {c: c for c in CLASSES}


@dataclass(frozen=True)
class Annos:
    """One frame's boxes as arrays (N rows): the devkit's ``get_label_anno`` dict.

    name (N,) str; truncated (N,); occluded (N,) int; alpha (N,) rad; bbox (N, 4) px
    x1 y1 x2 y2; dimensions_hwl (N, 3) m; location (N, 3) m bottom centre; rotation_y
    (N,) rad; score (N,) (0 for labels, as the devkit).
    """

    name: np.ndarray
    truncated: np.ndarray
    occluded: np.ndarray
    alpha: np.ndarray
    bbox: np.ndarray
    dimensions_hwl: np.ndarray
    location: np.ndarray
    rotation_y: np.ndarray
    score: np.ndarray

    @classmethod
    def from_objects(cls, objs: Iterable[KittiObject]) -> "Annos":
        """Any iterable, consumed once (a stream of a result file's lines): each object
        becomes 14 packed floats at once, never a list of Python objects."""
        names, occluded, v = [], array("q"), array("d")
        for o in objs:
            names.append(_CLASS_NAMES.get(o.cls, o.cls))  # one shared str per class
            occluded.append(o.occluded)
            v.extend((o.truncated, o.alpha, *o.bbox, *o.dimensions_hwl, *o.location, o.rotation_y,
                      0.0 if o.score is None else o.score))
        a = np.frombuffer(v, dtype=np.float64).reshape(-1, 14) if v else np.zeros((0, 14))  # a view: no copy
        name = np.empty(len(names), dtype=object)
        name[:] = names
        occ = np.frombuffer(occluded, dtype=np.int64) if occluded else np.zeros(0, np.int64)
        return cls(name=name, truncated=a[:, 0], occluded=occ, alpha=a[:, 1], bbox=a[:, 2:6], dimensions_hwl=a[:, 6:9], location=a[:, 9:12],
                   rotation_y=a[:, 12], score=a[:, 13])

    def __len__(self) -> int:
        return len(self.name)

    def boxes3d(self) -> np.ndarray:
        """(N, 7) h w l x y z ry, the layout of :mod:`.iou`."""
        return np.concatenate([self.dimensions_hwl, self.location, self.rotation_y[:, None]], axis=1)

    def boxes_bev(self) -> np.ndarray:
        """(N, 5) x z l w ry, the layout of :mod:`.iou`."""
        return _iou.boxes3d_to_bev(self.boxes3d())


# ------------------------------------------------------------------ devkit building blocks
def get_thresholds(scores: np.ndarray, num_gt: int, num_sample_pts: int = N_SAMPLE_PTS) -> np.ndarray:
    """Score thresholds at ~evenly spaced recalls (``get_thresholds`` in eval.py).

    scores: (n,) the TP scores over all frames; num_gt: non-ignored GT count.
    """
    scores = np.sort(np.asarray(scores, dtype=np.float64))[::-1]
    current_recall = 0.0
    out = []
    n = len(scores)
    for i, score in enumerate(scores):
        l_recall = (i + 1) / num_gt
        r_recall = (i + 2) / num_gt if i < n - 1 else l_recall
        if (r_recall - current_recall) < (current_recall - l_recall) and i < n - 1:
            continue
        out.append(score)
        current_recall += 1 / (num_sample_pts - 1.0)
    return np.array(out, dtype=np.float64)


def clean_data(gt: Annos, dt: Annos, current_class: str, difficulty: int, protocol: str = DEFAULT_PROTOCOL):
    """Per-box ignore flags for one frame (``clean_data`` in eval.py, ``cleanData`` in the devkit).

    Returns ``(num_valid_gt, ignored_gt (N,), ignored_dt (M,), dc_bboxes (C, 4))`` with flags
    0 = evaluated, 1 = ignored (neighbour class, too hard for this difficulty, or a
    detection lower than the minimum height), -1 = another class. The height rules follow
    ``protocol`` (module docstring).
    """
    check_protocol(protocol)
    cur = current_class.lower()
    gname = np.array([str(n).lower() for n in gt.name], dtype=object)
    height = gt.bbox[:, 3] - gt.bbox[:, 1]
    valid = np.where(gname == cur, 1, np.where(gname == _NEIGHBOUR.get(cur, "\0"), 0, -1))
    too_small = height < MIN_HEIGHT[difficulty] if protocol == "devkit" else height <= MIN_HEIGHT[difficulty]
    ignore = (gt.occluded > MAX_OCCLUSION[difficulty]) | (gt.truncated > MAX_TRUNCATION[difficulty]) | too_small
    ignored_gt = np.where((valid == 1) & ~ignore, 0, np.where((valid == 0) | (ignore & (valid == 1)), 1, -1)).astype(np.int64)
    dc = gt.bbox[np.array([n == "DontCare" for n in gt.name], dtype=bool)].reshape(-1, 4)
    dname = np.array([str(n).lower() for n in dt.name], dtype=object)
    dheight = np.abs(dt.bbox[:, 3] - dt.bbox[:, 1])
    if protocol == "devkit":
        dheight = np.trunc(dheight)  # the devkit stores it in an int32_t
    ignored_dt = np.where(dheight < MIN_HEIGHT[difficulty], 1, np.where(dname == cur, 0, -1)).astype(np.int64)
    return int((ignored_gt == 0).sum()), ignored_gt, ignored_dt, dc


def dontcare_overlaps(gt: Annos, dt: Annos, metric: int, protocol: str = DEFAULT_PROTOCOL) -> np.ndarray | None:
    """(M, C) share of each detection covered by each DontCare region (criterion 0), in the
    metric's geometry, or None where the protocol does not use DontCare for this metric.

    The devkit builds the bev/3d overlap from the DontCare's own 3D fields: its polygon for
    l = w = -1 is the same square as for 1, 1 (hence ``abs``), and its height -1 gives no
    vertical overlap, so 3d never absorbs and bev only near the DontCare's location.
    """
    check_protocol(protocol)
    dc = np.array([n == "DontCare" for n in gt.name], dtype=bool)
    if metric == 0:
        return _iou.box2d_overlap(dt.bbox, gt.bbox[dc].reshape(-1, 4), 0)
    if protocol != "devkit":
        return None
    boxes = gt.boxes3d()[dc].reshape(-1, 7).copy()
    boxes[:, 1:3] = np.abs(boxes[:, 1:3])
    if metric == 1:
        return _iou.bev_overlap(dt.boxes_bev(), _iou.boxes3d_to_bev(boxes), 0)
    return _iou.iou3d_overlap(dt.boxes3d(), boxes, 0)


def compute_statistics(overlaps, gt_alpha, dt_alpha, dt_score, ignored_gt, ignored_det, dc_overlaps,
                       min_overlap, thresh=0.0, compute_fp=False, compute_aos=False):
    """One frame at one score threshold: ``compute_statistics_jit`` in eval.py, verbatim logic.

    overlaps (M, N) detection x GT; dc_overlaps (M, C) detection area covered by each
    DontCare box (criterion 0), or None to skip the DontCare pass (the Python port runs it
    for bbox only). Returns ``(tp, fp, fn, similarity, thresholds)``.
    """
    det_size, gt_size = len(dt_score), len(gt_alpha)
    assigned = [False] * det_size
    ignored_threshold = [bool(compute_fp and dt_score[i] < thresh) for i in range(det_size)]
    tp = fp = fn = 0
    similarity = 0.0
    thresholds, delta = [], []
    for i in range(gt_size):
        if ignored_gt[i] == -1:
            continue
        det_idx, valid_detection, max_overlap, assigned_ignored_det = -1, NO_DETECTION, 0.0, False
        for j in range(det_size):
            if ignored_det[j] == -1 or assigned[j] or ignored_threshold[j]:
                continue
            overlap = overlaps[j, i]
            if not compute_fp and overlap > min_overlap and dt_score[j] > valid_detection:
                det_idx, valid_detection = j, dt_score[j]
            elif (compute_fp and overlap > min_overlap and (overlap > max_overlap or assigned_ignored_det)
                  and ignored_det[j] == 0):
                max_overlap, det_idx, valid_detection, assigned_ignored_det = overlap, j, 1, False
            elif compute_fp and overlap > min_overlap and valid_detection == NO_DETECTION and ignored_det[j] == 1:
                det_idx, valid_detection, assigned_ignored_det = j, 1, True
        if valid_detection == NO_DETECTION and ignored_gt[i] == 0:
            fn += 1
        elif valid_detection != NO_DETECTION and (ignored_gt[i] == 1 or ignored_det[det_idx] == 1):
            assigned[det_idx] = True
        elif valid_detection != NO_DETECTION:
            tp += 1
            thresholds.append(dt_score[det_idx])
            if compute_aos:
                delta.append(gt_alpha[i] - dt_alpha[det_idx])
            assigned[det_idx] = True
    if compute_fp:
        for i in range(det_size):
            if not (assigned[i] or ignored_det[i] == -1 or ignored_det[i] == 1 or ignored_threshold[i]):
                fp += 1
        nstuff = 0
        if dc_overlaps is not None:
            for i in range(dc_overlaps.shape[1]):
                for j in range(det_size):
                    if assigned[j] or ignored_det[j] in (-1, 1) or ignored_threshold[j]:
                        continue
                    if dc_overlaps[j, i] > min_overlap:
                        assigned[j] = True
                        nstuff += 1
        fp -= nstuff
        if compute_aos:
            similarity = float(np.sum((1.0 + np.cos(np.array(delta))) / 2.0)) if (tp > 0 or fp > 0) else -1
    return tp, fp, fn, similarity, np.array(thresholds, dtype=np.float64)


def ap_r11(precision: np.ndarray) -> np.ndarray:
    """11-point AP in percent from (..., 41) interpolated precision (``get_mAP``)."""
    return precision[..., ::4].sum(-1) / 11 * 100


def ap_r40(precision: np.ndarray) -> np.ndarray:
    """40-point AP in percent, recall 0 excluded (``get_mAP_R40``)."""
    return precision[..., 1:].sum(-1) / 40 * 100


# ---------------------------------------------------------------------------- overlaps
def frame_overlaps(gts: Sequence[Annos], dts: Sequence[Annos], metric: int) -> list[np.ndarray]:
    """Per frame the (M, N) detection x GT overlap (``calculate_iou_partly``).

    Bird's-eye and 3D pairs of all frames go through one vectorised call; DontCare GT rows
    (dimensions -1) are left at 0: they are never matched.
    """
    if metric == 0:
        return [_iou.box2d_overlap(d.bbox, g.bbox) for g, d in zip(gts, dts)]
    da, ga, spans = [], [], []
    for g, d in zip(gts, dts):
        keep = np.flatnonzero(g.name != "DontCare")
        ii, jj = np.meshgrid(np.arange(len(d)), keep, indexing="ij")
        db = d.boxes3d()[ii.ravel()]
        gb = g.boxes3d()[jj.ravel()]
        da.append(db)
        ga.append(gb)
        spans.append((len(d), len(g), keep, ii.size))
    a = np.concatenate(da) if da else np.zeros((0, 7))
    b = np.concatenate(ga) if ga else np.zeros((0, 7))
    if metric == 1:
        flat = _iou.overlap_ratio(_iou.bev_intersection_pairs(_iou.boxes3d_to_bev(a), _iou.boxes3d_to_bev(b)),
                           a[:, 2] * a[:, 1], b[:, 2] * b[:, 1], -1)
    elif metric == 2:
        flat = _iou.iou3d_pairs(a, b)
    else:
        raise ValueError(f"metric must be 0 (bbox), 1 (bev) or 2 (3d), got {metric!r}")
    out, lo = [], 0
    for m, n, keep, size in spans:
        ov = np.zeros((m, n))
        ov[:, keep] = flat[lo:lo + size].reshape(m, len(keep))
        out.append(ov)
        lo += size
    return out


# -------------------------------------------------------------------- vectorised engine
@dataclass
class _Frame:
    """One frame restricted to the boxes that matter for one class (order preserved)."""

    ov: dict  # metric index -> (D, G) detection x GT overlap
    ig_gt: np.ndarray  # (3, G)
    ig_dt: np.ndarray  # (3, D)
    score: np.ndarray  # (D,)
    dt_alpha: np.ndarray  # (D,)
    gt_alpha: np.ndarray  # (G,)
    dc_max: dict  # metric index -> (D,) max DontCare overlap (criterion 0); absent: not used


def _first_pass(fr: _Frame, ov: np.ndarray, min_ov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """compute_fp=False matching for all (difficulty, overlap) at once: TP scores.

    ov: (D, G) the frame's overlaps for the metric. Returns ``(mask (G, 3, K), score
    (G, 3, K))``: the TP found for each GT, if any.
    """
    D, G = ov.shape
    K = len(min_ov)
    igd = fr.ig_dt[:, None, :]  # (3, 1, D)
    usable = (igd != -1) & (fr.score > NO_DETECTION)
    assigned = np.zeros((3, K, D), dtype=bool)
    masks = np.zeros((G, 3, K), dtype=bool)
    vals = np.zeros((G, 3, K))
    ar = np.arange(D)
    for g in range(G):
        over = (ov[:, g][None, :] > min_ov[:, None])[None]  # (1, K, D)
        cand = usable & ~assigned & over
        found = cand.any(-1)
        j = np.where(cand, fr.score, -np.inf).argmax(-1)  # first of the highest scores
        det_ign = np.take_along_axis(np.broadcast_to(fr.ig_dt[:, None, :], (3, K, D)), j[..., None], -1)[..., 0]
        masks[g] = found & (fr.ig_gt[:, g][:, None] == 0) & (det_ign == 0)
        vals[g] = fr.score[j]
        assigned |= found[..., None] & (ar == j[..., None])
    return masks, vals


def _second_pass(fr: _Frame, ovm: np.ndarray, dc_max: np.ndarray | None, min_ov: np.ndarray, thr: np.ndarray,
                 aos: bool) -> np.ndarray:
    """compute_fp=True statistics for all (difficulty, overlap, threshold): (3, K, T, 4).

    The last axis is tp, fp, fn, similarity, summed as ``fused_compute_statistics`` does.
    """
    D, G = ovm.shape
    K, T = thr.shape[1], thr.shape[2]
    igd = fr.ig_dt[:, None, None, :]  # (3, 1, 1, D)
    usable = (fr.score >= thr[..., None]) & (igd != -1)  # (3, K, T, D)
    assigned = np.zeros((3, K, T, D), dtype=bool)
    tp = np.zeros((3, K, T))
    fn = np.zeros((3, K, T))
    sim = np.zeros((3, K, T))
    ar = np.arange(D)
    is0, is1 = igd == 0, igd == 1
    for g in range(G):
        ov = ovm[:, g]
        over = (ov[None, :] > min_ov[:, None])[None, :, None, :]  # (1, K, 1, D)
        cand = usable & ~assigned & over
        c0 = cand & is0
        c1 = cand & is1
        any0 = c0.any(-1)
        found = any0 | c1.any(-1)
        # valid detections: the highest overlap (first on ties); else the first ignored one
        j = np.where(any0, np.where(c0, ov, -1.0).argmax(-1), c1.argmax(-1))
        igg = fr.ig_gt[:, g][:, None, None]
        fn += ~found & (igg == 0)
        hit = any0 & (igg == 0)
        tp += hit
        if aos:
            sim += np.where(hit, (1.0 + np.cos(fr.gt_alpha[g] - fr.dt_alpha[j])) / 2.0, 0.0)
        assigned |= found[..., None] & (ar == j[..., None])
    free = usable & ~assigned & is0
    if dc_max is not None:
        free &= ~(dc_max[None, :] > min_ov[:, None])[None, :, None, :]
    fp = free.sum(-1)
    return np.stack([tp, fp, fn, sim], axis=-1)


def _prepare(gts, dts, cls: str, overlaps: dict, protocol: str):
    """Per frame the boxes relevant to ``cls``; overlaps: metric index -> list of (M, N)."""
    frames, num_valid = [], np.zeros(3, dtype=np.int64)
    for f, (g, d) in enumerate(zip(gts, dts)):
        rets = [clean_data(g, d, cls, diff, protocol) for diff in range(3)]
        num_valid += [r[0] for r in rets]
        ig_gt = np.stack([r[1] for r in rets]).reshape(3, len(g))
        ig_dt = np.stack([r[2] for r in rets]).reshape(3, len(d))
        gsel = ig_gt[0] != -1  # -1 (another class) does not depend on the difficulty
        dsel = (ig_dt != -1).any(0)
        dc_max = {}
        for m in overlaps:
            dco = dontcare_overlaps(g, d, m, protocol)
            if dco is not None:
                dc_max[m] = dco[dsel].max(1) if dco.shape[1] else np.zeros(int(dsel.sum()))
        ov = {m: o[f][np.ix_(dsel, gsel)] for m, o in overlaps.items()}
        frames.append(_Frame(ov, ig_gt[:, gsel], ig_dt[:, dsel], d.score[dsel],
                             d.alpha[dsel], g.alpha[gsel], dc_max))
    return frames, num_valid


def _pool_empty(frames: list[_Frame]) -> tuple[list[_Frame], np.ndarray, _Frame | None]:
    """Split frames into those needing matching, the fn of frames with no detections
    (3,) and one pooled frame of all detections in frames with no relevant GT."""
    busy, fn, lonely = [], np.zeros(3), []
    for fr in frames:
        D, G = len(fr.score), len(fr.gt_alpha)
        if D and G:
            busy.append(fr)
        elif G:
            fn += (fr.ig_gt == 0).sum(1)
        elif D:
            lonely.append(fr)
    pooled = None
    if lonely:
        cat = lambda k: np.concatenate([getattr(f, k) for f in lonely], axis=-1)  # noqa: E731
        pooled = _Frame({}, np.zeros((3, 0), np.int64), cat("ig_dt"), cat("score"), cat("dt_alpha"), np.zeros(0),
                        {m: np.concatenate([f.dc_max[m] for f in lonely]) for m in lonely[0].dc_max})
    return busy, fn, pooled


def _finish(pr: np.ndarray, n_thr: np.ndarray, aos: bool):
    """tp/fp/fn sums (3, K, 41, 4) -> interpolated precision and AOS (3, K, 41)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        prec = pr[..., 0] / (pr[..., 0] + pr[..., 1])
        orient = pr[..., 3] / (pr[..., 0] + pr[..., 1])
    live = np.arange(N_SAMPLE_PTS) < n_thr[..., None]
    prec = np.where(live, prec, 0.0)
    orient = np.where(live, orient, 0.0)
    # "max precision to the right": np.max over precision[i:] (NaN propagates as in numpy)
    prec = np.maximum.accumulate(prec[..., ::-1], axis=-1)[..., ::-1]
    orient = np.maximum.accumulate(orient[..., ::-1], axis=-1)[..., ::-1]
    return prec, (orient if aos else None)


def eval_class(gts: Sequence[Annos], dts: Sequence[Annos], cls: str, metric: int, min_overlaps: Sequence[float],
               compute_aos: bool = False, overlaps: list[np.ndarray] | None = None, *,
               protocol: str = DEFAULT_PROTOCOL, vectorised: bool = True) -> dict:
    """Precision curves for one class and metric (``eval_class`` in eval.py and the devkit).

    Returns ``{"precision": (3, K, 41), "aos": (3, K, 41) or None, "n_gt": (3,)}`` for the
    difficulties easy/moderate/hard and the K ``min_overlaps``, under ``protocol``
    (module docstring).
    """
    check_protocol(protocol)
    if len(gts) != len(dts):
        raise ValueError(f"need one prediction list per GT frame, got {len(gts)} GT and {len(dts)} prediction frames")
    if overlaps is None:
        overlaps = frame_overlaps(gts, dts, metric)
    min_ov = np.asarray(min_overlaps, dtype=np.float64)
    aos = compute_aos and metric == 0
    if not vectorised:
        return _eval_class_loop(gts, dts, cls, metric, min_ov, aos, overlaps, protocol)
    frames, num_valid = _prepare(gts, dts, cls, {metric: overlaps}, protocol)
    return _eval_prepared(frames, num_valid, metric, min_ov, aos)


def _eval_prepared(frames: list[_Frame], num_valid: np.ndarray, metric: int, min_ov: np.ndarray, aos: bool) -> dict:
    """The vectorised engine on frames from ``_prepare`` (shared by the three metrics)."""
    K = len(min_ov)
    busy, fn_empty, pooled = _pool_empty(frames)
    tp_masks, tp_vals = [], []
    for fr in busy:
        m, v = _first_pass(fr, fr.ov[metric], min_ov)
        tp_masks.append(m)
        tp_vals.append(v)
    thr = np.full((3, K, N_SAMPLE_PTS), np.inf)
    n_thr = np.zeros((3, K), dtype=np.int64)
    if tp_masks:
        masks, vals = np.concatenate(tp_masks), np.concatenate(tp_vals)
        for d in range(3):
            for k in range(K):
                t = get_thresholds(vals[:, d, k][masks[:, d, k]], int(num_valid[d]))[:N_SAMPLE_PTS]
                thr[d, k, :len(t)] = t
                n_thr[d, k] = len(t)
    pr = np.zeros((3, K, N_SAMPLE_PTS, 4))
    for fr in busy:
        pr += _second_pass(fr, fr.ov[metric], fr.dc_max.get(metric), min_ov, thr, aos)
    if pooled is not None:
        pr += _second_pass(pooled, np.zeros((len(pooled.score), 0)), pooled.dc_max.get(metric), min_ov, thr, aos)
    pr[..., 2] += fn_empty[:, None, None]
    prec, orient = _finish(pr, n_thr, aos)
    return {"precision": prec, "aos": orient, "n_gt": num_valid}


def _eval_class_loop(gts, dts, cls, metric, min_ov, aos, overlaps, protocol) -> dict:
    """The reference control flow: compute_statistics per frame and threshold."""
    K = len(min_ov)
    prepared, num_valid = [], np.zeros(3, dtype=np.int64)
    for d in range(3):
        per = []
        for g, dt, ov in zip(gts, dts, overlaps):
            nv, ig_gt, ig_dt, _ = clean_data(g, dt, cls, d, protocol)
            num_valid[d] += nv
            dco = dontcare_overlaps(g, dt, metric, protocol)
            per.append((ov, g.alpha, dt.alpha, dt.score, ig_gt, ig_dt, dco))
        prepared.append(per)
    pr = np.zeros((3, K, N_SAMPLE_PTS, 4))
    n_thr = np.zeros((3, K), dtype=np.int64)
    for d in range(3):
        for k in range(K):
            scores = []
            for args in prepared[d]:
                scores += compute_statistics(*args, min_overlap=min_ov[k], thresh=0.0, compute_fp=False)[4].tolist()
            thr = get_thresholds(np.array(scores), int(num_valid[d]))
            n_thr[d, k] = len(thr)
            for args in prepared[d]:
                for t, th in enumerate(thr):
                    tp, fp, fn, sim, _ = compute_statistics(*args, min_overlap=min_ov[k], thresh=th,
                                                            compute_fp=True, compute_aos=aos)
                    pr[d, k, t, :3] += (tp, fp, fn)
                    if sim != -1:
                        pr[d, k, t, 3] += sim
    prec, orient = _finish(pr, n_thr, aos)
    return {"precision": prec, "aos": orient, "n_gt": num_valid}


# --------------------------------------------------------------------------- top level
def default_compute_aos(dts: Sequence[Annos], protocol: str = DEFAULT_PROTOCOL) -> bool:
    """Whether orientation is evaluated: the devkit skips AOS when any detection has alpha
    -10; the Python port looks at the first detection of the first frame with any."""
    check_protocol(protocol)
    if protocol == "devkit":
        return any(len(d) for d in dts) and not any(bool((d.alpha == -10).any()) for d in dts)
    for d in dts:
        if len(d):
            return bool(d.alpha[0] != -10)
    return False


def overlap_thresholds(cls: str, ious: Sequence[float], official: bool = True) -> list[float]:
    """The IoU thresholds evaluated for a class: its official one plus ``ious``, sorted, unique."""
    vals = ([OFFICIAL_OVERLAP[cls]] if official else []) + [float(v) for v in ious]
    return sorted(set(vals))


def validate_options(classes: Sequence[str], ious: Sequence[float], metrics: Sequence[str] = METRICS) -> None:
    """ValueError naming the first class, IoU threshold or metric that cannot be evaluated."""
    for c in classes:
        if c not in EVAL_CLASSES:
            raise ValueError(f"class {c!r} cannot be evaluated (allowed: {', '.join(EVAL_CLASSES)})")
    for m in metrics:
        if m not in METRICS:
            raise ValueError(f"metric {m!r} is unknown (allowed: {', '.join(METRICS)})")
    for v in ious:
        if not 0.0 < float(v) < 1.0:
            raise ValueError(f"IoU threshold {v!r} must lie in (0, 1)")


def evaluate(gts: Sequence[Annos], dts: Sequence[Annos], classes: Sequence[str] = ("Car", "Pedestrian", "Cyclist"),
             ious: Sequence[float] = (0.5, 0.75, 0.9), *, official: bool = True,
             metrics: Sequence[str] = METRICS, compute_aos: bool | None = None,
             protocol: str = DEFAULT_PROTOCOL) -> list[dict]:
    """AP rows for every metric, class, IoU threshold and difficulty.

    gts/dts: one :class:`Annos` per frame, same order. Each row is
    ``{"metric", "class", "iou", "difficulty", "ap_r11", "ap_r40", "n_gt"}`` with AP in
    percent (NaN where the devkit's arithmetic gives 0/0); ``aos`` rows (bbox overlaps)
    follow ``bbox`` when orientation is evaluated (``compute_aos=None``: the protocol's rule).
    ``protocol``: "devkit" (the C++ evaluator) or "python-port" (OpenPCDet/mmdetection3d).
    Rows are ordered by metric (bbox, aos, bev, 3d), the given class order, IoU, difficulty.
    """
    validate_options(classes, ious, metrics)
    check_protocol(protocol)
    if len(gts) != len(dts):
        raise ValueError(f"need one prediction list per GT frame, got {len(gts)} GT and {len(dts)} prediction frames")
    if compute_aos is None:
        compute_aos = default_compute_aos(dts, protocol)
    mis = [METRICS.index(m) for m in METRICS if m in metrics]
    overlaps = {mi: frame_overlaps(gts, dts, mi) for mi in mis}
    res = {}
    for c in classes:
        thr = overlap_thresholds(c, ious, official)
        frames, num_valid = _prepare(gts, dts, c, overlaps, protocol)
        for mi in mis:
            res[mi, c] = (thr, _eval_prepared(frames, num_valid, mi, np.asarray(thr), compute_aos and mi == 0))
    rows = []
    for mi in mis:
        names = [METRICS[mi]] + (["aos"] if mi == 0 and compute_aos else [])
        for name in names:
            key = "aos" if name == "aos" else "precision"
            for c in classes:
                thr, r = res[mi, c]
                r11, r40 = ap_r11(r[key]), ap_r40(r[key])
                for k, t in enumerate(thr):
                    for d, dn in enumerate(DIFFICULTIES):
                        rows.append({"metric": name, "class": c, "iou": t, "difficulty": dn,
                                     "ap_r11": float(r11[d, k]), "ap_r40": float(r40[d, k]), "n_gt": int(r["n_gt"][d])})
    return rows
