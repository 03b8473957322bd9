"""Streaming from object storage against local disk, through a network model.

    python tools/bench/remote_speed.py [--frames 120] [--shard-size 64] [--workers 2] [--latency-ms 0,30,100] [--mbps 50]

One dataset (``--frames`` synthetic SAV pairs at 1920x1080, converted to ``--shard-size``
sample shards) is read from a local folder and from the moto S3 server on loopback behind
``netproxy.py`` (``--latency-ms`` to each response's first byte, ``--mbps`` per
connection), each with the stream benchmark's training transform (augment + tensors of
the front crop), batches of 64, ``--workers`` DataLoader workers, shuffled, two epochs:

* local:        ``open_dataset(folder)`` (no prefetch: the page cache serves it);
* s3 plain:     ``open_dataset(s3://..., prefetch_bytes=0)``, the reader before prefetch;
* s3 prefetch:  the default (64 MiB prefetch per stream), no cache;
* s3 cached:    the default plus ``cache_dir`` (a fresh one per latency): epoch 2 from disk.

Per loader and epoch: samples/s after the first batch, time to the first batch, requests
and bytes per shard seen by the proxy, peak RSS of the workers. Ratios (s3 / local in the
same run) are printed per latency; nothing here asserts a timing.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from common import print_table  # noqa: E402
from netproxy import NetProxy  # noqa: E402

BATCH = 64


def _children_rss_mb(pid: int) -> float:
    """Sum of the resident memory of ``pid``'s child processes (the DataLoader workers), MB."""
    total = 0
    try:
        kids = open(f"/proc/{pid}/task/{pid}/children").read().split()
    except OSError:
        return 0.0
    for k in kids:
        try:
            for ln in open(f"/proc/{k}/status"):
                if ln.startswith("VmRSS:"):
                    total += int(ln.split()[1])
        except OSError:
            pass
    return total / 1024


class PeakRSS:
    """Polls the workers' summed RSS while a loader runs."""

    def __enter__(self):
        self.peak, self._stop = 0.0, threading.Event()
        self._t = threading.Thread(target=self._poll, daemon=True)
        self._t.start()
        return self

    def _poll(self):
        while not self._stop.wait(0.05):
            self.peak = max(self.peak, _children_rss_mb(os.getpid()))

    def __exit__(self, *exc):
        self._stop.set()
        self._t.join()


def epoch(loader) -> dict:
    t0 = time.perf_counter()
    t1, n, after = None, 0, 0
    with PeakRSS() as rss:
        for batch in loader:
            b = len(batch["image"])
            n += b
            if t1 is None:
                t1 = time.perf_counter()
            else:
                after += b
    t2 = time.perf_counter()
    rate = after / (t2 - t1) if after else n / (t2 - t0)
    return {"samples": n, "samples_per_s": round(rate, 1), "first_batch_s": round(t1 - t0, 3),
            "wall_s": round(t2 - t0, 2), "workers_peak_rss_mb": round(rss.peak, 1)}


def build(tmp: Path, frames: int, shard_size: int, workers: int) -> Path:
    from monobev_data.pipeline import convert as C
    from stream_speed import make_source

    src = make_source(tmp, frames, 1, workers=workers)
    out = tmp / "local"
    C.convert_sav(src, out, C.Options("sav", shard_size=shard_size), workers=max(1, workers), progress=False)
    return out


