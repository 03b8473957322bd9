"""Rasterising a :class:`~.synth.Scene`: a frontal pinhole image with its object-ID
buffer, and an orthographic bird's-eye image (cv2 polygon fills on numpy images).

Objects are unions of axis-aligned boxes ("parts") in the object's local frame
(x = length axis, +x the front; y down, 0 at the bottom; z = width axis), all inside the
object's KITTI box. Visibility is exact painter's order, no z-buffer: parts of one object
are ordered by a separating plane between them, objects by a separating line between
their ground footprints (the one on the camera's side is drawn later). The ID buffer is
filled with the same polygons in the same order, so the visible share of an object is
``ID pixels / own silhouette pixels``.

Appearance carries orientation: the front has a windshield and white-yellow headlights,
the back red tail lights and a plate; faces are shaded by their normal against the sun.
Images are BGR uint8 (H, W, 3); the ID buffer is uint8 (H, W), 0 = background, i + 1 =
object i (so at most 254 objects).
"""

from __future__ import annotations

import math
from functools import lru_cache

import cv2
import numpy as np

from ..geometry.boxes import rot_y
from .scenes import Scene, SceneObject, camera_centre, footprint, projected_box

SHIFT = 4  # sub-pixel bits of cv2's polygon fill
_ONE = 1 << SHIFT

GLASS, TYRE, GRILLE = (72, 52, 40), (28, 28, 30), (42, 42, 45)
HEAD, TAIL, PLATE = (205, 245, 255), (35, 30, 205), (225, 228, 228)
SKIN = (120, 160, 215)
AMBIENT, DIFFUSE = 0.5, 0.55

# Face keys: (axis, sign) of the outward normal in the local frame. A decal is
# (a0, a1, b0, b1, BGR, emissive) in the face's own coordinates, 0..1 along its two
# in-plane axes: +-x faces (a: z, b: y), +-z faces (a: x, b: y), top (a: x, b: z).
# b = 0 is the top edge on vertical faces; a = 1 is the front on side faces.
_IN_PLANE = {0: (2, 1), 2: (0, 1), 1: (0, 2)}
FRONT, BACK, LEFT, RIGHT, TOP = (0, 1), (0, -1), (2, -1), (2, 1), (1, -1)


def _part(lo, hi, color, **decals):
    keys = {"front": FRONT, "back": BACK, "sides": (LEFT, RIGHT), "top": TOP}
    d: dict = {}
    for name, items in decals.items():
        for k in (keys[name] if name == "sides" else (keys[name],)):
            d.setdefault(k, []).extend(items)
    return (np.array(lo, dtype=np.float64), np.array(hi, dtype=np.float64), tuple(color), d)


def _lights(a_pairs, b0, b1, color):
    return [(a0, a1, b0, b1, color, True) for a0, a1 in a_pairs]


def _tone(color, k):
    return tuple(int(min(max(c * k, 0), 255)) for c in color)


