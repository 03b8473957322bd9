"""Frames with their boxes: the frontal frame beside its bird's-eye view (paper Figs. 6-7)
and a column of frames with their 2D boxes. Pure drawing on matplotlib figures.

Every figure is titled with its dataset and frame. Tags (object index, and class for
KITTI) are placed by :func:`.tags.place_tags` once the layout is final, so none covers
another; a tag pushed away from its box is joined to it by a thin leader. KITTI's DontCare
regions (what the labels leave out: too small, too far or too hidden to label) are drawn
hatched, so a vehicle there does not look forgotten.
"""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch, Polygon, Rectangle

from ..geometry import targets as T
from .plots import FIG_DPI, LABEL_PT, top_rect
from .tags import place_tags, tag_leader

GT_COLOR, PRED_COLOR = "red", "blue"
DONTCARE_COLOR = "#f0f0f0"  # light hatching: reads on asphalt, sky and grass alike
DONTCARE_HATCH = "////"
DONTCARE_LABEL = "DontCare region (hatched): left unlabelled, too small, far or hidden"
TAG_PAD_PX = 3  # the tag's rounded box reaches this far past its glyphs


def dataset_title(rows: list[dict], frame: str | None = None) -> str:
    """"KITTI-format frame 000038" / "SAV-format frame 000024.jpg" from a frame's rows."""
    name = (rows[0].get("dataset") or "") if rows else ""
    frame = frame if frame is not None else (rows[0].get("frame", "") if rows else "")
    return f"{name.upper()}-format frame {frame}" if name else f"frame {frame}"


def _front_tag(r: dict, with_class: bool) -> str:
    return f"{r['object_index']} {r.get('class') or ''}".strip() if with_class else str(r["object_index"])


def _front_panel(ax, img_rgb: np.ndarray, rows: list[dict], dontcare) -> list:
    """The frame, its 2D boxes (red) and DontCare regions (hatched); returns the tag items
    (placed by :func:`tag_axes` once the layout is final)."""
    ax.imshow(img_rgb, interpolation="antialiased")
    ax.set_axis_off()
    for i, (x1, y1, x2, y2) in enumerate(dontcare or ()):
        ax.add_patch(Rectangle((x1, y1), x2 - x1, y2 - y1, fill=False, ec=DONTCARE_COLOR, lw=0.8,
                               hatch=DONTCARE_HATCH, gid=f"dontcare-{i}"))
    with_class = bool(rows) and rows[0]["top_box_frame"] == T.KITTI_TOP_FRAME
    items = []
    for r in rows:
        x1, y1, x2, y2 = r["front_box_px"]
        ax.add_patch(Rectangle((x1, y1), x2 - x1, y2 - y1, fill=False, ec=GT_COLOR, lw=1.5, gid=f"front-box-{r['object_index']}"))
        items.append((_front_tag(r, with_class), (x1, y2, x2, y1), GT_COLOR, f"front-{r['object_index']}", "above"))
    return items


def _front_summary(rows: list[dict], dontcare) -> str:
    n = len(rows)
    text = f"{n} labelled object{'s' * (n != 1)}"
    if dontcare:
        text += f", {len(dontcare)} DontCare region{'s' * (len(dontcare) != 1)} (hatched)"
    return text


def tag_axes(ax, items) -> list:
    """Write each tag of ``items`` — (text, box (x0, y0, x1, y1) in data units, colour, gid,
    "above"/"below") — beside its box, inside ``ax`` and clear of the others
    (:func:`.tags.place_tags` in display pixels), with a leader where it had to move away.
    Needs the final layout. Returns the text artists."""
    if not items:
        return []
    fig = ax.figure
    H = fig.bbox.height
    to_disp, inv = ax.transData.transform, ax.transData.inverted().transform
    kw = dict(fontsize=LABEL_PT, zorder=6, ha="left", va="bottom")
    texts, boxes, sizes = [], [], []
    for text, box, color, gid, _ in items:
        t = ax.text(0, 0, text, color=color, gid=gid,
                    bbox=dict(boxstyle="round,pad=0.15", fc="white", ec=color, lw=0.6, alpha=0.85), **kw)
        bb = t.get_window_extent()
        texts.append(t)
        sizes.append((bb.width + 2 * TAG_PAD_PX, bb.height + 2 * TAG_PAD_PX))
        (a, b), (c, d) = to_disp((box[0], box[1])), to_disp((box[2], box[3]))
        boxes.append((min(a, c), H - max(b, d), max(a, c), H - min(b, d)))  # display px, y down
    frame = ax.get_window_extent()
    rects = place_tags(boxes, sizes, (frame.x0, H - frame.y1, frame.x1, H - frame.y0), prefer=[it[4] for it in items])
    for t, rect, box, it in zip(texts, rects, boxes, items):
        t.set_position(inv((rect[0] + TAG_PAD_PX, H - rect[3] + TAG_PAD_PX)))
        seg = tag_leader(box, rect)
        if seg is not None:
            (p, q) = [inv((x, H - y)) for x, y in seg]
            ax.plot([p[0], q[0]], [p[1], q[1]], color=it[2], lw=0.7, zorder=5, gid=f"leader-{it[3]}")
    return texts


