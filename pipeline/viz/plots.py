"""Pictures: frames with 2D boxes, bird's-eye maps (paper Figs. 6-7), histograms (Fig. 4),
contact sheets of crops, loss curves. Pure drawing on arrays and matplotlib figures; callers
save them. Figures are ``matplotlib.figure.Figure`` objects, not pyplot's: no global
backend is switched and nothing needs closing.

Figures carry their own dpi (:data:`FIG_DPI`): ``fig.savefig(path)`` writes them at the
size their labels were laid out for (:data:`LABEL_PT` points, about 14 px tall).
"""

from __future__ import annotations

import math
from collections import Counter

import cv2
import numpy as np
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch, Polygon, Rectangle
from matplotlib.ticker import MaxNLocator

from ..geometry import targets as T

GT_COLOR, PRED_COLOR = "red", "blue"
_RGB = {"red": (230, 40, 40), "blue": (30, 90, 230), "green": (60, 200, 60)}
FIG_DPI = 100
LABEL_PT = 10  # labels of boxes and panels: 10 pt at 100 dpi, about 14 px tall in the PNG

# One colour per class, the same in every picture (matplotlib's tab10, spread so that the
# classes met together - Car/Van/Truck, Pedestrian/Person_sitting/Cyclist - differ most).
CLASS_COLORS = {
    "Car": "#1f77b4", "Van": "#ff7f0e", "Truck": "#8c564b", "Pedestrian": "#2ca02c",
    "Person_sitting": "#bcbd22", "Cyclist": "#9467bd", "Tram": "#e377c2", "Misc": "#7f7f7f",
    "Vehicle": "#d62728",
}
_SPARE_COLORS = ("#17becf", "#000000", "#aec7e8", "#ffbb78", "#98df8a", "#c5b0d5", "#c49c94", "#f7b6d2")


