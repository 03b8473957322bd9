"""`show` and `stats`: the paper's pictures from shards or sources."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from ..defaults import DEFAULT_IO_TIMEOUT_S
from .common import IoTimeout, fail, lazy
from .shards import Version

cv2 = lazy("cv2")
np = lazy("numpy")
pc = lazy("pyarrow.compute")
pq = lazy("pyarrow.parquet")
frame_rows = lazy("..convert.frame_rows", __package__)
tables = lazy("..format.tables", __package__)
T = lazy("..geometry.targets", __package__)
crops = lazy("..sources.crops", __package__)
kitti = lazy("..sources.kitti", __package__)
discover = lazy("..sources.discover", __package__)
images = lazy("..sources.images", __package__)
stores = lazy("..storage.store", __package__)
frames = lazy("..viz.frames", __package__)
plots = lazy("..viz.plots", __package__)

CANVAS_GREY = 96  # what no stored crop covers, in frames rebuilt from crops
# Columns `stats` reads: the histograms' and the range report's (not the whole table).
STATS_COLUMNS = ["class", "dataset", "location", "dimensions_hwl", "rotation_y", "yaw_deg", "distance",
                 "front_box_px", "top_box", "top_box_frame", "target", "target_mask"]
PRED_COLUMNS = ["key", "pred_top_box", "pred_location", "pred_dimensions_hwl", "pred_rotation_y"]


def _paste(canvas: np.ndarray, crop: np.ndarray, window) -> None:
    x1, y1, x2, y2 = window
    if x2 > x1 and y2 > y1:
        canvas[y1:y2, x1:x2] = cv2.resize(crop, (x2 - x1, y2 - y1), interpolation=cv2.INTER_AREA)


def _canvas_from_crops(url: str, rows: list[dict], version: int | None, budget) -> tuple[np.ndarray, np.ndarray | None]:
    """No source frame at hand: each stored crop pasted back into its window on grey.

    Returns (frontal (H, W, 3), SAV bird's-eye (H, W, 3) or None). The bird's-eye frame's
    size is not stored: the canvas takes the frontal frame's (real SAV pairs are both
    1920x1080, and so are the generator's), and each ``top`` crop goes where the
    converter cut it, ``int(rel * size)`` of ``rel = (top_box + 1) / 2``.
    """
    from ..format.stream import open_dataset  # torch: loaded only by the commands that read

    w, h = rows[0]["image_size"]
    front = np.full((h, w, 3), CANVAS_GREY, np.uint8)
    sav = rows[0]["top_box_frame"] == T.SAV_TOP_FRAME
    bev = np.full((h, w, 3), CANVAS_GREY, np.uint8) if sav else None
    want = {r["key"]: r for r in rows}
    splits = {r["split"] for r in rows}
    for item in open_dataset(url, splits.pop() if len(splits) == 1 else None, images=("front", "top") if sav else ("front",),
                             version=version, io_timeout=budget.seconds):
        r = want.pop(item["__key__"], None)
        if r is None:
            continue
        _paste(front, item["front"], r["crop_window"])
        if bev is not None and "top" in item and r.get("top_box") is not None:
            _paste(bev, item["top"], crops.sav_window(T.unit_to_relative(r["top_box"]), w, h))
        if not want:
            break
    return front, bev


def read_predictions(path: Path, keys: set[str]) -> dict[str, dict]:
    """key -> prediction row of the predictions.parquet rows for ``keys``."""
    names = pq.read_schema(path).names
    if "key" not in names or "pred_top_box" not in names:
        raise ValueError(f"{path}: no key / pred_top_box columns (not a predictions.parquet from `predict`)")
    table = pq.read_table(path, columns=[c for c in PRED_COLUMNS if c in names], filters=[("key", "in", sorted(keys))])
    return {r["key"]: r for r in table.to_pylist()}


def kitti_dontcare(src: str, frame: str, budget=None) -> list[list[float]]:
    """The DontCare boxes (x1, y1, x2, y2) px of frame ``frame`` in the KITTI root ``src``
    (the converter leaves them out of the shards); [] for an SAV folder."""
    store = stores.Store(src, budget)
    if not store.isdir(kitti.LABEL_DIR):
        return []
    name = kitti.frame_names(frame)["label"]
    objs = kitti.parse_label_file(discover.read_source(store, name), store.display(name))
    return [list(o.bbox) for o in objs if o.cls == "DontCare"]


def show_cmd(
    path: Annotated[str, typer.Argument(help="A shard dataset (folder/URL with manifest.json), or a KITTI root / SAV folder.")],
    frame: Annotated[str, typer.Option(help="Frame id (KITTI '000123') or SAV frontal frame path relative to SRC.")],
    out: Annotated[Path, typer.Option(dir_okay=False, help="PNG to write.")],
    src: Annotated[Optional[str], typer.Option(help="Source folder for the full frames when PATH is a shard dataset.")] = None,
    predictions: Annotated[Optional[Path], typer.Option(exists=True, dir_okay=False, help="predictions.parquet from `predict`: drawn in blue, tagged with the ground truth's object index.")] = None,
    version: Version = None,
    io_timeout: IoTimeout = DEFAULT_IO_TIMEOUT_S,
):
    """The frontal frame with its 2D boxes beside its bird's-eye view (paper Figs. 6-7):
    the KITTI 80 m x 100 m grid with 3D footprints, or the real SAV bird's-eye frame."""
    budget = stores.IoBudget(io_timeout)
    with fail():
        bev, note, dontcare = None, "", None
        is_dataset = tables.is_dataset(path, budget)
        if is_dataset:
            table = tables.read_table(path, version=version, budget=budget)
            rows = table.filter(pc.equal(table["frame"], frame)).to_pylist()
            if not rows:
                raise ValueError(f"{path}: no samples of frame {frame!r}")
            if src:
                sf = frame_rows.frame_rows_from_source(src, frame, rows[0]["source"] if rows[0]["top_box_frame"] == T.SAV_TOP_FRAME else None,
                                                       budget)
                img = images.decode_rgb(sf.image, f"{src} frame {frame}")
                if sf.birdseye is not None:
                    bev = images.decode_rgb(sf.birdseye, f"{src} {sf.birdseye_path}")
                dontcare = kitti_dontcare(src, frame, budget)
            else:
                img, bev = _canvas_from_crops(path, rows, version, budget)
                note = "rebuilt from the stored top crops" if bev is not None else ""
        else:
            sf = frame_rows.frame_rows_from_source(path, frame, budget=budget)
            rows = sf.rows
            img = images.decode_rgb(sf.image, f"{path} frame {frame}")
            if sf.birdseye is not None:
                bev = images.decode_rgb(sf.birdseye, f"{path} {sf.birdseye_path}")
            dontcare = kitti_dontcare(path, frame, budget)
        rows = sorted(rows, key=lambda r: r["object_index"])
        preds = read_predictions(predictions, {r["key"] for r in rows}) if predictions else None
        title = f"{frames.dataset_title(rows, frame)} in {path}" + ("" if src or not is_dataset else " (rebuilt from the stored crops)")
        fig = frames.frame_and_bev(img, rows, preds, title=title, birdseye=bev, bev_note=note, dontcare=dontcare)
        out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out)
    predicted = f", {len(preds)} predicted" if preds is not None else ""
    typer.echo(f"wrote {out} ({len(rows)} object{'s' * (len(rows) != 1)}{predicted})")
    if preds is not None and not preds:
        typer.echo(f"warning: {predictions} has no prediction for any object of frame {frame!r} (keys differ?)", err=True)


