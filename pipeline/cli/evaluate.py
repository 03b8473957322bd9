"""``monobev-data eval-kitti`` (KITTI result files against labels, devkit semantics) and
``monobev-data eval`` (a checkpoint on shards: predict, then the paper's metrics).

I/O only: read the folders, call the metrics, write ``results.json`` and ``results.md``
beside each other, print the table.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

from ..defaults import DEFAULT_PROTOCOL
from ..storage.files import atomic_write, pretty_json
from ..defaults import DEFAULT_IO_TIMEOUT_S
from .common import IoTimeout, Quiet, default_loader_workers, fail, lazy

kitti_eval = lazy("..eval.kitti_eval", __package__)
top_view = lazy("..eval.top_view", __package__)
kitti_files = lazy("..eval.kitti_files", __package__)


def _list(text: str, what: str, conv) -> list:
    items = [t.strip() for t in text.split(",") if t.strip()]
    try:
        if not items:
            raise ValueError
        return [conv(t) for t in items]
    except ValueError:
        raise typer.BadParameter(f"{text!r} is not a comma-separated list{' of numbers' if conv is float else ''}",
                                 param_hint=f"'{what}'") from None


def _checked(classes: list[str], ious: list[float], what: str) -> None:
    try:  # before reading thousands of files
        kitti_eval.validate_options(classes, ious)
    except ValueError as e:
        raise typer.BadParameter(str(e), param_hint=f"'{what}'") from None


def eval_kitti(
    gt_dir: Annotated[Path, typer.Argument(help="KITTI label_2 folder, or a KITTI root with training/label_2")],
    pred_dir: Annotated[Path, typer.Argument(help="Folder of <frame>.txt result files (16 fields, trailing score)")],
    out: Annotated[Path, typer.Option("--out", help="results JSON; results.md is written beside it")] = Path("results.json"),
    iou: Annotated[str, typer.Option("--iou", help="extra IoU thresholds, comma-separated (the official ones are always included)")] = "0.5,0.75,0.9",
    classes: Annotated[str, typer.Option("--classes", help="classes, comma-separated")] = "Car,Pedestrian,Cyclist",
    protocol: Annotated[str, typer.Option("--protocol", help="devkit: the KITTI devkit's C++ evaluator (GT boxes of exactly the minimum height count). "
                                          "python-port: OpenPCDet/mmdetection3d, what most papers report (they do not).")] = DEFAULT_PROTOCOL,
) -> None:
    """Evaluate KITTI result files with the official devkit's semantics (bbox, bev, 3d, aos)."""
    ious, cls = _list(iou, "--iou", float), _list(classes, "--classes", str)
    _checked(cls, ious, "--classes/--iou")
    if protocol not in kitti_eval.PROTOCOLS:
        raise typer.BadParameter(f"{protocol!r} is not a protocol (allowed: {', '.join(kitti_eval.PROTOCOLS)})", param_hint="'--protocol'")
    with fail():
        if out.is_dir():  # before reading thousands of files
            raise IsADirectoryError(f"--out {out} is a folder: give the results file, e.g. --out {out / 'results.json'}")
        if out.with_suffix(".md").is_dir():
            raise IsADirectoryError(f"{out.with_suffix('.md')} is a folder: results.md cannot be written beside --out {out}")
        frames, gts, dts, stray = kitti_files.load_frames(gt_dir, pred_dir)
        rows = kitti_eval.evaluate(gts, dts, cls, ious, protocol=protocol)
        table = kitti_files.markdown_table(rows)
        out.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(out, pretty_json({"protocol": protocol, "rows": kitti_files.json_safe(rows), "n_frames": len(frames)}))
        atomic_write(out.with_suffix(".md"), table.encode())
    if stray:
        typer.echo(f"note: {len(stray)} prediction file(s) have no label and were ignored (e.g. {stray[0]}.txt)", err=True)
    missing = sum(1 for f in frames if not (Path(pred_dir) / f"{f}.txt").is_file())
    if missing:
        typer.echo(f"note: {missing} of {len(frames)} frames have no prediction file (no detections)", err=True)
    sys.stdout.write(table)


def eval_cmd(
    checkpoint: Annotated[Path, typer.Option("--checkpoint", help="A stage-1 or stage-2 checkpoint (last.pt/best.pt).")],
    data: Annotated[list[str], typer.Option("--data", help="Shard dataset URL to evaluate on (repeatable).")],
    out: Annotated[Path, typer.Option("--out", file_okay=False, help="Folder for predictions and results.json / results.md.")],
    split: Annotated[Optional[str], typer.Option(help="Only this split (e.g. val).")] = None,
    kitti_gt: Annotated[Optional[Path], typer.Option(help="KITTI label_2 folder or root for the devkit metrics (with DontCare); default: labels rebuilt from the shards.")] = None,
    iou: Annotated[str, typer.Option("--iou", help="IoU thresholds, comma-separated.")] = "0.5,0.75,0.9",
    batch_size: Annotated[int, typer.Option(min=1)] = 64,
    workers: Annotated[Optional[int], typer.Option(min=0, help="DataLoader worker processes (default: the CPU cores; 0: load in this process).")] = None,
    version: Annotated[Optional[int], typer.Option("--version", min=0, help="Dataset version to read (default: the current one).")] = None,
    position: Annotated[Optional[str], typer.Option(help="Where a KITTI object's location comes from: br4, fit2d (the 3D box fitted to the 2D box) or br3 (the centre of BR-3's bird's-eye box); default: the checkpoint's.")] = None,
    io_timeout: IoTimeout = DEFAULT_IO_TIMEOUT_S,
    quiet_: Quiet = False,
) -> None:
    """Predict with a checkpoint, then the paper's metrics: top-view hit rate and AP, KITTI AP, 3D errors."""
    from monobev_data.train.evaluate import evaluate_run  # torch: loaded only when this command runs
    from monobev_data.train.provenance import describe

    ious = _list(iou, "--iou", float)
    _checked(["Car"], ious, "--iou")
    with fail():
        result = evaluate_run(checkpoint, data, out, kitti_gt=kitti_gt, ious=ious, batch_size=batch_size, split=split,
                              workers=default_loader_workers() if workers is None else workers, version=version,
                              position=position, io_timeout=io_timeout, progress=not quiet_)
        text = top_view.markdown(result)
        atomic_write(out / "results.json", pretty_json(result))
        atomic_write(out / "results.md", text.encode())
    sys.stdout.write("".join(line + "\n" for line in describe(result["datasets"])) + text)
