"""The main job on the embedded synthetic default: synthesize, convert, summarise, draw.

``monobev-data demo --out demo_out`` (and ``make demo``) needs no data on the machine:
it renders a small KITTI-format set and a small SAV-format set, converts both into
shards, prints a summary and writes pictures into ``OUT/pictures``.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import typer

from ..storage.files import atomic_write, pretty_json
from .common import fail, lazy
from .viz import kitti_dontcare, read_predictions

np = lazy("numpy")
pq = lazy("pyarrow.parquet")
C = lazy("..convert", __package__)
tables = lazy("..format.tables", __package__)
versions = lazy("..format.versions", __package__)
stores = lazy("..storage.store", __package__)
writers = lazy("..synth.writers", __package__)
top_view = lazy("..eval.top_view", __package__)
kitti = lazy("..sources.kitti", __package__)
images = lazy("..sources.images", __package__)
frames = lazy("..viz.frames", __package__)
plots = lazy("..viz.plots", __package__)
frame_rows = lazy("..convert.frame_rows", __package__)  # pictures(): the SAV bird's-eye frame, as `show` finds it


def _rgb(path: Path) -> np.ndarray:
    return images.decode_rgb(path.read_bytes(), str(path))


def pictures(out: Path, kitti_src: Path, kitti_shards: Path, sav_src: Path, sav_shards: Path) -> list[Path]:
    """Frames with 2D boxes, a frame beside its bird's-eye map (KITTI grid, SAV real frame),
    a contact sheet, Fig. 4 per class for both sets. The frame/bird's-eye figures are
    `show`'s (``frames.frame_and_bev``), drawn from the same source frames; every picture
    is titled with its dataset and frame, KITTI's DontCare regions hatched."""
    pic = out / "pictures"
    pic.mkdir(parents=True, exist_ok=True)
    written = []
    krows = tables.read_table(str(kitti_shards)).to_pylist()
    names = sorted({r["frame"] for r in krows})
    by_frame = {f: sorted((r for r in krows if r["frame"] == f), key=lambda r: r["object_index"]) for f in names}
    busiest = sorted(names, key=lambda f: (-len(by_frame[f]), f))[:3]
    panels = [(_rgb(kitti_src / kitti.frame_names(f)["image"]), by_frame[f], kitti_dontcare(str(kitti_src), f),
               frames.dataset_title(by_frame[f], f)) for f in busiest]
    fig = frames.frames_with_boxes(panels, title=f"KITTI-format demo set: the {len(busiest)} frames with the most objects")
    fig.savefig(pic / "kitti_frames_2d_boxes.png")
    written.append(pic / "kitti_frames_2d_boxes.png")

    img, rows, dontcare, _ = panels[0]
    frames.frame_and_bev(img, rows, dontcare=dontcare).savefig(pic / "kitti_frame_and_bev.png")
    written.append(pic / "kitti_frame_and_bev.png")

    srows = tables.read_table(str(sav_shards)).to_pylist()
    sframe = max(sorted({r["frame"] for r in srows}), key=lambda f: sum(r["frame"] == f for r in srows))
    rows = sorted((r for r in srows if r["frame"] == sframe), key=lambda r: r["object_index"])
    sf = frame_rows.frame_rows_from_source(str(sav_src), sframe, rows[0]["source"])  # the bird's-eye frame its annotation line names
    fig = frames.frame_and_bev(images.decode_rgb(sf.image, sframe), rows, birdseye=images.decode_rgb(sf.birdseye, sf.birdseye_path))
    fig.savefig(pic / "sav_front_and_birdseye.png")
    written.append(pic / "sav_front_and_birdseye.png")

    from ..format.stream import open_dataset  # torch

    groups = []
    for name, url, n in (("KITTI-format demo set", kitti_shards, 24), ("SAV-format demo set", sav_shards, 16)):
        crops, caps = [], []
        for i, item in enumerate(open_dataset(str(url), shuffle=True, seed=0, buffer_size=64, images=("front",))):
            if i >= n:
                break
            j = item["json"]
            crops.append(item["front"])
            caps.append(f"{j['class']}\n{Path(j['frame']).stem} #{j['object_index']}")
        groups.append((f"{name} ({url.name}), shuffled", crops, caps))
    fig = plots.contact_sheet(groups, cols=8, title="Front crops as stored (224 px, shown at 112): class, frame #object index")
    fig.savefig(pic / "crops_contact_sheet.png")
    written.append(pic / "crops_contact_sheet.png")

    for name, rs in (("kitti", krows), ("sav", srows)):
        plots.histograms(rs, title=f"{name.upper()}-format demo set, per class").savefig(pic / f"{name}_histograms.png")
        written.append(pic / f"{name}_histograms.png")
    return written


