"""Synthetic scenes: sampling from a numpy Generator and the label geometry (pure, no I/O).

A scene is a flat road world seen by a pinhole camera with a 3x4 projection matrix ``P``.
Coordinates are KITTI camera coordinates: x right, y down, z forward, metres; the ground
is the plane ``y = cam_height``. Every object is a KITTI-style 3D box: ``loc`` is the
bottom centre, ``hwl`` is (height, width, length), ``ry`` turns the object's length
axis (its local +x, the vehicle's *front*) about the camera y axis, so ``ry = 0`` faces
right, ``ry = -pi/2`` drives away from the camera (its back is seen), ``ry = +pi/2``
comes towards it. Corners follow the KITTI devkit's ``computeBox3D``.

The scene's geometry is rounded to the label precision (0.01 m, 0.01 rad) *before*
anything is rendered or measured, so the written 2-decimal labels describe the rendered
boxes exactly.

SAV conventions (bird's-eye frame, see :data:`SAV_BEV_M_PER_PX`):

* The ego camera sits at the bottom centre of the bird's-eye frame, far is up:
  pixel ``u = W/2 + x / m_per_px``, ``v = H - z / m_per_px``.
* ``distance`` = ``hypot(x, z)`` of the vehicle's centre in the ground plane (m).
* ``yaw`` (degrees) = ``degrees(ry) mod 360`` with the KITTI ``ry`` above, in [0, 360):
  0 faces right (+x), 90 faces the ego camera (towards -z, i.e. down in the bird's-eye
  frame), 270 drives away (up in the bird's-eye frame).
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass, field

import cv2
import numpy as np

from ..geometry.boxes import box_corners, projected_extent
from ..geometry.targets import alpha_from_rotation, footprint_corners, wrap_angle

KITTI_SIZE = (1242, 375)  # (W, H) px of the reference drive
SAV_SIZE = (1920, 1080)

# Rectified projections of the KITTI raw drive 2011_09_26 (calib_cam_to_cam.txt), row major.
KITTI_REF_P = {
    "P0": (7.215377e02, 0.0, 6.095593e02, 0.0, 0.0, 7.215377e02, 1.728540e02, 0.0, 0.0, 0.0, 1.0, 0.0),
    "P1": (7.215377e02, 0.0, 6.095593e02, -3.875744e02, 0.0, 7.215377e02, 1.728540e02, 0.0, 0.0, 0.0, 1.0, 0.0),
    "P2": (7.215377e02, 0.0, 6.095593e02, 4.485728e01, 0.0, 7.215377e02, 1.728540e02, 2.163791e-01, 0.0, 0.0, 1.0, 2.745884e-03),
    "P3": (7.215377e02, 0.0, 6.095593e02, -3.395242e02, 0.0, 7.215377e02, 1.728540e02, 2.199936e00, 0.0, 0.0, 1.0, 2.729905e-03),
}
KITTI_REF_EXTRA = {
    "R0_rect": (9.999239e-01, 9.837760e-03, -7.445048e-03, -9.869795e-03, 9.999421e-01, -4.278459e-03, 7.402527e-03, 4.351614e-03, 9.999631e-01),
    "Tr_velo_to_cam": (7.533745e-03, -9.999714e-01, -6.166020e-04, -4.069766e-03, 1.480249e-02, 7.280733e-04, -9.998902e-01, -7.631618e-02, 9.998621e-01, 7.523790e-03, 1.480755e-02, -2.717806e-01),
    "Tr_imu_to_velo": (9.999976e-01, 7.553071e-04, -2.035826e-03, -8.086759e-01, -7.854027e-04, 9.998898e-01, -1.482298e-02, 3.195559e-01, 2.024406e-03, 1.482454e-02, 9.998881e-01, -7.997231e-01),
}
KITTI_CAM_HEIGHT = 1.65  # m, camera above the ground plane

# KITTI class means (h, w, l) in metres.
CLASS_MEANS_HWL = {
    "Car": (1.53, 1.63, 3.88),
    "Van": (2.21, 1.90, 5.08),
    "Truck": (3.25, 2.59, 10.11),
    "Pedestrian": (1.76, 0.66, 0.84),
    "Cyclist": (1.74, 0.60, 1.76),
}
DIM_SPREAD = 0.05  # relative standard deviation of sampled dimensions (clipped at 3 sigma)

# Labeling thresholds (KITTI-like). DontCare marks what is too small or too hidden to label;
# an object cut by the image edge is labelled, with its truncation, as KITTI labels the near
# cars it cuts (a truncation limit once made the nearest, largest vehicles DontCare).
MIN_LABEL_HEIGHT_PX = 20.0  # clipped box height below: DontCare
MIN_LABEL_VISIBLE = 0.10  # visible share below: DontCare
MIN_ANY_VISIBLE = 0.02  # visible share below: no line at all

# SAV frontal camera and bird's-eye frame.
SAV_CAM_HEIGHT = 1.5  # m (a GTA V bonnet camera)
SAV_FOCAL_PX = 1100.0  # at 1920x1080: about 82 degrees horizontal field of view
# Bird's-eye scale: metres per pixel at the reference height of 1080 px. The real SAV
# sample pair (004190: a car annotated at 20.367 m whose bird's-eye box centre lies 990 px
# from the bottom-centre ego point) gives 0.0206 m/px, so the frame spans 1080 * 0.0206 =
# 22.2 m ahead and +-19.8 m sideways; at another size the frame spans the same metres
# (m/px = SAV_BEV_M_PER_PX * 1080 / H), see :func:`sav_bev_m_per_px`.
SAV_BEV_M_PER_PX = 0.0206
SAV_BEV_REF_HEIGHT = 1080
SAV_MIN_VISIBLE = 0.75  # frontal visible share a vehicle needs to get an annotation line
SAV_MODELS = (  # (model name, class, (h, w, l) m); hash = crc32 of the name (GTA's are 32-bit too)
    ("sedan", "Car", (1.45, 1.80, 4.60)), ("compact", "Car", (1.48, 1.70, 3.80)),
    ("coupe", "Car", (1.30, 1.85, 4.40)), ("suv", "Car", (1.75, 1.95, 4.80)),
    ("taxi", "Car", (1.50, 1.80, 4.70)), ("minivan", "Van", (1.90, 1.95, 5.00)),
    ("boxvan", "Van", (2.40, 2.05, 5.60)), ("boxtruck", "Truck", (3.30, 2.50, 8.50)),
)


@dataclass(frozen=True)
class SceneObject:
    """One object of a scene (KITTI box conventions, see the module docstring).

    ``hwl`` (h, w, l) m; ``loc`` (x, y, z) m, bottom centre; ``ry`` rad in [-pi, pi);
    ``color`` BGR 0-255 body colour; ``variant`` picks a shape variant (0-2).
    """

    cls: str
    hwl: tuple[float, float, float]
    loc: tuple[float, float, float]
    ry: float
    color: tuple[int, int, int] = (160, 160, 160)
    variant: int = 0
    vehicle_id: int = 0  # SAV only
    model_hash: int = 0  # SAV only


@dataclass(frozen=True)
class Scene:
    """A road world. ``road`` = (x_left, x_right) m of the carriageway; ``lanes`` = x of the
    dashed lane lines; ``crosswalk_z`` = near edge (m) of a zebra crossing or None;
    ``sun`` = unit vector towards the light (camera frame); ``detail_seed`` seeds the
    renderer's background detail (so rendering is a pure function of the scene)."""

    objects: tuple[SceneObject, ...]
    cam_height: float
    road: tuple[float, float]
    lanes: tuple[float, ...]
    crosswalk_z: float | None = None
    sun: tuple[float, float, float] = (0.3, -0.8, 0.5)
    sky: tuple[int, int, int] = (235, 206, 160)
    grass: tuple[int, int, int] = (60, 120, 80)
    asphalt: tuple[int, int, int] = (95, 95, 100)
    detail_seed: int = 0
    meta: dict = field(default_factory=dict, compare=False)