def class_colors(classes) -> dict[str, str]:
    """Colour of each class name: :data:`CLASS_COLORS`, spare colours for unknown names (sorted)."""
    spare = iter(_SPARE_COLORS * (1 + len(classes) // len(_SPARE_COLORS)))
    return {c: CLASS_COLORS[c] if c in CLASS_COLORS else next(spare) for c in sorted(set(classes))}


def draw_boxes(img_rgb: np.ndarray, boxes_px, labels=None, color: str = GT_COLOR) -> np.ndarray:
    """(H, W, 3) RGB -> a copy with (N, 4) pixel boxes x1 y1 x2 y2 drawn and labelled.

    Labels are white on a filled tag of the box colour, about 2.5 % of the frame's larger
    side tall (17 px on a KITTI frame, 26 px on a 1920x1080 SAV frame), above the box where
    there is room and clear of the tags already placed, else below it."""
    out = img_rgb.copy()
    rgb = _RGB[color]
    h_img, w_img = out.shape[:2]
    scale = max(0.6, max(w_img, h_img) / 1600)
    t = max(1, round(scale * 2))  # box and stroke thickness grow with the frame
    placed: list[tuple[int, int, int, int]] = []
    for i, b in enumerate(boxes_px):
        x1, y1, x2, y2 = (int(round(v)) for v in b)
        cv2.rectangle(out, (x1, y1), (x2, y2), rgb, t)
        if not labels:
            continue
        text = str(labels[i])
        (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, t)
        tw, th = tw + 2 * t, th + base + 2 * t
        tx = min(max(0, x1), max(0, w_img - tw))
        for ty in (y1 - th - 1, y2 + 1, y1 - 2 * th - 2, y2 + th + 2, y1 + 1):  # above, below, then stacked
            rect = (tx, ty, tx + tw, ty + th)
            if ty >= 0 and ty + th <= h_img and not any(_overlap(rect, p) for p in placed):
                break
        else:
            rect = (tx, max(0, y1 - th - 1), tx + tw, max(0, y1 - th - 1) + th)
        placed.append(rect)
        cv2.rectangle(out, rect[:2], (rect[2], rect[3]), rgb, -1)
        cv2.putText(out, text, (rect[0] + t, rect[3] - base - t), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), t, cv2.LINE_AA)
    return out


def _overlap(a, b) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def contact_sheet(crops: list[np.ndarray], cols: int = 8, cell: int = 112, captions=None) -> np.ndarray:
    """Crops (each (h, w, 3) RGB) tiled into one (rows*cell, cols*cell, 3) image; captions
    in white on a dark strip along the bottom of each tile."""
    cols = max(1, min(cols, len(crops)))
    rows = max(1, math.ceil(len(crops) / cols))
    sheet = np.full((rows * cell, cols * cell, 3), 255, np.uint8)
    for i, c in enumerate(crops):
        r, k = divmod(i, cols)
        tile = cv2.resize(c, (cell - 2, cell - 2), interpolation=cv2.INTER_AREA)
        if captions:
            tile[-16:] = (tile[-16:] * 0.35).astype(np.uint8)
            cv2.putText(tile, str(captions[i])[:14], (3, cell - 7), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (255, 255, 255), 1, cv2.LINE_AA)
        sheet[r * cell + 1:(r + 1) * cell - 1, k * cell + 1:(k + 1) * cell - 1] = tile
    return sheet


# --- the frame and its bird's-eye view (Figs. 6-7) -------------------------------------

def bev_axes(ax, frame: str, birdseye: np.ndarray | None = None) -> None:
    """A bird's-eye map, ego at the bottom centre and far up: the KITTI window in metres,
    or the SAV frame in top-box units (u, v in [-1, 1]) over the bird's-eye image
    ``birdseye`` ((h, w, 3) RGB, drawn with square pixels) where there is one."""
    if frame == T.KITTI_TOP_FRAME:
        ax.set_xlim(-T.BEV_HALF_WIDTH_M, T.BEV_HALF_WIDTH_M)
        ax.set_ylim(0, T.BEV_DEPTH_M)
        ax.set_xticks(range(-40, 41, 10))
        ax.set_yticks(range(0, 101, 10))
        ax.set_xlabel("x (m)")
        ax.set_ylabel("z (m)")
        ax.plot([0], [0], marker="^", color="k", markersize=10, clip_on=False)
        ax.grid(True, color="0.8", linewidth=0.6)
        ax.set_aspect("equal")
        return
    if birdseye is not None:
        h, w = birdseye.shape[:2]
        ax.imshow(birdseye, extent=(-1, 1, 1, -1), interpolation="antialiased")
        ax.set_aspect(h / w)  # square pixels: 2 units of u span w px, 2 of v span h px
        ax.grid(True, color="white", linewidth=0.5, alpha=0.35)
    else:
        ax.set_aspect("equal")
        ax.grid(True, color="0.8", linewidth=0.6)
    ax.set_xlim(-1, 1)
    ax.set_ylim(1, -1)  # image rows: far (v = -1) up
    ax.set_xticks(np.linspace(-1, 1, 5))
    ax.set_yticks(np.linspace(-1, 1, 5))
    ax.set_xlabel("u (top-box units, 2c - 1)")
    ax.set_ylabel("v")
    ax.plot([0], [1], marker="^", color="k", markersize=10, clip_on=False)


def _top_rect(box, frame: str) -> tuple[float, float, float, float]:
    """A top box as (x0, y0, x1, y1) in the bird's-eye axes' data units (metres for KITTI)."""
    if frame == T.KITTI_TOP_FRAME:
        return T.top_box_to_metres(box)
    return tuple(box)


def bev_box(ax, box, frame: str, color: str, label=None, footprint=None, dashed: bool = False, gid: str | None = None) -> None:
    """Draw one top box (u1, v1, u2, v2); for KITTI optionally the rotated (4, 2) footprint
    in metres. A ``label`` is placed at the box's top-left (see :func:`frame_and_bev` for
    labels kept clear of each other)."""
    x0, y0, x1, y1 = _top_rect(box, frame)
    ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, ec=color, lw=1.5, ls="--" if dashed else "-", gid=gid))
    if footprint is not None:
        ax.add_patch(Polygon(footprint, closed=True, fc=color, alpha=0.25, ec="none"))
    if label is not None:
        ax.text(x0, y1 if frame == T.KITTI_TOP_FRAME else y0, str(label), color=color, fontsize=LABEL_PT)