DEMO_IMAGE_SIZE = 64  # BR-1's input side in the demo: small enough to pretrain on 2 CPU cores in a minute
DEMO_HEAD_WIDTH = 256  # BR-4 hidden width: the default 1024 makes every checkpoint twice the size
DEMO_SAV_SIZE = (960, 540)  # SAV-format frames at half SAV's size (bench-learn's): a quarter of the bytes
KEEP = ("final", "all")  # checkpoints the demo leaves: kitti_stage2/best.pt only, or every run's best.pt


def train_and_evaluate(out: Path, epochs: int, echo=print, backbone_epochs: int = 4, keep: str = "final") -> dict:
    """The bench-learn path at a tiny size: pretrain BR-1 on the demo's training crops (both
    formats), then the paper's stages on top of it with the trainer's defaults (the learn
    recipe) but a narrower BR-4 and ``epochs`` per stage, then `eval` on the held-out frames.

    Stage 1 on SAV (held-out SAV frames give the top-view hit rate), stage 1 and stage 2
    on KITTI train (its val split gives the KITTI metrics and the stage-2 errors). Every run
    keeps only its product (``keep_checkpoints=1``: no resume state) and prints its first and
    last epoch; ``keep="final"`` then removes what the later runs embed (BR-1 is in every
    stage checkpoint, KITTI stage 1's BR-1..BR-3 in stage 2's) and the SAV stage 1, leaving
    ``runs/kitti_stage2/best.pt``.
    """
    from monobev_data.train.evaluate import evaluate_run  # torch: loaded only when the demo trains
    from monobev_data.train.model import ModelConfig
    from monobev_data.train.trainer import TrainConfig, train

    if keep not in KEEP:
        raise ValueError(f"keep must be one of {', '.join(KEEP)}, got {keep!r}")
    runs, pic = out / "runs", out / "pictures"
    results = {}

    def batch(data: str, split: str | None) -> int:
        m = versions.read_version(stores.Store(data))
        return max(1, min(16, m["splits"][split]["samples"] if split else m["samples"]))

    # each run keeps only its product and saves once, at its end (save_epochs below); no step
    # progress: the trainer still prints its first and last epoch
    quiet_runs = dict(keep_checkpoints=1, progress=False)
    echo(f"stage 0 (KITTI+SAV): pretraining BR-1 (resnet18, {DEMO_IMAGE_SIZE} px, {backbone_epochs} epochs) on the training crops ...")
    train(TrainConfig(stage=0, data=[str(out / "shards_kitti"), str(out / "shards_sav")], split="train",
                      out=str(runs / "backbone"), epochs=backbone_epochs, image_size=DEMO_IMAGE_SIZE, batch_size=16,
                      log_epochs=backbone_epochs, save_epochs=backbone_epochs, **quiet_runs))
    weights = str(runs / "backbone" / "backbone.pt")
    heads = ModelConfig(target_hidden=DEMO_HEAD_WIDTH)  # BR-3's size is the recipe's
    jobs = [
        ("sav_stage1", "stage 1 (SAV)", dict(stage=1, data=[str(out / "shards_sav")], backbone_weights=weights,
                                             image_size=DEMO_IMAGE_SIZE, val_data=[str(out / "shards_sav_val")], model=heads)),
        ("kitti_stage1", "stage 1 (KITTI)", dict(stage=1, data=[str(out / "shards_kitti")], split="train", backbone_weights=weights,
                                                 image_size=DEMO_IMAGE_SIZE, val_data=[str(out / "shards_kitti")], val_split="val",
                                                 model=heads)),
        ("kitti_stage2", "stage 2 (KITTI)", dict(stage=2, init=str(runs / "kitti_stage1" / "best.pt"), data=[str(out / "shards_kitti")],
                                                 split="train", val_data=[str(out / "shards_kitti")], val_split="val", model=heads)),
    ]
    for name, label, kw in jobs:
        echo(f"{label}: training {name} ({epochs} epochs) ...")
        train(TrainConfig(out=str(runs / name), epochs=epochs, batch_size=batch(kw["data"][0], kw.get("split")),
                          log_epochs=epochs, save_epochs=epochs, **quiet_runs, **kw))
        atomic_write(pic / f"loss_{name}.png", (runs / name / "loss.png").read_bytes())
    atomic_write(pic / "loss_backbone.png", (runs / "backbone" / "loss.png").read_bytes())
    for name, ck, data, split in (("sav", "sav_stage1", out / "shards_sav_val", None), ("kitti", "kitti_stage2", out / "shards_kitti", "val")):
        res = evaluate_run(runs / ck / "best.pt", [str(data)], out / "eval" / name, split=split, progress=False)
        atomic_write(out / "eval" / name / "results.json", pretty_json(res))
        atomic_write(out / "eval" / name / "results.md", top_view.markdown(res).encode())
        results[name] = res
        echo(f"\nevaluation, {name} held-out ({ck}):")
        short = [r for r in res["rows"] if (r["metric"] == "top" and r["class"] == "all" and r["difficulty"] in ("all", "moderate")
                                            and r["iou"] == 0.5)
                 or (r["metric"] in ("bev", "3d") and r["class"] == "Car" and r["iou"] == 0.5)
                 or (r["metric"] == "aos" and r["class"] == "Car" and r["iou"] == 0.7)]
        echo(top_view.markdown({**res, "rows": short}) + f"(all rows: {out / 'eval' / name / 'results.md'})")
    if keep == "final":
        for p in (runs / "backbone" / "backbone.pt", runs / "kitti_stage1" / "best.pt", runs / "sav_stage1" / "best.pt"):
            p.unlink(missing_ok=True)
    return results