# --- cameras ---------------------------------------------------------------------------

def kitti_calib(size=KITTI_SIZE) -> dict[str, np.ndarray]:
    """Calib matrices for an image of ``size`` (W, H): P0..P3 (3, 4) and the extras.

    The reference size returns the 2011_09_26 values exactly. Another size scales the
    focal length by ``min(W/1242, H/375)`` and moves the principal point with the image
    (the same relative position), keeping each camera's baseline in metres.
    """
    out = {k: np.array(v, dtype=np.float64).reshape(3, 4) for k, v in KITTI_REF_P.items()}
    if tuple(size) != KITTI_SIZE:
        W, H = size
        s = min(W / KITTI_SIZE[0], H / KITTI_SIZE[1])
        kref = out["P0"][:, :3]
        knew = np.array([[kref[0, 0] * s, 0, kref[0, 2] * W / KITTI_SIZE[0]],
                         [0, kref[1, 1] * s, kref[1, 2] * H / KITTI_SIZE[1]], [0, 0, 1]])
        for k, p in out.items():
            t = np.linalg.solve(kref, p[:, 3])  # camera offset in metres
            out[k] = np.hstack([knew, (knew @ t)[:, None]])
    out.update({k: np.array(v, dtype=np.float64) for k, v in KITTI_REF_EXTRA.items()})
    return out