def _label_box(ax, text: str, box_data, color: str, placed: list, gid: str, prefer: str = "above"):
    """Write ``text`` beside a box (x0, y0, x1, y1 in data units) where it lies inside the
    axes and clear of the tags in ``placed`` (display bboxes, appended to): above the box,
    below it, right, left, inside, then stacked further above or below with a thin leader
    to the box; the first place if none is clear. Needs the final layout (display px)."""
    to_disp = ax.transData.transform
    (ax0, ay0), (ax1, ay1) = to_disp((box_data[0], box_data[1])), to_disp((box_data[2], box_data[3]))
    x0, x1, y0, y1 = min(ax0, ax1), max(ax0, ax1), min(ay0, ay1), max(ay0, ay1)  # display px, y up
    step = LABEL_PT * ax.figure.dpi / 72 * 1.5  # one tag height and a gap
    spots = {"above": (x0, y1 + 3, "left", "bottom"), "below": (x0, y0 - 3, "left", "top"),
             "right": (x1 + 4, y1, "left", "top"), "left": (x0 - 4, y1, "right", "top"),
             "inside": (x0 + 2, y1 - 2, "left", "top")}
    order = [spots[prefer]] + [v for k, v in spots.items() if k != prefer]
    for k in range(1, 9):  # crowded: stack outwards, preferred side first
        up, down = (x0, y1 + 3 + k * step, "left", "bottom"), (x0, y0 - 3 - k * step, "left", "top")
        order += [down, up] if prefer == "below" else [up, down]
    frame_bb = ax.get_window_extent()
    inv = ax.transData.inverted()
    kw = dict(color=color, fontsize=LABEL_PT, gid=gid, zorder=6,
              bbox=dict(boxstyle="round,pad=0.15", fc="white", ec=color, lw=0.6, alpha=0.85))
    for n, (px, py, ha, va) in enumerate(order):
        t = ax.text(*inv.transform((px, py)), text, ha=ha, va=va, **kw)
        bb = t.get_window_extent().padded(3)  # the tag's rounded box reaches past the glyphs
        inside = frame_bb.x0 <= bb.x0 and bb.x1 <= frame_bb.x1 and frame_bb.y0 <= bb.y0 and bb.y1 <= frame_bb.y1
        if inside and not any(bb.overlaps(p) for p in placed):
            placed.append(bb)
            if n >= len(spots):  # stacked away from its box: a leader joins them
                ya = y1 if py > y1 else y0
                ax.plot(*inv.transform([(px + 2, py), (px + 2, ya)]).T, color=color, lw=0.6, zorder=5)
            return t
        t.remove()
    px, py, ha, va = order[0]
    t = ax.text(*inv.transform((px, py)), text, ha=ha, va=va, **kw)
    placed.append(t.get_window_extent().padded(3))
    return t


def _pred_of(preds: dict | None, key: str):
    """(top box or None, KITTI footprint (4, 2) m or None) of one prediction: a bare top box
    or a ``predictions.parquet`` row (stage 2 adds pred_location / dimensions / rotation)."""
    if not preds or key not in preds or preds[key] is None:
        return None, None
    p = preds[key]
    if not isinstance(p, dict):
        return list(p), None
    fp = None
    if p.get("pred_location") is not None and p.get("pred_dimensions_hwl") is not None and p.get("pred_rotation_y") is not None:
        fp = T.footprint_corners(p["pred_location"], p["pred_dimensions_hwl"], p["pred_rotation_y"])
    return p.get("pred_top_box"), fp