def show_predictions(out: Path, kitti_src: Path) -> Path:
    """A KITTI val frame beside its bird's-eye map: ground truth red, stage-2 predictions blue
    (top box and 3D footprint), each tagged with the ground truth's object index."""
    keys = set(pq.read_table(out / "eval/kitti/predictions.parquet", columns=["key"]).column("key").to_pylist())
    rows = [r for r in tables.read_table(str(out / "shards_kitti"), "val").to_pylist() if r["key"] in keys]
    frame = max(sorted({r["frame"] for r in rows}), key=lambda f: sum(r["frame"] == f for r in rows))
    mine = sorted((r for r in rows if r["frame"] == frame), key=lambda r: r["object_index"])
    preds = read_predictions(out / "eval/kitti/predictions.parquet", {r["key"] for r in mine})
    fig = frames.frame_and_bev(_rgb(kitti_src / kitti.frame_names(frame)["image"]), mine, preds, dontcare=kitti_dontcare(str(kitti_src), frame),
                               title=f"{frames.dataset_title(mine, frame)} (val split): stage-2 predictions")
    path = out / "pictures" / "kitti_val_predictions_bev.png"
    fig.savefig(path)
    return path


def run(out: Path, kitti_frames: int = 80, sav_frames: int = 60, workers: int = 2, seed: int = 0, epochs: int = 60,
        train: bool = True, echo=print, backbone_epochs: int = 4, keep: str = "final") -> dict:
    t0 = time.time()
    out = Path(out)
    ks, ss, sv = out / "synth_kitti", out / "synth_sav", out / "synth_sav_val"
    echo(f"synthesizing {kitti_frames} KITTI-format frames and {sav_frames} (+{max(1, sav_frames // 4)} held-out) SAV-format pairs ...")
    writers.write_kitti(ks, kitti_frames, seed, workers=workers)
    writers.write_sav(ss, sav_frames, seed + 1, size=DEMO_SAV_SIZE, workers=workers)
    writers.write_sav(sv, max(1, sav_frames // 4), seed + 2, size=DEMO_SAV_SIZE, workers=workers)
    summary = {}
    for name, fn, src, kw in (("kitti", C.convert_kitti, ks, {"splits": ["train", "val"]}), ("sav", C.convert_sav, ss, {}),
                              ("sav_val", C.convert_sav, sv, {"split": "val"})):
        m = fn(src, out / f"shards_{name}", C.Options(name.split("_")[0]), workers=workers, progress=False, **kw).manifest
        summary[name] = {"samples": m["samples"], "shards": len(m["shards"]), "splits": {k: v["samples"] for k, v in m["splits"].items()},
                         "rejected": m["rejected"], "out_of_range": m["out_of_range"]["samples"]}
        echo(f"{name:5}: {m['samples']:5d} samples in {len(m['shards'])} shards "
             f"({', '.join(f'{k} {v}' for k, v in summary[name]['splits'].items())}), "
             f"rejected {m['rejected']['objects']} objects and {m['rejected']['files']} files, "
             f"out of range {m['out_of_range']['samples']}")
    pics = pictures(out, ks, out / "shards_kitti", ss, out / "shards_sav")
    if train:
        ev = train_and_evaluate(out, epochs, echo, backbone_epochs=backbone_epochs, keep=keep)
        summary["eval"] = {k: [r for r in v["rows"] if r["metric"] == "top" and r["class"] == "all"] for k, v in ev.items()}
        summary["stage2_errors"] = ev["kitti"].get("errors")
        pics += sorted((out / "pictures").glob("loss_*.png"))
        pics.append(show_predictions(out, ks))
    echo(f"pictures: {', '.join(p.name for p in pics)}")
    summary["seconds"] = round(time.time() - t0, 1)
    atomic_write(out / "summary.json", pretty_json(summary))
    echo(f"done in {summary['seconds']:.0f} s, pictures in {out / 'pictures'}")
    return summary


def demo_cmd(
    out: Annotated[Path, typer.Option(file_okay=False, help="Folder for the synthetic sets, shards and pictures.")] = Path("demo_out"),
    kitti_frames: Annotated[int, typer.Option(min=2, help="Synthetic KITTI-format frames.")] = 80,
    sav_frames: Annotated[int, typer.Option(min=1, help="Synthetic SAV-format frame pairs (and a quarter as many held out).")] = 60,
    workers: Annotated[int, typer.Option(min=1, help="Worker processes.")] = 2,
    epochs: Annotated[int, typer.Option(min=1, help="Epochs of each training stage.")] = 60,
    train: Annotated[bool, typer.Option(help="Also train both stages briefly and evaluate.")] = True,
    keep_checkpoints: Annotated[str, typer.Option("--keep-checkpoints", help="final: only runs/kitti_stage2/best.pt (the demo's model, weights only); all: every run's best.pt and backbone.pt.")] = "final",
):
    """The main job on the embedded synthetic default: synthesize, convert, summarise, draw."""
    with fail():
        if keep_checkpoints not in KEEP:
            raise ValueError(f"--keep-checkpoints {keep_checkpoints!r}: one of {', '.join(KEEP)}")
        run(out, kitti_frames, sav_frames, workers, epochs=epochs, train=train, echo=typer.echo, keep=keep_checkpoints)