def kitti_calib_text(size=KITTI_SIZE) -> str:
    """The calib file of KITTI's object benchmark: ``KEY: floats`` in ``%.12e``."""
    lines = []
    for k, m in kitti_calib(size).items():
        lines.append(f"{k}: " + " ".join(f"{v:.12e}" for v in np.asarray(m).ravel()))
    return "\n".join(lines) + "\n"


def sav_projection(size=SAV_SIZE) -> np.ndarray:
    """(3, 4) pinhole of the SAV frontal camera at the ego origin, principal point centred."""
    W, H = size
    f = SAV_FOCAL_PX * min(W / SAV_SIZE[0], H / SAV_SIZE[1])
    return np.array([[f, 0, W / 2, 0], [0, f, H / 2, 0], [0, 0, 1, 0]], dtype=np.float64)


def sav_bev_m_per_px(size=SAV_SIZE) -> float:
    """Metres per bird's-eye pixel for a frame of ``size``: the frame always spans
    ``SAV_BEV_M_PER_PX * 1080`` m ahead."""
    return SAV_BEV_M_PER_PX * SAV_BEV_REF_HEIGHT / size[1]


def camera_centre(P) -> np.ndarray:
    """(3,) centre of the camera with projection ``P`` (3, 4)."""
    P = np.asarray(P, dtype=np.float64)
    return -np.linalg.solve(P[:, :3], P[:, 3])


# --- box geometry ----------------------------------------------------------------------

def projected_box(P, loc, hwl, ry) -> np.ndarray:
    """(4,) unclipped pixel box (x1, y1, x2, y2) of the 8 projected corners."""
    return projected_extent(P, box_corners(loc, hwl, ry))


def clip_box(box, size) -> np.ndarray:
    """Clip a pixel box to the image, KITTI style (x in [0, W-1], y in [0, H-1])."""
    W, H = size
    x1, y1, x2, y2 = box
    return np.array([min(max(x1, 0), W - 1), min(max(y1, 0), H - 1), min(max(x2, 0), W - 1), min(max(y2, 0), H - 1)])


def truncation(box, size) -> float:
    """Share of the unclipped box area outside the image, in [0, 1]."""
    area = (box[2] - box[0]) * (box[3] - box[1])
    c = clip_box(box, size)
    inside = max(c[2] - c[0], 0.0) * max(c[3] - c[1], 0.0)
    return float(min(max(1.0 - inside / area, 0.0), 1.0)) if area > 0 else 1.0


def occlusion_level(visible: float) -> int:
    """KITTI occluded flag from the visible share of the silhouette: 0, 1 or 2."""
    return 0 if visible >= 0.9 else 1 if visible >= 0.5 else 2


def _separated(fa: np.ndarray, fb: np.ndarray, margin: float) -> bool:
    """Separating-axis test of two (4, 2) rectangles, with a clearance ``margin`` (m)."""
    for f in (fa, fb):
        for e in (f[1] - f[0], f[2] - f[1]):
            n = np.array([-e[1], e[0]]) / math.hypot(e[0], e[1])
            pa, pb = fa @ n, fb @ n
            if pa.max() + margin <= pb.min() or pb.max() + margin <= pa.min():
                return True
    return False


def footprint(obj: SceneObject) -> np.ndarray:
    """(4, 2) ground-plane corners (x, z) m of the object's box."""
    return footprint_corners(obj.loc, obj.hwl, obj.ry)


# --- label text ------------------------------------------------------------------------

