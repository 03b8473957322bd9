"""Normalised targets and boxes (paper Eq. 1; ``schemas/README.md``, Targets), with exact inverses.

Conventions, in one place:

* Camera frame (KITTI): x right, y down, z forward, metres. ``location`` is the bottom
  centre of the 3D box; ``dimensions_hwl`` is (height, width, length) in metres.
* ``rotation_y`` and ``alpha`` are radians wrapped to [-pi, pi) by :func:`wrap_angle`.
* Front box: pixel corners (x1, y1, x2, y2) -> ``2 x / W - 1``, ``2 y / H - 1``.
* Top box (bird's-eye): corners (u1, v1, u2, v2), top-left then bottom-right, in [-1, 1],
  ego at the bottom centre and far up. SAV: ``2 c - 1`` of the relative bird's-eye box.
  KITTI: the rotated l x w footprint's axis-aligned extent with ``u = x / 40`` and
  ``v = 1 - z / 50`` (the 80 m x 100 m window Eq. 1 implies).
* Target: 8 floats ``X Y Z W L H sin cos`` with ``X = x/40``, ``Y = (y-2)/2``,
  ``Z = (z-50)/50``, ``W = (w-1.5)/1.5``, ``L = (l-3.5)/3.5``, ``H = (h-1.5)/1.5``,
  ``sin(rotation_y)``, ``cos(rotation_y)``. Values outside [-1, 1] are kept, not clipped.
"""

from __future__ import annotations

import math

import numpy as np

TARGET_NAMES = ("X", "Y", "Z", "W", "L", "H", "sin", "cos")

# Eq. 1 as (offset, scale): normalised = (value - offset) / scale, for x y z w l h.
NORMALIZATION = {
    "X": {"offset": 0.0, "scale": 40.0, "unit": "m", "source": "location.x"},
    "Y": {"offset": 2.0, "scale": 2.0, "unit": "m", "source": "location.y"},
    "Z": {"offset": 50.0, "scale": 50.0, "unit": "m", "source": "location.z"},
    "W": {"offset": 1.5, "scale": 1.5, "unit": "m", "source": "dimensions_hwl.w"},
    "L": {"offset": 3.5, "scale": 3.5, "unit": "m", "source": "dimensions_hwl.l"},
    "H": {"offset": 1.5, "scale": 1.5, "unit": "m", "source": "dimensions_hwl.h"},
    "sin": {"source": "sin(rotation_y)"},
    "cos": {"source": "cos(rotation_y)"},
}
_OFFSETS = tuple(NORMALIZATION[k]["offset"] for k in TARGET_NAMES[:6])
_SCALES = tuple(NORMALIZATION[k]["scale"] for k in TARGET_NAMES[:6])
_OFFSET, _SCALE = np.array(_OFFSETS), np.array(_SCALES)

# The KITTI bird's-eye window of the top box: x in [-40, 40] m, z in [0, 100] m.
BEV_HALF_WIDTH_M = 40.0
BEV_DEPTH_M = 100.0
# The frames a top box can be in (a sample's ``top_box_frame``): only the KITTI one is metric.
SAV_TOP_FRAME = "sav_birdseye"
KITTI_TOP_FRAME = "kitti_bev_80x100m"
TOP_BOX_FRAMES = {
    SAV_TOP_FRAME: "relative box of the SAV bird's-eye frame, 2c - 1; ego bottom centre, far up",
    KITTI_TOP_FRAME: "u = x / 40, v = 1 - z / 50 for camera x in [-40, 40] m, z in [0, 100] m",
}


def wrap_angle(a):
    """Wrap radians to [-pi, pi). Works on floats and numpy arrays.

    Values already in range come back unchanged (no rounding noise on labeled angles).
    """
    if isinstance(a, (int, float)):  # the per-object path: plain math, no array round trip
        a = float(a)
        return a if -math.pi <= a < math.pi else (a + math.pi) % (2 * math.pi) - math.pi
    a = np.asarray(a, dtype=np.float64)
    w = np.where((a >= -math.pi) & (a < math.pi), a, np.mod(a + math.pi, 2 * math.pi) - math.pi)
    return float(w) if np.ndim(w) == 0 else w


def encode_target(location, dimensions_hwl, rotation_y) -> list[float]:
    """(x, y, z) m, (h, w, l) m, rotation_y rad -> the 8 floats of Eq. 1 (float math: the
    per-object path of the converter; the same IEEE operations as an array version)."""
    x, y, z = location
    h, w, l = dimensions_hwl
    lin = [(float(v) - o) / sc for v, o, sc in zip((x, y, z, w, l, h), _OFFSETS, _SCALES)]
    return lin + [math.sin(rotation_y), math.cos(rotation_y)]


def decode_target(target):
    """Exact inverse of :func:`encode_target`: (8,) -> (location, dimensions_hwl, rotation_y).

    ``rotation_y = atan2(sin, cos)``, so unnormalised sin/cos pairs (network outputs) work.
    """
    t = np.asarray(target, dtype=np.float64)
    x, y, z, w, l, h = t[:6] * _SCALE + _OFFSET
    return (x, y, z), (h, w, l), math.atan2(t[6], t[7])


def normalize_box(box_px, width: int, height: int) -> list[float]:
    """Pixel box (x1, y1, x2, y2) -> [-1, 1] with the frame's real size."""
    x1, y1, x2, y2 = box_px
    return [2 * x1 / width - 1, 2 * y1 / height - 1, 2 * x2 / width - 1, 2 * y2 / height - 1]


def denormalize_box(box, width: int, height: int) -> list[float]:
    """Inverse of :func:`normalize_box`."""
    u1, v1, u2, v2 = box
    return [(u1 + 1) * width / 2, (v1 + 1) * height / 2, (u2 + 1) * width / 2, (v2 + 1) * height / 2]


