"""How precise can a SAV top box be from what a crop's annotation holds? A ceiling for BR-3.

``python tools/bench/top_ceiling.py TRAIN_SHARDS VAL_SHARDS [--epochs 600]`` fits one small
MLP (3 hidden layers of 256, AdamW, cosine, MSE) per input to the top box (4,) of every
vehicle of TRAIN_SHARDS and prints the held-out hit rates at IoU 0.5 / 0.75 / 0.9 on
VAL_SHARDS (the same axis-aligned IoU as ``eval``). The inputs:

* ``front box``: the normalised front box (4,), what BR-2 encodes (``--br3-input enc``);
* ``front box + yaw``: and the true sin, cos of SAV's yaw, an oracle of what BR-1 would
  have to read off the crop;
* ``front box + yaw + distance``: and the true distance / 50 m.

The gap between the first row and ``eval`` of a trained stage 1 is what the heads and the
training leave; the gap between the first and the second is what a better orientation from
the pixels could add. No GPU, a minute or two per row on one core. Not part of the tests.
"""

from __future__ import annotations

import argparse
import math

import torch

from monobev_data.pipeline.format.stream import open_dataset
from monobev_data.pipeline.geometry.iou import box2d_iou_pairs

INPUTS = {"front box": 4, "front box + yaw": 6, "front box + yaw + distance": 7}


def load(url: str) -> tuple[torch.Tensor, torch.Tensor]:
    """(N, 7) front box, sin yaw, cos yaw, distance / 50; (N, 4) top box, of the vehicles with both."""
    xs, ys = [], []
    for s in open_dataset(url, images=()):
        j = s["json"]
        if j.get("top_box") is None or j.get("yaw_deg") is None or j.get("distance") is None:
            continue
        yaw = math.radians(j["yaw_deg"])
        xs.append([*j["front_box"], math.sin(yaw), math.cos(yaw), j["distance"] / 50.0])
        ys.append(j["top_box"])
    if not xs:
        raise ValueError(f"{url}: no SAV vehicle with a top box, yaw and distance")
    return torch.tensor(xs), torch.tensor(ys)


def fit(x: torch.Tensor, y: torch.Tensor, epochs: int, seed: int) -> torch.nn.Module:
    torch.manual_seed(seed)
    dims = [x.shape[1], 256, 256, 256]
    layers: list[torch.nn.Module] = []
    for a, b in zip(dims, dims[1:]):
        layers += [torch.nn.Linear(a, b), torch.nn.ReLU()]
    net = torch.nn.Sequential(*layers, torch.nn.Linear(256, 4))
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, epochs)
    for _ in range(epochs):
        for idx in torch.randperm(len(x)).split(64):
            loss = ((net(x[idx]) - y[idx]) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        sched.step()
    return net.eval()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("train", help="SAV-format shard dataset to fit on")
    ap.add_argument("val", help="SAV-format shard dataset to score on (held out)")
    ap.add_argument("--epochs", type=int, default=600)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    if a.epochs < 1:
        ap.error(f"--epochs must be >= 1, got {a.epochs}")
    torch.set_num_threads(1)
    (xt, yt), (xv, yv) = load(a.train), load(a.val)
    print(f"{len(xt)} training vehicles, {len(xv)} held out, {a.epochs} epochs")
    for name, width in INPUTS.items():
        net = fit(xt[:, :width], yt, a.epochs, a.seed)
        with torch.no_grad():
            iou = box2d_iou_pairs(net(xv[:, :width]).double().numpy(), yv.double().numpy())
        print(f"{name:28s} " + "  ".join(f"@{t:g} {float((iou >= t).mean()):.1%}" for t in (0.5, 0.75, 0.9)),
              flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
