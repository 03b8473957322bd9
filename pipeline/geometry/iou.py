"""Box overlaps with the KITTI devkit's semantics (pure numpy, no numba, no GPU).

Three kinds of boxes:

- image boxes ``(N, 4)``: ``x1 y1 x2 y2`` in pixels;
- bird's-eye boxes ``(N, 5)``: ``x z l w rotation_y`` (m, m, m, m, rad), the footprint in
  the camera's x-z plane, ``l`` along x and ``w`` along z before rotating by ``rotation_y``
  (the layout of the devkit's ``rotate_iou``);
- 3D boxes ``(N, 7)``: ``h w l x y z rotation_y`` in the label file's order (m, rad);
  ``x y z`` is the bottom centre and y points down, so a box spans ``y - h .. y``.

``criterion`` follows the devkit everywhere: ``-1`` intersection over union, ``0`` over
the area (volume) of the first box, ``1`` over that of the second, ``2`` the raw
intersection.

References: ``image_box_overlap``, ``d3_box_overlap(_kernel)`` in OpenPCDet
``pcdet/datasets/kitti/kitti_object_eval_python/eval.py`` and ``rbbox_to_corners`` /
``devRotateIoUEval`` in ``.../rotate_iou.py`` (identical in mmdetection3d
``mmdet3d/evaluation/functional/kitti_utils/``). The rotated intersection here is exact
polygon geometry in float64; the reference computes the same polygon in float32 on a GPU,
so values agree to ~1e-6.
"""

from __future__ import annotations

import numpy as np

_CRITERIA = (-1, 0, 1, 2)
# Pairs handled per vectorised block in the rotated overlap: bounds memory (~24 points
# x 2 coords x 8 bytes x a few temporaries per pair) while keeping numpy calls few.
_CHUNK = 32768
# Tolerance (relative to box size) for "corner on the other box's edge": a vertex that
# rounding puts a hair outside would otherwise be lost and the area under-counted.
_EPS = 1e-9


def _check(boxes: np.ndarray, width: int, name: str) -> np.ndarray:
    a = np.asarray(boxes, dtype=np.float64)
    if a.ndim == 1 and a.size == 0:
        a = a.reshape(0, width)
    if a.ndim != 2 or a.shape[1] != width:
        raise ValueError(f"{name} must have shape (N, {width}), got {a.shape}")
    return a


def _check_criterion(criterion: int) -> None:
    if criterion not in _CRITERIA:
        raise ValueError(f"criterion must be one of {_CRITERIA}, got {criterion!r}")


def overlap_ratio(inter: np.ndarray, area_a: np.ndarray, area_b: np.ndarray, criterion: int) -> np.ndarray:
    """inter / denominator by criterion; 0 where there is no intersection (as the devkit)."""
    if criterion == -1:
        den = area_a + area_b - inter
    elif criterion == 0:
        den = np.broadcast_to(area_a, inter.shape)
    elif criterion == 1:
        den = np.broadcast_to(area_b, inter.shape)
    else:
        return inter
    out = np.zeros(inter.shape, dtype=np.float64)
    np.divide(inter, den, out=out, where=inter > 0)
    return out


# --------------------------------------------------------------------------- image boxes
def box2d_overlap(boxes: np.ndarray, query: np.ndarray, criterion: int = -1) -> np.ndarray:
    """Pairwise overlap of image boxes, ``(N, 4)`` x ``(K, 4)`` -> ``(N, K)``.

    Follows ``image_box_overlap`` (OpenPCDet kitti_object_eval_python/eval.py): a pair
    counts only where the intersection's width and height are both positive.
    """
    _check_criterion(criterion)
    a, b = _check(boxes, 4, "boxes"), _check(query, 4, "query")
    iw = np.minimum(a[:, None, 2], b[None, :, 2]) - np.maximum(a[:, None, 0], b[None, :, 0])
    ih = np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1])
    inter = np.where((iw > 0) & (ih > 0), iw * ih, 0.0)
    area_a = ((a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1]))[:, None]
    area_b = ((b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1]))[None, :]
    return overlap_ratio(inter, area_a, area_b, criterion)



