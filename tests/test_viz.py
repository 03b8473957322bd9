"""Pictures and statistics: `show`, `stats`, the demo, and the range report's arithmetic.

Pictures are checked the way a reader looks at them: label tags of a minimum height, clear
of each other; prediction tags carrying the ground truth's index; the SAV bird's-eye frame
actually drawn (pixels of the frame, not an empty grid); one colour per class; Eq. 1's
window at its raw-unit bounds."""

import json

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from builders import car, kitti_tree, sav_folder, sav_line
from monobev_data.pipeline.cli import app
from monobev_data.pipeline.cli.viz import kitti_dontcare
from monobev_data.pipeline.convert.frame_rows import frame_rows_from_source
from monobev_data.pipeline.format import tables
from monobev_data.pipeline.geometry.targets import NORMALIZATION, footprint_corners
from monobev_data.pipeline.sources.images import decode_rgb
from monobev_data.pipeline.viz import frames, plots, tags as T

runner = CliRunner()
MIN_LABEL_PX = 12  # a tag shorter than this is not readable in the PNG at its default size
# The histogram panel of each Eq. 1 field, by the start of its title.
PANEL = {"X": "x (m)", "Y": "y (m)", "Z": "z (m)", "W": "width w (m)", "L": "length l (m)", "H": "height h (m)"}


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


def rgb_of(hex_color: str) -> tuple[int, int, int]:
    return tuple(int(hex_color[i:i + 2], 16) for i in (1, 3, 5))


def count_rgb(png_bgr: np.ndarray, rgb, tol: int = 0) -> int:
    return int((np.abs(png_bgr[..., ::-1].astype(int) - np.array(rgb)).max(axis=-1) <= tol).sum())


def tags(fig, prefix: str):
    """{gid: text artist} of the tags whose gid starts with prefix."""
    return {t.get_gid(): t for ax in fig.axes for t in ax.texts if (t.get_gid() or "").startswith(prefix)}


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    d = tmp_path_factory.mktemp("viz")
    src = kitti_tree(d / "k", {"000000": [car(5, 5, 50, 50), car(60, 10, 120, 60, z=120.0)],
                               # a DontCare first: the objects are lines 1 and 2, so an index is not a position
                               "000001": [car(200, 10, 220, 30, cls="DontCare"), car(10, 10, 40, 40, cls="Pedestrian"),
                                          car(90, 20, 150, 80, cls="Truck", z=35.0)]},
                     size=(320, 180))
    assert run("convert", "kitti", src, d / "out", "--workers", 1).exit_code == 0
    return src, d / "out"


@pytest.fixture(scope="module")
def sav_set(tmp_path_factory):
    """An SAV folder whose bird's-eye frames are a solid green (easy to find in a picture),
    named without the `_b` convention (the annotation's second field says where), and its shards."""
    d = tmp_path_factory.mktemp("savviz")
    lines = [sav_line("a.jpg", "top/a_view.jpg", vid=i, dist=8.0 + 6 * i, yaw=40.0 * i,
                      front=(0.1 + 0.25 * i, 0.3, 0.3 + 0.25 * i, 0.6), top=(0.2 + 0.25 * i, 0.2 + 0.2 * i, 0.3 + 0.25 * i, 0.4 + 0.2 * i))
             for i in range(3)]
    src = sav_folder(d / "src", lines, size=(480, 270))
    cv2.imwrite(str(src / "top/a_view.jpg"), np.full((270, 480, 3), (40, 200, 40), np.uint8))  # BGR green
    assert run("convert", "sav", src, d / "out", "--workers", 1).exit_code == 0
    return src, d / "out"


GREEN = (40, 200, 40)


# --- stats ---------------------------------------------------------------------------

def test_stats_range_report_and_histograms(shards, tmp_path):
    _, out = shards
    r = run("stats", out, "--plots", tmp_path / "p")
    assert r.exit_code == 0, r.output
    # z = 120 m: Z = (120 - 50) / 50 = 1.4 is outside; its top box too (v = 1 - 121.95/50 < -1)
    z_line = next(ln for ln in r.output.splitlines() if ln.startswith("Z "))
    assert z_line.split()[1:3] == ["4", "1"]
    top_line = next(ln for ln in r.output.splitlines() if ln.startswith("top_box"))
    assert top_line.split()[1:3] == ["4", "1"]
    img = cv2.imread(str(tmp_path / "p" / "histograms.png"))
    assert img is not None and img.shape[1] > 800