def frame_and_bev(img_rgb: np.ndarray, rows: list[dict], preds: dict | None = None, title: str = "",
                  birdseye: np.ndarray | None = None, bev_note: str = "") -> Figure:
    """Figure: the frontal frame with its 2D boxes beside the bird's-eye view with
    ground-truth (red, solid) and predicted (blue, dashed) top boxes.

    ``img_rgb``: (H, W, 3) uint8, the frame ``front_box_px`` is in. ``rows``: that frame's
    sample rows (optional fields read with ``.get``). ``preds``: key -> prediction (a top
    box, or a predictions.parquet row; stage-2 rows also draw the predicted 3D footprint).
    ``birdseye``: SAV only, (h, w, 3) uint8 bird's-eye frame drawn under the top boxes.
    Every box is tagged with its ``object_index``: a prediction carries the id of the
    ground truth it was made for, joined to it by a thin line, so pairs read at a glance.
    KITTI front tags also give the class. Artists' gids: tags ``front-<id>``, ``gt-<id>``,
    ``pred-<id>``; bird's-eye boxes ``gt-box-<id>``, ``pred-box-<id>``.
    """
    frame = rows[0]["top_box_frame"] if rows else T.KITTI_TOP_FRAME
    h, w = img_rgb.shape[:2]
    if frame == T.KITTI_TOP_FRAME:
        bev_aspect = T.BEV_HALF_WIDTH_M * 2 / T.BEV_DEPTH_M * 1.15  # and room for the axis labels
    else:
        bev_aspect = birdseye.shape[1] / birdseye.shape[0] if birdseye is not None else 1.0
    fig = Figure(figsize=(16, 5.6), dpi=FIG_DPI)
    a, b = fig.subplots(1, 2, gridspec_kw={"width_ratios": [w / h, bev_aspect]})
    a.imshow(img_rgb, interpolation="antialiased")
    a.set_axis_off()
    a.set_title(title or (rows[0].get("frame", "") if rows else ""), fontsize=LABEL_PT + 1)
    for r in rows:
        x1, y1, x2, y2 = r["front_box_px"]
        a.add_patch(Rectangle((x1, y1), x2 - x1, y2 - y1, fill=False, ec=GT_COLOR, lw=1.5))

    bev_axes(b, frame, birdseye)
    drawn = []  # (row, gt rect, pred rect) in data units, labelled after the layout is fixed
    n_pred = n_outside = n_footprints = 0
    for r in rows:
        gt = r.get("top_box")
        if gt is None:
            continue
        n_outside += bool(T.out_of_range(gt).any())
        fp = None
        if r.get("location") is not None and r.get("dimensions_hwl") is not None and r.get("rotation_y") is not None:
            fp = T.footprint_corners(r["location"], r["dimensions_hwl"], r["rotation_y"])
            n_footprints += 1
        bev_box(b, gt, frame, GT_COLOR, footprint=fp, gid=f"gt-box-{r['object_index']}")
        pbox, pfp = _pred_of(preds, r["key"])
        prect = None
        if pbox is not None:
            n_pred += 1
            bev_box(b, pbox, frame, PRED_COLOR, footprint=pfp, dashed=True, gid=f"pred-box-{r['object_index']}")
            prect = _top_rect(pbox, frame)
            g = _top_rect(gt, frame)
            b.plot([(g[0] + g[2]) / 2, (prect[0] + prect[2]) / 2], [(g[1] + g[3]) / 2, (prect[1] + prect[3]) / 2],
                   color=PRED_COLOR, lw=0.8, ls=":")
        drawn.append((r, _top_rect(gt, frame), prect))
    where = {T.KITTI_TOP_FRAME: "bird's-eye grid, KITTI window 80 m x 100 m",
             T.SAV_TOP_FRAME: "SAV bird's-eye frame" if birdseye is not None else "SAV bird's-eye (no frame)"}[frame]
    extra = [bev_note] if bev_note else []
    if n_outside:
        extra.append(f"{n_outside} outside the window")
    # the notes on a line of their own: beside the name they ran off the figure's right edge
    b.set_title(where + (f"\n({'; '.join(extra)})" if extra else ""), fontsize=LABEL_PT + 1)

    with_class = frame == T.KITTI_TOP_FRAME  # every SAV object is a "Vehicle": its tag is the index alone
    handles = [Patch(fill=False, ec=GT_COLOR, lw=1.5, label="ground truth (tag: object index" + (", class)" if with_class else ")"))]
    if n_footprints:
        handles.append(Patch(fc=GT_COLOR, alpha=0.25, label="ground-truth 3D footprint"))
    if preds:
        handles.append(Line2D([], [], color=PRED_COLOR, ls="--", lw=1.5, label=f"predicted top box, same index ({n_pred} of {len(drawn)})"))
        if any(_pred_of(preds, r["key"])[1] is not None for r, _, _ in drawn):
            handles.append(Patch(fc=PRED_COLOR, alpha=0.25, label="predicted 3D footprint (stage 2)"))
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=LABEL_PT, frameon=False)
    fig.tight_layout(rect=(0, 0.07, 1, 1))

    placed: list = []
    for r in rows:
        x1, y1, x2, y2 = r["front_box_px"]
        tag = f"{r['object_index']} {r.get('class') or ''}".strip() if with_class else str(r["object_index"])
        _label_box(a, tag, (x1, y2, x2, y1), GT_COLOR, placed, f"front-{r['object_index']}")
    placed = []
    for r, g, p in drawn:
        _label_box(b, str(r["object_index"]), g, GT_COLOR, placed, f"gt-{r['object_index']}")
        if p is not None:
            _label_box(b, str(r["object_index"]), p, PRED_COLOR, placed, f"pred-{r['object_index']}", prefer="below")
    return fig


