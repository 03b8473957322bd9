"""KITTI label and result folders at the I/O edge of evaluation, and the results table."""

from __future__ import annotations

import math
from pathlib import Path

from . import kitti_eval
from ..sources.kitti import LABEL_DIR, iter_label_file
from ..storage.files import open_regular


def label_dir(gt_dir: Path) -> Path:
    """GT_DIR itself, or GT_DIR/training/label_2 when GT_DIR is a KITTI root."""
    if not gt_dir.exists():
        raise FileNotFoundError(f"GT_DIR {gt_dir}: no such folder")
    nested = gt_dir / LABEL_DIR
    if nested.is_dir():
        return nested
    if not gt_dir.is_dir():
        raise FileNotFoundError(f"GT_DIR {gt_dir}: not a folder")
    return gt_dir


def read_annos(path: Path, *, result: bool = False) -> kitti_eval.Annos:
    """One label (or result) file as Annos, parsed as a stream (memory: the arrays, not the
    file); a missing result file means no detections."""
    path = Path(path)
    if result and not path.exists():  # a FIFO or a folder there is refused below, not taken for none
        return kitti_eval.Annos.from_objects([])
    with open_regular(path) as f:
        return kitti_eval.Annos.from_objects(iter_label_file(f, str(path), result=result))


def load_frames(gt_dir: Path, pred_dir: Path, frames: list[str] | None = None):
    """(frame ids, GT annos, prediction annos, prediction files without a label).

    ``frames``: only these frame ids (default: every label file under GT_DIR)."""
    labels = label_dir(Path(gt_dir))
    if not Path(pred_dir).is_dir():
        raise FileNotFoundError(f"PRED_DIR {pred_dir}: no such folder")
    if frames is None:
        frames = sorted(p.stem for p in labels.iterdir() if p.suffix == ".txt" and p.is_file())
        if not frames:
            raise FileNotFoundError(f"{labels}: no label files (*.txt)")
    gts = [read_annos(labels / f"{f}.txt") for f in frames]
    dts = [read_annos(Path(pred_dir) / f"{f}.txt", result=True) for f in frames]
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


def json_safe(v):
    """NaN -> None, recursively: the devkit's 0/0 gives NaN, which strict JSON cannot hold."""
    if isinstance(v, float) and math.isnan(v):
        return None
    if isinstance(v, dict):
        return {k: json_safe(x) for k, x in v.items()}
    if isinstance(v, list):
        return [json_safe(x) for x in v]
    return v
