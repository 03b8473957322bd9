"""`show` and `stats`: the paper's pictures from shards or sources."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import cv2
import numpy as np
import pyarrow.parquet as pq
import typer

from ..convert.frame_rows import frame_rows_from_source
from ..format import tables
from ..sources.images import decode_rgb
from ..viz import plots
from .common import fail


def _canvas_from_crops(url: str, rows: list[dict]) -> np.ndarray:
    """No source frame at hand: paste each stored crop back into its window on grey."""
    from ..format.stream import open_dataset  # torch: loaded only by the commands that read

    w, h = rows[0]["image_size"]
    img = np.full((h, w, 3), 96, np.uint8)
    want = {r["key"]: r for r in rows}
    for item in open_dataset(url, images=("front",)):
        r = want.get(item["__key__"])
        if r:
            x1, y1, x2, y2 = r["crop_window"]
            img[y1:y2, x1:x2] = cv2.resize(item["front"], (x2 - x1, y2 - y1), interpolation=cv2.INTER_AREA)
    return img


def show_cmd(
    path: Annotated[str, typer.Argument(help="A shard dataset (folder/URL with manifest.json), or a KITTI root / SAV folder.")],
    frame: Annotated[str, typer.Option(help="Frame id (KITTI '000123') or SAV frontal frame path relative to SRC.")],
    out: Annotated[Path, typer.Option(dir_okay=False, help="PNG to write.")],
    src: Annotated[Optional[str], typer.Option(help="Source folder for the full frontal frame when PATH is a shard dataset.")] = None,
    predictions: Annotated[Optional[Path], typer.Option(exists=True, dir_okay=False, help="predictions.parquet from `predict`: drawn in blue.")] = None,
):
    """The frontal frame with its 2D boxes beside its bird's-eye grid map (paper Figs. 6-7)."""
    with fail():
        if tables.is_dataset(path):
            rows = [r for r in tables.read_table(path).to_pylist() if r["frame"] == frame]
            if not rows:
                raise ValueError(f"{path}: no samples of frame {frame!r}")
            if src:
                img = decode_rgb(frame_rows_from_source(src, frame)[1], f"{src} frame {frame}")
            else:
                img = _canvas_from_crops(path, rows)
        else:
            rows, data = frame_rows_from_source(path, frame)
            img = decode_rgb(data, f"{path} frame {frame}")
        preds = None
        if predictions:
            preds = {r["key"]: r["pred_top_box"] for r in pq.read_table(predictions, columns=["key", "pred_top_box"]).to_pylist()}
        fig = plots.frame_and_bev(img, sorted(rows, key=lambda r: r["object_index"]), preds, title=f"{path} frame {frame}")
        out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out, dpi=110)
    typer.echo(f"wrote {out} ({len(rows)} objects)")


def stats_cmd(
    url: Annotated[str, typer.Argument(help="A shard dataset (folder or URL with manifest.json).")],
    plots_dir: Annotated[Optional[Path], typer.Option("--plots", file_okay=False, help="Write the Figure 4 histograms here.")] = None,
    split: Annotated[Optional[str], typer.Option(help="Only this split.")] = None,
):
    """Distributions of X, Y, Z, yaw, W, L, H (paper Fig. 4) and the range report."""
    with fail():
        rows = tables.read_table(url, split).to_pylist()
    typer.echo(f"{len(rows)} samples")
    typer.echo(f"{'field':8} {'known':>7} {'outside':>8} {'share':>7}   (normalised values outside [-1, 1])")
    for r in plots.range_report(rows):
        typer.echo(f"{r['field']:8} {r['known']:7d} {r['outside']:8d} {100 * r['share']:6.2f}%")
    if plots_dir:
        plots_dir.mkdir(parents=True, exist_ok=True)
        plots.histograms(rows).savefig(plots_dir / "histograms.png", dpi=100)
        typer.echo(f"wrote {plots_dir / 'histograms.png'}")