# --- statistics (Fig. 4) ----------------------------------------------------------------

# Raw-unit panels of Eq. 1's fields: target name -> (row field, index in it, axis label).
_EQ1_FIELDS = {
    "X": ("location", 0, "x (m)"), "Y": ("location", 1, "y (m)"), "Z": ("location", 2, "z (m)"),
    "W": ("dimensions_hwl", 1, "width w (m)"), "L": ("dimensions_hwl", 2, "length l (m)"), "H": ("dimensions_hwl", 0, "height h (m)"),
}
HIST_FIELDS = ("X", "Y", "Z", "yaw", "W", "L", "H")
WINDOW_GID = "eq1_window"  # gid of the dashed lines that mark a panel's Eq. 1 window
KITTI_HEIGHT_LIMITS_PX = (25, 40)  # KITTI difficulty: moderate/hard need > 25 px, easy > 40 px


def eq1_window(name: str) -> tuple[float, float]:
    """Raw-unit bounds of Eq. 1's [-1, 1] for target ``name``: offset -+ scale (X: -40, 40 m)."""
    n = T.NORMALIZATION[name]
    return n["offset"] - n["scale"], n["offset"] + n["scale"]


def _class_hist(ax, by_class: dict[str, list[float]], colors: dict, lo: float, hi: float, bins: int = 40) -> None:
    """Stacked histogram, one colour per class, largest class at the bottom."""
    classes = sorted((c for c in by_class if by_class[c]), key=lambda c: (-len(by_class[c]), c))
    if not classes:
        ax.text(0.5, 0.5, "no data", ha="center", transform=ax.transAxes)
        return
    ax.hist([by_class[c] for c in classes], bins=bins, range=(lo, hi), stacked=True,
            color=[colors[c] for c in classes], label=classes)
    ax.set_xlim(lo, hi)
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_ylabel("objects")


def _span(values, lo: float | None = None, hi: float | None = None, pad: float = 0.03) -> tuple[float, float]:
    """[min, max] of ``values`` widened to include lo and hi, padded by ``pad`` of the width."""
    vs = [v for v in values if v is not None and math.isfinite(v)]
    a = min(vs + ([lo] if lo is not None else [])) if vs or lo is not None else 0.0
    b = max(vs + ([hi] if hi is not None else [])) if vs or hi is not None else 1.0
    if b <= a:
        a, b = a - 0.5, b + 0.5
    d = (b - a) * pad
    return a - d, b + d


def _by_class(rows, get) -> dict[str, list[float]]:
    out: dict[str, list[float]] = {}
    for r in rows:
        v = get(r)
        if v is not None:
            out.setdefault(r.get("class") or "?", []).append(float(v))
    return out