def frames_with_boxes(panels: list[tuple[np.ndarray, list[dict], list, str]], title: str = "") -> Figure:
    """Figure: frames one above the other, each with its 2D boxes, tags and DontCare regions.

    ``panels``: (frame (H, W, 3) uint8, its sample rows, DontCare boxes (x1, y1, x2, y2) px,
    panel title (e.g. :func:`dataset_title`)). Each panel's title also counts its objects
    and DontCare regions. Tags' gids: ``front-<object_index>`` (in each panel)."""
    h, w = panels[0][0].shape[:2]
    fig = Figure(figsize=(w / FIG_DPI + 0.4, len(panels) * (h / FIG_DPI + 0.45) + 0.9), dpi=FIG_DPI)
    axes = np.atleast_1d(fig.subplots(len(panels), 1))
    todo = []
    for ax, (img, rows, dontcare, name) in zip(axes, panels):
        todo.append((ax, _front_panel(ax, img, rows, dontcare)))
        ax.set_title(f"{name}: {_front_summary(rows, dontcare)}", fontsize=LABEL_PT + 1)
    if title:
        fig.suptitle(title, fontsize=LABEL_PT + 2)
    handles = [Patch(fill=False, ec=GT_COLOR, lw=1.5, label="ground truth (tag: object index = label line, class)")]
    if any(p[2] for p in panels):
        handles.append(Patch(fc="0.55", ec=DONTCARE_COLOR, hatch=DONTCARE_HATCH, label=DONTCARE_LABEL))
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=LABEL_PT, frameon=False)
    fig.tight_layout(rect=(0, 0.4 / fig.get_figheight(), 1, 1))
    for ax, items in todo:
        tag_axes(ax, items)
    return fig


# --- the bird's-eye view -----------------------------------------------------------------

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


def bev_box(ax, box, frame: str, color: str, footprint=None, dashed: bool = False, gid: str | None = None) -> None:
    """Draw one top box (u1, v1, u2, v2); for KITTI optionally the rotated (4, 2) footprint
    in metres (its gid: the box's with ``-footprint``)."""
    x0, y0, x1, y1 = top_rect(box, frame)
    ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, ec=color, lw=1.5, ls="--" if dashed else "-", gid=gid))
    if footprint is not None:
        ax.add_patch(Polygon(footprint, closed=True, fc=color, alpha=0.25, ec="none", gid=gid and f"{gid}-footprint"))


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


def _centre(rect) -> tuple[float, float]:
    return (rect[0] + rect[2]) / 2, (rect[1] + rect[3]) / 2