@pytest.mark.slow  # renders and reads back full-size figures
def test_stats_histograms_one_colour_per_class(shards, tmp_path):
    _, out = shards
    assert run("stats", out, "--plots", tmp_path).exit_code == 0
    png = cv2.imread(str(tmp_path / "histograms.png"))
    colors = plots.class_colors(["Car", "Pedestrian", "Truck"])
    assert len(set(colors.values())) == 3
    # bars of each class in its own colour across the panels: far more pixels than a legend swatch holds
    for c, hexc in colors.items():
        assert count_rgb(png, rgb_of(hexc)) > 1000, c
    assert len(set(plots.CLASS_COLORS.values())) == len(plots.CLASS_COLORS)
    fig = plots.histograms(tables.read_table(str(out)).to_pylist())
    legend = [t.get_text() for t in fig.legends[0].get_texts()]
    assert {"Car (2)", "Pedestrian (1)", "Truck (1)"} <= set(legend)


def test_stats_marks_the_eq1_window_in_raw_units(shards, tmp_path):
    _, out = shards
    rows = tables.read_table(str(out)).to_pylist()
    fig = plots.histograms(rows)
    fig.savefig(tmp_path / "h.png")
    png = cv2.imread(str(tmp_path / "h.png"))
    by_title = {ax.get_title(): ax for ax in fig.axes}
    for name, start in PANEL.items():
        lo, hi = NORMALIZATION[name]["offset"] - NORMALIZATION[name]["scale"], NORMALIZATION[name]["offset"] + NORMALIZATION[name]["scale"]
        (title,) = [t for t in by_title if t.startswith(start)]
        ax = by_title[title]
        xs = sorted(ln.get_xdata()[0] for ln in ax.lines if ln.get_gid() == plots.WINDOW_GID)
        assert xs == [lo, hi], name
        a, b = ax.get_xlim()
        assert a < lo and hi < b, name  # both bounds inside the panel, so both are seen
        assert f"[{lo:g}, {hi:g}]" in title
        for x in (lo, hi):  # and drawn: dark pixels down the bound's column inside the panel
            px, _ = ax.transData.transform((x, 0))
            bb = ax.get_window_extent()
            col = png[int(png.shape[0] - bb.y1) + 5:int(png.shape[0] - bb.y0) - 5, int(round(px)) - 1:int(round(px)) + 2]
            assert (col.max(axis=-1) < 80).any(axis=1).mean() > 0.3, (name, x)
    z = next(t for t in by_title if t.startswith("z (m)"))
    assert "1 outside" in z  # the 120 m car
    _assert_titles_inside(fig)


def test_stats_sav_panels_show_what_sav_has(sav_set, tmp_path):
    _, out = sav_set
    r = run("stats", out, "--plots", tmp_path)
    assert r.exit_code == 0, r.output
    assert count_rgb(cv2.imread(str(tmp_path / "histograms.png")), rgb_of(plots.CLASS_COLORS["Vehicle"])) > 1000
    fig = plots.histograms(tables.read_table(str(out)).to_pylist())
    titles = [ax.get_title() for ax in fig.axes if ax.get_title()]
    assert [t.split("  ")[0] for t in titles] == ["distance (m)", "yaw (deg, as annotated)", "front-box height (px)",
                                                 "top-box centres (u, v of the bird's-eye frame)"]
    assert all("n=3" in t for t in titles)
    assert not any(t.get_text() == "no data" for ax in fig.axes for t in ax.texts)
    dist = next(ax for ax in fig.axes if ax.get_title().startswith("distance"))
    assert sum(p.get_height() for p in dist.patches) == 3  # every object in a bar
    centres = next(ax for ax in fig.axes if ax.get_title().startswith("top-box"))
    assert len(centres.collections[0].get_offsets()) == 3
    _assert_titles_inside(fig)