def histograms(rows: list[dict], title: str = "", max_points: int = 20000) -> Figure:
    """Figure 4 of the paper, per class: the panels a dataset has data for.

    * 3D labels (KITTI): x, y, z, rotation_y, w, l, h in raw units, each of Eq. 1's with its
      [-1, 1] window marked (dashed lines at offset -+ scale, outside shaded) and the count
      outside in the panel title.
    * SAV: distance (m) and yaw (deg, as annotated: GTA's heading).
    * Boxes (both): the front-box height in pixels (KITTI's 25 / 40 px difficulty limits
      dotted) and the top-box centres in the bird's-eye window (dashed), at most
      ``max_points`` of them (every k-th).
    Stacked histograms, one colour per class (:func:`class_colors`), a shared legend.
    """
    colors = class_colors([r.get("class") or "?" for r in rows])
    counts = Counter(r.get("class") or "?" for r in rows)
    panels = []  # (title, draw(ax))
    has_3d = any(r.get("location") is not None for r in rows)
    if has_3d:
        for name in HIST_FIELDS:
            if name == "yaw":
                vals = _by_class(rows, lambda r: math.degrees(r["rotation_y"]) if r.get("rotation_y") is not None else None)
                panels.append((f"rotation_y (deg)  n={sum(map(len, vals.values()))}", _angle_panel(vals, colors, (-180, 180))))
                continue
            field, i, label = _EQ1_FIELDS[name]
            vals = _by_class(rows, lambda r, f=field, i=i: r[f][i] if r.get(f) is not None else None)
            lo, hi = eq1_window(name)
            flat = [v for vs in vals.values() for v in vs]
            n_out = sum(not lo <= v <= hi for v in flat)
            panels.append((f"{label}  n={len(flat)}, {n_out} outside [{lo:g}, {hi:g}]", _window_panel(vals, colors, lo, hi)))
    if any(r.get("distance") is not None for r in rows):
        vals = _by_class(rows, lambda r: r.get("distance"))
        flat = [v for vs in vals.values() for v in vs]
        panels.append((f"distance (m)  n={len(flat)}", _plain_panel(vals, colors, *_span(flat, lo=0.0))))
    if any(r.get("yaw_deg") is not None for r in rows):
        vals = _by_class(rows, lambda r: r.get("yaw_deg"))
        flat = [v for vs in vals.values() for v in vs]
        span = (0, 360) if min(flat) >= 0 and max(flat) <= 360 else _span(flat, -180, 180)
        panels.append((f"yaw (deg, as annotated)  n={len(flat)}", _angle_panel(vals, colors, span)))
    heights = _by_class(rows, lambda r: (r["front_box_px"][3] - r["front_box_px"][1]) if r.get("front_box_px") is not None else None)
    flat = [v for vs in heights.values() for v in vs]
    kitti_rows = any(r.get("dataset") == "kitti" for r in rows)
    panels.append((f"front-box height (px)  n={len(flat)}", _height_panel(heights, colors, flat, kitti_rows)))
    top_rows = [r for r in rows if r.get("top_box") is not None]
    if top_rows:
        frame = Counter(r["top_box_frame"] for r in top_rows).most_common(1)[0][0]
        top_rows = [r for r in top_rows if r["top_box_frame"] == frame]
        step = max(1, math.ceil(len(top_rows) / max_points))
        shown = top_rows[::step]
        note = f", every {step}th shown" if step > 1 else ""
        unit = "x, z in m" if frame == T.KITTI_TOP_FRAME else "u, v of the bird's-eye frame"
        panels.append((f"top-box centres ({unit})  n={len(top_rows)}{note}", _centres_panel(shown, frame, colors)))

    ncols = 3 if len(panels) > 4 else 2
    nrows = math.ceil(len(panels) / ncols)
    fig = Figure(figsize=(5.2 * ncols, 4.0 * nrows + 1.0), dpi=FIG_DPI)
    axes = np.atleast_1d(fig.subplots(nrows, ncols)).ravel()
    for ax, (name, draw) in zip(axes, panels):
        draw(ax)
        ax.set_title(name, fontsize=LABEL_PT)
        ax.tick_params(labelsize=LABEL_PT - 1)
    for ax in axes[len(panels):]:
        ax.set_axis_off()
    order = sorted(counts, key=lambda c: (-counts[c], c))
    handles = [Patch(fc=colors[c], label=f"{c} ({counts[c]})") for c in order]
    if has_3d:
        handles.append(Line2D([], [], color="k", ls="--", lw=1.2, label="Eq. 1 window: normalised target in [-1, 1]"))
    ncol = max(1, len(handles)) if len(handles) <= 7 else 5
    fig.legend(handles=handles, loc="lower center", ncol=ncol, fontsize=LABEL_PT, frameon=False)
    if title:
        fig.suptitle(title, fontsize=LABEL_PT + 2)
    legend_in = 0.35 * math.ceil(len(handles) / ncol) + 0.1  # inches the legend rows take at the bottom
    fig.tight_layout(rect=(0, legend_in / fig.get_figheight(), 1, 1))
    return fig


