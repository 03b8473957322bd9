"""Pictures: histograms (paper Fig. 4), contact sheets of crops, loss curves (frames with
their boxes and bird's-eye maps, Figs. 6-7: :mod:`.frames`). Pure drawing on arrays and
matplotlib figures; callers save them. Figures are ``matplotlib.figure.Figure`` objects,
not pyplot's: no global backend is switched and nothing needs closing.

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
from matplotlib.patches import Patch, Rectangle
from matplotlib.ticker import FuncFormatter, MaxNLocator

from ..geometry import targets as T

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


def _tiles(crops: list[np.ndarray], cols: int, cell: int, captions=None) -> np.ndarray:
    """Crops (each (h, w, 3) RGB) tiled into one (rows*cell, cols*cell, 3) image; captions
    (one or two lines, split at "\\n") in white on a dark strip along each tile's bottom."""
    rows = max(1, math.ceil(len(crops) / cols))
    sheet = np.full((rows * cell, cols * cell, 3), 255, np.uint8)
    for i, c in enumerate(crops):
        r, k = divmod(i, cols)
        tile = cv2.resize(c, (cell - 2, cell - 2), interpolation=cv2.INTER_AREA)
        if captions:
            lines = str(captions[i]).split("\n")[:2]
            strip = 4 + 14 * len(lines)
            tile[-strip:] = (tile[-strip:] * 0.35).astype(np.uint8)
            for j, ln in enumerate(lines):
                cv2.putText(tile, ln[:15], (3, cell - strip + 13 + 14 * j), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (255, 255, 255), 1, cv2.LINE_AA)
        sheet[r * cell + 1:(r + 1) * cell - 1, k * cell + 1:(k + 1) * cell - 1] = tile
    return sheet


def contact_sheet(groups: list[tuple[str, list[np.ndarray], list[str] | None]], cols: int = 8, cell: int = 112,
                  title: str = "") -> Figure:
    """Figure: one block of tiles per group, titled with the group's name (e.g. which
    dataset its crops come from), so a reader knows which rows are which.

    ``groups``: (name, crops (each (h, w, 3) RGB), captions or None). Tiles are ``cell`` px,
    drawn at their pixel size (the figure's dpi is :data:`FIG_DPI`)."""
    groups = [g for g in groups if g[1]]
    if not groups:
        raise ValueError("contact_sheet: no crops in any group")
    cols = max(1, min(cols, max(len(g[1]) for g in groups)))
    sheets = [_tiles(crops, cols, cell, caps) for _, crops, caps in groups]
    head = LABEL_PT * 2.4 / 72  # inches a block's title takes
    top = (LABEL_PT + 2) * 3 / 72 if title else 0.1
    fig = Figure(figsize=(cols * cell / FIG_DPI + 0.2, sum(s.shape[0] / FIG_DPI + head for s in sheets) + top), dpi=FIG_DPI)
    axes = np.atleast_1d(fig.subplots(len(sheets), 1, gridspec_kw={"height_ratios": [s.shape[0] for s in sheets]}))
    for ax, sheet, (name, crops, _) in zip(axes, sheets, groups):
        ax.imshow(sheet, interpolation="nearest")
        ax.set_axis_off()
        ax.set_title(f"{name} ({len(crops)} crop{'s' * (len(crops) != 1)})", fontsize=LABEL_PT + 1, loc="left")
    if title:
        fig.suptitle(title, fontsize=LABEL_PT + 2)
    fig.tight_layout(pad=0.3, h_pad=0.6)
    return fig


def top_rect(box, frame: str) -> tuple[float, float, float, float]:
    """A top box as (x0, y0, x1, y1) in a bird's-eye map's data units (metres for KITTI)."""
    if frame == T.KITTI_TOP_FRAME:
        return T.top_box_to_metres(box)
    return tuple(box)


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

    * 3D labels (KITTI): x, y, z, rotation_y, w, l, h in raw units (m; rotation_y in rad,
      as labelled, ticks at multiples of pi/2), each of Eq. 1's with its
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
                vals = _by_class(rows, lambda r: r.get("rotation_y"))
                panels.append((f"rotation_y (rad)  n={sum(map(len, vals.values()))}", _radian_panel(vals, colors)))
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


def _pi_label(x: float, _pos=None) -> str:
    k = round(x / (math.pi / 2))  # ticks sit at multiples of pi/2
    return {0: "0", 1: "\u03c0/2", -1: "-\u03c0/2", 2: "\u03c0", -2: "-\u03c0"}.get(k, f"{k / 2:g}\u03c0")


def _radian_panel(vals, colors):
    def draw(ax):
        _class_hist(ax, vals, colors, -math.pi, math.pi, bins=36)
        ax.set_xticks(np.arange(-2, 3) * math.pi / 2)
        ax.xaxis.set_major_formatter(FuncFormatter(_pi_label))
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
            x0, y0, x1, y1 = top_rect(r["top_box"], frame)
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


STAGE_NAMES = {0: "BR-1 pretraining", 1: "BR-2 + BR-3 learn top-view boxes", 2: "BR-4 learns the 3D box"}


def _data_names(urls, split) -> str:
    """"shards_kitti (split val)": the datasets' folder names, as a reader recognises them."""
    names = ", ".join(str(u).rstrip("/").rsplit("/", 1)[-1] or str(u) for u in urls)
    return names + (f" (split {split})" if split else "")


def loss_curves(metrics: list[dict], data=(), split: str | None = None, val_data=(), val_split: str | None = None) -> Figure:
    """Train and validation loss per epoch (log scale where positive), like the paper's
    figures; ``metrics`` are the trainer's ``metrics.jsonl`` records. Epochs count from 1,
    as the trainer's log does (a record's ``epoch`` counts from 0). The title names the
    stage and, when given, the datasets trained (``data``, ``split``) and validated on."""
    fig = Figure(figsize=(6.4, 4.4), dpi=FIG_DPI)
    ax = fig.subplots()
    ep = [m["epoch"] + 1 for m in metrics]
    marker = "o" if len(ep) <= 30 else None  # a few epochs: each one seen
    ax.plot(ep, [m["train_loss"] for m in metrics], label="train", marker=marker, ms=3)
    val = [(m["epoch"] + 1, m["val_loss"]) for m in metrics if m.get("val_loss") is not None]
    if val:
        ax.plot(*zip(*val), label="validation", marker=marker, ms=3)
    stage = metrics[-1]["stage"] if metrics else "?"
    title = f"stage {stage}: {STAGE_NAMES[stage]}" if stage in STAGE_NAMES else f"stage {stage}"
    if data:
        title += f"\ntrain: {_data_names(data, split)}"
        title += f"; validation: {_data_names(val_data, val_split)}" if val_data else "; no validation set"
    # stage 0 (BR-1 pretraining) adds a cross-entropy term to its masked MSE (train/backbone.py)
    ax.set(xlabel="epoch", ylabel="masked MSE + weighted cross-entropy" if stage == 0 else "MSE loss")
    ax.set_title(title, fontsize=LABEL_PT + 1)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    if ep:
        ax.set_xlim(1 - 0.02 * max(1, ep[-1] - 1), ep[-1] + 0.02 * max(1, ep[-1] - 1))
    if all(m["train_loss"] > 0 for m in metrics) and all(v > 0 for _, v in val):
        ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    return fig