def stats_cmd(
    url: Annotated[str, typer.Argument(help="A shard dataset (folder or URL with manifest.json).")],
    plots_dir: Annotated[Optional[Path], typer.Option("--plots", file_okay=False, help="Write the Figure 4 histograms (per class) here.")] = None,
    split: Annotated[Optional[str], typer.Option(help="Only this split.")] = None,
    version: Version = None,
    io_timeout: IoTimeout = DEFAULT_IO_TIMEOUT_S,
):
    """Distributions per class (paper Fig. 4: x, y, z, yaw, w, l, h with Eq. 1's window;
    SAV: distance, yaw) and the share of normalised values outside [-1, 1]."""
    with fail():
        rows = tables.read_table(url, split, columns=STATS_COLUMNS, version=version, budget=stores.IoBudget(io_timeout)).to_pylist()
    typer.echo(f"{len(rows)} samples")
    typer.echo(f"{'field':8} {'known':>7} {'outside':>8} {'share':>7}   (normalised values outside [-1, 1])")
    for r in plots.range_report(rows):
        typer.echo(f"{r['field']:8} {r['known']:7d} {r['outside']:8d} {100 * r['share']:6.2f}%")
    if plots_dir:
        with fail():
            plots_dir.mkdir(parents=True, exist_ok=True)
            plots.histograms(rows, title=f"{url}" + (f" split {split}" if split else "")).savefig(plots_dir / "histograms.png")
        typer.echo(f"wrote {plots_dir / 'histograms.png'}")