def relative_to_unit(box_rel) -> list[float]:
    """Relative box in [0, 1] -> [-1, 1] (``2 c - 1``, the SDPN reference loader)."""
    return [2 * c - 1 for c in box_rel]


def unit_to_relative(box) -> list[float]:
    """Inverse of :func:`relative_to_unit`."""
    return [(c + 1) / 2 for c in box]


def footprint_corners(location, dimensions_hwl, rotation_y) -> np.ndarray:
    """(4, 2) bird's-eye corners (x, z) in metres of the l x w footprint.

    KITTI's rotation_y turns the object's length axis (its local x) about the camera's
    y axis (down): local (dx, dz) -> (cos r dx + sin r dz, -sin r dx + cos r dz).
    """
    x, _, z = location
    _, w, l = dimensions_hwl
    dx = np.array([l, l, -l, -l]) / 2
    dz = np.array([w, -w, -w, w]) / 2
    c, s = math.cos(rotation_y), math.sin(rotation_y)
    return np.stack([x + c * dx + s * dz, z - s * dx + c * dz], axis=1)


def kitti_top_box(location, dimensions_hwl, rotation_y) -> list[float]:
    """Top box (u1, v1, u2, v2) of a KITTI object in the 80 x 100 m window (frame KITTI_TOP_FRAME).

    The corners of :func:`footprint_corners`, in float math (the converter's per-object path)."""
    x, _, z = location
    _, w, l = dimensions_hwl
    c, s = math.cos(rotation_y), math.sin(rotation_y)
    pts = [(x + c * dx + s * dz, z - s * dx + c * dz) for dx, dz in ((l / 2, w / 2), (l / 2, -w / 2), (-l / 2, -w / 2), (-l / 2, w / 2))]
    xs, zs = [p[0] for p in pts], [p[1] for p in pts]
    return [min(xs) / BEV_HALF_WIDTH_M, 1 - max(zs) / (BEV_DEPTH_M / 2), max(xs) / BEV_HALF_WIDTH_M, 1 - min(zs) / (BEV_DEPTH_M / 2)]


def top_box_to_metres(box) -> tuple[float, float, float, float]:
    """Inverse of the KITTI top-box mapping: (u1, v1, u2, v2) -> (xmin, zmin, xmax, zmax) in metres."""
    u1, v1, u2, v2 = box
    return (u1 * BEV_HALF_WIDTH_M, (1 - v2) * BEV_DEPTH_M / 2, u2 * BEV_HALF_WIDTH_M, (1 - v1) * BEV_DEPTH_M / 2)


def alpha_from_rotation(rotation_y: float, x: float, z: float) -> float:
    """KITTI observation angle: alpha = rotation_y - atan2(x, z), wrapped."""
    return wrap_angle(rotation_y - math.atan2(x, z))


def sav_bearing(top_box, image_size) -> float | None:
    """atan2(x, z) of a SAV object's bird's-eye box centre, radians; None if unknown.

    top_box: (4,) ``sav_birdseye`` box in [-1, 1]; image_size: (W, H) px of the bird's-eye
    frame, which has square pixels and the ego at its bottom centre (SAV's frames and the
    synthetic ones share the frontal frame's size). x = (u_c / 2) W px right of the ego,
    z = ((1 - v_c) / 2) H px ahead of it.
    """
    if top_box is None or image_size is None:
        return None
    u_c = (top_box[0] + top_box[2]) / 2
    v_c = (top_box[1] + top_box[3]) / 2
    return math.atan2(u_c * image_size[0], (1 - v_c) * image_size[1])


def sav_alpha(yaw_deg: float | None, top_box, image_size) -> float | None:
    """SAV's observation angle: radians(yaw) - bearing (:func:`sav_bearing`), wrapped; None if unknown.

    SAV's yaw is rotation_y in degrees (``pipeline/synth/scenes.py``: 0 faces +x, 90 faces
    the ego camera), so this is KITTI's ``alpha`` for the SAV camera.
    """
    bearing = sav_bearing(top_box, image_size)
    if yaw_deg is None or bearing is None:
        return None
    return wrap_angle(math.radians(yaw_deg) - bearing)


def flip_yaw_deg(yaw_deg: float) -> float:
    """SAV yaw (degrees, [0, 360)) under a horizontal flip: 180 - yaw, mod 360."""
    y = (180.0 - yaw_deg) % 360.0
    return 0.0 if y >= 360.0 else y


# --- horizontal flip (schemas/README.md, Frames and angles): with the crop, the annotation --

def flip_box(box) -> list[float]:
    """Mirror a [-1, 1] box about u = 0; the corners swap so x1 < x2 still holds."""
    u1, v1, u2, v2 = box
    return [-u2, v1, -u1, v2]


def flip_box_px(box_px, width: float) -> list[float]:
    """Mirror a pixel box in a frame of ``width`` pixels."""
    x1, y1, x2, y2 = box_px
    return [width - x2, y1, width - x1, y2]


def flip_angle(a: float) -> float:
    """rotation_y or alpha under a horizontal flip: pi - a, wrapped."""
    return wrap_angle(math.pi - a)


def flip_target(target) -> np.ndarray:
    """Target under a horizontal flip: X negated, sin kept, cos negated."""
    t = np.array(target, dtype=np.float64)
    t[0] = -t[0]
    t[7] = -t[7]
    return t


def out_of_range(values) -> np.ndarray:
    """Boolean mask of entries outside [-1, 1] (NaN never counts as in range); a bool for a float."""
    if isinstance(values, (int, float)):  # the per-object path: no array round trip
        return not -1.0 <= values <= 1.0
    v = np.asarray(values, dtype=np.float64)
    return ~((v >= -1.0) & (v <= 1.0))
