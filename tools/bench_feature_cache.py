"""Benchmark (not a test): stage-1 head training time per epoch, streamed crops vs the BR-1 feature cache.

    .venv/bin/python tools/bench_feature_cache.py [--frames 24] [--epochs 2] [--backbone resnet18]

Writes synthetic SAV frames, converts them to shards, then times (a) ``--epochs`` epochs
streaming and decoding crops with BR-1 in every step, (b) the one-off cache build, and
(c) ``--epochs`` epochs from the cache, same data, batch size and heads. Prints seconds per
epoch and the ratio (issue 5's goal: 20x or more). The default run is under ~2 minutes on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from monobev_data.pipeline.convert import Options, convert_sav
from monobev_data.pipeline.synth_io import write_sav
from monobev_data.train.trainer import TrainConfig, train


def epoch_seconds(out: Path) -> list[float]:
    return [json.loads(ln)["seconds"] for ln in (out / "metrics.jsonl").read_text().splitlines()]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=24, help="synthetic SAV frames (~2 crops each)")
    ap.add_argument("--epochs", type=int, default=2)
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--backbone", default="resnet18")
    ap.add_argument("--workers", type=int, default=0)
    ap.add_argument("--tmp", default=None, help="work folder (default: a temporary one)")
    a = ap.parse_args()
    root = Path(a.tmp or tempfile.mkdtemp(prefix="bench-cache-"))
    write_sav(root / "sav", a.frames, seed=1, size=(640, 360))
    n = convert_sav(root / "sav", root / "sh", Options("sav", shard_size=64), progress=False)["samples"]
    common = dict(data=[str(root / "sh")], backbone=a.backbone, batch_size=a.batch_size, epochs=a.epochs,
                  augment=False, workers=a.workers, lr=0.003)
    train(TrainConfig(out=str(root / "stream"), **common))
    t0 = time.time()
    train(TrainConfig(out=str(root / "cache"), cache_features=True, standardize_features=True, **common))
    cache_total = time.time() - t0
    stream, cached = epoch_seconds(root / "stream"), epoch_seconds(root / "cache")
    s, c = sum(stream) / len(stream), sum(cached) / len(cached)
    build = cache_total - sum(cached)
    print(json.dumps({"samples": n, "backbone": a.backbone, "batch_size": a.batch_size, "epochs": a.epochs,
                      "stream_s_per_epoch": round(s, 3), "cached_s_per_epoch": round(c, 4),
                      "cache_build_s_incl_setup": round(build, 2), "speedup_per_epoch": round(s / c, 1),
                      "epochs_to_amortise_build": round(build / max(s - c, 1e-9), 2)}, indent=1))


if __name__ == "__main__":
    main()
