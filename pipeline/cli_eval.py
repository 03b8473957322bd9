"""``monobev-data eval-kitti``: KITTI result files against KITTI labels, devkit semantics.

I/O only: read the label and result files, call :func:`.kitti_eval.evaluate`, write
``results.json`` and ``results.md`` beside it, print the table.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

from . import kitti_eval
from .errors import InputError
from .kitti import parse_label_file

app = typer.Typer(add_completion=False, help="Evaluate KITTI-format detections (AP R11/R40, AOS).")


def _label_dir(gt_dir: Path) -> Path:
    """GT_DIR itself, or GT_DIR/training/label_2 when GT_DIR is a KITTI root."""
    if not gt_dir.exists():
        raise FileNotFoundError(f"GT_DIR {gt_dir}: no such folder")
    nested = gt_dir / "training" / "label_2"
    if nested.is_dir():
        return nested
    if not gt_dir.is_dir():
        raise FileNotFoundError(f"GT_DIR {gt_dir}: not a folder")
    return gt_dir


def _parse_list(text: str, what: str, conv):
    items = [t.strip() for t in text.split(",") if t.strip()]
    if not items:
        raise ValueError(f"{what} is empty: give a comma-separated list")
    try:
        return [conv(t) for t in items]
    except ValueError:
        raise ValueError(f"{what} {text!r} is not a comma-separated list of numbers") from None


def load_frames(gt_dir: Path, pred_dir: Path):
    """(frame ids, GT annos, prediction annos, prediction files without a label)."""
    labels = _label_dir(Path(gt_dir))
    if not Path(pred_dir).is_dir():
        raise FileNotFoundError(f"PRED_DIR {pred_dir}: no such folder")
    paths = sorted(p for p in labels.iterdir() if p.suffix == ".txt" and p.is_file())
    if not paths:
        raise FileNotFoundError(f"{labels}: no label files (*.txt)")
    frames, gts, dts = [], [], []
    for p in paths:
        frames.append(p.stem)
        gts.append(kitti_eval.Annos.from_objects(parse_label_file(p.read_text(), str(p))))
        q = Path(pred_dir) / p.name
        objs = parse_label_file(q.read_text(), str(q), result=True) if q.is_file() else []
        dts.append(kitti_eval.Annos.from_objects(objs))
    stray = sorted(set(q.stem for q in Path(pred_dir).glob("*.txt")) - set(frames))
    return frames, gts, dts, stray


def _fmt(v) -> str:
    return "nan" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.2f}"


def markdown_table(rows: list[dict]) -> str:
    """One line per (metric, class, IoU): AP R11 and R40 per difficulty, then GT counts."""
    groups: dict = {}
    for r in rows:
        groups.setdefault((r["metric"], r["class"], r["iou"]), {})[r["difficulty"]] = r
    diffs = kitti_eval.DIFFICULTIES
    head = ["metric", "class", "IoU"] + [f"R11 {d}" for d in diffs] + [f"R40 {d}" for d in diffs]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for (m, c, t), by in groups.items():
        cells = [m, c, f"{t:g}"] + [_fmt(by[d]["ap_r11"]) for d in diffs] + [_fmt(by[d]["ap_r40"]) for d in diffs]
        lines.append("| " + " | ".join(cells) + " |")
    counts: dict = {}
    for r in rows:
        counts.setdefault(r["class"], {})[r["difficulty"]] = r["n_gt"]
    lines += ["", "| class | " + " | ".join(f"GT {d}" for d in diffs) + " |", "|---|" + "---|" * len(diffs)]
    for c, by in counts.items():
        lines.append(f"| {c} | " + " | ".join(str(by[d]) for d in diffs) + " |")
    return "\n".join(lines) + "\n"


def _json_safe(rows: list[dict]) -> list[dict]:
    # the devkit's 0/0 gives NaN, which strict JSON cannot hold: write null
    return [{k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in r.items()} for r in rows]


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
    out.write_text(json.dumps({"rows": _json_safe(rows), "n_frames": len(frames)}, indent=1) + "\n")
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
