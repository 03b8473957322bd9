"""`monobev-data eval`: predict with a checkpoint, then the paper's metrics.

Top-view hit rate and AP (:mod:`monobev_data.pipeline.eval.top_view`), 3D errors and, for
stage-2 checkpoints on KITTI data, the devkit's bbox/bev/3d rows
(:mod:`monobev_data.pipeline.eval.kitti_eval`). With the ground truth rebuilt from the shards
(no ``kitti_gt``) also by distance band, as monocular 3D papers report them: the bev/3d
rows and the errors per class of the objects whose true depth z lies in each band (each
prediction belongs to one ground-truth object, so a band keeps both).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pyarrow.parquet as pq

from monobev_data.pipeline.eval import kitti_eval, top_view
from monobev_data.pipeline.eval.kitti_files import json_safe, load_frames, read_annos
from monobev_data.pipeline.storage.store import DEFAULT_IO_TIMEOUT_S
from monobev_data.pipeline.format import tables

from .predict import predict

# Depth bands (m, [lo, hi)) of the per-band rows
DISTANCE_BANDS = ((0.0, 20.0), (20.0, 40.0), (40.0, math.inf))


def band_name(lo: float, hi: float) -> str:
    return f"{lo:g}-{hi:g}" if math.isfinite(hi) else f"{lo:g}+"


def _take(annos: kitti_eval.Annos, keep) -> kitti_eval.Annos:
    return kitti_eval.Annos(**{f.name: getattr(annos, f.name)[keep] for f in dataclasses.fields(annos)})


def distance_bands(by_frame: dict[str, list[dict]], dts: dict[str, kitti_eval.Annos], classes, ious) -> list[dict]:
    """Per band of :data:`DISTANCE_BANDS`: ``{band, rows (bev and 3d), errors {class: error_summary}}``.

    by_frame: a frame's joined sample + prediction rows; dts: its result file's objects, one
    per row in object_index order (``predict`` writes them so)."""
    out = []
    for lo, hi in DISTANCE_BANDS:
        gts_b, dts_b, sel = [], [], []
        for f, rows in by_frame.items():
            rows = sorted(rows, key=lambda r: r["object_index"])
            keep = [lo <= r["location"][2] < hi for r in rows]
            gts_b.append(kitti_eval.Annos.from_objects(top_view.kitti_objects_from_rows([r for r, k in zip(rows, keep) if k])))
            dts_b.append(_take(dts[f], keep))
            sel += [r for r, k in zip(rows, keep) if k]
        present = [c for c in classes if any(r["class"] == c for r in sel)]
        out.append({"band": band_name(lo, hi), "objects": len(sel),
                    "rows": kitti_eval.evaluate(gts_b, dts_b, present, ious, metrics=("bev", "3d")) if present else [],
                    "errors": {c: top_view.error_summary([r for r in sel if r["class"] == c]) for c in present}})
    return out


def evaluate_run(checkpoint, data_urls: list[str], out_dir, *, kitti_gt=None, ious=top_view.TOP_IOUS, batch_size: int = 64,
                 workers: int = 0, split: str | None = None, version=None, position: str | None = None,
                 io_timeout: float = DEFAULT_IO_TIMEOUT_S, progress: bool = True) -> dict:
    """Predict with ``checkpoint`` over ``data_urls`` into ``out_dir``, then measure.

    Returns ``{"rows", "errors", "stage", "objects", "datasets"}`` and, for stage-2 checkpoints on
    KITTI data without ``kitti_gt``, ``"bands"`` (:func:`distance_bands`) (datasets: the URL, version
    and digest of each dataset read, ``version`` as for predict); rows share eval-kitti's format,
    with ``metric: "top"`` rows also carrying ``hit_rate``.
    """
    out = Path(out_dir)
    info = predict(checkpoint, data_urls, out, batch_size=batch_size, workers=workers, split=split, version=version,
                   position=position, io_timeout=io_timeout, progress=progress)
    preds = {r["key"]: r for r in pq.read_table(out / "predictions.parquet").to_pylist()}
    samples = [r for u, d in zip(data_urls, info["datasets"])
               for r in tables.read_table(str(u), split, version=d["version"]).to_pylist() if r["key"] in preds]
    rows = [{**s, **{k: v for k, v in preds[s["key"]].items() if k.startswith(("pred_", "top_iou"))}} for s in samples]
    result = {"stage": info["stage"], "objects": len(rows), "datasets": info["datasets"], "rows": top_view.top_rows(rows, ious), "errors": top_view.error_summary(rows)}
    kitti_rows = [r for r in rows if r["dataset"] == "kitti"]
    if kitti_rows and info["stage"] >= 2 and info.get("kitti_dir"):
        frames = sorted({r["frame"] for r in kitti_rows})
        kd = Path(info["kitti_dir"])
        if kitti_gt:
            _, gts, dts, _ = load_frames(Path(kitti_gt), kd, frames)
        else:
            by_frame: dict = {}
            for r in kitti_rows:
                by_frame.setdefault(r["frame"], []).append(r)
            gts = [kitti_eval.Annos.from_objects(top_view.kitti_objects_from_rows(by_frame[f])) for f in frames]
            dts = [read_annos(kd / f"{f}.txt", result=True) for f in frames]
        classes = [c for c in ("Car", "Pedestrian", "Cyclist") if any(r["class"] == c for r in kitti_rows)]
        if classes:
            result["rows"] += kitti_eval.evaluate(gts, dts, classes, ious)
            if not kitti_gt:
                result["bands"] = distance_bands(by_frame, dict(zip(frames, dts)), classes, ious)
        result["kitti_gt"] = str(kitti_gt) if kitti_gt else "rebuilt from the shards (no DontCare regions)"
    return json_safe(result)
