"""Pictures: frames with 2D boxes, bird's-eye grid maps (paper Figs. 6-7), histograms (Fig. 4),
contact sheets of crops, loss curves. Pure drawing on arrays and matplotlib figures; callers
save them. Figures are ``matplotlib.figure.Figure`` objects, not pyplot's: no global
backend is switched and nothing needs closing."""

from __future__ import annotations

import math

import cv2
import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Polygon, Rectangle

from ..geometry import targets as T

GT_COLOR, PRED_COLOR = "red", "blue"
_BGR = {"red": (40, 40, 230), "blue": (230, 90, 30), "green": (60, 200, 60)}


def draw_boxes(img_rgb: np.ndarray, boxes_px, labels=None, color: str = GT_COLOR) -> np.ndarray:
    """(H, W, 3) RGB -> a copy with (N, 4) pixel boxes x1 y1 x2 y2 drawn and labelled."""
    out = img_rgb.copy()
    bgr = _BGR[color][::-1]
    t = max(1, round(out.shape[1] / 640))
    for i, b in enumerate(boxes_px):
        x1, y1, x2, y2 = (int(round(v)) for v in b)
        cv2.rectangle(out, (x1, y1), (x2, y2), bgr, t)
        if labels:
            cv2.putText(out, str(labels[i]), (x1, max(12, y1 - 4)), cv2.FONT_HERSHEY_SIMPLEX, 0.4 * t, bgr, t, cv2.LINE_AA)
    return out