def _window_panel(vals, colors, lo, hi):
    def draw(ax):
        a, b = _span([v for vs in vals.values() for v in vs], lo, hi)
        _class_hist(ax, vals, colors, a, b)
        ax.axvspan(a, lo, color="0.88", zorder=0, lw=0)  # outside the window: shaded
        ax.axvspan(hi, b, color="0.88", zorder=0, lw=0)
        for x in (lo, hi):
            ax.axvline(x, color="k", ls="--", lw=1.2, gid=WINDOW_GID)
        ax.set_xlim(a, b)
    return draw


def _angle_panel(vals, colors, span):
    def draw(ax):
        _class_hist(ax, vals, colors, span[0], span[1], bins=36)
        ax.set_xticks(np.arange(math.ceil(span[0] / 90) * 90, span[1] + 1, 90))
    return draw


def _plain_panel(vals, colors, lo, hi):
    return lambda ax: _class_hist(ax, vals, colors, lo, hi)


def _height_panel(vals, colors, flat, kitti_rows: bool):
    def draw(ax):
        _class_hist(ax, vals, colors, *_span(flat, lo=0.0))
        if kitti_rows:
            for x, ha in zip(KITTI_HEIGHT_LIMITS_PX, ("right", "left")):  # the two limits are close: tags face apart
                ax.axvline(x, color="0.3", ls=":", lw=1.2)
                ax.text(x, 0.99, f" {x} px ", transform=ax.get_xaxis_transform(), ha=ha, va="top", fontsize=LABEL_PT - 1, color="0.3")
    return draw


def _centres_panel(rows, frame, colors):
    def draw(ax):
        pts: dict[str, list] = {}
        for r in rows:
            x0, y0, x1, y1 = _top_rect(r["top_box"], frame)
            pts.setdefault(r.get("class") or "?", []).append(((x0 + x1) / 2, (y0 + y1) / 2))
        for c, p in sorted(pts.items(), key=lambda kv: -len(kv[1])):
            p = np.asarray(p)
            ax.scatter(p[:, 0], p[:, 1], s=24 if len(rows) < 2000 else 5, color=colors[c], alpha=0.8, lw=0, rasterized=True)
        allp = np.concatenate([np.asarray(p) for p in pts.values()])
        if frame == T.KITTI_TOP_FRAME:
            wx, wy = (-T.BEV_HALF_WIDTH_M, T.BEV_HALF_WIDTH_M), (0.0, T.BEV_DEPTH_M)
            ax.set_xlabel("x (m)")
            ax.set_ylabel("z (m)")
        else:
            wx = wy = (-1.0, 1.0)
            ax.set_xlabel("u")
            ax.set_ylabel("v (far up)")
        ax.add_patch(Rectangle((wx[0], wy[0]), wx[1] - wx[0], wy[1] - wy[0], fill=False, ec="k", ls="--", lw=1.2, gid=WINDOW_GID))
        ax.set_xlim(*_span(allp[:, 0], *wx))
        ax.set_ylim(*_span(allp[:, 1], *wy))
        if frame != T.KITTI_TOP_FRAME:
            ax.invert_yaxis()  # image rows: far (v = -1) up
        ax.grid(True, color="0.85", lw=0.5)
    return draw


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
    # stage 0 (BR-1 pretraining) adds a cross-entropy term to its masked MSE (train/backbone.py)
    ax.set(xlabel="epoch", ylabel="masked MSE + weighted cross-entropy" if stage == 0 else "MSE loss",
           title="stage 0 (BR-1 pretraining)" if stage == 0 else f"stage {stage}")
    if all(m["train_loss"] > 0 for m in metrics) and all(v > 0 for _, v in val):
        ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    return fig