def object_parts(o: SceneObject) -> list:
    """Parts of an object: list of (lo (3,), hi (3,), BGR, decals), local frame, metres."""
    h, w, l = o.hwl
    c, v = o.color, o.variant
    x0, x1 = -l / 2, l / 2
    if o.cls in ("Car", "Van"):
        van = o.cls == "Van"
        hb = h * (0.45 if van else 0.50 + 0.03 * v)
        trunk, hood = ((0.0, 0.16) if van else ((0.20, 0.30), (0.08, 0.33), (0.22, 0.26))[v])
        wheels = [(0.10, 0.27, 0.45, 1.0, TYRE, False), (0.73, 0.90, 0.45, 1.0, TYRE, False)]
        body = _part((x0, -hb, -w / 2), (x1, 0, w / 2), c,
                     front=_lights([(0.05, 0.24), (0.76, 0.95)], 0.12, 0.42, HEAD)
                     + [(0.32, 0.68, 0.18, 0.5, GRILLE, False), (0.0, 1.0, 0.78, 0.92, GRILLE, False)],
                     back=_lights([(0.03, 0.22), (0.78, 0.97)], 0.08, 0.40 if not van else 0.7, TAIL)
                     + [(0.39, 0.61, 0.45, 0.68, PLATE, False)],
                     sides=wheels,
                     top=_lights([(0.97, 1.0)], 0.06, 0.26, HEAD) + _lights([(0.97, 1.0)], 0.74, 0.94, HEAD)
                     + _lights([(0.0, 0.02)], 0.05, 0.25, TAIL) + _lights([(0.0, 0.02)], 0.75, 0.95, TAIL))
        cw = w * (0.47 if van else 0.43)
        side_windows = ([(0.70, 0.97, 0.10, 0.6, GLASS, False), (0.05, 0.6, 0.12, 0.5, GLASS, False)] if van
                        else [(0.06, 0.48, 0.14, 0.95, GLASS, False), (0.52, 0.94, 0.14, 0.95, GLASS, False)])
        cabin = _part((x0 + trunk * l, -h, -cw), (x1 - hood * l, -hb, cw), c,
                      front=[(0.04, 0.96, 0.07, 1.0, GLASS, False)],
                      back=([(0.08, 0.46, 0.1, 0.5, GLASS, False), (0.54, 0.92, 0.1, 0.5, GLASS, False)] if van
                            else [(0.12, 0.88, 0.2, 0.85, GLASS, False)]),
                      sides=side_windows,
                      top=[(0.84 if van else 0.72, 1.0, 0.04, 0.96, GLASS, False)]
                      + ([] if van else [(0.0, 0.14, 0.06, 0.94, GLASS, False)]))
        return [body, cabin]
    if o.cls == "Truck":
        hc = min(0.82 * h, 2.9)
        cab = _part((x1 - 0.2 * l, -hc, -0.48 * w), (x1, 0, 0.48 * w), c,
                    front=[(0.05, 0.95, 0.08, 0.45, GLASS, False), (0.3, 0.7, 0.55, 0.82, GRILLE, False)]
                    + _lights([(0.05, 0.22), (0.78, 0.95)], 0.70, 0.82, HEAD),
                    sides=[(0.5, 0.95, 0.08, 0.42, GLASS, False), (0.45, 0.8, 0.74, 1.0, TYRE, False)],
                    top=_lights([(0.97, 1.0)], 0.05, 0.25, HEAD) + _lights([(0.97, 1.0)], 0.75, 0.95, HEAD))
        cargo_c = (230, 230, 232) if v == 0 else _tone(c, 0.9) if v == 1 else (150, 160, 170)
        cargo = _part((x0, -h, -w / 2), (x1 - 0.215 * l, 0, w / 2), cargo_c,
                      back=_lights([(0.03, 0.16), (0.84, 0.97)], 0.84, 0.93, TAIL)
                      + [(0.495, 0.505, 0.03, 0.82, GRILLE, False), (0.0, 1.0, 0.94, 1.0, GRILLE, False)],
                      sides=[(0.05, 0.14, 0.88, 1.0, TYRE, False), (0.16, 0.25, 0.88, 1.0, TYRE, False),
                             (0.0, 1.0, 0.80, 0.86, _tone(c, 0.8), False)],
                      top=[(0.0, 1.0, 0.0, 0.04, _tone(cargo_c, 0.8), False), (0.0, 1.0, 0.96, 1.0, _tone(cargo_c, 0.8), False)])
        return [cargo, cab]
    if o.cls == "Pedestrian":
        trousers = ((60, 45, 35), (40, 40, 40), (110, 90, 70))[v]
        return [_part((-0.2 * l, -0.48 * h, -0.3 * w), (0.2 * l, 0, 0.3 * w), trousers),
                _part((-0.18 * l, -0.86 * h, -0.42 * w), (0.18 * l, -0.48 * h, 0.42 * w), c),
                _part((-0.13 * l, -h, -0.15 * w), (0.13 * l, -0.86 * h, 0.15 * w), SKIN,
                      back=[(0.0, 1.0, 0.0, 0.5, (30, 40, 60), False)])]
    # Cyclist: a thin bike, a rider on it.
    return [_part((x0, -0.45 * h, -0.06 * w), (x1, 0, 0.06 * w), (50, 50, 55),
                  sides=[(0.0, 0.36, 0.2, 1.0, TYRE, False), (0.64, 1.0, 0.2, 1.0, TYRE, False)]),
            _part((-0.14 * l, -0.84 * h, -0.4 * w), (0.1 * l, -0.45 * h, 0.4 * w), c),
            _part((-0.06 * l, -h, -0.2 * w), (0.08 * l, -0.84 * h, 0.2 * w), SKIN)]


