"""The paper's metrics on predictions joined with their samples: top-view hit rate and AP
at IoU 0.5/0.75/0.9, and 3D errors in metres and degrees (pure: rows in, rows out).

Top-view AP. The model regresses one top box per ground-truth object and has no
confidence, so every prediction scores 1: the precision/recall curve is the single point
(h, h) with h the hit rate at the IoU threshold, and the interpolated AP is
``h * |{r in R : r <= h}| / |R|`` over the R11 (0, 0.1, .., 1) or R40 (1/40, .., 1) recall
points. Difficulty rows are cumulative like the devkit's (moderate includes easy).
"""

from __future__ import annotations

import numpy as np

from ..geometry.targets import wrap_angle
from ..sources.kitti import KittiObject
from . import kitti_eval
from .kitti_files import markdown_table

R11 = np.linspace(0, 1, 11)
R40 = np.linspace(1 / 40, 1, 40)
TOP_IOUS = (0.5, 0.75, 0.9)


def single_point_ap(hit_rate: float, recall_points: np.ndarray) -> float:
    """Interpolated AP (percent) of a PR curve that is the single point (h, h)."""
    return float(100 * hit_rate * np.mean(recall_points <= hit_rate + 1e-12))


def _difficulty_groups(rows: list[dict], kitti_levels: bool) -> list[tuple[str, list[dict]]]:
    if not kitti_levels:  # SAV: no KITTI difficulty
        return [("all", rows)]
    return [(name, [r for r in rows if 0 <= r["difficulty"] <= d]) for d, name in enumerate(kitti_eval.DIFFICULTIES)]


def top_rows(rows: list[dict], ious=TOP_IOUS) -> list[dict]:
    """rows: joined prediction + sample dicts with ``class``, ``difficulty``, ``top_iou``
    (None where the object has no ground-truth top box)."""
    out = []
    rows = [r for r in rows if r["top_iou"] is not None]
    classes = ["all"] + sorted({r["class"] for r in rows})
    kitti_levels = any(r["difficulty"] != -1 for r in rows)
    for cls in classes:
        sel = rows if cls == "all" else [r for r in rows if r["class"] == cls]
        for t in ious:
            for diff, group in _difficulty_groups(sel, kitti_levels):
                ious_ = np.array([r["top_iou"] for r in group], dtype=np.float64)
                h = float((ious_ > t).mean()) if len(ious_) else float("nan")
                out.append({"metric": "top", "class": cls, "iou": t, "difficulty": diff, "n_gt": len(group),
                            "hit_rate": h, "ap_r11": single_point_ap(h, R11) if len(ious_) else None,
                            "ap_r40": single_point_ap(h, R40) if len(ious_) else None})
    return out


def _stats(v) -> dict:
    v = np.asarray(v, dtype=np.float64)
    if not len(v):
        return {"n": 0, "mean": None, "median": None}
    return {"n": int(len(v)), "mean": float(v.mean()), "median": float(np.median(v))}


def error_summary(rows: list[dict]) -> dict:
    """Errors of stage-2 predictions against the labels: depth and lateral position (m),
    each dimension (m), yaw (deg, wrapped) and top-box centre (m, KITTI window)."""
    r3 = [r for r in rows if r.get("pred_location") is not None and r.get("location") is not None]
    if not r3:
        return {}
    loc = np.array([r["location"] for r in r3])
    ploc = np.array([r["pred_location"] for r in r3])
    dims = np.array([r["dimensions_hwl"] for r in r3])
    pdims = np.array([r["pred_dimensions_hwl"] for r in r3])
    yaw = np.array([abs(wrap_angle(r["pred_rotation_y"] - r["rotation_y"])) for r in r3])
    return {
        "depth_m": _stats(np.abs(ploc[:, 2] - loc[:, 2])),
        "lateral_m": _stats(np.abs(ploc[:, 0] - loc[:, 0])),
        "height_m": _stats(np.abs(pdims[:, 0] - dims[:, 0])),
        "width_m": _stats(np.abs(pdims[:, 1] - dims[:, 1])),
        "length_m": _stats(np.abs(pdims[:, 2] - dims[:, 2])),
        "yaw_deg": _stats(np.degrees(yaw)),
    }


def kitti_objects_from_rows(rows: list[dict]) -> list[KittiObject]:
    """Ground truth of one frame rebuilt from its sample rows (DontCare is not in shards)."""
    return [KittiObject(r["class"], r["truncated"], r["occluded"], r["alpha"], tuple(r["front_box_px"]),
                        tuple(r["dimensions_hwl"]), tuple(r["location"]), r["rotation_y"], line=r["object_index"])
            for r in sorted(rows, key=lambda r: r["object_index"])]


def markdown(result: dict) -> str:
    """The top-view table, then the KITTI table (eval-kitti's layout) and the errors."""
    top = [r for r in result["rows"] if r["metric"] == "top"]
    lines = ["| metric | class | IoU | difficulty | hit rate | AP R11 | AP R40 | n |", "|---|---|---|---|---|---|---|---|"]
    for r in top:
        f = (lambda v: "-" if v is None else f"{v:.2f}")
        lines.append(f"| top | {r['class']} | {r['iou']:g} | {r['difficulty']} | {f(None if r['hit_rate'] is None else 100 * r['hit_rate'])}% | "
                     f"{f(r['ap_r11'])} | {f(r['ap_r40'])} | {r['n_gt']} |")
    text = "\n".join(lines) + "\n"
    rest = [r for r in result["rows"] if r["metric"] != "top"]
    if rest:
        text += "\n" + markdown_table(rest)
    if result.get("errors"):
        text += "\n| error | n | mean | median |\n|---|---|---|---|\n"
        for k, v in result["errors"].items():
            text += f"| {k} | {v['n']} | {v['mean']:.3f} | {v['median']:.3f} |\n"
    return text