@pytest.mark.slow  # renders and reads back full-size figures
def test_stats_real_samples(kitti_root, sav_root, tmp_path):
    assert run("convert", "kitti", kitti_root, tmp_path / "k", "--workers", 1).exit_code == 0
    assert run("convert", "sav", sav_root, tmp_path / "s", "--workers", 1).exit_code == 0
    r = run("stats", tmp_path / "k", "--plots", tmp_path / "pk")
    assert r.exit_code == 0, r.output
    png = cv2.imread(str(tmp_path / "pk/histograms.png"))
    for c in ("Car", "Pedestrian", "Truck", "Cyclist", "Misc"):  # the real frames' classes
        assert count_rgb(png, rgb_of(plots.CLASS_COLORS[c])) > 300, c
    r = run("stats", tmp_path / "s", "--plots", tmp_path / "ps")
    assert r.exit_code == 0, r.output
    fig = plots.histograms(tables.read_table(str(tmp_path / "s")).to_pylist())
    dist = next(ax for ax in fig.axes if ax.get_title().startswith("distance"))
    assert [p.get_x() <= 20.367 <= p.get_x() + p.get_width() for p in dist.patches if p.get_height()] == [True]


# --- show ------------------------------------------------------------------------------

def test_show_from_shards_and_from_source(shards, tmp_path):
    src, out = shards
    for args in ((out,), (out, "--src", src), (src,)):
        png = tmp_path / f"show{len(args)}.png"
        r = run("show", *args, "--frame", "000000", "--out", png)
        assert r.exit_code == 0 and "(2 objects)" in r.output, r.output
        assert cv2.imread(str(png)).shape[0] > 300
    r = run("show", out, "--frame", "999999", "--out", tmp_path / "x.png")
    assert r.exit_code == 1 and "no samples of frame '999999'" in r.output


def _assert_readable(fig, n_objects: int):
    """Every box has a front tag and a bird's-eye tag, each at least MIN_LABEL_PX tall,
    inside its panel and clear of the other tags of that panel."""
    for prefix in ("front-", "gt-"):
        found = tags(fig, prefix)
        assert len(found) == n_objects, prefix
        boxes = [t.get_window_extent() for t in found.values()]
        for t, bb in zip(found.values(), boxes):
            assert bb.height >= MIN_LABEL_PX, (t.get_text(), bb.height)
            ax = t.axes.get_window_extent()
            assert ax.x0 <= bb.x0 and bb.x1 <= ax.x1 and ax.y0 <= bb.y0 and bb.y1 <= ax.y1, t.get_text()
        assert not any(a.overlaps(b) for i, a in enumerate(boxes) for b in boxes[i + 1:]), prefix
    _assert_titles_inside(fig)


def _assert_titles_inside(fig):
    """Every panel's title, and the figure's, is drawn whole, not cut at the figure's edge."""
    fig.draw_without_rendering()  # titles find their place above their axes when drawn
    page = fig.bbox
    for t in [ax.title for ax in fig.axes] + ([fig._suptitle] if fig._suptitle else []):
        bb = t.get_window_extent()
        assert page.x0 <= bb.x0 and bb.x1 <= page.x1 and bb.y1 <= page.y1, t.get_text()


def test_show_labels_readable_on_the_real_kitti_frame(kitti_root, tmp_path):
    r = run("show", kitti_root, "--frame", "000001", "--out", tmp_path / "k.png")
    assert r.exit_code == 0 and "(3 objects)" in r.output, r.output
    sf = frame_rows_from_source(str(kitti_root), "000001")
    fig = frames.frame_and_bev(decode_rgb(sf.image, "000001"), sf.rows)
    png = cv2.imread(str(tmp_path / "k.png"))
    assert png.shape[1::-1] == tuple(int(v) for v in fig.get_size_inches() * fig.dpi)  # the CLI saves at the figure's size
    _assert_readable(fig, 3)
    assert {t.get_text() for t in tags(fig, "front-").values()} == {"0 Truck", "1 Car", "2 Cyclist"}


def test_show_tags_of_crowded_boxes_stay_apart():
    """Five pedestrians side by side at 20-30 m: their tags would pile up at the default spot."""
    rows = [{"key": f"k{i}", "object_index": i, "class": "Pedestrian", "front_box_px": [500 + 14 * i, 150, 512 + 14 * i, 200],
             "top_box": [-0.1 + 0.03 * i, 0.5, -0.08 + 0.03 * i, 0.52], "top_box_frame": "kitti_bev_80x100m"} for i in range(5)]
    _assert_readable(frames.frame_and_bev(np.zeros((375, 1242, 3), np.uint8), rows), 5)


