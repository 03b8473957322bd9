"""Parsed records -> the canonical sample annotation (schemas/sample.v2.json). Pure.

One dict per object, JSON-able, keys exactly the schema's properties, None where the
dataset has no value (the table keeps a null there, ``<key>.json`` leaves the key out).
Targets and boxes are computed here, once, from the parsed records; every writer stores
this dict.
"""

from __future__ import annotations

import re

from ..geometry import targets as T
from ..sources.kitti import KittiObject, difficulty
from ..sources.sav import SavObject

_KEEP = re.compile(r"[A-Za-z0-9_]")
_PLAIN = re.compile(r"[A-Za-z0-9_]*")
_ESCAPES = {"/": "-s", "-": "--", ".": "-d"}


def escape_key_part(text: str) -> str:
    """``text`` in the key alphabet (letters, digits, '_', '-'; no dots), injectively.

    Letters, digits and '_' stay; '/' -> '-s', '-' -> '--', '.' -> '-d', any other
    character -> '-x' + its UTF-8 bytes in hex + '-'. Every escape starts with '-' and is
    prefix-free, so two different paths never give the same key (``sub/a`` -> ``sub-sa``,
    ``sub-a`` -> ``sub--a``).
    """
    if _PLAIN.fullmatch(text):  # KITTI's frame ids: nothing to escape
        return text
    return "".join(c if _KEEP.match(c) else _ESCAPES.get(c) or f"-x{c.encode().hex()}-" for c in text)


def kitti_key(frame: str, line: int) -> str:
    return f"kitti_{escape_key_part(frame)}_{line:03d}"


def sav_key(source: str, line: int) -> str:
    """``sav_<annotation file relative to SRC, '.txt' dropped, escaped>_<line:07d>``."""
    stem = source[:-4] if source.endswith(".txt") else source
    return f"sav_{escape_key_part(stem)}_{line:07d}"


def _out_of_range(target: list[float], mask: list[bool], top_box) -> list[str]:
    names = [n for n, v, m in zip(T.TARGET_NAMES[:6], target[:6], mask[:6]) if m and T.out_of_range(v)]
    if top_box is not None and any(T.out_of_range(v) for v in top_box):
        names.append("top_box")
    return names


def kitti_sample(obj: KittiObject, *, frame: str, split: str, source: str, image_size: tuple[int, int],
                 P2: list[float], window: tuple[int, int, int, int]) -> dict:
    """Sample dict of one labeled (non-DontCare) KITTI object; ``image_size`` = (w, h) px."""
    w, h = image_size
    target = T.encode_target(obj.location, obj.dimensions_hwl, obj.rotation_y)
    mask = [True] * 8
    top = T.kitti_top_box(obj.location, obj.dimensions_hwl, obj.rotation_y)
    return {
        "key": kitti_key(frame, obj.line),
        "dataset": "kitti", "split": split, "frame": frame, "source": source,
        "object_index": obj.line, "class": obj.cls,
        "image_size": [int(w), int(h)],
        "front_box_px": list(obj.bbox), "front_box": T.normalize_box(obj.bbox, w, h),
        "crop_window": list(window),
        "top_box": top, "top_box_frame": T.KITTI_TOP_FRAME,
        "location": list(obj.location), "dimensions_hwl": list(obj.dimensions_hwl),
        "rotation_y": T.wrap_angle(obj.rotation_y), "alpha": T.wrap_angle(obj.alpha),
        "truncated": obj.truncated, "occluded": obj.occluded,
        "difficulty": difficulty(obj.height_px, obj.occluded, obj.truncated),
        "distance": None, "yaw_deg": None, "vehicle_id": None, "model_hash": None,
        "target": target, "target_mask": mask,
        "out_of_range": _out_of_range(target, mask, top),
        "P2": [float(v) for v in P2],
    }


def sav_sample(obj: SavObject, *, frame: str, split: str, source: str, image_size: tuple[int, int],
               window: tuple[int, int, int, int]) -> dict:
    """Sample dict of one SAV line. ``frame`` is the frontal frame relative to SRC.

    SAV has no full 3D box and its yaw is GTA's heading, not KITTI's rotation_y, so the
    whole Eq. 1 target is masked; distance and yaw are stored as annotated.
    """
    w, h = image_size
    target, mask = [0.0] * 8, [False] * 8
    top = T.relative_to_unit(obj.top_rel)
    return {
        "key": sav_key(source, obj.line),
        "dataset": "sav", "split": split, "frame": frame, "source": source,
        "object_index": obj.line, "class": "Vehicle",
        "image_size": [int(w), int(h)],
        "front_box_px": [obj.front_rel[0] * w, obj.front_rel[1] * h, obj.front_rel[2] * w, obj.front_rel[3] * h],
        "front_box": T.relative_to_unit(obj.front_rel),
        "crop_window": list(window),
        "top_box": top, "top_box_frame": T.SAV_TOP_FRAME,
        "location": None, "dimensions_hwl": None, "rotation_y": None, "alpha": None,
        "truncated": None, "occluded": None, "difficulty": -1,
        "distance": obj.distance, "yaw_deg": obj.yaw_deg,
        "vehicle_id": obj.vehicle_id, "model_hash": obj.model_hash,
        "target": target, "target_mask": mask,
        "out_of_range": _out_of_range(target, mask, top),
        "P2": None,
    }