def contact_sheet(crops: list[np.ndarray], cols: int = 8, cell: int = 112, captions=None) -> np.ndarray:
    """Crops (each (h, w, 3) RGB) tiled into one (rows*cell, cols*cell, 3) image."""
    cols = max(1, min(cols, len(crops)))
    rows = max(1, math.ceil(len(crops) / cols))
    sheet = np.full((rows * cell, cols * cell, 3), 255, np.uint8)
    for i, c in enumerate(crops):
        r, k = divmod(i, cols)
        tile = cv2.resize(c, (cell - 2, cell - 2), interpolation=cv2.INTER_AREA)
        sheet[r * cell + 1:(r + 1) * cell - 1, k * cell + 1:(k + 1) * cell - 1] = tile
        if captions:
            cv2.putText(sheet, str(captions[i])[:14], (k * cell + 3, (r + 1) * cell - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.33, (255, 255, 0), 1, cv2.LINE_AA)
    return sheet


def bev_axes(ax, frame: str) -> None:
    """A bird's-eye grid map: metres for KITTI's window, unit coordinates for SAV; ego at the bottom."""
    if frame == T.KITTI_TOP_FRAME:
        ax.set_xlim(-T.BEV_HALF_WIDTH_M, T.BEV_HALF_WIDTH_M)
        ax.set_ylim(0, T.BEV_DEPTH_M)
        ax.set_xticks(range(-40, 41, 10))
        ax.set_yticks(range(0, 101, 10))
        ax.set_xlabel("x (m)")
        ax.set_ylabel("z (m)")
        ax.plot([0], [0], marker="^", color="k", markersize=10)
    else:
        ax.set_xlim(-1, 1)
        ax.set_ylim(1, -1)  # image rows: far (v = -1) up
        ax.set_xticks(np.linspace(-1, 1, 9))
        ax.set_yticks(np.linspace(-1, 1, 9))
        ax.set_xlabel("u")
        ax.set_ylabel("v")
        ax.plot([0], [1], marker="^", color="k", markersize=10, clip_on=False)
    ax.grid(True, color="0.8", linewidth=0.6)
    ax.set_aspect("equal")


def bev_box(ax, box, frame: str, color: str, label=None, footprint=None) -> None:
    """Draw one top box (u1, v1, u2, v2); for KITTI optionally the rotated (4, 2) footprint in metres."""
    if frame == T.KITTI_TOP_FRAME:
        xmin, zmin, xmax, zmax = T.top_box_to_metres(box)
        ax.add_patch(Rectangle((xmin, zmin), xmax - xmin, zmax - zmin, fill=False, ec=color, lw=1.2))
        if footprint is not None:
            ax.add_patch(Polygon(footprint, closed=True, fc=color, alpha=0.25, ec="none"))
        y_text = zmax
        x_text = xmin
    else:
        u1, v1, u2, v2 = box
        ax.add_patch(Rectangle((u1, v1), u2 - u1, v2 - v1, fill=False, ec=color, lw=1.2))
        x_text, y_text = u1, v1
    if label:
        ax.text(x_text, y_text, str(label), color=color, fontsize=6)


def frame_and_bev(img_rgb: np.ndarray, rows: list[dict], preds: dict | None = None, title: str = ""):
    """Figure: the frontal frame with its 2D boxes beside the bird's-eye grid map with
    ground-truth (red) and predicted (blue, ``preds``: key -> top box) top-view boxes."""
    frame = rows[0]["top_box_frame"] if rows else T.KITTI_TOP_FRAME
    fig = Figure(figsize=(14, 5))
    a, b = fig.subplots(1, 2, gridspec_kw={"width_ratios": [2.2, 1]})
    a.imshow(draw_boxes(img_rgb, [r["front_box_px"] for r in rows], [str(r["object_index"]) for r in rows]))
    a.set_axis_off()
    a.set_title(title or (rows[0]["frame"] if rows else ""))
    bev_axes(b, frame)
    for r in rows:
        if r.get("top_box") is None:
            continue
        fp = None
        if r.get("location") is not None:
            fp = T.footprint_corners(r["location"], r["dimensions_hwl"], r["rotation_y"])
        bev_box(b, r["top_box"], frame, GT_COLOR, r["object_index"], fp)
        if preds and r["key"] in preds:
            bev_box(b, preds[r["key"]], frame, PRED_COLOR)
    b.set_title("bird's-eye: ground truth (red)" + (", predicted (blue)" if preds else ""))
    fig.tight_layout()
    return fig


HIST_FIELDS = ("X", "Y", "Z", "yaw", "W", "L", "H")


def histograms(rows: list[dict]):
    """Figure 4 of the paper: distributions of X, Y, Z, yaw, W, L, H (raw units) of the labeled samples."""
    vals: dict[str, list[float]] = {k: [] for k in HIST_FIELDS}
    for r in rows:
        if r.get("location") is not None:
            x, y, z = r["location"]
            h, w, l = r["dimensions_hwl"]
            for k, v in zip(("X", "Y", "Z", "W", "L", "H"), (x, y, z, w, l, h)):
                vals[k].append(v)
        if r.get("rotation_y") is not None:
            vals["yaw"].append(math.degrees(r["rotation_y"]))
        elif r.get("yaw_deg") is not None:
            vals["yaw"].append(r["yaw_deg"])
    units = {"X": "x (m)", "Y": "y (m)", "Z": "z (m)", "yaw": "yaw (deg)", "W": "width (m)", "L": "length (m)", "H": "height (m)"}
    fig = Figure(figsize=(16, 7))
    axes = fig.subplots(2, 4)
    for ax, k in zip(axes.flat, HIST_FIELDS):
        ax.hist(vals[k], bins=40, color="steelblue") if vals[k] else ax.text(0.5, 0.5, "no data", ha="center", transform=ax.transAxes)
        ax.set_title(f"{units[k]}  (n={len(vals[k])})")
    axes.flat[-1].set_axis_off()
    fig.tight_layout()
    return fig


def range_report(rows: list[dict]) -> list[dict]:
    """Share of known normalised values outside [-1, 1], per target field and for top boxes."""
    out = []
    for j, name in enumerate(T.TARGET_NAMES[:6]):
        known = [r["target"][j] for r in rows if r["target_mask"][j]]
        n_out = int(T.out_of_range(known).sum()) if known else 0
        out.append({"field": name, "known": len(known), "outside": n_out, "share": n_out / len(known) if known else 0.0})
    tops = [r["top_box"] for r in rows if r.get("top_box") is not None]
    n_out = int(sum(T.out_of_range(t).any() for t in tops))
    out.append({"field": "top_box", "known": len(tops), "outside": n_out, "share": n_out / len(tops) if tops else 0.0})
    return out


def loss_curves(metrics: list[dict]) -> Figure:
    """Train and validation loss per epoch (log scale where positive), like the paper's
    figures; ``metrics`` are the trainer's ``metrics.jsonl`` records."""
    fig = Figure(figsize=(6, 4), dpi=100)
    ax = fig.subplots()
    ep = [m["epoch"] for m in metrics]
    ax.plot(ep, [m["train_loss"] for m in metrics], label="train")
    val = [(m["epoch"], m["val_loss"]) for m in metrics if m.get("val_loss") is not None]
    if val:
        ax.plot(*zip(*val), label="validation")
    stage = metrics[-1]["stage"] if metrics else "?"
    ax.set(xlabel="epoch", ylabel="MSE loss", title=f"stage {stage}")
    if all(m["train_loss"] > 0 for m in metrics) and all(v > 0 for _, v in val):
        ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    return fig