# --- ordering --------------------------------------------------------------------------

def _topo(n: int, before: list[tuple[int, int]], far_first: list[float]) -> list[int]:
    """Order 0..n-1 so each (a, b) in ``before`` draws a before b; ties (and any cycle)
    broken by ``far_first`` (larger first)."""
    succ = [[] for _ in range(n)]
    indeg = [0] * n
    for a, b in before:
        succ[a].append(b)
        indeg[b] += 1
    left, out = set(range(n)), []
    while left:
        ready = [i for i in left if indeg[i] == 0] or list(left)  # a cycle: fall back to distance
        i = max(ready, key=lambda k: (far_first[k], -k))
        out.append(i)
        left.discard(i)
        for j in succ[i]:
            indeg[j] -= 1
    return out


def _part_order(parts, cam_local) -> list[int]:
    before = []
    for i in range(len(parts)):
        for j in range(i + 1, len(parts)):
            (lo_a, hi_a), (lo_b, hi_b) = parts[i][:2], parts[j][:2]
            for k in range(3):
                if hi_a[k] <= lo_b[k] + 1e-9:  # a below b along k: a nearer if the camera is on a's side
                    before.append((j, i) if cam_local[k] < hi_a[k] else (i, j))
                    break
                if hi_b[k] <= lo_a[k] + 1e-9:
                    before.append((i, j) if cam_local[k] < hi_b[k] else (j, i))
                    break
    dist = [float(np.linalg.norm((p[0] + p[1]) / 2 - cam_local)) for p in parts]
    return _topo(len(parts), before, dist)


def _footprint_before(fa, fb, cam_xz) -> tuple[bool, bool] | None:
    """(a first?) for two disjoint (4, 2) footprints, from their separating axis; None if
    they are not separated (cannot happen for sampled scenes)."""
    for f in (fa, fb):
        for e in (f[1] - f[0], f[2] - f[1]):
            n = np.array([-e[1], e[0]])
            pa, pb, pc = fa @ n, fb @ n, cam_xz @ n
            if pa.max() <= pb.min():
                return pc > (pa.max() + pb.min()) / 2  # camera on b's side: a is farther, first
            if pb.max() <= pa.min():
                return pc < (pb.max() + pa.min()) / 2
    return None


def object_order(scene: Scene, P, boxes=None) -> list[int]:
    """Painter's order (far to near) of the scene's objects for camera ``P``.
    ``boxes`` (n, 4) screen boxes restrict constraints to overlapping pairs."""
    objs = scene.objects
    cam = camera_centre(P)
    cxz = cam[[0, 2]]
    fps = [footprint(o) for o in objs]
    before = []
    for i in range(len(objs)):
        for j in range(i + 1, len(objs)):
            if boxes is not None:
                a, b = boxes[i], boxes[j]
                if a[2] < b[0] or b[2] < a[0] or a[3] < b[1] or b[3] < a[1]:
                    continue
            r = _footprint_before(fps[i], fps[j], cxz)
            if r is not None:
                before.append((i, j) if r else (j, i))
    dist = [math.hypot(o.loc[0] - cam[0], o.loc[2] - cam[2]) for o in objs]
    return _topo(len(objs), before, dist)


# --- frontal rendering -----------------------------------------------------------------

def _px(uv) -> np.ndarray:
    return np.round(uv * _ONE).astype(np.int32)


def _fill(img, pts, color):
    cv2.fillConvexPoly(img, pts, color, cv2.LINE_8, SHIFT)


