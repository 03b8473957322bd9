"""The translation that makes a 3D box fit its 2D box (Deep3DBox, Mousavian et al. 2017).

Given the box's dimensions (h, w, l), its rotation_y, the camera matrix P2 and the 2D box
(x1, y1, x2, y2) its projection must fill, each side of the 2D box is touched by one of the
8 corners. For one assignment of corners to the 4 sides, every side is a linear equation
in the location T = (x, y, z) (KITTI's bottom centre): with a corner's offset ``o`` from T,
``(P[r, :3] - s P[2, :3]) . (T + o) + P[r, 3] - s P[2, 3] = 0`` for side value ``s`` and row
``r`` (0 for x1/x2, 1 for y1/y2). Four equations, three unknowns: least squares. Every
assignment (8^4) is solved at once and the one whose projected box is closest to the 2D
box (sum of the absolute side differences, px) wins; for exact inputs it is exact.
"""

from __future__ import annotations

import itertools

import numpy as np

from .boxes import box_corners, projected_extent

_ASSIGN = np.array(list(itertools.product(range(8), repeat=4)))  # (4096, 4): corner per side x1, y1, x2, y2
_ROWS = np.array([0, 1, 0, 1])


def fit_translation(box_px, dimensions_hwl, rotation_y: float, P) -> tuple[np.ndarray, float]:
    """(location (3,) m, error px): the bottom centre whose projected box best fits ``box_px``.

    Only locations with every corner in front of the camera count. Raises ValueError for a
    degenerate box or P (no assignment gives such a location).
    """
    P = np.asarray(P, dtype=np.float64).reshape(3, 4)
    box = np.asarray(box_px, dtype=np.float64).reshape(4)
    if not (box[2] > box[0] and box[3] > box[1]):
        raise ValueError(f"2D box {box.tolist()} is empty: need x2 > x1 and y2 > y1")
    off = box_corners((0.0, 0.0, 0.0), dimensions_hwl, rotation_y)  # (8, 3) offsets from the bottom centre
    coef = P[_ROWS, :3] - box[:, None] * P[2, :3]  # (4, 3): one row per side
    const = P[_ROWS, 3] - box * P[2, 3]  # (4,)
    o = off[_ASSIGN]  # (K, 4, 3): the corner touching each side
    A = np.broadcast_to(coef, o.shape)
    b = -(np.einsum("sj,ksj->ks", coef, o) + const)  # (K, 4)
    AtA, Atb = np.einsum("ksi,ksj->kij", A, A), np.einsum("ksi,ks->ki", A, b)
    ok = np.abs(np.linalg.det(AtA)) > 1e-12
    if not ok.any():
        raise ValueError("no location fits: the camera matrix is degenerate")
    T = np.linalg.solve(AtA[ok], Atb[ok][..., None])[..., 0]  # (K', 3)
    corners = T[:, None, :] + off[None]  # (K', 8, 3)
    front = (corners[..., 2] > 1e-3).all(axis=1)
    if not front.any():
        raise ValueError("no location puts the whole box in front of the camera")
    T, corners = T[front], corners[front]
    err = np.abs(projected_extent(P, corners) - box).sum(axis=1)
    i = int(np.argmin(err))
    return T[i], float(err[i])