def start_moto():
    """(the running moto server, its host:port)."""
    from moto.server import ThreadedMotoServer

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    return server, f"127.0.0.1:{port}"


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--shard-size", type=int, default=64)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--latency-ms", default="0,30,100", help="comma-separated first-byte delays to sweep")
    ap.add_argument("--mbps", type=float, default=50.0, help="bandwidth per connection, MB/s")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)

    import fsspec
    import s3fs

    from monobev_data.pipeline.format.stream import open_dataset
    from monobev_data.pipeline.format.tensors import collate
    from stream_speed import OursItem

    tmp = Path(tempfile.mkdtemp(prefix="remote_speed-"))
    local = build(tmp, a.frames, a.shard_size, a.workers)
    manifest = json.loads((local / "manifest.json").read_text())
    n_shards = len(manifest["shards"])
    listed = sum(s["bytes"] + s["table"]["bytes"] for s in manifest["shards"])
    moto, upstream = start_moto()
    saved = {k: os.environ.get(k) for k in ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY", "AWS_DEFAULT_REGION", "AWS_ENDPOINT_URL")}
    os.environ.update({"AWS_ACCESS_KEY_ID": "bench", "AWS_SECRET_ACCESS_KEY": "bench", "AWS_DEFAULT_REGION": "us-east-1"})
    proxy = NetProxy(upstream, 0.0, a.mbps * 1e6).start()
    os.environ["AWS_ENDPOINT_URL"] = f"http://{upstream}"
    s3fs.S3FileSystem.clear_instance_cache()
    fs = fsspec.filesystem("s3")
    fs.mkdir("bench")
    fs.put(str(local) + "/", "bench/ds/", recursive=True)
    s3fs.S3FileSystem.clear_instance_cache()
    os.environ["AWS_ENDPOINT_URL"] = proxy.url
    remote = "s3://bench/ds"

    def loaders(cache: Path):
        common = dict(shuffle=True, seed=0, buffer_size=128, transform=OursItem(), images=("front",))
        return {"local": (str(local), {}), "s3 plain": (remote, {"prefetch_bytes": 0}),
                "s3 prefetch": (remote, {}), "s3 cached": (remote, {"cache_dir": cache})}, common

    runs, rows = [], []
    for ms in [float(x) for x in a.latency_ms.split(",")]:
        proxy.latency = ms / 1000
        specs, common = loaders(tmp / f"cache-{ms:g}")
        got = {}
        for name, (url, opts) in specs.items():
            ds = open_dataset(url, **common, **opts)
            loader = ds.loader(BATCH, num_workers=a.workers, collate_fn=collate)
            for e in (1, 2):
                proxy.reset()
                r = epoch(loader)
                st = proxy.stats()
                r.update({"loader": name, "latency_ms": ms, "epoch": e,
                          "requests_per_shard": round(st["requests"] / n_shards, 2) if name != "local" else None,
                          "downloaded_per_listed": round(st["bytes_down"] / listed, 3) if name != "local" else None,
                          "max_concurrency": st["max_concurrency"] if name != "local" else None,
                          "connections": st["connections"] if name != "local" else None})
                got[(name, e)] = r
                runs.append(r)
        for e in (1, 2):
            base = got[("local", e)]
            for name in ("s3 plain", "s3 prefetch", "s3 cached"):
                r = got[(name, e)]
                rows.append({"latency_ms": ms, "epoch": e, "loader": name,
                             "s3/local samples/s": round(r["samples_per_s"] / base["samples_per_s"], 2),
                             "first batch s3/local": round(r["first_batch_s"] / base["first_batch_s"], 2),
                             "requests/shard": r["requests_per_shard"], "bytes/listed": r["downloaded_per_listed"],
                             "workers RSS MB": r["workers_peak_rss_mb"]})
    proxy.stop()
    moto.stop()
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v
    print(f"\n{n_shards} shards, {sum(s['samples'] for s in manifest['shards'])} samples, {listed / 1e6:.1f} MB listed; "
          f"{a.workers} workers, {a.mbps:g} MB/s per connection")
    print_table(runs, ["latency_ms", "loader", "epoch", "samples_per_s", "first_batch_s", "requests_per_shard",
                       "downloaded_per_listed", "max_concurrency", "workers_peak_rss_mb"])
    print()
    print_table(rows, list(rows[0]))
    out = {"shards": n_shards, "listed_bytes": listed, "workers": a.workers, "mbps": a.mbps, "runs": runs, "rows": rows}
    if a.json:
        a.json.write_text(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main()
