"""Reading the shards: raw reads against the decode, and a training loop against the peers.

    python tools/bench/stream_speed.py --frames 150 --repeat 6 --workers 2

Raw (one process, no augmentation): ``open_dataset(shards, images=("front",))`` iterated
(each front crop decoded, each JSON parsed, every member checked against its table row),
the same with ``verify=False``, and decoding the same front JPEG bytes from memory with the
same decoder as OpenCV, and with the fastest decoder of the same pixels (the reader's,
``sources.decode``). Ratios: ours / decode (goal <= 1.3), ours / fastest decode (goal
<= 1.2); verified / unverified - 1 (goal <= 5%).

Training loop:

Source: ``--frames`` synthetic SAV frame pairs at the native 1920x1080, its annotation file
repeated ``--repeat`` times (more samples without more rendering), converted to our shards.
Every loader delivers the model's input to the loop, batches of 64 after ``make_augment``
(boxes/targets and a (3,224,224) image), through a torch DataLoader with ``--workers``
workers. All but the naive one deliver what the trainer's loader delivers:
``sample_to_tensors(..., normalize=False)`` (uint8 images), the trainer's collate
(``tensors.collate``); the normalisation to float32 is the model's first step, on its
device (``tensors.model_input``), and is not timed, as the rest of the model is not;
``--normalize`` times it in the loop (here: this machine's CPU, the main process).

* ours:   ``open_dataset(shards, transform=..., images=("front",))`` as the trainer uses it.
* ours_all_images (diagnostic, no goal): also extracts and decodes top.jpg.
* naive:  map-style Dataset over the Parquet rows; each item ``cv2.imread``s the source
          frame, crops its window, resizes to 224 and normalises to float32 (the common
          research-code loader, default collate; on this machine it runs faster that way than
          with uint8 images); at most ``--naive-samples`` samples a run.
* mds:    MosaicML Streaming: ``MDSWriter`` (columns front, top: bytes, json: str, no
          compression) fed our shards' bytes, read by ``StreamingDataset(local=dir)``.
* litdata: LitData ``BinaryWriter`` with the same items, read by ``litdata.StreamingDataset``.
  These two decode the front bytes with the same decoder as the floor (``PeerItem``): the
  readers alone are compared.
* mds (own decode), litdata (own decode): each peer stores and decodes the front crop the way
  its docs show a user (``peer_formats.write_*_own``: the crop's .jpg opened with PIL, MDS's
  ``jpeg`` column / LitData's JPEG serializer, both of which keep those bytes; decoded by
  Pillow / torchvision's ``decode_jpeg``), then the same augment + tensors (``OwnItem``).
  ``peer_formats.own_pixels`` compares a few of their decoded crops with ours (mean absolute difference),
  and with what a re-encode at quality 75 / 95 would give.
* floor:  the same front JPEG bytes and parsed annotations held in a Python list in memory;
          items are decode + augment + tensors and nothing else.

Each rate counts the samples after the first batch, timed from the first batch to the
last (worker start-up excluded alike); every loader runs ``--repeats`` times round-robin
and keeps its best. Ratios: ours / naive (goal >= 10), ours / mds and ours / litdata
(>= 1.0), ours / mds (own decode) (>= 1.5), ours / litdata (own decode) (>= 1.15),
floor / ours (goal <= 1.3); each row's ``rounds``: the same ratio in each round.
``--profile`` cProfiles our reader in one process (workers 0).
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

sys.path.insert(0, str(Path(__file__).resolve().parent))
import peer_formats as peers  # noqa: E402
from common import print_table, profile_rows  # noqa: E402

BATCH = 64
OWN = {"mds": "mds (own decode)", "litdata": "litdata (own decode)"}  # the peers decoding their own way
GOALS = {"naive": 10.0, "mds": 1.0, "litdata": 1.0, OWN["mds"]: 1.5, OWN["litdata"]: 1.15}  # ours / baseline >= goal
PIXEL_CHECKS = 8  # decoded crops compared with ours per own-decode peer
FLOOR_GOAL = 1.3  # floor / ours <= goal
FAST_RAW_GOAL = 1.2  # raw reads / the fastest same-pixel decode of the crops
RAW_GOAL = 1.3  # raw reads: ours time / decoding the same bytes <= goal
VERIFY_GOAL = 0.05  # the member checks cost at most 5% of read time


class Tensors:
    """(RGB image, annotation) -> sample_to_tensors(augment(...), normalize=False): the
    trainer's per-sample work; augment seeded per process. ``normalize=True``: float32
    images, normalised here (the naive loader's way)."""

    def __init__(self, seed: int = 0, normalize: bool = False):
        # imported here, in the process that builds the loader, so that its workers fork with
        # albumentations loaded, as the trainer's do; imported in each worker's first call,
        # it cost every loader run 0.6 s of start-up in each worker (measured)
        from monobev_data.pipeline.format.tensors import sample_to_tensors
        from monobev_data.train.augment import make_augment

        self._to_tensors, self._make = sample_to_tensors, make_augment
        self.seed, self.normalize, self._pid, self._aug = seed, normalize, None, None

    def __call__(self, image: np.ndarray, ann: dict) -> dict:
        if self._pid != os.getpid():
            self._pid, self._aug = os.getpid(), self._make(self.seed + os.getpid())
        image, ann = self._aug(image, ann)
        return self._to_tensors(image, ann, normalize=self.normalize)


def _rgb(data: bytes) -> np.ndarray:
    """The decoder every loader uses: straight to RGB, as our reader decodes crops."""
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR_RGB)