def frame_and_bev(img_rgb: np.ndarray, rows: list[dict], preds: dict | None = None, title: str = "",
                  birdseye: np.ndarray | None = None, bev_note: str = "", dontcare=None) -> Figure:
    """Figure: the frontal frame with its 2D boxes beside the bird's-eye view with
    ground-truth (red, solid) and predicted (blue, dashed) top boxes.

    ``img_rgb``: (H, W, 3) uint8, the frame ``front_box_px`` is in. ``rows``: that frame's
    sample rows (optional fields read with ``.get``). ``preds``: key -> prediction (a top
    box, or a predictions.parquet row; stage-2 rows also draw the predicted 3D footprint).
    ``birdseye``: SAV only, (h, w, 3) uint8 bird's-eye frame drawn under the top boxes.
    ``dontcare``: KITTI's DontCare boxes (x1, y1, x2, y2) px, drawn hatched. ``title``:
    the figure's title (default: dataset and frame, :func:`dataset_title`).
    Every box is tagged with its ``object_index``: a prediction carries the id of the
    ground truth it was made for and a line joins its centre to the ground truth's, so
    pairs read at a glance. KITTI front tags also give the class. Artists' gids: tags
    ``front-<id>``, ``gt-<id>``, ``pred-<id>``; bird's-eye boxes ``gt-box-<id>``,
    ``pred-box-<id>`` (footprints: ``...-footprint``), links ``link-<id>``; DontCare
    regions ``dontcare-<i>``.
    """
    frame = rows[0]["top_box_frame"] if rows else T.KITTI_TOP_FRAME
    h, w = img_rgb.shape[:2]
    if frame == T.KITTI_TOP_FRAME:
        bev_aspect = T.BEV_HALF_WIDTH_M * 2 / T.BEV_DEPTH_M * 1.15  # and room for the axis labels
    else:
        bev_aspect = birdseye.shape[1] / birdseye.shape[0] if birdseye is not None else 1.0
    fig = Figure(figsize=(16, 5.9), dpi=FIG_DPI)
    a, b = fig.subplots(1, 2, gridspec_kw={"width_ratios": [w / h, bev_aspect]})
    front_items = _front_panel(a, img_rgb, rows, dontcare)
    a.set_title(f"frontal frame: {_front_summary(rows, dontcare)}", fontsize=LABEL_PT + 1)
    fig.suptitle(title or dataset_title(rows), fontsize=LABEL_PT + 2)

    bev_axes(b, frame, birdseye)
    bev_items = []
    n_pred = n_outside = n_footprints = n_pred_fp = 0
    for r in rows:
        gt = r.get("top_box")
        if gt is None:
            continue
        i = r["object_index"]
        n_outside += bool(T.out_of_range(gt).any())
        fp = None
        if r.get("location") is not None and r.get("dimensions_hwl") is not None and r.get("rotation_y") is not None:
            fp = T.footprint_corners(r["location"], r["dimensions_hwl"], r["rotation_y"])
            n_footprints += 1
        bev_box(b, gt, frame, GT_COLOR, footprint=fp, gid=f"gt-box-{i}")
        g = top_rect(gt, frame)
        bev_items.append((str(i), g, GT_COLOR, f"gt-{i}", "above"))
        pbox, pfp = _pred_of(preds, r["key"])
        if pbox is None:
            continue
        n_pred += 1
        bev_box(b, pbox, frame, PRED_COLOR, footprint=pfp, dashed=True, gid=f"pred-box-{i}")
        p = top_rect(pbox, frame)
        (gx, gy) = _centre(g)
        b.plot([gx], [gy], marker="o", ms=3, color=GT_COLOR, zorder=4)  # where the links start
        b.plot([gx, _centre(p)[0]], [gy, _centre(p)[1]], color=PRED_COLOR, lw=1.0, ls=":", gid=f"link-{i}", zorder=4)
        bev_items.append((str(i), p, PRED_COLOR, f"pred-{i}", "below"))
        if pfp is not None:  # stage 2's own 3D box: it lies elsewhere than stage 1's top box, so it is tagged and linked too
            n_pred_fp += 1
            f = (*pfp.min(axis=0), *pfp.max(axis=0))
            b.plot([gx, _centre(f)[0]], [gy, _centre(f)[1]], color=PRED_COLOR, lw=1.0, gid=f"link3d-{i}", zorder=4)
            bev_items.append((f"{i} 3D", f, PRED_COLOR, f"pred3d-{i}", "below"))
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
    if dontcare:
        handles.append(Patch(fc="0.55", ec=DONTCARE_COLOR, hatch=DONTCARE_HATCH, label="DontCare region (hatched)"))
    if preds:
        n_gt = sum(r.get("top_box") is not None for r in rows)
        handles.append(Line2D([], [], color=PRED_COLOR, ls="--", lw=1.5,
                              label=f"predicted top box, same index, dotted to its ground truth ({n_pred} of {n_gt})"))
        if n_pred_fp:
            handles.append(Patch(fc=PRED_COLOR, alpha=0.25, label="predicted 3D footprint (stage 2, tag 'index 3D'), solid line to its ground truth"))
    ncol = len(handles) if len(handles) <= 3 else (len(handles) + 1) // 2
    fig.legend(handles=handles, loc="lower center", ncol=ncol, fontsize=LABEL_PT, frameon=False)
    legend_in = 0.3 * -(-len(handles) // ncol) + 0.15
    fig.tight_layout(rect=(0, legend_in / fig.get_figheight(), 1, 1))
    tag_axes(a, front_items)
    tag_axes(b, bev_items)
    return fig