def _face_quad(lo, hi, key):
    """(4, 3) local corners of a box face, ordered around it; and the lerp helper."""
    k, s = key
    i, j = _IN_PLANE[k]
    q = np.empty((4, 3))
    q[:, k] = hi[k] if s > 0 else lo[k]
    for n, (a, b) in enumerate(((0, 0), (1, 0), (1, 1), (0, 1))):
        q[n, i] = lo[i] if a == 0 else hi[i]
        q[n, j] = lo[j] if b == 0 else hi[j]
    return q


def _decal_quad(lo, hi, key, a0, a1, b0, b1):
    k, s = key
    i, j = _IN_PLANE[k]
    q = _face_quad(lo, hi, key)
    ai = lo[i] + np.array([a0, a1, a1, a0]) * (hi[i] - lo[i])
    bj = lo[j] + np.array([b0, b0, b1, b1]) * (hi[j] - lo[j])
    q[:, i], q[:, j] = ai, bj
    return q


def _shade(color, normal_world, sun) -> tuple[int, int, int]:
    k = AMBIENT + DIFFUSE * max(0.0, float(normal_world @ sun))
    return _tone(color, k)


def draw_object(img, ids, idx: int, o: SceneObject, P, cam, sun, sil=None, offset=(0, 0)) -> None:
    """Draw object ``o`` into ``img`` (and ``ids`` with value idx + 1, ``sil`` with 1;
    ``offset`` whole pixels (x, y) subtracted, to draw into a crop with the same pixels)."""
    off = np.array(offset, dtype=np.int32) * _ONE
    R = rot_y(o.ry)
    t = np.asarray(o.loc, dtype=np.float64)
    cam_local = R.T @ (cam - t)
    parts = object_parts(o)
    M = P[:, :3] @ R  # local -> image: P (R x + t)
    m4 = P[:, :3] @ t + P[:, 3]

    def proj(q):
        h = q @ M.T + m4
        return _px(h[:, :2] / h[:, 2:3]) - off

    for pi in _part_order(parts, cam_local):
        lo, hi, color, decals = parts[pi]
        for k in range(3):
            for s in (1, -1):
                if (s > 0 and cam_local[k] <= hi[k]) or (s < 0 and cam_local[k] >= lo[k]):
                    continue  # back face
                key = (k, s)
                pts = proj(_face_quad(lo, hi, key))
                n = R[:, k] * s
                if img is not None:
                    _fill(img, pts, _shade(color, n, sun))
                    for a0, a1, b0, b1, dc, emissive in decals.get(key, ()):
                        _fill(img, proj(_decal_quad(lo, hi, key, a0, a1, b0, b1)),
                              dc if emissive else _shade(dc, n, sun))
                if ids is not None:
                    _fill(ids, pts, idx + 1)
                if sil is not None:
                    _fill(sil, pts, 1)


@lru_cache(maxsize=8)
def _noise(h: int, w: int):
    """Fixed film-grain texture (pos, neg) uint8 (h, w, 3): deterministic, cached per size."""
    n = np.random.default_rng(20240611).normal(0.0, 3.5, (h, w, 3))
    return np.clip(n, 0, 255).astype(np.uint8), np.clip(-n, 0, 255).astype(np.uint8)


def _add_grain(img, rng):
    H, W = img.shape[:2]
    pos, neg = _noise(H + 32, W + 32)
    oy, ox = (int(v) for v in rng.integers(0, 32, 2))
    cv2.add(img, pos[oy:oy + H, ox:ox + W], dst=img)
    cv2.subtract(img, neg[oy:oy + H, ox:ox + W], dst=img)


