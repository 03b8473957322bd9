"""Where the tags of boxes go so that none covers another: pure geometry on pixel rects.

Every rect is (x0, y0, x1, y1) in one pixel frame with y down (an image's rows, or a
figure's display pixels turned over). :func:`place_tags` picks the spots, :func:`tag_leader`
the line that joins a tag pushed away from its box back to it.
"""

from __future__ import annotations

import numpy as np

SPOTS = ("above", "below", "inside", "right", "left")  # tried in this order, next to the box
LEADER_MIN_PX = 3.0  # a tag farther than this from its box gets a leader line


def _overlaps(cands: np.ndarray, rects: np.ndarray, gap: float) -> np.ndarray:
    """(M,) bool: candidate m comes within ``gap`` of any of ``rects`` (K, 4)."""
    if not len(rects):
        return np.zeros(len(cands), bool)
    c, r = cands[:, None, :], rects[None, :, :]
    return ((c[..., 0] < r[..., 2] + gap) & (r[..., 0] < c[..., 2] + gap)
            & (c[..., 1] < r[..., 3] + gap) & (r[..., 1] < c[..., 3] + gap)).any(axis=1)


def _gap(a: np.ndarray, b) -> np.ndarray:
    """(M,) distance between rects ``a`` (M, 4) and one rect ``b``: 0 where they touch or overlap."""
    dx = np.maximum(0.0, np.maximum(b[0] - a[:, 2], a[:, 0] - b[2]))
    dy = np.maximum(0.0, np.maximum(b[1] - a[:, 3], a[:, 1] - b[3]))
    return np.hypot(dx, dy)


def place_tags(boxes, sizes, bounds, prefer=None, gap: float = 1.0) -> list[tuple[float, float, float, float]]:
    """Spots for the tags of ``boxes``, none within ``gap`` of another.

    ``boxes`` (N, 4) x1 y1 x2 y2; ``sizes`` (N, 2) each tag's width and height; ``bounds``
    (x0, y0, x1, y1) the area every tag must lie in; ``prefer``: None or N of "above" /
    "below" (which side is tried first). Returns N rects in box order. A tag goes next
    to its box's top-left corner: above the box, below it, inside its top, right of it or
    left of it (shifted into ``bounds``), where it covers no other box if one of these
    does; else at the free spot nearest its box (join them with :func:`tag_leader`).
    Greedy, in box order: a tag overlaps another (at its first spot) only when none of the
    spots it tries - those beside its box, then a grid of half its size over ``bounds`` -
    is free.
    """
    B = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    S = np.asarray(sizes, dtype=np.float64).reshape(-1, 2)
    if len(B) != len(S):
        raise ValueError(f"place_tags: {len(B)} boxes but {len(S)} tag sizes")
    bx0, by0, bx1, by1 = (float(v) for v in bounds)
    placed = np.empty((0, 4))
    out = []
    for i, ((x1, y1, x2, y2), (tw, th)) in enumerate(zip(B, S)):
        spots = {"above": (x1, y1 - gap - th), "below": (x1, y2 + gap), "inside": (x1 + gap, y1 + gap),
                 "right": (x2 + gap, y1), "left": (x1 - gap - tw, y1)}
        first = prefer[i] if prefer is not None else "above"
        near = np.array([spots[first]] + [spots[k] for k in SPOTS if k != first])
        # a step of half a tag height: fine enough to find room between tags, few enough spots to test
        step = max(1.0, min(tw, th) / 2)
        gx, gy = np.meshgrid(np.arange(bx0, max(bx0, bx1 - tw) + 1e-9, step), np.arange(by0, max(by0, by1 - th) + 1e-9, step))
        grid = np.stack([gx.ravel(), gy.ravel()], axis=1)
        xy = np.concatenate([near, grid])
        xy[:, 0] = np.maximum(np.minimum(xy[:, 0], bx1 - tw), bx0)  # shifted into the bounds
        xy[:, 1] = np.maximum(np.minimum(xy[:, 1], by1 - th), by0)
        cands = np.concatenate([xy, xy + (tw, th)], axis=1)
        n = len(near)
        others = np.delete(B, i, axis=0)
        clear = ~_overlaps(cands[:n], others, 0.0)
        # next to the box and clear of the other boxes, next to it, then the nearest spot anywhere
        d = _gap(cands[n:], (x1, y1, x2, y2))
        corner = np.hypot(cands[n:, 0] - x1, cands[n:, 3] - y1)  # ties: nearest its top-left corner
        order = np.concatenate([np.flatnonzero(clear), np.flatnonzero(~clear), n + np.lexsort((corner, d))])
        free = order[~_overlaps(cands[order], placed, gap)]
        rect = cands[free[0]] if len(free) else cands[0]
        placed = np.vstack([placed, rect])
        out.append(tuple(float(v) for v in rect))
    return out


def tag_leader(box, rect, min_px: float = LEADER_MIN_PX):
    """The segment ((x, y), (x, y)) from tag ``rect`` to ``box`` across the gap between them,
    or None when the tag lies within ``min_px`` of its box."""
    (ax0, ay0, ax1, ay1), (bx0, by0, bx1, by1) = rect, box

    def ends(lo_a, hi_a, lo_b, hi_b):
        if hi_a < lo_b:
            return hi_a, lo_b
        if hi_b < lo_a:
            return lo_a, hi_b
        mid = (max(lo_a, lo_b) + min(hi_a, hi_b)) / 2  # the spans overlap: straight across
        return mid, mid

    (px, qx), (py, qy) = ends(ax0, ax1, bx0, bx1), ends(ay0, ay1, by0, by1)
    if np.hypot(qx - px, qy - py) <= min_px:
        return None
    return (float(px), float(py)), (float(qx), float(qy))