def test_show_bev_title_with_notes_fits_the_figure():
    """An object outside the window and a caller's note lengthen the bird's-eye title,
    which once ran off the figure's right edge in the demo's picture."""
    rows = [{"key": f"k{i}", "object_index": i, "class": "Car", "front_box_px": [300 + 200 * i, 150, 380 + 200 * i, 210],
             "top_box": [-0.2 + 0.2 * i, 0.5 + 0.3 * i, -0.15 + 0.2 * i, 0.55 + 0.3 * i], "top_box_frame": "kitti_bev_80x100m"}
            for i in range(3)]  # the third reaches past the window's near edge (y > 1)
    fig = frames.frame_and_bev(np.zeros((375, 1242, 3), np.uint8), rows, bev_note="stage 2 predictions")
    assert "1 outside the window" in fig.axes[1].get_title()
    _assert_readable(fig, 3)


def _write_predictions(path, rows, shift=0.05, stage2=False):
    cols = {"key": [r["key"] for r in rows], "pred_top_box": [[u + shift, v + shift, u2 + shift, v2 + shift] for u, v, u2, v2 in (r["top_box"] for r in rows)]}
    if stage2:
        cols["pred_location"] = [[x + 1, y, z - 2] for x, y, z in (r["location"] for r in rows)]
        cols["pred_dimensions_hwl"] = [r["dimensions_hwl"] for r in rows]
        cols["pred_rotation_y"] = [r["rotation_y"] + 0.2 for r in rows]
    pq.write_table(pa.table(cols), path)