# --- loaders -------------------------------------------------------------------------

class OursItem:
    def __init__(self):
        self.t = Tensors()

    def __call__(self, item):
        return self.t(item["front"], item["json"])


class NaiveDataset(Dataset):
    """Per object: read and decode the full source frame, crop, resize, normalise to float32
    (research-code style; default collate)."""

    def __init__(self, src: Path, rows: list[dict]):
        self.src, self.rows, self.t = src, rows, Tensors(normalize=True)

    def __len__(self):
        return len(self.rows)

    def __getitem__(self, i):
        r = self.rows[i]
        img = cv2.imread(str(self.src / r["frame"]), cv2.IMREAD_COLOR)
        x1, y1, x2, y2 = r["crop_window"]
        crop = cv2.resize(img[y1:y2, x1:x2], (224, 224), interpolation=cv2.INTER_LINEAR)
        return self.t(cv2.cvtColor(crop, cv2.COLOR_BGR2RGB), r["ann"])


class FloorDataset(Dataset):
    """The same JPEG bytes from memory: decode + augment + tensors, nothing else."""

    def __init__(self, items: list[tuple[bytes, dict]]):
        self.items, self.t = items, Tensors()

    def __len__(self):
        return len(self.items)

    def __getitem__(self, i):
        data, ann = self.items[i]
        return self.t(_rgb(data), ann)


def _rate(dataset, workers: int, limit: int | None = None, normalize: bool = False, collate_fn=None) -> dict:
    """samples/s after the first batch, and the total wall time (start-up included).
    ``normalize``: uint8 batches are also normalised here (what the model does first).
    ``collate_fn``: None is torch's default collate."""
    from monobev_data.pipeline.format.tensors import normalize_images

    loader = DataLoader(dataset, batch_size=BATCH, num_workers=workers, persistent_workers=False, collate_fn=collate_fn)
    t0 = time.perf_counter()
    t1, n, n_after = None, 0, 0
    for batch in loader:
        images = batch["image"]
        if normalize and images.dtype == torch.uint8:
            images = normalize_images(images)
        b = len(images)
        # torch's default collate is the naive loader's, whose items are float32 already; ours deliver uint8
        assert images.shape[1:] == (3, 224, 224) and images.dtype == (torch.float32 if normalize or collate_fn is None else torch.uint8)
        n += b
        if t1 is None:
            t1 = time.perf_counter()
        else:
            n_after += b
        if limit and n >= limit:
            break
    t2 = time.perf_counter()
    del loader
    if not n_after:  # a single batch: fall back to the whole run
        return {"samples": n, "samples_per_s": round(n / (t2 - t0), 1), "wall_s": round(t2 - t0, 2)}
    return {"samples": n, "samples_per_s": round(n_after / (t2 - t1), 1), "wall_s": round(t2 - t0, 2)}


# --- peers ---------------------------------------------------------------------------

class PeerItem:
    """A peer's stored sample (front JPEG bytes, JSON text) -> the same item as ours."""

    def __init__(self):
        self.t = Tensors()

    def __call__(self, s):
        return self.t(_rgb(s["front"]), json.loads(s["json"]))