def _f2(v: float) -> str:
    return f"{round(float(v), 2) + 0.0:.2f}"  # + 0.0 turns -0.00 into 0.00


def kitti_label_line(obj: SceneObject, box, trunc: float, occluded: int) -> str:
    """A 15-field KITTI label line; ``box`` is the clipped pixel box."""
    x, y, z = obj.loc
    alpha = alpha_from_rotation(obj.ry, x, z)
    # A truncation that would print as 0.00 still is one: never call a clipped box untruncated.
    t = 0.01 if 0 < trunc < 0.005 else trunc
    f = [obj.cls, _f2(t), str(int(occluded)), _f2(alpha), *map(_f2, box), *map(_f2, obj.hwl), *map(_f2, obj.loc), _f2(obj.ry)]
    return " ".join(f)


def dontcare_line(box) -> str:
    """A real-KITTI style DontCare line for a clipped pixel box."""
    return "DontCare -1 -1 -10 " + " ".join(map(_f2, box)) + " -1 -1 -1 -1000 -1000 -1000 -10"


def kitti_labels(scene: Scene, P, size, visible) -> list[str]:
    """Label lines of a frame: labelled objects first (scene order), then DontCare.

    ``visible`` (n,) = visible share of each object's own silhouette in the image (from
    the renderer's ID buffer). Objects entirely outside the image, or hidden, get no line;
    a DontCare line marks an object whose part in the image is under
    :data:`MIN_LABEL_HEIGHT_PX` tall or under :data:`MIN_LABEL_VISIBLE` visible. Truncation
    (the share of the projected box outside the image) never makes an object DontCare.
    """
    lines, dontcare = [], []
    for obj, vis in zip(scene.objects, visible):
        raw = projected_box(P, obj.loc, obj.hwl, obj.ry)
        box = clip_box(raw, size)
        if box[2] - box[0] <= 0 or box[3] - box[1] <= 0 or vis < MIN_ANY_VISIBLE:
            continue
        trunc = truncation(raw, size)
        if box[3] - box[1] < MIN_LABEL_HEIGHT_PX or vis < MIN_LABEL_VISIBLE:
            dontcare.append(dontcare_line(box))
        else:
            lines.append(kitti_label_line(obj, box, trunc, occlusion_level(vis)))
    return lines + dontcare


def sav_yaw_deg(ry: float) -> float:
    """SAV yaw in degrees, [0, 360) after 3-decimal rounding (see module docstring)."""
    y = round(math.degrees(ry) % 360.0, 3)
    return 0.0 if y >= 360.0 else y


def sav_boxes(obj: SceneObject, P, size) -> tuple[np.ndarray, np.ndarray]:
    """Relative (0..1) frontal box and bird's-eye box (x_min, y_min, x_max, y_max), (4,) each."""
    W, H = size
    fb = projected_box(P, obj.loc, obj.hwl, obj.ry) / np.array([W, H, W, H])
    mpp = sav_bev_m_per_px(size)
    fp = footprint(obj)
    u = (W / 2 + fp[:, 0] / mpp) / W
    v = (H - fp[:, 1] / mpp) / H
    return fb, np.array([u.min(), v.min(), u.max(), v.max()])


def sav_line(front_name: str, bev_name: str, obj: SceneObject, P, size) -> str:
    """One SAV annotation line (14 comma-separated fields, as ``sources.sav`` parses them)."""
    fb, bb = sav_boxes(obj, P, size)
    dist = math.hypot(obj.loc[0], obj.loc[2])
    nums = ", ".join(f"{round(float(c), 3) + 0.0:.3f}" for c in (*fb, *bb))
    return f"{front_name}, {bev_name}, {obj.vehicle_id:09d}, {obj.model_hash:012d}, {dist:.3f}, {sav_yaw_deg(obj.ry):.3f}, {nums}"


# --- sampling --------------------------------------------------------------------------

def _color(rng: np.random.Generator) -> tuple[int, int, int]:
    """A car paint colour (BGR): mostly greys/white/black, some saturated."""
    if rng.random() < 0.55:
        g = int(rng.choice([30, 60, 140, 180, 215, 235]) + rng.integers(-15, 16))
        return (g, g, min(g + int(rng.integers(0, 10)), 255))
    hsv = np.uint8([[[rng.integers(0, 180), rng.integers(120, 256), rng.integers(90, 230)]]])
    return tuple(int(c) for c in cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)[0, 0])