def test_show_predictions_carry_the_ground_truth_index(shards, tmp_path):
    src, out = shards
    rows = sorted((r for r in tables.read_table(str(out)).to_pylist() if r["frame"] == "000001"), key=lambda r: r["object_index"])
    _write_predictions(tmp_path / "p.parquet", rows, stage2=True)
    r = run("show", out, "--frame", "000001", "--src", src, "--predictions", tmp_path / "p.parquet", "--out", tmp_path / "p.png")
    assert r.exit_code == 0 and "(2 objects, 2 predicted)" in r.output, r.output
    png = cv2.imread(str(tmp_path / "p.png"))
    assert count_rgb(png[:, png.shape[1] // 2:], (0, 0, 255), tol=40) > 100  # blue boxes in the bird's-eye panel
    preds = {p["key"]: p for p in pq.read_table(tmp_path / "p.parquet").to_pylist()}
    fig = frames.frame_and_bev(decode_rgb(frame_rows_from_source(str(src), "000001").image, "f"), rows, preds)
    gt, pred = tags(fig, "gt-"), tags(fig, "pred-")
    assert sorted(t.get_text() for t in pred.values()) == sorted(t.get_text() for t in gt.values()) == ["1", "2"]
    boxes = {p.get_gid(): p.get_window_extent() for ax in fig.axes for p in ax.patches if p.get_gid()}
    for i in ("1", "2"):  # each tag sits at its own box: within a few pixels of it
        for kind in ("gt", "pred"):
            t, bx = pred[f"pred-{i}"] if kind == "pred" else gt[f"gt-{i}"], boxes[f"{kind}-box-{i}"]
            tb = t.get_window_extent()
            gap = max(bx.x0 - tb.x1, tb.x0 - bx.x1, bx.y0 - tb.y1, tb.y0 - bx.y1, 0)
            assert t.get_text() == i and gap < 8, (kind, i, gap)
    assert {t.get_color() for t in pred.values()} == {frames.PRED_COLOR} and {t.get_color() for t in gt.values()} == {frames.GT_COLOR}
    assert all(t.get_window_extent().height >= MIN_LABEL_PX for t in pred.values())
    legend = " ".join(t.get_text() for t in fig.legends[0].get_texts())
    assert "predicted top box, same index, dotted to its ground truth (2 of 2)" in legend and "predicted 3D footprint" in legend
    # a predictions file for other data: said, not silently drawn without blue
    _write_predictions(tmp_path / "other.parquet", [{**rows[0], "key": "nope"}])
    r = run("show", out, "--frame", "000001", "--predictions", tmp_path / "other.parquet", "--out", tmp_path / "o.png")
    assert r.exit_code == 0 and "(2 objects, 0 predicted)" in r.output and "no prediction for any object" in r.output
    pq.write_table(pa.table({"key": ["x"]}), tmp_path / "bad.parquet")
    r = run("show", out, "--frame", "000001", "--predictions", tmp_path / "bad.parquet", "--out", tmp_path / "b.png")
    assert r.exit_code == 1 and "error:" in r.output and "pred_top_box" in r.output


def _green_share(png: np.ndarray) -> float:
    right = png[:, png.shape[1] // 2:]
    return count_rgb(right, GREEN[::-1], tol=30) / (right.shape[0] * right.shape[1])


def test_show_sav_draws_the_real_birdseye_frame(sav_set, tmp_path):
    src, out = sav_set
    sf = frame_rows_from_source(str(src), "a.jpg")
    assert sf.birdseye_path == "top/a_view.jpg" and len(sf.rows) == 3  # the annotation's second field, not a guessed name
    for name, args in (("source", (src,)), ("shards_src", (out, "--src", src))):
        r = run("show", *args, "--frame", "a.jpg", "--out", tmp_path / f"{name}.png")
        assert r.exit_code == 0 and "(3 objects)" in r.output, r.output
        assert _green_share(cv2.imread(str(tmp_path / f"{name}.png"))) > 0.3, name  # the frame fills the bird's-eye panel
    # no source: the stored top crops pasted into their windows, grey around them
    r = run("show", out, "--frame", "a.jpg", "--out", tmp_path / "crops.png")
    assert r.exit_code == 0, r.output
    share = _green_share(cv2.imread(str(tmp_path / "crops.png")))
    assert 0.005 < share < 0.2
    fig = frames.frame_and_bev(decode_rgb(sf.image, "a"), sf.rows, birdseye=decode_rgb(sf.birdseye, "b"))
    _assert_readable(fig, 3)
    assert {t.get_text() for t in tags(fig, "front-").values()} == {"0", "1", "2"}


def test_show_real_sav_pair(sav_root, tmp_path):
    r = run("show", sav_root, "--frame", "004190.jpg", "--out", tmp_path / "s.png")
    assert r.exit_code == 0 and "(1 object)" in r.output, r.output
    right = cv2.imread(str(tmp_path / "s.png"))[:, 820:]
    # the GTA bird's-eye photo, not an empty white grid: most of the panel is coloured, and varied
    assert (right.min(axis=-1) < 200).mean() > 0.5 and right.std() > 30
    sf = frame_rows_from_source(str(sav_root), "004190.jpg")
    assert sf.birdseye_path == "004190_b.jpg"
    fig = frames.frame_and_bev(decode_rgb(sf.image, "f"), sf.rows, birdseye=decode_rgb(sf.birdseye, "b"))
    _assert_readable(fig, 1)


# --- tags, DontCare, titles ---------------------------------------------------------------

def _crowd(n=12):
    """A queue of far cars and pedestrians side by side (the demo's frame 000038 had its
    '8 Pedestrian' tag over '1 Car'): boxes 14-40 px apart, each tag wider than that."""
    boxes = [(540 + 16 * i, 160 + (i % 3) * 4, 556 + 16 * i, 190 + (i % 3) * 4) for i in range(n)]
    return boxes, [(96, 18)] * n


def _apart(rects, gap):
    return all(a[2] + gap <= b[0] or b[2] + gap <= a[0] or a[3] + gap <= b[1] or b[3] + gap <= a[1]
               for i, a in enumerate(rects) for b in rects[i + 1:])


def test_place_tags_crowded_frame_no_two_overlap():
    boxes, sizes = _crowd()
    bounds = (0, 0, 1242, 375)
    rects = T.place_tags(boxes, sizes, bounds)
    assert len(rects) == len(boxes) and _apart(rects, 1.0)
    for (x0, y0, x1, y1), (w, h) in zip(rects, sizes):
        assert 0 <= x0 and x1 <= 1242 and 0 <= y0 and y1 <= 375 and (x1 - x0, y1 - y0) == (w, h)
    # the first box has room right above its top-left corner: its tag is there
    assert rects[0] == (540.0, 160.0 - 1 - 18, 636.0, 159.0)
    # a tag pushed away stays near: within a few tag heights of its box, never across the frame
    dist = [T._gap(np.array([r]), b)[0] for r, b in zip(rects, boxes)]
    assert max(dist) < 6 * 18, dist
    # at a frame's edge: shifted inside it
    (r,) = T.place_tags([(1230, 5, 1241, 40)], [(96, 18)], bounds)
    assert r[2] <= 1242 and r[1] >= 0
    # prefer "below": the tag goes under the box
    (r,) = T.place_tags([(100, 100, 150, 150)], [(40, 18)], bounds, prefer=["below"])
    assert r[1] == 151
    with pytest.raises(ValueError, match="2 boxes but 1 tag sizes"):
        T.place_tags([(0, 0, 1, 1)] * 2, [(1, 1)], bounds)


def test_place_tags_full_frame_overlaps_only_when_no_room_is_left():
    # a strip of two tags' width above two boxes: the tags fill it side by side
    boxes, bounds = [(0, 30, 10, 40), (60, 30, 70, 40)], (0, 0, 100, 20)
    rects = T.place_tags(boxes, [(50, 20)] * 2, bounds, gap=0.0)
    assert rects == [(0, 0, 50, 20), (50, 0, 100, 20)]
    # a third has nowhere to go: it overlaps, still inside the bounds
    rects = T.place_tags(boxes + [(30, 30, 40, 40)], [(50, 20)] * 3, bounds, gap=0.0)
    assert len(rects) == 3 and not _apart(rects, 0.0) and rects[2] == (30, 0, 80, 20)


def test_tag_leader_joins_a_tag_moved_away():
    assert T.tag_leader((100, 100, 150, 150), (100, 80, 140, 99)) is None  # right above: no line
    (p, q) = T.tag_leader((100, 100, 150, 150), (100, 40, 140, 58))
    assert p == (120.0, 58.0) and q == (120.0, 100.0)  # straight down, across the gap
    (p, q) = T.tag_leader((100, 100, 150, 150), (200, 200, 240, 218))
    assert p == (200.0, 200.0) and q == (150.0, 150.0)  # corner to corner


def _kitti_rows(boxes, classes=None):
    return [{"key": f"k{i}", "dataset": "kitti", "frame": "000038", "object_index": i, "class": (classes or ["Car"] * len(boxes))[i],
             "front_box_px": list(b), "top_box": [-0.5 + 0.08 * i, 0.2, -0.47 + 0.08 * i, 0.25], "top_box_frame": "kitti_bev_80x100m"}
            for i, b in enumerate(boxes)]


def _png(fig, path):
    fig.savefig(path)
    return cv2.imread(str(path))


def _region(fig, artist, png):
    """The PNG pixels of ``artist``'s extent (display px are PNG px: the figure saves at its dpi)."""
    bb = artist.get_window_extent()
    h = png.shape[0]
    return png[int(h - bb.y1) + 3:int(h - bb.y0) - 3, int(bb.x0) + 3:int(bb.x1) - 3]


def _assert_hatched(changed: np.ndarray):
    """``changed`` (h, w) bool: stripes of '/' - some pixels, not all, along the diagonals."""
    assert changed.shape[0] > 20 and changed.shape[1] > 20, changed.shape
    assert 0.08 < changed.mean() < 0.7, changed.mean()
    along = (changed[1:, :-1] == changed[:-1, 1:]).mean()  # (x, y) and (x + 1, y - 1): one '/' stroke
    across = (changed[:-1, :-1] == changed[1:, 1:]).mean()
    assert along > 0.9 and along > across + 0.15, (along, across)


def test_frames_with_boxes_titles_tags_and_hatched_dontcare(tmp_path):
    boxes, _ = _crowd(9)
    rows = _kitti_rows(boxes, ["Car", "Pedestrian", "Car", "Van", "Pedestrian", "Car", "Cyclist", "Car", "Pedestrian"])
    img = np.full((375, 1242, 3), 90, np.uint8)
    dontcare = [[0.0, 183.13, 313.08, 374.0]]  # where frame 000059's near car once was
    fig = frames.frames_with_boxes([(img, rows, dontcare, "KITTI-format frame 000038"), (img, rows[:2], [], "KITTI-format frame 000059")],
                                   title="KITTI-format demo set")
    titles = [ax.get_title() for ax in fig.axes]
    assert titles == ["KITTI-format frame 000038: 9 labelled objects, 1 DontCare region (hatched)",
                      "KITTI-format frame 000059: 2 labelled objects"]
    assert fig._suptitle.get_text() == "KITTI-format demo set"
    for ax in fig.axes:
        found = [t for t in ax.texts if (t.get_gid() or "").startswith("front-")]
        bbs = [t.get_window_extent() for t in found]
        assert len(found) == (9 if ax is fig.axes[0] else 2)
        assert not any(a.overlaps(b) for i, a in enumerate(bbs) for b in bbs[i + 1:])
        assert all(bb.height >= MIN_LABEL_PX for bb in bbs)
    assert "DontCare" in " ".join(t.get_text() for t in fig.legends[0].get_texts())
    _assert_titles_inside(fig)
    # the DontCare region is hatched: against the same figure without it, its pixels change in '/' stripes
    png = _png(fig, tmp_path / "a.png")
    plain = _png(frames.frames_with_boxes([(img, rows, [], "KITTI-format frame 000038"), (img, rows[:2], [], "KITTI-format frame 000059")],
                                          title="KITTI-format demo set"), tmp_path / "b.png")
    (patch,) = [p for p in fig.axes[0].patches if p.get_gid() == "dontcare-0"]
    changed = (np.abs(_region(fig, patch, png).astype(int) - _region(fig, patch, plain).astype(int)).max(axis=-1) > 40)
    _assert_hatched(changed)


@pytest.mark.slow  # renders and reads back full-size figures
def test_show_draws_dontcare_hatched_and_titles_dataset_and_frame(shards, sav_set, tmp_path):
    src, out = shards  # frame 000001's first label line is DontCare 200 10 220 30
    sf = frame_rows_from_source(str(src), "000001")
    img = decode_rgb(sf.image, "f")
    assert kitti_dontcare(str(src), "000001") == [[200.0, 10.0, 220.0, 30.0]]
    assert kitti_dontcare(str(sav_set[0]), "a.jpg") == []  # SAV has no DontCare
    fig = frames.frame_and_bev(img, sf.rows, dontcare=kitti_dontcare(str(src), "000001"))
    assert fig._suptitle.get_text() == "KITTI-format frame 000001"
    assert fig.axes[0].get_title() == "frontal frame: 2 labelled objects, 1 DontCare region (hatched)"
    png, plain = _png(fig, tmp_path / "a.png"), _png(frames.frame_and_bev(img, sf.rows), tmp_path / "b.png")
    (patch,) = [p for p in fig.axes[0].patches if p.get_gid() == "dontcare-0"]
    _assert_hatched(np.abs(_region(fig, patch, png).astype(int) - _region(fig, patch, plain).astype(int)).max(axis=-1) > 40)
    # the CLI draws them, from the source and from shards with --src (the shards hold no DontCare)
    for args in ((src,), (out, "--src", src)):
        r = run("show", *args, "--frame", "000001", "--out", tmp_path / "s.png")
        assert r.exit_code == 0, r.output
        want = frames.frame_and_bev(img, sf.rows, dontcare=[[200.0, 10.0, 220.0, 30.0]], title=f"KITTI-format frame 000001 in {args[0]}")
        assert (cv2.imread(str(tmp_path / "s.png")) == _png(want, tmp_path / "w.png")).all(), args


def test_bev_stage2_footprints_tagged_and_linked_to_their_ground_truth(shards, tmp_path):
    src, out = shards
    rows = sorted((r for r in tables.read_table(str(out)).to_pylist() if r["frame"] == "000001"), key=lambda r: r["object_index"])
    _write_predictions(tmp_path / "p.parquet", rows, stage2=True)
    preds = {p["key"]: p for p in pq.read_table(tmp_path / "p.parquet").to_pylist()}
    fig = frames.frame_and_bev(decode_rgb(frame_rows_from_source(str(src), "000001").image, "f"), rows, preds)
    bev = fig.axes[1]
    three_d = tags(fig, "pred3d-")
    assert sorted(t.get_text() for t in three_d.values()) == ["1 3D", "2 3D"]
    lines = {ln.get_gid(): ln for ln in bev.lines if ln.get_gid()}
    for r in rows:
        i = r["object_index"]
        gx0, gy0, gx1, gy1 = plots.top_rect(r["top_box"], r["top_box_frame"])
        p = preds[r["key"]]
        fp = footprint_corners(p["pred_location"], p["pred_dimensions_hwl"], p["pred_rotation_y"])
        xs, ys = lines[f"link3d-{i}"].get_data()
        assert xs[0] == pytest.approx((gx0 + gx1) / 2) and ys[0] == pytest.approx((gy0 + gy1) / 2)  # from the ground truth
        assert xs[1] == pytest.approx((fp[:, 0].min() + fp[:, 0].max()) / 2) and ys[1] == pytest.approx((fp[:, 1].min() + fp[:, 1].max()) / 2)
        assert f"link-{i}" in lines  # the stage-1 top box is linked too
    bbs = [t.get_window_extent() for t in list(tags(fig, "gt-").values()) + list(tags(fig, "pred").values())]
    assert not any(a.overlaps(b) for i, a in enumerate(bbs) for b in bbs[i + 1:])


def test_contact_sheet_says_which_rows_are_which():
    crops = [np.full((224, 224, 3), 40 * i, np.uint8) for i in range(5)]
    fig = plots.contact_sheet([("KITTI-format set", crops[:3], ["Car\n000001 #0"] * 3), ("SAV-format set", crops[3:], None)],
                              cols=2, cell=64, title="crops")
    a, b = fig.axes
    assert a.get_title(loc="left") == "KITTI-format set (3 crops)" and b.get_title(loc="left") == "SAV-format set (2 crops)"
    assert a.images[0].get_array().shape[:2] == (2 * 64, 2 * 64) and b.images[0].get_array().shape[:2] == (64, 2 * 64)
    fig.draw_without_rendering()
    assert a.get_window_extent().y0 > b.get_window_extent().y1  # KITTI's block above SAV's
    with pytest.raises(ValueError, match="no crops"):
        plots.contact_sheet([("x", [], None)])


def test_loss_curves_count_epochs_from_one_and_name_the_data():
    metrics = [{"epoch": e, "stage": 1, "train_loss": 1.0 / (e + 1), "val_loss": 2.0 / (e + 1)} for e in range(3)]
    fig = plots.loss_curves(metrics, ["out/shards_sav/"], None, ["s3://b/shards_sav_val"], "val")
    ax = fig.axes[0]
    assert [list(ln.get_xdata()) for ln in ax.lines] == [[1, 2, 3], [1, 2, 3]]  # as the log counts: epoch 1/3 ...
    assert ax.get_xlim()[0] > 0.9 and ax.get_xlim()[0] < 1
    assert ax.get_title() == "stage 1: BR-2 + BR-3 learn top-view boxes\ntrain: shards_sav; validation: shards_sav_val (split val)"
    assert all(float(t).is_integer() for t in ax.get_xticks())
    assert plots.loss_curves([{**m, "stage": 0} for m in metrics]).axes[0].get_title() == "stage 0: BR-1 pretraining"


def test_stats_rotation_y_in_raw_units():
    rows = [{"class": "Car", "location": [0, 1.6, 20], "dimensions_hwl": [1.5, 1.6, 3.9], "rotation_y": ry,
             "front_box_px": [0, 0, 10, 30], "top_box": None} for ry in (-1.57, 1.57, 3.0)]
    fig = plots.histograms(rows)
    (ax,) = [ax for ax in fig.axes if ax.get_title().startswith("rotation_y")]
    assert ax.get_title().startswith("rotation_y (rad)")
    assert ax.get_xlim() == pytest.approx((-np.pi, np.pi))
    assert sum(p.get_height() for p in ax.patches if p.get_x() <= 3.0 <= p.get_x() + p.get_width()) == 1  # 3.0 rad, not 3 degrees
    fig.draw_without_rendering()
    assert [t.get_text() for t in ax.get_xticklabels()] == ["-\u03c0", "-\u03c0/2", "0", "\u03c0/2", "\u03c0"]


def test_range_report_counts_only_known_values():
    rows = [{"target": [2.0] * 8, "target_mask": [False] * 8, "top_box": None},
            {"target": [0.5, 0, 1.5, 0, 0, 0, 0, 1], "target_mask": [True] * 8, "top_box": [-1.2, 0, 0, 0]}]
    rep = {r["field"]: r for r in plots.range_report(rows)}
    assert rep["X"]["known"] == 1 and rep["X"]["outside"] == 0
    assert rep["Z"]["outside"] == 1 and rep["Z"]["share"] == 1.0
    assert rep["top_box"] == {"field": "top_box", "known": 1, "outside": 1, "share": 1.0}
