"""Predictions of a trained checkpoint on shard data: a Parquet table and KITTI result files.

``OUT/predictions.parquet``, one row per object (crop): key, dataset, split, frame,
object_index, class, top_box_frame, pred_top_box (4, normalised), pred_top_box_m (4,
(xmin, zmin, xmax, zmax) metres; only for the metric KITTI top-box frame, else null),
gt_top_box (null where unlabelled), top_iou (axis-aligned IoU of pred vs gt top box, null
where gt is null), and for stage-2 checkpoints pred_target (8, Eq. 1 with sin/cos of rotation_y;
a BR-4 that regresses alpha is converted with its own X and Z, one that regresses another
``depth_form`` than Eq. 1's with :func:`.model.decode_depth`), pred_location (x, y, z m),
pred_dimensions_hwl (h, w, l m), pred_rotation_y and pred_alpha (rad, wrapped).

With ``position="fit2d"`` a KITTI object's pred_location is the translation that fits its 3D
box to its 2D box (:func:`fitted_location`), not BR-4's X, Y, Z; with ``position="br3"`` its
x and z are the centre of BR-3's bird's-eye box (the footprint's centre, in the metric KITTI
frame; y stays BR-4's).

``OUT/kitti/<frame>.txt`` for KITTI data (stage-2 checkpoints), the 16-field result format:
``class -1 -1 alpha x1 y1 x2 y2 h w l x y z rotation_y score``. The model predicts no 2D box,
so bbox is the ground-truth ``front_box_px`` of the crop, and truncation and occlusion are
the ground truth's too (the devkit's -1 -1 for "unknown" is rejected by
``pipeline.sources.kitti.parse_label_line``, and the evaluation reads neither from results);
the score is 1.0 for every object (the model has no confidence output, and every
crop is a given detection). One line per object, sorted by object_index; every frame that
has a sample in the data gets a file, and so does every frame listed in ``kitti_frames``
(empty if it has no objects).
"""

from __future__ import annotations

import os
from collections import defaultdict
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from monobev_data.pipeline import progress as P
from monobev_data.pipeline.format.stream import open_dataset
from monobev_data.pipeline.storage.store import DEFAULT_IO_TIMEOUT_S
from monobev_data.pipeline.format.tensors import annotation_arrays, collate, image_tensor
from monobev_data.pipeline.geometry.fit import fit_translation
from monobev_data.pipeline.geometry.iou import box2d_iou_pairs
from monobev_data.pipeline.geometry.targets import KITTI_TOP_FRAME, alpha_from_rotation, decode_target, top_box_to_metres
from monobev_data.pipeline.storage.files import atomic_write

from .checkpoint import load_checkpoint, model_from_checkpoint
from .distributed import resolve_device
from .batches import resize_crop
from .features import normalize_features
from .model import POSITIONS, alpha_to_yaw, decode_depth
from .provenance import check_frame, stream_records

META = ("key", "dataset", "split", "frame", "object_index", "class", "top_box_frame", "front_box_px",
        "truncated", "occluded", "P2")
FILE_ONLY = ("front_box_px", "truncated", "occluded", "P2")  # read for the KITTI files and the fit, not table columns
MIN_DIM_M = 0.01  # a saturated tanh decodes to a zero size; KITTI files need positive h w l
SCORE = 1.0


class _Transform:
    """Stream item -> BR-1's input at the run's image size, the front box, what the files need."""

    def __init__(self, image_size: int):
        self.image_size = image_size

    def __call__(self, item: dict) -> dict:
        ann = item["json"]
        arr = annotation_arrays(ann)
        return {"image": image_tensor(resize_crop(item["front"], self.image_size), normalize=False),  # uint8: the model normalises
                "front_box": torch.from_numpy(arr["front_box"]), "focal": torch.from_numpy(np.asarray(arr["focal"])),
                "meta": {k: ann.get(k) for k in META}, "gt_top_box": ann.get("top_box")}


