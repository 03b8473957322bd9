"""The main job on the embedded synthetic default: synthesize, convert, summarise, draw.

``monobev-data demo --out demo_out`` (and ``make demo``) needs no data on the machine:
it renders a small KITTI-format set and a small SAV-format set, converts both into
shards, prints a summary and writes pictures into ``OUT/pictures``.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from . import plots, tables
from .convert import convert_kitti, convert_sav
from .plan import Options
from .stream import open_dataset
from .synth_io import write_kitti, write_sav


def _rgb(path: Path) -> np.ndarray:
    return cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)


def _save(path: Path, rgb: np.ndarray) -> None:
    cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def pictures(out: Path, kitti_src: Path, kitti_shards: Path, sav_src: Path, sav_shards: Path) -> list[Path]:
    """Frames with 2D boxes, a bird's-eye scene with its top boxes, a contact sheet, Figs. 4 and 6."""
    pic = out / "pictures"
    pic.mkdir(parents=True, exist_ok=True)
    written = []
    krows = tables.read_table(str(kitti_shards)).to_pylist()
    frames = sorted({r["frame"] for r in krows})
    by_frame = {f: [r for r in krows if r["frame"] == f] for f in frames}
    busiest = sorted(frames, key=lambda f: (-len(by_frame[f]), f))[:3]
    strips = [plots.draw_boxes(_rgb(kitti_src / "training/image_2" / f"{f}.png"), [r["front_box_px"] for r in by_frame[f]],
                               [r["class"] for r in by_frame[f]]) for f in busiest]
    _save(pic / "kitti_frames_2d_boxes.png", np.concatenate(strips, axis=0))
    written.append(pic / "kitti_frames_2d_boxes.png")

    fig = plots.frame_and_bev(_rgb(kitti_src / "training/image_2" / f"{busiest[0]}.png"), by_frame[busiest[0]], title=f"KITTI-format frame {busiest[0]}")
    fig.savefig(pic / "kitti_frame_and_bev.png", dpi=100)
    written.append(pic / "kitti_frame_and_bev.png")

    srows = tables.read_table(str(sav_shards)).to_pylist()
    sframe = max(sorted({r["frame"] for r in srows}), key=lambda f: sum(r["frame"] == f for r in srows))
    rows = [r for r in srows if r["frame"] == sframe]
    bev = _rgb(sav_src / (sframe.rsplit(".", 1)[0] + "_b.jpg"))  # the generator's naming: NNNNNN_b.jpg
    h, w = bev.shape[:2]
    boxes = [[(u + 1) / 2 * w, (v + 1) / 2 * h, (u2 + 1) / 2 * w, (v2 + 1) / 2 * h] for u, v, u2, v2 in (r["top_box"] for r in rows)]
    bev_drawn = plots.draw_boxes(bev, boxes, [str(r["object_index"]) for r in rows])
    front = plots.draw_boxes(_rgb(sav_src / sframe), [r["front_box_px"] for r in rows], [str(r["object_index"]) for r in rows])
    _save(pic / "sav_front_and_birdseye.png", np.concatenate([front, bev_drawn], axis=1))
    written.append(pic / "sav_front_and_birdseye.png")

    crops, caps = [], []
    for url, n in ((kitti_shards, 24), (sav_shards, 16)):
        for i, item in enumerate(open_dataset(str(url), shuffle=True, seed=0, buffer_size=64, images=("front",))):
            if i >= n:
                break
            crops.append(item["front"])
            caps.append(item["json"]["class"])
    _save(pic / "crops_contact_sheet.png", plots.contact_sheet(crops, cols=8, captions=caps))
    written.append(pic / "crops_contact_sheet.png")

    plots.histograms(krows).savefig(pic / "kitti_histograms.png", dpi=90)
    written.append(pic / "kitti_histograms.png")
    return written


def run(out: Path, kitti_frames: int = 80, sav_frames: int = 40, workers: int = 2, seed: int = 0, echo=print) -> dict:
    out = Path(out)
    ks, ss = out / "synth_kitti", out / "synth_sav"
    echo(f"synthesizing {kitti_frames} KITTI-format frames and {sav_frames} SAV-format pairs ...")
    write_kitti(ks, kitti_frames, seed, workers=workers)
    write_sav(ss, sav_frames, seed + 1, workers=workers)
    summary = {}
    for name, fn, src, kw in (("kitti", convert_kitti, ks, {"splits": ["train", "val"]}), ("sav", convert_sav, ss, {})):
        m = fn(src, out / f"shards_{name}", Options(name), workers=workers, progress=False, **kw)
        summary[name] = {"samples": m["samples"], "shards": len(m["shards"]), "splits": {k: v["samples"] for k, v in m["splits"].items()},
                         "rejected": m["rejected"], "out_of_range": m["out_of_range"]["samples"]}
        echo(f"{name:5}: {m['samples']:5d} samples in {len(m['shards'])} shards "
             f"({', '.join(f'{k} {v}' for k, v in summary[name]['splits'].items())}), "
             f"rejected {m['rejected']}, out of range {m['out_of_range']['samples']}")
    pics = pictures(out, ks, out / "shards_kitti", ss, out / "shards_sav")
    echo("pictures:")
    for p in pics:
        echo(f"  {p}")
    (out / "summary.json").write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n")
    return summary
