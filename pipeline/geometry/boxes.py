"""A KITTI 3D box's corners and their projection, written once for the synthetic scenes
(:mod:`..synth.scenes`) and the 2D-box fit (:mod:`.fit`).

Camera frame (KITTI): x right, y down, z forward, metres; ``loc`` is the box's bottom
centre, ``hwl`` its (height, width, length), ``ry`` the rotation of its length axis about
the camera y axis (:mod:`.targets` holds the conventions).
"""

from __future__ import annotations

import math

import numpy as np


def rot_y(ry: float) -> np.ndarray:
    """(3, 3) KITTI rotation about the camera y axis."""
    c, s = math.cos(ry), math.sin(ry)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def box_corners(loc, hwl, ry: float) -> np.ndarray:
    """(8, 3) corners exactly as the KITTI devkit's computeBox3D (bottom 0-3, top 4-7);
    ``loc = (0, 0, 0)`` gives their offsets from the bottom centre."""
    h, w, l = (float(v) for v in hwl)
    xs = np.array([l, l, -l, -l, l, l, -l, -l]) / 2
    ys = np.array([0, 0, 0, 0, -h, -h, -h, -h], dtype=np.float64)
    zs = np.array([w, -w, -w, w, w, -w, -w, w]) / 2
    return (rot_y(ry) @ np.stack([xs, ys, zs])).T + np.asarray(loc, dtype=np.float64)


def project(P, pts) -> np.ndarray:
    """(..., 3) camera-frame points -> (..., 2) pixels with the (3, 4) ``P``."""
    P = np.asarray(P, dtype=np.float64)
    q = np.asarray(pts, dtype=np.float64) @ P[:, :3].T + P[:, 3]
    return q[..., :2] / q[..., 2:3]


def projected_extent(P, corners) -> np.ndarray:
    """(..., 4) unclipped pixel box (x1, y1, x2, y2) of (..., 8, 3) projected corners."""
    uv = project(P, corners)
    return np.concatenate([uv.min(axis=-2), uv.max(axis=-2)], axis=-1)
