"""Does the paper's model learn from pixels here? ``make bench-learn``: one run, one table.

Synthesizes separate training and held-out sets in both formats (seeds never shared),
converts them, pretrains BR-1 (``train backbone``) on the training crops of both, then runs
the paper's stages on top of it with every option at its default but data and output:
stage 1 on SAV-format crops (held-out top-view hit rate), stage 1 then stage 2 on
KITTI-format crops (held-out yaw error, AOS, depth error, bev AP). Ablation rows in the
same run: random BR-1, BR-3's other input (``br3``: the paper's ``feat+enc``; learn's is ``enc``,
the front box alone), BR-3 at the paper's size (``br3_size``: 8 layers 1024 wide for 60 epochs;
learn's is 4 x 256 for 200; asked for, not in the default list), BR-4 regressing the other yaw
reading (alpha: the default is the paper's rotation_y), the depth term off,
the paper's recipe (on cached features: the paper streams images through BR-1 every step,
which a CPU cannot afford; a frozen BR-1 makes them the same computation without
augmentation), and the paper's transfer (``sav_pretrain``: the SAV stage 1 fine-tuned on
KITTI with ``train stage1 --init`` for as many KITTI epochs as the main row's KITTI stage 1,
then stage 2; the main row is KITTI alone). Where a Car's position comes from (issue 31.3):
``position_<p>`` rows evaluate the main row's stage 2 at another ``--position`` than its
recipe's (br4: BR-4's X, Y, Z; fit2d: the 3D box fitted to the 2D box; br3, learn's: the
centre of BR-3's top box), without training; ``depth_<form>`` rows train stage 2 anew with
BR-4's Z in another ``depth_form`` (log, box_height), evaluated at br4 (the only position
that reads BR-4's Z for every object). Each KITTI row also has bev AP and the depth error by
distance band (0-20, 20-40, 40+ m). ``--seeds 0,1,2`` repeats the main row's KITTI stages
(and the transfer's) per training seed (BR-1 and the SAV stage 1 shared) and prints the
spread. Writes ``OUT/learn.json``.

Default size: about 30 minutes on a 2-core CPU with nothing else running (2026-12-24: every
row but BR-1's pretraining 1,160 s, the paper row 342 s more; BR-1 313 s when it was trained;
docs/training-results.md). A GPU run would use ``--kitti-frames 3000
--sav-frames 3000 --image-size 224 --backbone-epochs 30 --backbone resnet50`` (hours on
CPU). ``--smoke`` is the tiny size the tests run.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import print_table, spread  # noqa: E402

GOALS = {"sav_top_hit_0.5": (">=", 0.90), "sav_top_hit_0.75": (">=", 0.75), "yaw_median_deg": ("<=", 10.0),
         "aos_r40_moderate": (">=", 95.0), "depth_median_m": ("<=", 1.0), "bev_ap_0.5_r40_moderate": (">=", 40.0)}
METRICS = list(GOALS)
KITTI_METRICS = [m for m in METRICS if not m.startswith("sav_")]  # what the seeds repeat
# no goal: the SAV top boxes at 0.9 (the paper's third IoU); what SAV pretraining changes in
# KITTI's top boxes (moderate, every class)
EXTRA = ["sav_top_hit_0.9", "kitti_top_hit_0.5", "kitti_top_hit_0.75"]
# no goal: Car bev AP@0.5 (R40, moderate) and depth error median by true depth (train/evaluate.py)
BANDS = ("0-20", "20-40", "40+")
# stage-1 epochs of the rows with the paper's 1024 x 8 BR-3 (paper_recipe, br3_size): learn's
# count before its 256 x 4 BR-3 took 200; 200 of the wide one would add about 14 minutes
WIDE_BR3_EPOCHS = 60
BAND_METRICS = [f"{m}_{b}" for b in BANDS for m in ("bev_ap", "depth_m")]


def met(name: str, value) -> str:
    if value is None:
        return "-"
    op, goal = GOALS[name]
    return "met" if (value >= goal if op == ">=" else value <= goal) else "not met"


def finished(run_dir: Path, cfg) -> bool:
    """True if RUN_DIR holds a completed run of the same config (its last epoch logged)."""
    try:
        saved = json.loads((run_dir / "config.json").read_text())
        last = json.loads((run_dir / "metrics.jsonl").read_text().splitlines()[-1])
    except (OSError, ValueError, IndexError):
        return False
    from dataclasses import asdict

    from monobev_data.train.config import BR3_KEYS
    from monobev_data.train.model import ModelConfig

    want = json.loads(json.dumps(asdict(cfg)))
    keys = ["stage", "data", "split", "epochs", "recipe", "init", "optimizer", "dropout", "cache_features", "batch_size",
            "seed"]
    # BR-3's architecture is stage 1's alone (stage 2 takes it from --init, stage 0 has no BR-3); the
    # backbone, its weights and image size stage 2 takes from --init too
    model_keys = ["yaw", "depth_loss_weight", "depth_form"] + (list(BR3_KEYS) if cfg.stage == 1 else [])
    keys += ["backbone_weights", "image_size", "backbone"] if cfg.stage < 2 else []
    default = asdict(ModelConfig())  # what a run saved before an option existed trained with
    same = all(saved.get(k) == want[k] for k in keys) and all(
        saved["model"].get(k, default[k]) == want["model"][k] for k in model_keys)
    best = run_dir / "best.pt"
    if not (same and last["epoch"] == cfg.epochs - 1 and best.exists()):
        return False
    # a run started from a checkpoint trained again since (a changed default retrains a stage 1
    # under the same name) is stale though its config reads the same
    return not cfg.init or os.path.getmtime(cfg.init) <= os.path.getmtime(best)


def kitti_metrics(res: dict, pred_dir: Path, val_shards: list[str]) -> dict:
    """The goals' KITTI numbers for class Car: AOS and bev AP (R40, moderate) from the eval rows,
    median yaw and depth errors over the held-out Car objects."""
    import numpy as np
    import pyarrow.parquet as pq

    from monobev_data.pipeline.format import tables
    from monobev_data.pipeline.geometry.targets import wrap_angle

    def row(metric, iou):
        for r in res["rows"]:
            if r["metric"] == metric and r["class"] == "Car" and r["difficulty"] == "moderate" and (iou is None or r["iou"] == iou):
                return r["ap_r40"]
        return None
    gt = {r["key"]: r for u in val_shards for r in tables.read_table(u).to_pylist()}
    cars = [(p, gt[p["key"]]) for p in pq.read_table(pred_dir / "predictions.parquet").to_pylist() if p["class"] == "Car"]
    yaw = [abs(wrap_angle(p["pred_rotation_y"] - g["rotation_y"])) for p, g in cars]
    depth = [abs(p["pred_location"][2] - g["location"][2]) for p, g in cars]
    out = {"yaw_median_deg": float(np.degrees(np.median(yaw))) if cars else None, "aos_r40_moderate": row("aos", None),
           "depth_median_m": float(np.median(depth)) if cars else None, "bev_ap_0.5_r40_moderate": row("bev", 0.5),
           "cars": len(cars)}
    for band in res.get("bands", []):
        car = [r["ap_r40"] for r in band["rows"] if r["metric"] == "bev" and r["class"] == "Car"
               and r["difficulty"] == "moderate" and r["iou"] == 0.5]
        err = band["errors"].get("Car", {}).get("depth_m", {})
        out[f"bev_ap_{band['band']}"], out[f"depth_m_{band['band']}"] = (car[0] if car else None), err.get("median")
        out[f"cars_{band['band']}"] = err.get("n", 0)
    return out


def top_hit(res: dict, iou: float, difficulty: str = "all"):
    """The top-view hit rate at ``iou`` over every class (KITTI: of a difficulty, cumulative)."""
    hit = [r["hit_rate"] for r in res["rows"] if r["metric"] == "top" and r["class"] == "all"
           and r["difficulty"] == difficulty and r["iou"] == iou]
    return hit[0] if hit else None


def sav_metrics(res: dict) -> dict:
    return {f"sav_top_hit_{iou:g}": top_hit(res, iou) for iou in (0.5, 0.75, 0.9)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="bench_out/learn")
    ap.add_argument("--json", default="bench_out/learn.json")
    ap.add_argument("--kitti-frames", type=int, default=500, help="KITTI-format training frames (held out: a quarter)")
    ap.add_argument("--sav-frames", type=int, default=400, help="SAV-format training pairs (held out: a quarter)")
    ap.add_argument("--sav-size", default="960x540")
    ap.add_argument("--image-size", type=int, default=64, help="BR-1 input side (px)")
    ap.add_argument("--backbone", default="resnet18")
    ap.add_argument("--backbone-epochs", type=int, default=10)
    ap.add_argument("--stage1-epochs", type=int, default=None, help="default: the recipe's")
    ap.add_argument("--stage2-epochs", type=int, default=None, help="default: the recipe's")
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--ablations", default="random,br3,yaw,no_depth,paper,transfer,position_fit2d,position_br3,"
                    "position_br4,depth_log,depth_box_height,depth_linear",
                    help="comma list of random, br3, br3_size, yaw, no_depth, paper, transfer, position_{br4,fit2d,br3}, "
                    "depth_{linear,log,box_height} (the default's position_ and depth_ rows are the main row; br3_size, "
                    "the paper's BR-3 size for 60 epochs, is not in the default list; '' for none)")
    ap.add_argument("--seeds", default="0", help="comma list of training seeds of the main row's KITTI stages (and of "
                    "its position_ and transfer rows): every seed after the first adds a row main_seedN (and "
                    "position_X_seedN, sav_pretrain_seedN) "
                    "and the JSON's seeds the spread")
    ap.add_argument("--smoke", action="store_true", help="tiny sizes, for the tests")
    a = ap.parse_args(argv)
    if a.smoke:
        a.kitti_frames, a.sav_frames, a.sav_size, a.image_size = 12, 10, "480x270", 32
        a.backbone_epochs, a.stage1_epochs, a.stage2_epochs, a.batch_size = 1, 2, 2, 8

    from monobev_data.pipeline.convert import Options, convert_kitti, convert_sav
    from monobev_data.pipeline.synth.writers import write_kitti, write_sav
    from monobev_data.train.evaluate import evaluate_run
    from monobev_data.train.options import read_recipe
    from monobev_data.train.trainer import TrainConfig, train

    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.time()
    times: dict[str, float] = {}
    size = tuple(int(v) for v in a.sav_size.lower().split("x"))
    held = lambda n: max(2, n // 4)  # noqa: E731
    # seeds never shared between a training set and its held-out set
    sets = {"kitti": ("kitti", a.kitti_frames, 101), "kitti_val": ("kitti", held(a.kitti_frames), 202),
            "sav": ("sav", a.sav_frames, 303), "sav_val": ("sav", held(a.sav_frames), 404)}
    t = time.time()
    shards = {}
    for name, (fmt, n, seed) in sets.items():
        src, dst = out / f"src_{name}", out / f"shards_{name}"
        if not (dst / "manifest.json").exists():
            if fmt == "kitti":
                write_kitti(src, n, seed, workers=a.workers)
                convert_kitti(src, dst, Options("kitti"), workers=a.workers, progress=False)
            else:
                write_sav(src, n, seed, size=size, workers=a.workers)
                convert_sav(src, dst, Options("sav"), workers=a.workers, progress=False)
        shards[name] = [str(dst)]
    times["data_s"] = round(time.time() - t, 1)

    def run(name: str, **kw) -> Path:
        t = time.time()
        rd = out / "runs" / name
        cfg = TrainConfig(out=str(rd), **{"workers": 0, "batch_size": a.batch_size, **kw})
        if finished(rd, cfg):  # a rerun of the benchmark re-scores finished runs, never retrains them
            print(f"[{time.time() - t_start:6.0f}s] {name}: finished before, kept", flush=True)
            return rd
        print(f"[{time.time() - t_start:6.0f}s] training {name} ...", flush=True)
        train(cfg)
        times[f"{name}_s"] = round(time.time() - t, 1)
        return rd

    t = time.time()
    bb = run("backbone", stage=0, data=shards["kitti"] + shards["sav"], backbone=a.backbone, image_size=a.image_size,
             epochs=a.backbone_epochs, workers=a.workers)
    weights = str(bb / "backbone.pt")
    common = dict(image_size=a.image_size)

    def variant(label: str, weights: str | None, stage1: dict, stage2: dict, reuse_kitti_s1: Path | None = None,
                sav: bool = True, kitti: bool = True, kitti_init: Path | None = None,
                reuse_kitti_s2: Path | None = None, position: str | None = None) -> dict:
        base = dict(common, backbone=a.backbone, backbone_weights=weights)
        stage1, stage2 = {"epochs": a.stage1_epochs, **stage1}, {"epochs": a.stage2_epochs, **stage2}
        row = {"run": label}
        if sav:
            s1 = run(f"{label}-sav-s1", stage=1, data=shards["sav"], **base, **stage1)
            row.update(sav_metrics(evaluate_run(s1 / "best.pt", shards["sav_val"], out / "eval" / f"{label}-sav")))
        if not kitti:
            return row
        init = {"init": str(kitti_init / "best.pt")} if kitti_init else {}  # fine-tune: BR-1 and the heads from it
        k1 = reuse_kitti_s1 or run(f"{label}-kitti-s1", stage=1, data=shards["kitti"], **base, **stage1, **init)
        k2 = reuse_kitti_s2 or run(f"{label}-kitti-s2", stage=2, init=str(k1 / "best.pt"), data=shards["kitti"], **stage2)
        ev = out / "eval" / f"{label}-kitti"
        # the position the run's recipe saves (a stage 2 kept from before position was a recipe key has none)
        position = position or read_recipe(stage2.get("recipe", "learn"), TrainConfig)[2]["position"]
        res = evaluate_run(k2 / "best.pt", shards["kitti_val"], ev, position=position)
        row.update(kitti_metrics(res, ev, shards["kitti_val"]))
        row.update({f"kitti_top_hit_{iou:g}": top_hit(res, iou, "moderate") for iou in (0.5, 0.75)})
        row["_kitti_s1"], row["_kitti_s2"] = str(k1), str(k2)
        return row

    from monobev_data.train.model import DEPTH_FORMS, POSITIONS, ModelConfig

    abl = [x for x in a.ablations.split(",") if x]
    rows = [variant("main", weights, {}, {})]
    main_k1, main_k2 = Path(rows[0]["_kitti_s1"]), Path(rows[0]["_kitti_s2"])
    if "transfer" in abl:
        # the paper's path: the main row's SAV stage 1 fine-tuned on KITTI for as many KITTI epochs as
        # the main row's KITTI stage 1 (which starts from BR-1 alone), then the same stage 2
        rows.append(variant("sav_pretrain", weights, {}, {}, sav=False, kitti_init=out / "runs" / "main-sav-s1"))
    # learn's BR-3 input; with enc BR-3 never reads BR-1, so a SAV stage 1 on a random BR-1
    # would give the main row's top boxes again: not trained, not compared
    learn = read_recipe("learn", TrainConfig)  # {stage: its values}
    br3_reads_br1 = learn[1]["br3_input"] != "enc"
    if "random" in abl:
        rows.append(variant("random_BR1", None, {}, {}, sav=br3_reads_br1))
    if "br3" in abl:
        # BR-3's other input than learn's: both formats' top boxes, and KITTI's bev AP (position br3)
        other = "enc" if br3_reads_br1 else "feat+enc"
        rows.append(variant(f"br3_{other}", weights, {"br3_input": other}, {}))
    if "br3_size" in abl:
        # the paper's BR-3 (8 layers, 1024 wide here) in learn's stage 1 as it was before 256 x 4 for 200
        paper = read_recipe("paper", TrainConfig)[1]
        rows.append(variant(f"br3_{paper['top_hidden']}x{paper['top_layers']}", weights,
                            {"top_hidden": paper["top_hidden"], "top_layers": paper["top_layers"],
                             "epochs": a.stage1_epochs or WIDE_BR3_EPOCHS}, {}))
    if "yaw" in abl:  # the other reading of BR-4's sin/cos than the default
        other = "alpha" if ModelConfig().yaw == "rotation_y" else "rotation_y"
        rows.append(variant(f"yaw_{other}", weights, {}, {"model": ModelConfig(yaw=other)}, reuse_kitti_s1=main_k1, sav=False))
    if "no_depth" in abl:
        rows.append(variant("depth_term_off", weights, {}, {"model": ModelConfig(depth_loss_weight=0.0)}, reuse_kitti_s1=main_k1, sav=False))
    if "paper" in abl:
        # the paper's recipe at short epoch counts (its 400 + 120 epochs would take this run's whole
        # budget; the lr step at epoch 100 then never comes): stage 1 as br3_size's, stage 2 learn's
        paper = {"recipe": "paper", "cache_features": True}
        rows.append(variant("paper_recipe", weights, {**paper, "epochs": a.stage1_epochs or WIDE_BR3_EPOCHS},
                            {**paper, "epochs": a.stage2_epochs or learn[2]["epochs"]}))
    # issue 31, item 3: where depth comes from. position_*: the main row's stage 2 evaluated with
    # another location (fit2d: the one that fits its 3D box to the 2D box; br3: the centre of
    # BR-3's top box), no training; depth_*: stage 2 trained anew on the main row's stage 1 with
    # BR-4's Z in another form (log, box_height: scale-aware; linear: Eq. 1's)
    default_position = learn[2]["position"]
    positions = [p for p in POSITIONS if f"position_{p}" in abl and p != default_position]
    for pos in positions:
        rows.append(variant(f"position_{pos}", weights, {}, {}, reuse_kitti_s1=main_k1, reuse_kitti_s2=main_k2,
                            sav=False, position=pos))
    seeds = [int(v) for v in a.seeds.split(",") if v.strip()]
    for seed in seeds[1:]:  # the main row's KITTI stages again (BR-1 and the data are shared), seeded anew
        r = variant(f"main_seed{seed}", weights, {"seed": seed}, {"seed": seed}, sav=False)
        rows.append(r)
        if "transfer" in abl:  # and the transfer's, from the same SAV stage 1 (shared like BR-1)
            rows.append(variant(f"sav_pretrain_seed{seed}", weights, {"seed": seed}, {"seed": seed}, sav=False,
                                kitti_init=out / "runs" / "main-sav-s1"))
        for pos in positions:
            rows.append(variant(f"position_{pos}_seed{seed}", weights, {}, {}, reuse_kitti_s1=Path(r["_kitti_s1"]),
                                reuse_kitti_s2=Path(r["_kitti_s2"]), sav=False, position=pos))
    for form in DEPTH_FORMS:
        if f"depth_{form}" in abl and form != ModelConfig().depth_form:  # the default's row is the main one
            # at BR-4's position: the depth form changes BR-4's Z, which only br4 reads for every object
            rows.append(variant(f"depth_{form}", weights, {}, {"model": ModelConfig(depth_form=form)},
                                reuse_kitti_s1=main_k1, sav=False, position="br4"))
    for r in rows:
        r.pop("_kitti_s1", None)
        r.pop("_kitti_s2", None)
        for m in METRICS + EXTRA + BAND_METRICS:
            r.setdefault(m, None)

    main_row = rows[0]
    goals = [{"metric": m, "goal": f"{GOALS[m][0]} {GOALS[m][1]:g}", "value": main_row.get(m), "status": met(m, main_row.get(m))}
             for m in METRICS]
    rnd = next((r for r in rows if r["run"] == "random_BR1"), None)
    if rnd is not None:
        # with enc BR-3's top box does not depend on BR-1, nor then (position br3) a car's depth
        compared = METRICS if br3_reads_br1 else [m for m in KITTI_METRICS if not (
            m == "depth_median_m" and learn[2]["position"] == "br3")]
        better = [(main_row[m] is not None and rnd[m] is not None and
                   (main_row[m] > rnd[m] if GOALS[m][0] == ">=" else main_row[m] < rnd[m])) for m in compared]
        goals.append({"metric": "pretrained beats random on every metric" + (
                          "" if br3_reads_br1 else f" BR-1 reaches ({', '.join(compared)})"),
                      "goal": "yes", "value": all(better),
                      "status": "met" if all(better) else "not met"})
    by_seed = {}  # row -> metric -> its values over the seeds
    for base in ["main"] + ["sav_pretrain"] * ("transfer" in abl) + [f"position_{p}" for p in positions]:
        group = [r for r in rows if r["run"] == base or r["run"] in {f"{base}_seed{s}" for s in seeds[1:]}]
        by_seed[base] = {m: [r[m] for r in group if r.get(m) is not None] for m in KITTI_METRICS + EXTRA[1:]}
    times["total_s"] = round(time.time() - t_start, 1)
    result = {"config": vars(a), "rows": rows, "goals": goals, "seconds": times, "seeds": by_seed,
              "machine": {"cpus": os.cpu_count(), "python": sys.version.split()[0]}}
    Path(a.json).parent.mkdir(parents=True, exist_ok=True)
    Path(a.json).write_text(json.dumps(result, indent=2, sort_keys=True) + "\n")
    fmt = lambda v: "-" if v is None else (f"{v:.3f}" if isinstance(v, float) else str(v))  # noqa: E731
    print_table([{k: fmt(v) for k, v in r.items()} for r in rows], ["run"] + METRICS + EXTRA)
    print()
    print_table([{k: fmt(v) for k, v in r.items()} for r in rows if r.get("cars")], ["run"] + BAND_METRICS)
    print()
    print_table([{k: fmt(v) for k, v in g.items()} for g in goals], ["metric", "goal", "value", "status"])
    if len(seeds) > 1:
        print(f"\nover the seeds {', '.join(map(str, seeds))}:")
        print_table([{"run": b, **{m: spread(v) for m, v in ms.items()}} for b, ms in by_seed.items()],
                    ["run"] + KITTI_METRICS + EXTRA[1:])
    print(f"\n{times['total_s']:.0f} s in all -> {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