class OwnItem:
    """A peer's sample as its own reader decoded it -> the same item as ours: ``to_array``
    makes its image the HWC uint8 RGB array the transform takes, ``parse`` (if any) its annotation a dict."""

    def __init__(self, to_array, parse=None):
        self.t, self.to_array, self.parse = Tensors(), to_array, parse

    def __call__(self, s):
        return self.t(self.to_array(s["front"]), self.parse(s["json"]) if self.parse else s["json"])


def _mds_dataset(local: Path, items):
    peers.write_mds(local, items())
    peers.clean_mds_shared_memory()
    return peers.mds_dataset(PeerItem(), local=str(local), shuffle=False, batch_size=BATCH)


def _litdata_dataset(local: Path, items):
    peers.write_litdata(local, items())
    return peers.litdata_dataset(str(local), PeerItem(), shuffle=False)


def _mds_own_dataset(local: Path, files):
    peers.write_mds_own(local, files())
    peers.clean_mds_shared_memory()
    return peers.mds_dataset(OwnItem(peers.mds_front_array), local=str(local), shuffle=False, batch_size=BATCH)


def _litdata_own_dataset(local: Path, files):
    peers.write_litdata_own(local, files())
    return peers.litdata_dataset(str(local), OwnItem(peers.litdata_front_array, json.loads), shuffle=False)


def _own_notes(tmp: Path, loaders: dict, fronts: list[bytes]) -> dict[str, str]:
    """Per own-decode peer written: whether it stored ``fronts`` as they were, and what decodes them."""
    import PIL

    notes = {}
    for peer, decoder in (("mds", lambda: f"Pillow {PIL.__version__}"), ("litdata", lambda: peers.litdata_decoder(fronts[0]))):
        if OWN[peer] in loaders:
            notes[OWN[peer]] = f"stored as is: {peers.stored_as_is(tmp / f'{peer}_own', fronts)}; decoded by {decoder()}"
    return notes


def _own_decoded(tmp: Path, loaders: dict) -> dict:
    """Per own-decode peer written: i -> its i-th front crop as its reader decodes it (HWC uint8)."""
    decoded = {}  # each read by a dataset of its own without the transform
    if OWN["mds"] in loaders:
        from streaming import StreamingDataset

        mds_own = StreamingDataset(local=str(tmp / "mds_own"), shuffle=False)
        decoded[OWN["mds"]] = lambda i: peers.mds_front_array(mds_own[i]["front"])
    if OWN["litdata"] in loaders:
        lit_own = peers.litdata_dataset(str(tmp / "litdata_own"), None, shuffle=False)
        decoded[OWN["litdata"]] = lambda i: peers.litdata_front_array(lit_own[i]["front"])
    return decoded


# --- the benchmark ---------------------------------------------------------------------

def make_source(tmp: Path, frames: int, repeat: int, seed: int = 0, workers: int = 2) -> Path:
    from monobev_data.pipeline.synth import writers as synth_io

    src = tmp / "sav-src"
    synth_io.write_sav(src, frames, seed, workers=max(1, workers))
    ann = src / "annotations.txt"
    ann.write_text(ann.read_text() * repeat)
    return src


def raw_reads(url: str, fronts: list[bytes], repeats: int) -> dict:
    """One process, no augmentation: our reader's items (front crop decoded, JSON parsed),
    with and without the member checks, against decoding the same front bytes from memory
    with the same decoder. Best of ``repeats`` each, round-robin."""
    from monobev_data.pipeline.format.stream import open_dataset

    cv2.setNumThreads(1)  # one decode thread, as in the conversion workers
    from monobev_data.pipeline.sources import decode

    best = {"floor": 1e9, "fast_floor": 1e9, "ours": 1e9, "ours_unverified": 1e9}
    for _ in range(max(1, repeats)):
        t = time.perf_counter()
        for data in fronts:
            _rgb(data)
        best["floor"] = min(best["floor"], time.perf_counter() - t)
        t = time.perf_counter()
        for data in fronts:  # the fastest decoder of OpenCV's pixels (the one our reader uses)
            decode.pixels(data, "jpg", "crop", rgb=True)
        best["fast_floor"] = min(best["fast_floor"], time.perf_counter() - t)
        for name, verify in (("ours", True), ("ours_unverified", False)):
            t = time.perf_counter()
            n = sum(1 for _ in open_dataset(url, images=("front",), verify=verify))
            best[name] = min(best[name], time.perf_counter() - t)
    assert n == len(fronts)
    return {"samples": n, **{f"{k}_s": round(v, 3) for k, v in best.items()},
            "ours_vs_floor": round(best["ours"] / best["floor"], 3),
            "ours_vs_fast_floor": round(best["ours"] / best["fast_floor"], 3),
            "verify_cost": round(best["ours"] / best["ours_unverified"] - 1, 3)}


