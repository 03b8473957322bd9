"""``monobev-data eval-kitti``: KITTI result files against KITTI labels, devkit semantics.

I/O only: read the label and result files, call :func:`.kitti_eval.evaluate`, write
``results.json`` and ``results.md`` beside it, print the table.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

from . import kitti_eval
from .errors import InputError
from .kitti_files import json_safe, load_frames, markdown_table

app = typer.Typer(add_completion=False, help="Evaluate KITTI-format detections (AP R11/R40, AOS).")


def _parse_list(text: str, what: str, conv):
    items = [t.strip() for t in text.split(",") if t.strip()]
    if not items:
        raise ValueError(f"{what} is empty: give a comma-separated list")
    try:
        return [conv(t) for t in items]
    except ValueError:
        raise ValueError(f"{what} {text!r} is not a comma-separated list of numbers") from None


@app.command("eval-kitti")
def eval_kitti(
    gt_dir: Annotated[Path, typer.Argument(help="KITTI label_2 folder, or a KITTI root with training/label_2")],
    pred_dir: Annotated[Path, typer.Argument(help="Folder of <frame>.txt result files (16 fields, trailing score)")],
    out: Annotated[Path, typer.Option("--out", help="results JSON; results.md is written beside it")] = Path("results.json"),
    iou: Annotated[str, typer.Option("--iou", help="extra IoU thresholds, comma-separated (the official ones are always included)")] = "0.5,0.75,0.9",
    classes: Annotated[str, typer.Option("--classes", help="classes, comma-separated")] = "Car,Pedestrian,Cyclist",
) -> None:
    """Evaluate KITTI result files with the official devkit's semantics (bbox, bev, 3d, aos)."""
    try:
        ious = _parse_list(iou, "--iou", float)
        cls = _parse_list(classes, "--classes", str)
        # check the options before reading thousands of files
        kitti_eval.validate_options(cls, ious)
        frames, gts, dts, stray = load_frames(gt_dir, pred_dir)
        rows = kitti_eval.evaluate(gts, dts, cls, ious)
    except (InputError, ValueError, FileNotFoundError, OSError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    if stray:
        typer.echo(f"note: {len(stray)} prediction file(s) have no label and were ignored (e.g. {stray[0]}.txt)", err=True)
    missing = sum(1 for f in frames if not (Path(pred_dir) / f"{f}.txt").is_file())
    if missing:
        typer.echo(f"note: {missing} of {len(frames)} frames have no prediction file (no detections)", err=True)
    table = markdown_table(rows)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"rows": json_safe(rows), "n_frames": len(frames)}, indent=1) + "\n")
    out.with_suffix(".md").write_text(table)
    sys.stdout.write(table)


def eval_cmd(
    checkpoint: Annotated[Path, typer.Option("--checkpoint", exists=True, dir_okay=False, help="A trainer checkpoint (last.pt/best.pt).")],
    data: Annotated[list[str], typer.Option("--data", help="Shard dataset URL to evaluate on (repeatable).")],
    out: Annotated[Path, typer.Option("--out", file_okay=False, help="Folder for predictions and results.json / results.md.")],
    split: Annotated[Optional[str], typer.Option(help="Only this split (e.g. val).")] = None,
    kitti_gt: Annotated[Optional[Path], typer.Option(help="KITTI label_2 folder or root for the devkit metrics (with DontCare); default: labels rebuilt from the shards.")] = None,
    iou: Annotated[str, typer.Option("--iou", help="IoU thresholds, comma-separated.")] = "0.5,0.75,0.9",
    batch_size: Annotated[int, typer.Option(min=1)] = 64,
    workers: Annotated[int, typer.Option(min=0, help="DataLoader workers.")] = 0,
) -> None:
    """Predict with a checkpoint, then the paper's metrics: top-view hit rate and AP, KITTI AP, 3D errors."""
    from .evaluate import evaluate_run, markdown

    try:
        ious = _parse_list(iou, "--iou", float)
        kitti_eval.validate_options(["Car"], ious)
        result = evaluate_run(checkpoint, data, out, kitti_gt=kitti_gt, ious=ious, batch_size=batch_size, workers=workers, split=split)
    except (InputError, ValueError, FileNotFoundError, OSError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    text = markdown(result)
    (out / "results.json").write_text(json.dumps(result, indent=1, sort_keys=True) + "\n")
    (out / "results.md").write_text(text)
    sys.stdout.write(text)