def _dims(rng, mean) -> tuple[float, float, float]:
    k = np.clip(rng.normal(1.0, DIM_SPREAD, 3), 1 - 3 * DIM_SPREAD, 1 + 3 * DIM_SPREAD)
    return tuple(round(float(m * s), 2) for m, s in zip(mean, k))


def _round_angle(a: float) -> float:
    r = round(wrap_angle(a), 2)
    return r if -math.pi <= r < math.pi else round(wrap_angle(r), 2)


def _road(rng) -> tuple[tuple[float, float], tuple[float, ...], float]:
    lane_w = float(rng.uniform(3.2, 3.8))
    n_left, n_right = int(rng.integers(1, 4)), int(rng.integers(1, 3))
    ego_off = float(rng.uniform(-0.4, 0.4))  # ego drives roughly in its lane centre
    left, right = -lane_w * (n_left - 0.5) + ego_off, lane_w * (n_right + 0.5) + ego_off
    lanes = tuple(left + lane_w * k for k in range(1, n_left + n_right))
    return (left, right), lanes, ego_off - lane_w / 2  # lanes left of the ego lane: oncoming


def _lane_centres(road, lanes) -> list[float]:
    edges = [road[0], *lanes, road[1]]
    return [(a + b) / 2 for a, b in zip(edges[:-1], edges[1:])]


def _place(rng, objects, make, accept, tries: int = 40):
    """Reject-sample ``make(rng)`` until it is clear of ``objects`` and ``accept``s."""
    for _ in range(tries):
        o = make(rng)
        fp = footprint(o)
        if not accept(o):
            continue
        if all(_separated(fp, footprint(p), 0.4) for p in objects):
            objects.append(o)
            return o
    return None


def _in_front(o: SceneObject, min_z: float = 1.0) -> bool:
    return bool(box_corners(o.loc, o.hwl, o.ry)[:, 2].min() > min_z)


def _scene_base(rng, cam_height, crosswalk_p=0.0):
    road, lanes, oncoming = _road(rng)
    el = math.radians(rng.uniform(25, 70))
    az = rng.uniform(-math.pi, math.pi)
    sun = (math.cos(el) * math.sin(az), -math.sin(el), math.cos(el) * math.cos(az))
    sky = tuple(int(c) for c in np.clip(np.array([235, 200, 150]) + rng.integers(-25, 20, 3), 0, 255))
    grass = tuple(int(c) for c in np.clip(np.array([70, 125, 95]) + rng.integers(-30, 30, 3), 0, 255))
    g = int(rng.integers(80, 115))
    crosswalk = float(rng.uniform(8, 22)) if rng.random() < crosswalk_p else None
    return dict(cam_height=cam_height, road=road, lanes=lanes, sun=sun, sky=sky, grass=grass,
                asphalt=(g, g, g + 4), crosswalk_z=crosswalk, detail_seed=int(rng.integers(0, 2**31)),
                meta={"oncoming_x": oncoming})