def box2d_iou_pairs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of matching rows, ``(N, 4)`` x ``(N, 4)`` -> ``(N,)`` (0 where the union is empty);
    for per-object predictions against their own ground truth (top boxes)."""
    a, b = _check(a, 4, "a"), _check(b, 4, "b")
    iw = np.clip(np.minimum(a[:, 2], b[:, 2]) - np.maximum(a[:, 0], b[:, 0]), 0, None)
    ih = np.clip(np.minimum(a[:, 3], b[:, 3]) - np.maximum(a[:, 1], b[:, 1]), 0, None)
    inter = iw * ih
    area = lambda x: np.clip(x[:, 2] - x[:, 0], 0, None) * np.clip(x[:, 3] - x[:, 1], 0, None)  # noqa: E731
    union = area(a) + area(b) - inter
    return np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)


# ----------------------------------------------------------------------- bird's-eye boxes
def bev_corners(boxes: np.ndarray) -> np.ndarray:
    """Corners ``(N, 4, 2)`` (x, z) of bird's-eye boxes ``(N, 5)`` = x z l w ry.

    Same corner order and rotation as ``rbbox_to_corners`` (rotate_iou.py):
    ``x' = cos*dx + sin*dz``, ``z' = -sin*dx + cos*dz``, i.e. KITTI's rotation about y.
    """
    b = _check(boxes, 5, "boxes")
    dx = np.array([-0.5, -0.5, 0.5, 0.5])[None, :] * b[:, 2:3]
    dz = np.array([-0.5, 0.5, 0.5, -0.5])[None, :] * b[:, 3:4]
    c, s = np.cos(b[:, 4:5]), np.sin(b[:, 4:5])
    return np.stack([c * dx + s * dz + b[:, 0:1], -s * dx + c * dz + b[:, 1:2]], axis=-1)


def _inside(pts: np.ndarray, quad: np.ndarray, tol: np.ndarray) -> np.ndarray:
    """Points ``(P, M, 2)`` inside rectangles ``(P, 4, 2)`` (boundary included, +-tol).

    The projection test of ``point_in_quadrilateral`` (rotate_iou.py).
    """
    o = quad[:, None, 0]
    ab = quad[:, None, 1] - o
    ad = quad[:, None, 3] - o
    ap = pts - o
    abab = (ab * ab).sum(-1)
    adad = (ad * ad).sum(-1)
    abap = (ab * ap).sum(-1)
    adap = (ad * ap).sum(-1)
    t = tol[:, None]
    return (abap >= -t * abab) & (abap <= abab * (1 + t)) & (adap >= -t * adad) & (adap <= adad * (1 + t))


def _edge_crossings(p: np.ndarray, q: np.ndarray, tol: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All 16 edge-edge intersection points of rectangles ``p``, ``q`` ``(P, 4, 2)``.

    Returns points ``(P, 16, 2)`` and a validity mask ``(P, 16)``; parallel edges give none
    (their shared points are corners, found by the inside test).
    """
    a = p[:, :, None, :]  # edge i of p: a -> a + r
    r = (np.roll(p, -1, axis=1) - p)[:, :, None, :]
    c = q[:, None, :, :]  # edge j of q: c -> c + s
    s = (np.roll(q, -1, axis=1) - q)[:, None, :, :]
    den = r[..., 0] * s[..., 1] - r[..., 1] * s[..., 0]
    ca = c - a
    tn = ca[..., 0] * s[..., 1] - ca[..., 1] * s[..., 0]
    un = ca[..., 0] * r[..., 1] - ca[..., 1] * r[..., 0]
    scale = (np.abs(r).sum(-1) * np.abs(s).sum(-1))
    ok = np.abs(den) > 1e-12 * np.maximum(scale, 1e-300)
    safe = np.where(ok, den, 1.0)
    t, u = tn / safe, un / safe
    e = tol[:, None, None]
    ok &= (t >= -e) & (t <= 1 + e) & (u >= -e) & (u <= 1 + e)
    pts = a + t[..., None] * r
    return pts.reshape(len(p), 16, 2), ok.reshape(len(p), 16)