def ground_marks(scene: Scene, z_min: float = 0.5, z_max: float = 400.0) -> list[tuple[np.ndarray, tuple]]:
    """Ground polygons in draw order: (N, 2) (x, z) metres and BGR colour. Shared by both
    views so they show the same road (``z_min`` > 0 for the pinhole view)."""
    rng = np.random.default_rng([scene.detail_seed, 1])
    (xl, xr), zn = scene.road, z_min
    walk = (150, 155, 160)
    out = [(np.array([[xl - 3.5, zn], [xl, zn], [xl, z_max], [xl - 3.5, z_max]]), walk),
           (np.array([[xr, zn], [xr + 3.5, zn], [xr + 3.5, z_max], [xr, z_max]]), walk),
           (np.array([[xl, zn], [xr, zn], [xr, z_max], [xl, z_max]]), scene.asphalt)]
    line = (215, 220, 222)
    for x in (xl + 0.3, xr - 0.3):
        out.append((np.array([[x - 0.08, zn], [x + 0.08, zn], [x + 0.08, 250], [x - 0.08, 250]]), line))
    phase = float(rng.uniform(0, 9))
    for x in scene.lanes:
        for z0 in np.arange(phase - 18, 150, 9.0):  # dash pattern independent of z_min
            za, zb = max(z0, zn), z0 + 3.0
            if zb > za:
                out.append((np.array([[x - 0.07, za], [x + 0.07, za], [x + 0.07, zb], [x - 0.07, zb]]), line))
    if scene.crosswalk_z is not None:
        cz = scene.crosswalk_z
        for x in np.arange(xl + 0.5, xr - 0.5, 1.0):
            out.append((np.array([[x, cz], [x + 0.5, cz], [x + 0.5, cz + 3], [x, cz + 3]]), line))
    return out


def _shadow_poly(o: SceneObject, sun) -> np.ndarray:
    """(N, 2) (x, z) hull of the object's ground shadow."""
    fp = footprint(o)
    lift = -o.hwl[0] / min(sun[1], -0.2)  # sun[1] < 0: light from above
    off = np.array([-sun[0], -sun[2]]) * lift * 0.5
    return cv2.convexHull(np.vstack([fp, fp + off]).astype(np.float32))[:, 0, :].astype(np.float64)


def _background(scene: Scene, P, size, rng) -> np.ndarray:
    W, H = size
    horizon = int(np.clip(P[1, 2] / P[2, 2], 0, H))
    t = np.linspace(0.0, 1.0, max(horizon, 1))[:, None]
    sky = np.array(scene.sky, dtype=np.float64)
    top = sky * np.array([0.85, 0.72, 0.6])
    img = np.empty((H, W, 3), np.uint8)
    img[:horizon] = ((1 - t) * top + t * np.minimum(sky * 1.08, 255))[:, None, :].astype(np.uint8)
    img[horizon:] = scene.grass
    # Far buildings and trees beside the road: flat boxes standing at z 160-300 m.
    for _ in range(int(rng.integers(6, 14))):
        z = float(rng.uniform(160, 300))
        side = -1 if rng.random() < 0.5 else 1
        edge = scene.road[1] + 6 if side > 0 else scene.road[0] - 6
        xa = edge + side * float(rng.uniform(0, 120))
        wid, hgt = float(rng.uniform(10, 40)), float(rng.uniform(6, 45))
        g = int(rng.integers(90, 200))
        col = (g, g + int(rng.integers(-10, 10)), g + int(rng.integers(0, 25))) if rng.random() < 0.6 else (40, 100, 60)
        q = np.array([[xa, scene.cam_height - hgt, z], [xa + side * wid, scene.cam_height - hgt, z],
                      [xa + side * wid, scene.cam_height, z], [xa, scene.cam_height, z]])
        _fill(img, _px(_proj(P, q)), tuple(min(max(int(c), 0), 255) for c in col))
    for poly, col in ground_marks(scene):
        q = np.column_stack([poly[:, 0], np.full(len(poly), scene.cam_height), poly[:, 1]])
        _fill(img, _px(_proj(P, q)), col)
    return img


def _proj(P, q):
    h = q @ P[:, :3].T + P[:, 3]
    return h[:, :2] / h[:, 2:3]


