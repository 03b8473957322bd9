"""Streaming from object storage against local disk and against the peers, through a network model.

    python tools/bench/remote_speed.py [--frames 120] [--shard-size 64] [--workers 2] [--latency-ms 0,30,100] [--mbps 50]
                                       [--rounds 3] [--peers litdata,mds]

One dataset (``--frames`` synthetic SAV pairs at 1920x1080, converted to ``--shard-size``
sample shards) is read from a local folder and from the moto S3 server on loopback behind
``netproxy.py`` (``--latency-ms`` to each response's first byte, ``--mbps`` per
connection), each with the stream benchmark's training transform (augment + tensors of
the front crop), batches of 64, ``--workers`` DataLoader workers, shuffled, two epochs:

* local:        ``open_dataset(folder)`` (no prefetch: the page cache serves it);
* s3 plain:     ``open_dataset(s3://..., prefetch_bytes=0)``, the reader before prefetch;
* s3 prefetch:  the default (64 MiB prefetch per stream), no cache;
* s3 cached:    the default plus ``cache_dir`` (a fresh one per latency and round): epoch 2 from disk;
* litdata:      the same samples written by LitData's writer (``chunk_size`` = ``--shard-size``),
                ``litdata.StreamingDataset("s3://...", cache_dir=<fresh>, shuffle=True,
                storage_options={"endpoint_url": <proxy>})`` through ``StreamingDataLoader``;
* mds:          the same samples in MDS shards of about ``--shard-size`` samples,
                ``streaming.StreamingDataset(remote="s3://...", local=<fresh>, shuffle=True,
                batch_size=64)`` through ``StreamingDataLoader``, its endpoint from ``S3_ENDPOINT_URL``.

The peers' folders are uploaded to moto directly (not through the proxy) and read through
the proxy; each stored sample goes through the same decode + transform as ours
(``stream_speed.PeerItem``), so the readers alone differ. A peer not installed is left
out with a line saying so (``--peers ""`` leaves both out).

Per loader and epoch: samples/s after the first batch, time to the first batch (from
``iter``; building the dataset is ``open_s``, and ``open_first_s`` adds it in epoch 1),
requests and bytes per shard seen by the proxy, peak RSS of the workers, and CPU seconds:
the workers' (per sample) and this process's (where moto's and the proxy's threads run, so
beyond the local loader's it is the emulated server's share of the same cores). Every loader
runs ``--rounds`` times round-robin (a fresh cache each round); a ratio is of the best
rates (or first batches) over the rounds, with each round's ratio beside it. Ratios:
s3 / local, and ours (s3 cached) / each peer, per epoch, with the workers' CPU per sample
in the same pairs (medians of the rounds); nothing here asserts a timing.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import socket
import statistics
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
OURS = ("local", "s3 plain", "s3 prefetch", "s3 cached")
PEER_GOAL = 1.1  # ours (s3 cached) / peer samples/s >= goal, each epoch
FIRST_GOAL = 1.0  # ours / peer time to the first batch <= goal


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


def _cpu_s(who: int) -> float:
    r = resource.getrusage(who)
    return r.ru_utime + r.ru_stime


def epoch(loader) -> dict:
    """One pass over ``loader``: rates, first batch, peak RSS and CPU seconds.

    ``main_cpu_s`` is this process: the loop, and through the proxy also moto's and the
    proxy's threads, which run here. ``workers_cpu_s`` is the DataLoader workers', counted
    when they are reaped at the epoch's end (the loaders here keep no persistent workers).
    """
    main0, kids0 = _cpu_s(resource.RUSAGE_SELF), _cpu_s(resource.RUSAGE_CHILDREN)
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
    main_cpu, workers_cpu = _cpu_s(resource.RUSAGE_SELF) - main0, _cpu_s(resource.RUSAGE_CHILDREN) - kids0
    return {"samples": n, "samples_per_s": round(rate, 1), "first_batch_s": round(t1 - t0, 3),
            "wall_s": round(t2 - t0, 2), "workers_peak_rss_mb": round(rss.peak, 1),
            "main_cpu_s": round(main_cpu, 3), "workers_cpu_s": round(workers_cpu, 3),
            "workers_cpu_ms_per_sample": round(1000 * workers_cpu / max(n, 1), 3)}


def build(tmp: Path, frames: int, shard_size: int, workers: int) -> Path:
    from monobev_data.pipeline import convert as C
    from stream_speed import make_source

    src = make_source(tmp, frames, 1, workers=workers)
    out = tmp / "local"
    C.convert_sav(src, out, C.Options("sav", shard_size=shard_size), workers=max(1, workers), progress=False)
    return out


def start_moto():
    """(the running moto server, its host:port)."""
    import logging

    from moto.server import ThreadedMotoServer

    # a peer's import may configure the root logger; then werkzeug prints a line per request
    logging.getLogger("werkzeug").setLevel(logging.WARNING)

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    return server, f"127.0.0.1:{port}"


class Env:
    """Set environment variables for a block and put back what was there."""

    def __init__(self, **values: str):
        self.values = values

    def __enter__(self):
        self.saved = {k: os.environ.get(k) for k in self.values}
        os.environ.update(self.values)
        return self

    def set(self, key: str, value: str) -> None:
        self.saved.setdefault(key, os.environ.get(key))
        os.environ[key] = value

    def __exit__(self, *exc):
        for k, v in self.saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def loaders(cache: Path, local: str, peer_names: list[str], workers: int, endpoint: str) -> dict:
    """name -> a function building its loader; the caches (ours, the peers') are fresh folders under ``cache``."""
    import peer_formats as P
    from monobev_data.pipeline.format.stream import open_dataset
    from monobev_data.pipeline.format.tensors import collate
    from stream_speed import OursItem, PeerItem

    remote = "s3://bench/ds"
    common = dict(shuffle=True, seed=0, buffer_size=128, transform=OursItem(), images=("front",))

    def ours(url, **opts):
        return lambda: open_dataset(url, **common, **opts).loader(BATCH, num_workers=workers, collate_fn=collate)

    def litdata():
        from litdata import StreamingDataLoader

        P.litdata_allow_http()
        ds = P.litdata_dataset("s3://bench/litdata", PeerItem(), cache_dir=str(cache / "litdata"), shuffle=True,
                               storage_options={"endpoint_url": endpoint})
        return StreamingDataLoader(ds, batch_size=BATCH, num_workers=workers, collate_fn=collate)

    def mds():
        from streaming import StreamingDataLoader

        P.clean_mds_shared_memory()
        ds = P.mds_dataset(PeerItem(), remote="s3://bench/mds", local=str(cache / "mds"), shuffle=True, batch_size=BATCH)
        return StreamingDataLoader(ds, batch_size=BATCH, num_workers=workers, collate_fn=collate,
                                   worker_init_fn=P.mds_fresh_client)

    out = {"local": ours(local), "s3 plain": ours(remote, prefetch_bytes=0), "s3 prefetch": ours(remote),
           "s3 cached": ours(remote, cache_dir=cache / "ours")}
    out.update({p: {"litdata": litdata, "mds": mds}[p] for p in peer_names})
    return out


def write_peers(tmp: Path, local: Path, names: list[str], shard_size: int) -> dict[str, Path]:
    """Each peer's format of our samples, about ``shard_size`` samples a shard or chunk, as ours."""
    import peer_formats as peers

    items = list(peers.shard_items(str(local)))
    out = {}
    if "litdata" in names:
        out["litdata"] = peers.write_litdata(tmp / "litdata", items, chunk_size=shard_size)
    if "mds" in names:
        # MDS closes a shard by bytes: the mean sample's stored size times the samples wanted
        per_sample = sum(len(f) + len(t) + len(j) for f, t, j in items) / len(items)
        out["mds"] = peers.write_mds(tmp / "mds", items, size_limit=int(per_sample * shard_size * 1.02))
    return out


def _ratios(got: dict, rounds: int, num: str, den: str, e: int, key: str, higher: bool) -> tuple[float, list[float]]:
    """num / den of the best ``key`` over the rounds (max if ``higher`` else min), and each round's."""
    pick = max if higher else min
    best = pick(got[(num, e, i)][key] for i in range(rounds)) / pick(got[(den, e, i)][key] for i in range(rounds))
    return round(best, 2), [round(got[(num, e, i)][key] / got[(den, e, i)][key], 2) for i in range(rounds)]


def _cpu_terms(at: dict, rounds: int, name: str, base: str, e: int) -> tuple[float | None, float | None]:
    """Medians over the rounds: ``name``'s workers' CPU per sample / ``base``'s, and the cores
    this process spent beyond ``base``'s during ``name``'s epoch (moto's and the proxy's
    threads serving it; about 0 for two local loaders). None without workers (``--workers
    0``: the loading runs in this process, beside the server)."""
    if any(at[(n, e, i)]["workers_cpu_s"] <= 0 for n in (name, base) for i in range(rounds)):
        return None, None
    per, cores = [], []
    for i in range(rounds):
        r, b = at[(name, e, i)], at[(base, e, i)]
        per.append((r["workers_cpu_s"] / r["samples"]) / (b["workers_cpu_s"] / b["samples"]))
        # the loop's own share is per sample, the same in both: what is left is the serving
        cores.append((r["main_cpu_s"] - b["main_cpu_s"]) / max(r["wall_s"], 0.01))
    return round(statistics.median(per), 2), round(statistics.median(cores), 2)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--shard-size", type=int, default=64)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--latency-ms", default="0,30,100", help="comma-separated first-byte delays to sweep")
    ap.add_argument("--mbps", type=float, default=50.0, help="bandwidth per connection, MB/s")
    ap.add_argument("--rounds", type=int, default=3, help="round-robin runs of every loader per latency")
    ap.add_argument("--peers", default="litdata,mds", help="comma-separated peers to read (those installed)")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)

    import fsspec
    import s3fs

    import peer_formats as P

    wanted = [p for p in a.peers.split(",") if p]
    unknown = set(wanted) - set(P.MODULES)
    if unknown:
        raise ValueError(f"--peers {a.peers!r}: unknown {sorted(unknown)}; allowed: {sorted(P.MODULES)}")
    installed = P.available()
    notes = {p: f"{p}: not installed ({P.MODULES[p]} not importable; pip install -e '.[bench]')" for p in wanted if p not in installed}
    names = [p for p in wanted if p in installed]
    if "litdata" in names:
        notes["litdata"] = P.LITDATA_HTTP_NOTE
    if "mds" in names:
        notes["mds"] = P.MDS_FORK_NOTE
    rounds = max(1, a.rounds)

    tmp = Path(tempfile.mkdtemp(prefix="remote_speed-"))
    local = build(tmp, a.frames, a.shard_size, a.workers)
    manifest = json.loads((local / "manifest.json").read_text())
    # what an epoch downloads per loader: (shards, their bytes); ours: tar + table per shard
    listed = {"ours": (len(manifest["shards"]), sum(s["bytes"] + s["table"]["bytes"] for s in manifest["shards"]))}
    peer_dirs = write_peers(tmp, local, names, a.shard_size)
    listed.update({p: P.data_files(d) for p, d in peer_dirs.items()})
    moto, upstream = start_moto()
    env = Env(AWS_ACCESS_KEY_ID="bench", AWS_SECRET_ACCESS_KEY="bench", AWS_DEFAULT_REGION="us-east-1",
              AWS_ENDPOINT_URL=f"http://{upstream}").__enter__()
    proxy = NetProxy(upstream, 0.0, a.mbps * 1e6).start()
    try:
        s3fs.S3FileSystem.clear_instance_cache()
        fs = fsspec.filesystem("s3")  # moto directly: the uploads are not measured
        fs.makedirs("bench", exist_ok=True)  # moto keeps its buckets per process: a second run finds it
        fs.put(str(local) + "/", "bench/ds/", recursive=True)
        for p, d in peer_dirs.items():
            fs.put(str(d) + "/", f"bench/{p}/", recursive=True)
        s3fs.S3FileSystem.clear_instance_cache()
        env.set("AWS_ENDPOINT_URL", proxy.url)
        env.set("S3_ENDPOINT_URL", proxy.url)  # MDS's S3 client reads its endpoint from here (and nowhere else)
        runs, got = [], {}
        ms_list = [float(x) for x in a.latency_ms.split(",")]
        for ms in ms_list:
            proxy.latency = ms / 1000
            for i in range(rounds):
                for name, make in loaders(tmp / f"r{ms:g}-{i}", str(local), names, a.workers, proxy.url).items():
                    t = time.perf_counter()
                    loader = make()
                    open_s = round(time.perf_counter() - t, 3)
                    n_shards, size = listed["ours" if name in OURS else name]
                    for e in (1, 2):
                        proxy.reset()
                        r = epoch(loader)
                        st = proxy.stats()
                        remote = name != "local"
                        # epoch 2 iterates the same loader again: only epoch 1 waits for the dataset to be built
                        r["open_first_s"] = round(r["first_batch_s"] + (open_s if e == 1 else 0), 3)
                        r.update({"loader": name, "latency_ms": ms, "epoch": e, "round": i + 1, "open_s": open_s,
                                  "requests_per_shard": round(st["requests"] / n_shards, 2) if remote else None,
                                  "downloaded_per_listed": round(st["bytes_down"] / size, 3) if remote else None,
                                  "max_concurrency": st["max_concurrency"] if remote else None,
                                  "connections": st["connections"] if remote else None})
                        got[(name, ms, e, i)] = r
                        runs.append(r)
                    del loader
    finally:
        proxy.stop()
        moto.stop()
        env.__exit__()
        shutil.rmtree(tmp, ignore_errors=True)
    rows, peer_rows = [], []
    for ms in ms_list:
        at = {(n, e, i): r for (n, m, e, i), r in got.items() if m == ms}
        for e in (1, 2):
            for name in ("s3 plain", "s3 prefetch", "s3 cached"):
                rate, rate_rounds = _ratios(at, rounds, name, "local", e, "samples_per_s", True)
                first, first_rounds = _ratios(at, rounds, name, "local", e, "first_batch_s", False)
                cpu, server = _cpu_terms(at, rounds, name, "local", e)
                last = at[(name, e, rounds - 1)]
                rows.append({"latency_ms": ms, "epoch": e, "loader": name, "s3/local samples/s": rate, "rounds": rate_rounds,
                             "first batch s3/local": first, "first_rounds": first_rounds,
                             "workers CPU/sample s3/local": cpu, "server cores": server,
                             "requests/shard": last["requests_per_shard"], "bytes/listed": last["downloaded_per_listed"],
                             "workers RSS MB": last["workers_peak_rss_mb"]})
            for name in names:
                rate, rate_rounds = _ratios(at, rounds, "s3 cached", name, e, "samples_per_s", True)
                first, first_rounds = _ratios(at, rounds, "s3 cached", name, e, "first_batch_s", False)
                built, built_rounds = _ratios(at, rounds, "s3 cached", name, e, "open_first_s", False)
                cpu, _ = _cpu_terms(at, rounds, "s3 cached", name, e)
                last = at[(name, e, rounds - 1)]
                peer_rows.append({"latency_ms": ms, "epoch": e, "peer": name, "ours/peer samples/s": rate, "rounds": rate_rounds,
                                  "workers CPU/sample ours/peer": cpu,
                                  "goal": f">= {PEER_GOAL}", "met": rate >= PEER_GOAL,
                                  "first batch ours/peer": first, "first_rounds": first_rounds,
                                  "first_goal": f"<= {FIRST_GOAL}", "first_met": first <= FIRST_GOAL,
                                  "open+first ours/peer": built, "open_first_rounds": built_rounds, "open_first_met": built <= FIRST_GOAL,
                                  "peer requests/shard": last["requests_per_shard"], "peer bytes/listed": last["downloaded_per_listed"],
                                  "peer workers RSS MB": last["workers_peak_rss_mb"]})
    n, size = listed["ours"]
    print(f"\n{n} shards, {sum(s['samples'] for s in manifest['shards'])} samples, {size / 1e6:.1f} MB listed; "
          + "".join(f"{p} {listed[p][0]} shards, {listed[p][1] / 1e6:.1f} MB; " for p in names)
          + f"{a.workers} workers, {a.mbps:g} MB/s per connection, {rounds} round(s)")
    for line in notes.values():
        print(line)
    print_table(runs, ["latency_ms", "round", "loader", "epoch", "samples_per_s", "first_batch_s", "open_s", "open_first_s", "requests_per_shard",
                       "downloaded_per_listed", "max_concurrency", "connections", "workers_peak_rss_mb", "main_cpu_s", "workers_cpu_s",
                       "workers_cpu_ms_per_sample"])
    print()
    print_table(rows, list(rows[0]))
    if peer_rows:
        print()
        print_table(peer_rows, list(peer_rows[0]))
    out = {"shards": n, "listed_bytes": size, "listed": listed, "workers": a.workers, "mbps": a.mbps, "rounds": rounds,
           "peers": names, "notes": notes, "runs": runs, "rows": rows, "peer_rows": peer_rows}
    if a.json:
        a.json.write_text(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main()