def profile_ours(url: str, samples: int, top: int = 15) -> list[dict]:
    from monobev_data.pipeline.format.stream import open_dataset

    ds = open_dataset(url, transform=OursItem(), images=("front",))
    torch.set_num_threads(1)  # as in a DataLoader worker
    prof = cProfile.Profile()
    prof.enable()
    for i, _ in enumerate(ds):
        if i + 1 >= samples:
            break
    prof.disable()
    return profile_rows(prof, top)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=150, help="synthetic SAV frame pairs (1920x1080)")
    ap.add_argument("--repeat", type=int, default=6, help="times the annotation file is repeated")
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1), help="DataLoader workers, every loader")
    ap.add_argument("--shard-size", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=5, help="round-robin runs of every loader; best kept")
    ap.add_argument("--naive-samples", type=int, default=640, help="samples the naive loader delivers (0: all)")
    ap.add_argument("--skip", default="", help="comma-separated loaders to leave out (naive, mds, litdata, mds_own, litdata_own, ...)")
    ap.add_argument("--normalize", action="store_true", help="also normalise every batch in the loop (CPU here)")
    ap.add_argument("--profile", type=int, default=0, metavar="N", help="cProfile our reader over N samples")
    ap.add_argument("--json", type=Path, help="write the result here")
    a = ap.parse_args(argv)
    skip = set(filter(None, a.skip.split(",")))

    from monobev_data.pipeline.convert import Options, convert_sav
    from monobev_data.pipeline.format.stream import open_dataset
    from monobev_data.pipeline.format.tables import read_table
    from monobev_data.pipeline.format.tensors import collate

    rates: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        src = make_source(tmp, a.frames, a.repeat, workers=a.workers)
        shards = tmp / "shards"
        manifest = convert_sav(str(src), str(shards), Options("sav", shard_size=a.shard_size), workers=a.workers, progress=False).manifest
        url = str(shards)

        raw_items = lambda: peers.shard_items(url)  # noqa: E731

        floor_items = [(f, json.loads(j)) for f, _, j in raw_items()]
        loaders = {
            "ours": lambda: open_dataset(url, transform=OursItem(), images=("front",)),
            "ours_all_images": lambda: open_dataset(url, transform=OursItem()),
            "floor": lambda: FloorDataset(floor_items),
        }
        notes: dict[str, str] = {}
        raw = raw_reads(url, [f for f, _ in floor_items], a.repeats)
        crops: list = []

        def files():  # the front crops as .jpg files, written once for both own-decode peers
            if not crops:
                crops.extend(peers.write_crop_files(tmp / "crops", raw_items()))
            return crops

        for peer, skip_as, build in (
                ("mds", "mds", lambda: _mds_dataset(tmp / "mds", raw_items)),
                ("litdata", "litdata", lambda: _litdata_dataset(tmp / "litdata", raw_items)),
                (OWN["mds"], "mds_own", lambda: _mds_own_dataset(tmp / "mds_own", files)),
                (OWN["litdata"], "litdata_own", lambda: _litdata_own_dataset(tmp / "litdata_own", files))):
            if skip_as in skip:
                continue
            try:  # write once; a peer that cannot install/import/write is reported, not fatal
                ds = build()
                loaders[peer] = (lambda d: (lambda: d))(ds)
            except Exception as e:  # noqa: BLE001
                rates[peer] = {"unavailable": f"{type(e).__name__}: {str(e).splitlines()[0][:160] if str(e) else ''}"}
        notes.update(_own_notes(tmp, loaders, [f for f, _ in floor_items[:PIXEL_CHECKS]]))
        if "naive" not in skip:
            rows = read_table(url, columns=["frame", "crop_window"]).to_pylist()
            for r, (_, ann) in zip(rows, floor_items):  # same manifest order as the stream without shuffle
                r["ann"] = ann
            loaders["naive"] = lambda: NaiveDataset(src, rows)
        limits = {"naive": a.naive_samples or None}
        collates = {name: None if name == "naive" else collate for name in loaders}  # naive: research code's default
        # round-robin repeats, best of each: load on these shared machines drifts over minutes
        per_round: list[dict[str, float]] = []  # samples/s of each loader, each round
        for _ in range(max(1, a.repeats)):
            per_round.append({})
            for name, make in loaders.items():
                try:
                    r = _rate(make(), a.workers, limits.get(name), a.normalize, collates[name])
                except Exception as e:  # noqa: BLE001 - only peers may fail
                    if name in ("ours", "ours_all_images", "floor", "naive"):
                        raise
                    rates[name] = {"unavailable": f"{type(e).__name__}: {str(e).splitlines()[0][:160]}"}
                    continue
                per_round[-1][name] = r["samples_per_s"]
                if name not in rates or r["samples_per_s"] > rates[name].get("samples_per_s", 0):
                    rates[name] = {**r, **({"note": notes[name]} if notes.get(name) else {})}

        # after the timed rounds, which these reads must not warm or disturb
        decoded = _own_decoded(tmp, loaders)
        pixels = peers.own_pixels(url, decoded, PIXEL_CHECKS) if decoded else {}
        prof = profile_ours(url, a.profile) if a.profile else []

    ours = rates["ours"]["samples_per_s"]
    rows = []
    for name, r in rates.items():
        row = {"loader": name, **r}
        if name in GOALS:  # an unavailable peer's row names its goal too
            row["goal"] = f">= {GOALS[name]}"
        if "samples_per_s" in r and name != "ours":
            # one direction per row, for the best rates and for each round's alike
            ratio = (lambda o, b: o / b) if name in GOALS else (lambda o, b: b / o)
            row["ratio"] = round(ratio(ours, r["samples_per_s"]), 3)
            row["rounds"] = [round(ratio(x["ours"], x[name]), 3) for x in per_round if "ours" in x and name in x]
            row["ratio_is"] = f"ours/{name}" if name in GOALS else f"{name}/ours"
            if name == "floor":
                row["goal"], row["met"] = f"<= {FLOOR_GOAL}", row["ratio"] <= FLOOR_GOAL
            elif name in GOALS:
                row["goal"], row["met"] = f">= {GOALS[name]}", row["ratio"] >= GOALS[name]
        rows.append(row)
    raw_rows = [{"mode": "raw (1 process)", "ratio_is": "ours time / decode the same bytes", "ratio": raw["ours_vs_floor"],
                 "goal": f"<= {RAW_GOAL}", "met": raw["ours_vs_floor"] <= RAW_GOAL},
                {"mode": "raw (1 process)", "ratio_is": "ours time / fastest same-pixel decode of the same bytes",
                 "ratio": raw["ours_vs_fast_floor"], "goal": f"<= {FAST_RAW_GOAL}", "met": raw["ours_vs_fast_floor"] <= FAST_RAW_GOAL},
                {"mode": "raw (1 process)", "ratio_is": "member checks: verified / unverified - 1", "ratio": raw["verify_cost"],
                 "goal": f"<= {VERIFY_GOAL}", "met": raw["verify_cost"] <= VERIFY_GOAL}]
    print(f"{manifest['samples']} samples in {len(manifest['shards'])} shards")
    print(f"raw reads: ours {raw['ours_s']} s, unverified {raw['ours_unverified_s']} s, decode from memory {raw['floor_s']} s")
    print_table(raw_rows, ["mode", "ratio_is", "ratio", "goal", "met"])
    where = "normalised in the loop" if a.normalize else "uint8 images; the model normalises them (not timed)"
    print(f"training transform (augment + tensors), batch {BATCH}, {a.workers} DataLoader workers, {where}:")
    print_table(rows, ["loader", "samples", "samples_per_s", "wall_s", "ratio_is", "ratio", "goal", "met", "unavailable", "note"])
    if pixels:
        print(f"front crops against ours, first {PIXEL_CHECKS} (uint8 levels):")
        print_table([{"decoded": k, **v} for k, v in pixels.items()], ["decoded", "mean_abs", "max_abs"])
    for p in prof:
        print(f"  [ours, 1 process] {p['share']:6.1%}  own {p['own_s']:7.3f}s  cum {p['cum_s']:7.3f}s  {p['function']}")
    result = {"benchmark": "stream_speed", "samples": manifest["samples"], "shards": len(manifest["shards"]),
              "normalize_in_loop": a.normalize, "workers": a.workers, "batch": BATCH, "rows": rows, "raw": raw, "raw_rows": raw_rows,
              "pixels": pixels, "profile": prof}
    if a.json:
        a.json.write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