def sample_kitti_scene(rng: np.random.Generator, size=KITTI_SIZE) -> Scene:
    """A KITTI-like street scene (camera 0 coordinates, projection :func:`kitti_calib` P2).

    Cars, vans, trucks, pedestrians and cyclists, most inside the Eq. 1 window
    (|x| <= 40 m, 0 < z <= 100 m), some beyond it; all yaws; no two boxes intersect;
    every corner at z > 1 m. The world is metric: ``size`` does not change it (only the
    camera of :func:`kitti_calib` does).
    """
    base = _scene_base(rng, KITTI_CAM_HEIGHT)
    centres = _lane_centres(base["road"], base["lanes"])
    oncoming_x = base["meta"]["oncoming_x"]

    def make_vehicle(cls):
        def make(r):
            hwl = _dims(r, CLASS_MEANS_HWL[cls])
            u = r.random()
            if u < 0.08:  # beyond the window: far ahead, or far to the side
                x, z = r.uniform(-40, 40), r.uniform(100, 130)
            elif u < 0.14:
                x, z = r.choice([-1, 1]) * r.uniform(40, 55), r.uniform(45, 100)
            elif u < 0.7:
                x, z = r.choice(centres) + r.normal(0, 0.3), 3 + 97 * r.random() ** 1.3
            else:
                x, z = r.uniform(-40, 40), 3 + 97 * r.random() ** 1.3
            on_road = base["road"][0] < x < base["road"][1]
            if (on_road and r.random() < 0.85) or r.random() < 0.3:
                ry = (math.pi / 2 if x < oncoming_x else -math.pi / 2) + r.normal(0, 0.06)
                ry += math.pi * (r.random() < 0.1)
            else:
                ry = r.uniform(-math.pi, math.pi)
            y = KITTI_CAM_HEIGHT + float(np.clip(r.normal(0, 0.04), -0.12, 0.12))
            return SceneObject(cls, hwl, (round(float(x), 2), round(y, 2), round(float(z), 2)), _round_angle(ry),
                               _color(r), int(r.integers(0, 3)))
        return make

    def make_person(cls):
        def make(r):
            hwl = _dims(r, CLASS_MEANS_HWL[cls])
            side = base["road"][0] - 1.5 if r.random() < 0.5 else base["road"][1] + 1.5
            x = side + r.normal(0, 1.0) if r.random() < 0.7 else r.uniform(-25, 25)
            z = 3 + 57 * r.random() ** 1.2
            y = KITTI_CAM_HEIGHT + float(np.clip(r.normal(0, 0.04), -0.12, 0.12))
            ry = r.uniform(-math.pi, math.pi)
            return SceneObject(cls, hwl, (round(float(x), 2), round(y, 2), round(float(z), 2)), _round_angle(ry),
                               _color(r), int(r.integers(0, 3)))
        return make

    counts = [("Truck", rng.integers(0, 2)), ("Van", rng.integers(0, 3)), ("Car", rng.integers(2, 11)),
              ("Cyclist", rng.integers(0, 2)), ("Pedestrian", rng.integers(0, 4))]
    objects: list[SceneObject] = []
    for cls, n in counts:
        maker = make_person(cls) if cls in ("Pedestrian", "Cyclist") else make_vehicle(cls)
        for _ in range(int(n)):
            _place(rng, objects, maker, _in_front)
    return Scene(objects=tuple(objects), **base)


def sav_model_hash(name: str) -> int:
    """The 12-digit model hash of a SAV model name (crc32, as GTA V's 32-bit hashes)."""
    return zlib.crc32(name.encode())


def sample_sav_scene(rng: np.random.Generator, size=SAV_SIZE) -> Scene:
    """A SAV-like scene: 2-6 cars/vans/trucks, each fully inside both the frontal frame
    (:func:`sav_projection`) and the bird's-eye frame (:func:`sav_bev_m_per_px`)."""
    base = _scene_base(rng, SAV_CAM_HEIGHT, crosswalk_p=0.3)
    centres = _lane_centres(base["road"], base["lanes"])
    P = sav_projection(size)
    span = SAV_BEV_M_PER_PX * SAV_BEV_REF_HEIGHT

    def make(r):
        name, cls, mean = SAV_MODELS[int(r.integers(len(SAV_MODELS)))]
        hwl = _dims(r, mean)
        x = r.choice(centres) + r.normal(0, 0.3) if r.random() < 0.75 else r.uniform(-12, 12)
        z = r.uniform(4, span - 2)
        if r.random() < 0.75:
            ry = (math.pi / 2 if x < base["meta"]["oncoming_x"] else -math.pi / 2) + r.normal(0, 0.08) + math.pi * (r.random() < 0.15)
        else:
            ry = r.uniform(-math.pi, math.pi)
        return SceneObject(cls, hwl, (round(float(x), 2), SAV_CAM_HEIGHT, round(float(z), 2)), _round_angle(ry),
                           _color(r), int(r.integers(0, 3)), int(r.integers(0, 10**9)), sav_model_hash(name))

    def accept(o):
        if not _in_front(o, 1.5):
            return False
        fb, bb = sav_boxes(o, P, size)
        return bool(fb.min() >= 0.0 and fb.max() <= 1.0 and bb.min() >= 0.0 and bb.max() <= 1.0)

    objects: list[SceneObject] = []
    for _ in range(int(rng.integers(2, 7))):
        _place(rng, objects, make, accept)
    return Scene(objects=tuple(objects), **base)
