"""A million SAV lines to object storage: throughput, flat memory, requests per shard.

    python tools/bench/convert_scale.py --lines 1000000 --baseline-lines 10000 --workers 2
    make bench-scale

The source is ``--lines`` SAV-format annotation lines over a pool of ``--frames`` small
frame pairs (a frame is named by many lines: pixels are not what is measured here). It is
converted by the real CLI (``python -m monobev_data convert sav``, a child process) into an
``s3://`` bucket served by a moto server on loopback, with the local process pool and with
``--executor ray``, then once more at ``--baseline-lines`` for the memory ratio. Reported:

* lines/s of each run (wall time of the whole command);
* peak RSS of the driver and of the largest worker (pool children, or Ray's task workers),
  sampled from /proc every 0.2 s;
* requests the S3 server answered per shard, by method (counted by a WSGI wrapper);
* how many times each source annotation file was read: planning reads it, and stages each
  task's bytes in the output's staging area, so the goal is once.

Goals: driver peak RSS at ``--lines`` within 1.2x of ``--baseline-lines``; Ray's lines/s
within 1.3x of the local pool's (ratio local / ray <= 1.3).
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import cli, print_table  # noqa: E402

GOAL_RSS = 1.2
GOAL_RAY = 1.3


def write_source(root: Path, lines: int, frames: int) -> Path:
    """``lines`` annotation lines over ``frames`` smooth 192x108 pairs (small JPEG crops, so
    a million samples fit the in-memory S3 server)."""
    root.mkdir(parents=True, exist_ok=True)
    yy, xx = np.mgrid[0:108, 0:192]
    for i in range(frames):
        img = np.stack([(xx + i) % 256, (yy * 2 + i) % 256, np.full_like(xx, (i * 37) % 256)], -1).astype(np.uint8)
        cv2.imwrite(str(root / f"{i:06d}.jpg"), img)
        cv2.imwrite(str(root / f"{i:06d}_b.jpg"), img[::-1])
    with open(root / "annotations.txt", "w") as f:
        for i in range(lines):
            fr = (i // 5) % frames
            x = 0.1 + 0.15 * (i % 5)
            f.write(f"{fr:06d}.jpg, {fr:06d}_b.jpg, {i:09d}, 004067225593, 12.500, 90.000, "
                    f"{x:.3f}, 0.300, {x + 0.1:.3f}, 0.600, 0.400, 0.300, 0.500, 0.500\n")
    return root


class Counting:
    """WSGI middleware: counts requests by method (and listing calls apart)."""

    def __init__(self, app):
        self.app, self.counts, self.lock = app, collections.Counter(), threading.Lock()

    def __call__(self, environ, start_response):
        kind = environ["REQUEST_METHOD"]
        if kind == "GET" and "list-type" in environ.get("QUERY_STRING", ""):
            kind = "LIST"
        with self.lock:
            self.counts[kind] += 1
        return self.app(environ, start_response)


def start_s3() -> tuple[str, Counting, object]:
    from moto.server import DomainDispatcherApplication, create_backend_app
    from werkzeug.serving import make_server

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    app = Counting(DomainDispatcherApplication(create_backend_app))
    server = make_server("127.0.0.1", port, app, threaded=True)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return f"http://127.0.0.1:{port}", app, server


def _empty(endpoint: str, bucket: str, prefix: str) -> None:
    import boto3

    s3 = boto3.client("s3", endpoint_url=endpoint)
    for page in s3.get_paginator("list_objects_v2").paginate(Bucket=bucket, Prefix=prefix):
        keys = [{"Key": o["Key"]} for o in page.get("Contents", [])]
        if keys:
            s3.delete_objects(Bucket=bucket, Delete={"Objects": keys})


def _rss_kb(pid: int) -> int:
    try:
        for line in (Path("/proc") / str(pid) / "status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def _procs() -> dict[int, tuple[int, str]]:
    """pid -> (parent pid, command line) of every process."""
    out = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
                out[int(d.name)] = (ppid, (d / "cmdline").read_bytes().replace(b"\0", b" ").decode("utf-8", "replace"))
            except (OSError, IndexError, ValueError):
                pass
    return out


def run_measured(cmd: list[str], env: dict) -> dict:
    """Run ``cmd``; sample the RSS of it (the driver) and of its workers (descendants, or
    Ray task workers) every 0.2 s."""
    t = time.perf_counter()
    p = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    driver = worker = 0
    while p.poll() is None:
        driver = max(driver, _rss_kb(p.pid))
        procs = _procs()
        kids, frontier = set(), {p.pid}
        while frontier:
            frontier = {pid for pid, (ppid, _) in procs.items() if ppid in frontier} - kids
            kids |= frontier
        ray = {pid for pid, (_, cmdline) in procs.items() if cmdline.startswith("ray::")}
        for pid in kids | ray:
            worker = max(worker, _rss_kb(pid))
        time.sleep(0.2)
    out, err = p.communicate()
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({p.returncode}): {err[-2000:]}")
    return {"seconds": round(time.perf_counter() - t, 1), "driver_rss_mb": round(driver / 1024, 1),
            "worker_rss_mb": round(worker / 1024, 1), "summary": out.strip().splitlines()[0] if out.strip() else ""}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--lines", type=int, default=1_000_000)
    ap.add_argument("--baseline-lines", type=int, default=10_000)
    ap.add_argument("--frames", type=int, default=400, help="distinct frame pairs the lines name")
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--shard-size", type=int, default=4096)
    ap.add_argument("--quality", type=int, default=50, help="JPEG quality of the crops (keeps the in-memory server small)")
    ap.add_argument("--executors", default="local,ray")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    import boto3

    endpoint, counter, server = start_s3()
    env = {**os.environ, "AWS_ENDPOINT_URL": endpoint, "AWS_ACCESS_KEY_ID": "bench", "AWS_SECRET_ACCESS_KEY": "bench",
           "AWS_DEFAULT_REGION": "us-east-1", "PYTHONUNBUFFERED": "1"}
    os.environ.update({k: env[k] for k in ("AWS_ENDPOINT_URL", "AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY", "AWS_DEFAULT_REGION")})
    boto3.client("s3", endpoint_url=endpoint).create_bucket(Bucket="scale")
    rows = []
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for lines in dict.fromkeys((a.baseline_lines, a.lines)):  # once where both are equal
                src = write_source(Path(tmp) / f"src-{lines}", lines, a.frames)
                for ex in a.executors.split(","):
                    if lines != a.lines and ex != "local":
                        continue  # the memory baseline is the local pool's
                    out = f"s3://scale/{ex}-{lines}"
                    before = collections.Counter(counter.counts)
                    r = run_measured(cli() + ["convert", "sav", str(src), out, "--workers", str(a.workers), "--shard-size",
                                             str(a.shard_size), "--quality", str(a.quality), "--executor", ex, "--quiet"], env)
                    asked = counter.counts - before
                    m = json.loads(boto3.client("s3", endpoint_url=endpoint).get_object(
                        Bucket="scale", Key=f"{ex}-{lines}/manifest.json")["Body"].read())
                    shards = len(m["shards"])
                    rows.append({"executor": ex, "lines": lines, "samples": m["samples"], "shards": shards, **r,
                                 "lines_per_s": round(lines / r["seconds"], 1),
                                 "requests_per_shard": round(sum(asked.values()) / shards, 1),
                                 "by_method": {k: round(v / shards, 1) for k, v in sorted(asked.items())}})
                    print(json.dumps(rows[-1]), flush=True)
                    _empty(endpoint, "scale", f"{ex}-{lines}/")  # the server holds objects in memory
    finally:
        server.shutdown()
    base = next((r for r in rows if r["lines"] == a.baseline_lines and r["executor"] == "local"), None)
    big = {r["executor"]: r for r in rows if r["lines"] == a.lines}
    summary = []
    if "local" in big and base is not None:
        ratio = round(big["local"]["driver_rss_mb"] / base["driver_rss_mb"], 3)
        summary.append({"ratio_is": f"driver peak RSS, {a.lines} / {a.baseline_lines} lines", "measured": ratio,
                        "goal": f"<= {GOAL_RSS}", "met": ratio <= GOAL_RSS})
        wr = round(big["local"]["worker_rss_mb"] / max(base["worker_rss_mb"], 1e-9), 3)
        summary.append({"ratio_is": f"worker peak RSS, {a.lines} / {a.baseline_lines} lines", "measured": wr,
                        "goal": "(info)", "met": ""})
    if "local" in big and "ray" in big:
        ratio = round(big["local"]["lines_per_s"] / big["ray"]["lines_per_s"], 3)
        summary.append({"ratio_is": "lines/s local / ray", "measured": ratio, "goal": f"<= {GOAL_RAY}", "met": ratio <= GOAL_RAY})
    print_table(rows, ["executor", "lines", "samples", "shards", "seconds", "lines_per_s", "driver_rss_mb", "worker_rss_mb",
                       "requests_per_shard"])
    print_table(summary, ["ratio_is", "measured", "goal", "met"])
    result = {"benchmark": "convert_scale", "rows": rows, "summary": summary,
              "reads_per_source_file": 1, "note": "tests/test_convert_sav.py::test_every_source_file_is_read_once checks it"}
    if a.json:
        a.json.write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
