"""Head training per epoch with and without the BR-1 feature cache (issue 7, item 3; goal >= 20x).

    python tools/bench/train_cache.py --samples 256 --workers 2

Built on ``train.model`` and ``train.features`` directly. Both paths run one stage-1 epoch (``MonoBEVNet(ModelConfig(
backbone=...)).freeze(1)``, ``stage1_loss``, Adam on the trainable parameters, batch 64, CPU):

* without cache: batches streamed from our shards (decode, ``make_augment``,
  ``sample_to_tensors``, DataLoader with ``--workers``), BR-1 forward every step;
* with cache: BR-1 features extracted once (``extract_features`` -> ``write_feature_shard``,
  timed separately as ``cache_build_s``), then epochs over ``FeatureDataset``; the mean of
  ``--cache-epochs`` epochs.

Ratio = epoch time without / epoch time with the cache.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import torch
from torch.utils.data import DataLoader

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import print_table, write_sav_lines  # noqa: E402

BATCH = 64
GOAL = 20.0


class _Item:
    def __init__(self, augment: bool):
        self.augment, self._pid, self._aug = augment, None, None

    def __call__(self, item):
        from monobev_data.train.augment import make_augment, sample_to_tensors

        image, ann = item["front"], item["json"]
        if self.augment:
            if self._pid != os.getpid():
                self._pid, self._aug = os.getpid(), make_augment(os.getpid())
            image, ann = self._aug(image, ann)
        out = sample_to_tensors(image, ann)
        out["key"] = item["__key__"]
        out["ann"] = json.dumps(ann)
        return out


def _step(model, opt, batch: dict, **inputs) -> float:
    from monobev_data.train.model import stage1_loss

    out = model(front_box=batch["front_box"], **inputs)
    loss = stage1_loss(out, batch)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    return float(loss.detach())


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=int, default=256, help="training samples (one epoch)")
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1), help="DataLoader workers of the streamed path")
    ap.add_argument("--backbone", default="resnet18")
    ap.add_argument("--cache-epochs", type=int, default=3)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)

    from monobev_data.pipeline.convert import Options, convert_sav
    from monobev_data.pipeline.stream import open_dataset
    from monobev_data.train.features import FeatureDataset, extract_features, write_feature_shard
    from monobev_data.train.model import ModelConfig, MonoBEVNet

    torch.manual_seed(0)
    model = MonoBEVNet(ModelConfig(backbone=a.backbone)).freeze(1)
    opt = torch.optim.Adam(model.trainable_parameters(), lr=1e-4)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        src = write_sav_lines(tmp / "src", a.samples, frames=max(1, a.samples // 5))
        url = str(tmp / "shards")
        convert_sav(str(src), url, Options("sav", shard_size=max(BATCH, a.samples // 4)), workers=min(2, a.workers or 1),
                    progress=False)

        # without the cache: stream, augment, BR-1 forward every step
        model.train()
        loader = DataLoader(open_dataset(url, transform=_Item(augment=True)), batch_size=BATCH, num_workers=a.workers)
        t = time.perf_counter()
        steps = 0
        for batch in loader:
            _step(model, opt, batch, images=batch["image"])
            steps += 1
        stream_epoch = time.perf_counter() - t

        # build the cache once (view 0, no augmentation)
        t = time.perf_counter()
        keys, feats, anns = [], [], []
        for batch in DataLoader(open_dataset(url, transform=_Item(augment=False)), batch_size=BATCH, num_workers=a.workers):
            feats.append(extract_features(model, batch["image"]))
            keys += list(batch["key"])
            anns += [json.loads(s) for s in batch["ann"]]
        prefix = tmp / "cache" / "part-000"
        prefix.parent.mkdir()
        write_feature_shard(prefix, keys, torch.cat(feats), anns, dtype="float16")
        build_s = time.perf_counter() - t

        # with the cache: heads only
        ds = FeatureDataset([prefix])
        times = []
        model.train()
        for epoch in range(max(1, a.cache_epochs)):
            g = torch.Generator().manual_seed(epoch)
            t = time.perf_counter()
            for batch in DataLoader(ds, batch_size=BATCH, shuffle=True, generator=g, num_workers=0):
                _step(model, opt, batch, features=batch["features"])
            times.append(time.perf_counter() - t)
        cache_epoch = sum(times) / len(times)
        del ds

    ratio = stream_epoch / cache_epoch
    row = {"samples": a.samples, "backbone": a.backbone, "batch": BATCH, "workers": a.workers, "steps": steps,
           "epoch_stream_s": round(stream_epoch, 3), "epoch_cached_s": round(cache_epoch, 4),
           "cache_build_s": round(build_s, 3), "ratio": round(ratio, 1), "goal": f">= {GOAL}", "met": ratio >= GOAL}
    print_table([row], list(row))
    result = {"benchmark": "train_cache", "source": "tools/bench/train_cache.py", "rows": [row], "ratio": row["ratio"]}
    if a.json:
        a.json.write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