def render_frontal(scene: Scene, P, size) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frontal image (H, W, 3) BGR, ID buffer (H, W) uint8 and visible share (n,) of each
    object's own in-image silhouette (0 where it has none)."""
    W, H = size
    P = np.asarray(P, dtype=np.float64)
    rng = np.random.default_rng([scene.detail_seed, 0])
    img = _background(scene, P, size, rng)
    sun = np.asarray(scene.sun, dtype=np.float64)
    shadow = tuple(int(c * 0.7) for c in scene.asphalt)
    for o in scene.objects:
        poly = _shadow_poly(o, sun)
        if poly[:, 1].min() > 0.5:
            q = np.column_stack([poly[:, 0], np.full(len(poly), scene.cam_height), poly[:, 1]])
            cv2.fillPoly(img, [_px(_proj(P, q))], shadow, cv2.LINE_8, SHIFT)
    ids = np.zeros((H, W), np.uint8)
    cam = camera_centre(P)
    boxes = np.array([projected_box(P, o.loc, o.hwl, o.ry) for o in scene.objects]).reshape(-1, 4)
    for i in object_order(scene, P, boxes):
        draw_object(img, ids, i, scene.objects[i], P, cam, sun)
    img = cv2.GaussianBlur(img, (3, 3), 0.6)
    _add_grain(img, rng)
    return img, ids, visible_shares(scene, P, size, ids, boxes)


def visible_shares(scene: Scene, P, size, ids, boxes) -> np.ndarray:
    """(n,) visible share of each object: its ID pixels over its own silhouette pixels,
    both inside the image (the silhouette drawn alone, same rasterisation)."""
    W, H = size
    cam = camera_centre(P)
    out = np.zeros(len(scene.objects))
    for i, o in enumerate(scene.objects):
        x1, y1 = max(int(math.floor(boxes[i][0])) - 1, 0), max(int(math.floor(boxes[i][1])) - 1, 0)
        x2, y2 = min(int(math.ceil(boxes[i][2])) + 2, W), min(int(math.ceil(boxes[i][3])) + 2, H)
        if x2 <= x1 or y2 <= y1:
            continue
        sil = np.zeros((y2 - y1, x2 - x1), np.uint8)
        draw_object(None, None, i, o, P, cam, None, sil=sil, offset=(x1, y1))
        area = int(np.count_nonzero(sil))
        if area:
            out[i] = np.count_nonzero(ids[y1:y2, x1:x2] == i + 1) / area
    return out


# --- bird's-eye rendering --------------------------------------------------------------

def render_birdseye(scene: Scene, size, m_per_px: float) -> np.ndarray:
    """Orthographic top view (H, W, 3) BGR: ego at the bottom centre, far up,
    ``u = W/2 + x / m_per_px``, ``v = H - z / m_per_px``."""
    W, H = size
    rng = np.random.default_rng([scene.detail_seed, 2])

    def px(xz):
        xz = np.asarray(xz, dtype=np.float64)
        return _px(np.column_stack([W / 2 + xz[:, 0] / m_per_px, H - xz[:, 1] / m_per_px]))

    img = np.empty((H, W, 3), np.uint8)
    img[:] = scene.grass
    for poly, col in ground_marks(scene, z_min=-5.0, z_max=H * m_per_px + 10):
        _fill(img, px(poly), col)
    sun = np.asarray(scene.sun, dtype=np.float64)
    shadow = tuple(int(c * 0.7) for c in scene.asphalt)
    for o in scene.objects:
        cv2.fillPoly(img, [px(_shadow_poly(o, sun))], shadow, cv2.LINE_8, SHIFT)
    up = np.array([0.0, -1.0, 0.0])
    for o in scene.objects:  # footprints are disjoint: any order
        R = rot_y(o.ry)
        t = np.asarray(o.loc, dtype=np.float64)
        parts = object_parts(o)
        for lo, hi, color, decals in sorted(parts, key=lambda p: -p[0][1]):  # lowest roof first
            q = _face_quad(lo, hi, TOP) @ R.T + t
            _fill(img, px(q[:, [0, 2]]), _shade(color, up, sun))
            for a0, a1, b0, b1, dc, emissive in decals.get(TOP, ()):
                q = _decal_quad(lo, hi, TOP, a0, a1, b0, b1) @ R.T + t
                _fill(img, px(q[:, [0, 2]]), dc if emissive else _shade(dc, up, sun))
    img = cv2.GaussianBlur(img, (3, 3), 0.6)
    _add_grain(img, rng)
    return img
