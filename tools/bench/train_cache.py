"""Stage-1 epochs with and without the BR-1 feature cache (goal >= 20x), through the trainer.

    python tools/bench/train_cache.py --samples 256 --workers 2

Both runs are ``train.trainer.train`` as ``monobev-data train stage1`` runs it (batch 64, CPU),
timed by the trainer's own per-epoch ``seconds`` in ``metrics.jsonl``:

* without the cache: crops streamed from the shards, augmented, BR-1 forward every step;
* with ``--cache-features``: BR-1 features extracted once (``cache_build_s``, from the
  cache's commit file), then ``--cache-epochs`` epochs of the heads over the cache.

Ratio = epoch time without / mean epoch time with the cache.

Both pin ``br3_input="feat+enc"`` (the paper recipe's): BR-3 reads BR-1's features, so the
cache holds them. Under the learn recipe's ``enc`` a stage 1 reads no crop at all (its cache
holds the annotations only, BR-1 never runs), which would time an epoch of the heads over
nothing against the streamed one.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import print_table, write_sav_lines  # noqa: E402

BATCH = 64
GOAL = 20.0
BR3_INPUT = "feat+enc"  # BR-3 reads BR-1's features: the cache holds them (see above)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=int, default=256, help="training samples (one epoch)")
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1), help="DataLoader workers of the streamed path")
    ap.add_argument("--backbone", default="resnet18")
    ap.add_argument("--cache-epochs", type=int, default=3)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)

    from monobev_data.pipeline.convert import Options, convert_sav
    from monobev_data.train.trainer import TrainConfig, train

    def epochs(run: Path) -> list[dict]:
        return [json.loads(ln) for ln in (run / "metrics.jsonl").read_text().splitlines()]

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        src = write_sav_lines(tmp / "src", a.samples, frames=max(1, a.samples // 5))
        url = str(tmp / "shards")
        convert_sav(str(src), url, Options("sav", shard_size=max(BATCH, a.samples // 4)), workers=min(2, a.workers or 1),
                    progress=False)

        batch = min(BATCH, a.samples)  # the smoke run's few samples still make one batch
        common = dict(stage=1, data=[url], backbone=a.backbone, batch_size=batch, workers=a.workers, augment=True, lr=1e-3,
                      br3_input=BR3_INPUT)
        train(TrainConfig(out=str(tmp / "stream"), epochs=1, cache_features=False, **common))
        stream = epochs(tmp / "stream")
        steps, stream_epoch = stream[0]["epoch_steps"], stream[0]["seconds"]
        train(TrainConfig(out=str(tmp / "cache"), epochs=max(1, a.cache_epochs), cache_features=True, **common))
        cache_epoch = sum(r["seconds"] for r in epochs(tmp / "cache")) / max(1, a.cache_epochs)
        marker = json.loads((tmp / "cache" / "features" / "train.json").read_text())
        build_s, features = marker["seconds"], marker["fingerprint"]["features"]

    ratio = stream_epoch / cache_epoch
    row = {"samples": a.samples, "backbone": a.backbone, "br3_input": BR3_INPUT, "batch": batch, "workers": a.workers, "steps": steps,
           "epoch_stream_s": round(stream_epoch, 3), "epoch_cached_s": round(cache_epoch, 4),
           "cache_build_s": round(build_s, 3), "cache_has_features": features, "ratio": round(ratio, 1),
           "goal": f">= {GOAL}", "met": ratio >= GOAL}
    print_table([row], list(row))
    result = {"benchmark": "train_cache", "source": "tools/bench/train_cache.py", "rows": [row], "ratio": row["ratio"]}
    if a.json:
        a.json.write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