def _convex_area(pts: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Area ``(P,)`` of the convex polygon whose vertices are the valid points ``(P, M, 2)``.

    Sorts by angle about the centroid (as ``sort_vertex_in_convex_polygon``) and applies
    the shoelace formula; invalid slots are replaced by the first vertex so they add
    zero-length edges.
    """
    n = valid.sum(-1)
    w = valid[..., None]
    centre = np.where(w, pts, 0.0).sum(1) / np.maximum(n, 1)[:, None]
    v = pts - centre[:, None, :]
    ang = np.where(valid, np.arctan2(v[..., 1], v[..., 0]), np.inf)
    order = np.argsort(ang, axis=1, kind="stable")
    sp = np.take_along_axis(pts, order[..., None], axis=1)
    sv = np.take_along_axis(valid, order, axis=1)
    sp = np.where(sv[..., None], sp, sp[:, :1, :])
    nxt = np.roll(sp, -1, axis=1)
    cross = sp[..., 0] * nxt[..., 1] - sp[..., 1] * nxt[..., 0]
    area = 0.5 * np.abs(cross.sum(-1))
    return np.where(n >= 3, area, 0.0)


def bev_intersection_pairs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Intersection area ``(P,)`` (m^2) of matching rows of bird's-eye boxes ``(P, 5)``.

    Intersection polygon = corners of each box inside the other + edge crossings (the
    construction of ``quadrilateral_intersection`` in rotate_iou.py), area by shoelace.
    """
    a, b = _check(a, 5, "a"), _check(b, 5, "b")
    if a.shape != b.shape:
        raise ValueError(f"a and b must have the same shape, got {a.shape} and {b.shape}")
    out = np.zeros(len(a))
    for lo in range(0, len(a), _CHUNK):
        pa, pb = bev_corners(a[lo:lo + _CHUNK]), bev_corners(b[lo:lo + _CHUNK])
        size = np.maximum(np.abs(a[lo:lo + _CHUNK, 2:4]).max(1), np.abs(b[lo:lo + _CHUNK, 2:4]).max(1))
        tol = np.full(len(pa), _EPS)
        # skip pairs whose circumscribed circles do not touch: most pairs in a frame
        reach = 0.5 * (np.hypot(a[lo:lo + _CHUNK, 2], a[lo:lo + _CHUNK, 3]) + np.hypot(b[lo:lo + _CHUNK, 2], b[lo:lo + _CHUNK, 3]))
        near = np.hypot(*(a[lo:lo + _CHUNK, :2] - b[lo:lo + _CHUNK, :2]).T) <= reach * (1 + 1e-9) + 1e-12 * size
        if not near.any():
            continue
        pa, pb, tol = pa[near], pb[near], tol[near]
        in_a = _inside(pa, pb, tol)
        in_b = _inside(pb, pa, tol)
        xp, xv = _edge_crossings(pa, pb, tol)
        pts = np.concatenate([pa, pb, xp], axis=1)
        valid = np.concatenate([in_a, in_b, xv], axis=1)
        seg = np.zeros(len(near))
        seg[near] = _convex_area(pts, valid)
        out[lo:lo + _CHUNK] = seg
    return out


def _pairwise(n: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    ii, jj = np.meshgrid(np.arange(n), np.arange(k), indexing="ij")
    return ii.ravel(), jj.ravel()


def bev_overlap(boxes: np.ndarray, query: np.ndarray, criterion: int = -1) -> np.ndarray:
    """Pairwise rotated bird's-eye overlap ``(N, 5)`` x ``(K, 5)`` -> ``(N, K)``.

    Follows ``bev_box_overlap`` / ``devRotateIoUEval`` (box areas ``l * w``).
    """
    _check_criterion(criterion)
    a, b = _check(boxes, 5, "boxes"), _check(query, 5, "query")
    ii, jj = _pairwise(len(a), len(b))
    inter = bev_intersection_pairs(a[ii], b[jj]).reshape(len(a), len(b))
    return overlap_ratio(inter, (a[:, 2] * a[:, 3])[:, None], (b[:, 2] * b[:, 3])[None, :], criterion)



# ------------------------------------------------------------------------------ 3D boxes
def boxes3d_to_bev(boxes: np.ndarray) -> np.ndarray:
    """3D boxes ``(N, 7)`` (h w l x y z ry) -> bird's-eye boxes ``(N, 5)`` (x z l w ry)."""
    b = _check(boxes, 7, "boxes")
    return b[:, [3, 5, 2, 1, 6]]


def iou3d_pairs(a: np.ndarray, b: np.ndarray, criterion: int = -1) -> np.ndarray:
    """Overlap ``(P,)`` of matching rows of 3D boxes ``(P, 7)`` (h w l x y z ry).

    Follows ``d3_box_overlap_kernel``: bird's-eye intersection area times the vertical
    overlap ``min(y_a, y_b) - max(y_a - h_a, y_b - h_b)`` (y down, bottom centre).
    """
    _check_criterion(criterion)
    a, b = _check(a, 7, "a"), _check(b, 7, "b")
    if a.shape != b.shape:
        raise ValueError(f"a and b must have the same shape, got {a.shape} and {b.shape}")
    area = bev_intersection_pairs(boxes3d_to_bev(a), boxes3d_to_bev(b))
    ih = np.minimum(a[:, 4], b[:, 4]) - np.maximum(a[:, 4] - a[:, 0], b[:, 4] - b[:, 0])
    inter = np.where((area > 0) & (ih > 0), area * ih, 0.0)
    vol_a = a[:, 0] * a[:, 1] * a[:, 2]
    vol_b = b[:, 0] * b[:, 1] * b[:, 2]
    return overlap_ratio(inter, vol_a, vol_b, criterion)


def iou3d_overlap(boxes: np.ndarray, query: np.ndarray, criterion: int = -1) -> np.ndarray:
    """Pairwise 3D overlap ``(N, 7)`` x ``(K, 7)`` -> ``(N, K)`` (h w l x y z ry)."""
    a, b = _check(boxes, 7, "boxes"), _check(query, 7, "query")
    ii, jj = _pairwise(len(a), len(b))
    return iou3d_pairs(a[ii], b[jj], criterion).reshape(len(a), len(b))