def kitti_line(cls: str, truncated: float, occluded: int, alpha: float, bbox, hwl, xyz, ry: float,
               score: float = SCORE) -> str:
    """One 16-field KITTI result line (h w l floored at MIN_DIM_M)."""
    hwl = [max(float(v), MIN_DIM_M) for v in hwl]
    vals = [alpha, *bbox, *hwl, *xyz, ry, score]
    return f"{cls} {truncated:.2f} {int(occluded)} " + " ".join(f"{v:.6g}" for v in vals)


def fitted_location(meta: dict, location, hwl, ry: float):
    """The location whose 3D box (BR-4's dimensions and yaw) fits the object's 2D box
    (:func:`..pipeline.geometry.fit.fit_translation`); BR-4's ``location`` where there is no
    P2, the object is cut by the image edge (its 2D box is not the projection's) or no fit exists."""
    if meta.get("P2") is None or (meta.get("truncated") or 0.0) > 0.0:
        return location
    try:
        loc, _ = fit_translation(meta["front_box_px"], [max(float(v), MIN_DIM_M) for v in hwl], ry, meta["P2"])
    except ValueError:
        return location
    return tuple(float(v) for v in loc)


def predict(checkpoint, data_urls, out_dir, batch_size: int = 64, workers: int = 0, split: str | None = None,
            device: str = "auto", kitti_frames=None, version=None, position: str | None = None,
            io_timeout: float = DEFAULT_IO_TIMEOUT_S, progress: bool = True) -> dict:
    """Run ``checkpoint`` over every sample of ``data_urls`` (``version``: None for the current
    version, an int, or one per URL); write the files the module docstring lists. Returns
    {objects, frames, stage, parquet, kitti_dir or None, datasets (URL, version, digest read)}.
    A checkpoint whose BR-3 learned its top boxes in another top-view frame than the data's
    is refused (``provenance.check_frame``). ``position``: where a stage-2 location comes from
    (``ModelConfig.position``; None: the checkpoint's)."""
    ck = load_checkpoint(checkpoint)
    stage = int(ck["config"]["stage"])
    if stage == 0:
        raise ValueError(f"{checkpoint}: a stage-0 (BR-1 pretraining) checkpoint predicts no boxes; give its "
                         "backbone.pt to `train stage1 --backbone-weights`")
    dev = resolve_device(device)
    model = model_from_checkpoint(ck).to(dev).eval()
    norm = ck.get("feature_norm")
    position = position or model.config.position
    if position not in POSITIONS:
        raise ValueError(f"position {position!r} is not one of {', '.join(POSITIONS)}")
    urls = [str(u) for u in ([data_urls] if isinstance(data_urls, (str, os.PathLike)) else data_urls)]
    if not urls:
        raise ValueError("no data: give at least one --data URL")
    ds = open_dataset(urls, split=split, transform=_Transform(ck["config"].get("image_size", 224)), images=("front",),
                      version=version, io_timeout=io_timeout)
    records = stream_records(ds)  # what the stream opened: its manifests are not read again
    check_frame(checkpoint, ck["config"].get("top_frame"), records, "predict")
    loader = ds.loader(batch_size, workers, collate)
    meta, gt, top, target = [], [], [], []
    with torch.no_grad(), P.bar("predict", len(ds), "object", enabled=progress) as bar:
        for b in loader:
            bar.update(len(b["meta"]))
            feat = normalize_features(model.backbone_features(b["image"].to(dev)), norm)
            o = model(front_box=b["front_box"].to(dev), features=feat)
            t = decode_depth(o["target"].double(), b["front_box"].to(dev).double(), b["focal"].to(dev).double(),
                             model.config.depth_form)
            top.append(o["top"].cpu().double().numpy())
            target.append((alpha_to_yaw(t) if model.config.yaw == "alpha" else t).cpu().numpy())
            meta += b["meta"]
            gt += b["gt_top_box"]
    n = len(meta)
    top = np.concatenate(top) if n else np.zeros((0, 4))
    target = np.concatenate(target) if n else np.zeros((0, 8))

    has_gt = np.array([g is not None for g in gt], dtype=bool)
    gt_arr = np.array([g if g is not None else [0.0] * 4 for g in gt], dtype=np.float64).reshape(-1, 4)
    iou = box2d_iou_pairs(top, gt_arr)
    cols = {k: [m[k] for m in meta] for k in META if k not in FILE_ONLY}
    cols["pred_top_box"] = top.tolist()
    cols["pred_top_box_m"] = [list(top_box_to_metres(t)) if m["top_box_frame"] == KITTI_TOP_FRAME else None
                              for t, m in zip(top, meta)]
    cols["gt_top_box"] = [list(map(float, g)) if g is not None else None for g in gt]
    cols["top_iou"] = [float(v) if h else None for v, h in zip(iou, has_gt)]
    decoded = []
    if stage == 2:
        for t, m, tb in zip(target, meta, top):
            (x, y, z), hwl, ry = decode_target(t)
            if position == "fit2d":
                x, y, z = fitted_location(m, (x, y, z), hwl, ry)
            elif position == "br3" and m["top_box_frame"] == KITTI_TOP_FRAME:
                xmin, zmin, xmax, zmax = top_box_to_metres(tb)
                x, z = (xmin + xmax) / 2, (zmin + zmax) / 2
            decoded.append(((x, y, z), hwl, ry, alpha_from_rotation(ry, x, z)))
        cols["pred_target"] = target.tolist()
        cols["pred_location"] = [list(map(float, d[0])) for d in decoded]
        cols["pred_dimensions_hwl"] = [list(map(float, d[1])) for d in decoded]
        cols["pred_rotation_y"] = [float(d[2]) for d in decoded]
        cols["pred_alpha"] = [float(d[3]) for d in decoded]
    vec = lambda k: pa.list_(pa.float64(), k)  # noqa: E731
    types = {"object_index": pa.int64(), "pred_top_box": vec(4), "pred_top_box_m": vec(4), "gt_top_box": vec(4),
             "top_iou": pa.float64(), "pred_target": vec(8), "pred_location": vec(3), "pred_dimensions_hwl": vec(3),
             "pred_rotation_y": pa.float64(), "pred_alpha": pa.float64()}
    table = pa.table({k: pa.array(v, type=types.get(k, pa.string())) for k, v in cols.items()})
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write(out / "predictions.parquet", write=lambda f: pq.write_table(table, f))

    kitti_dir = None
    frames = {(m["dataset"], m["frame"]) for m in meta}
    if stage == 2 and (any(m["dataset"] == "kitti" for m in meta) or kitti_frames):
        kitti_dir = out / "kitti"
        kitti_dir.mkdir(exist_ok=True)
        lines: dict[str, list[tuple[int, str]]] = defaultdict(list)
        for m, d in zip(meta, decoded):
            if m["dataset"] != "kitti":
                continue
            xyz, hwl, ry, alpha = d
            trunc, occ = m["truncated"] or 0.0, m["occluded"] or 0
            lines[m["frame"]].append((m["object_index"],
                                      kitti_line(m["class"], trunc, occ, alpha, m["front_box_px"], hwl, xyz, ry)))
        for f in set(lines) | set(kitti_frames or ()):
            text = "".join(ln + "\n" for _, ln in sorted(lines.get(f, [])))
            atomic_write(kitti_dir / f"{f}.txt", text.encode())
    return {"objects": n, "frames": len(frames), "stage": stage, "parquet": str(out / "predictions.parquet"),
            "kitti_dir": str(kitti_dir) if kitti_dir else None, "datasets": records,
            "top_iou_over_0.5": float((iou[has_gt] > 0.5).mean()) if has_gt.any() else None}
