"""Every benchmark in one run: one table of ratios next to their goals + bench.json.

    python tools/bench/run_all.py --out bench_out [--quick] [--only convert,parts,stream,train,memory,append,remote]

Sizes are each benchmark's flags; pass them through with e.g. ``--convert "--frames 400"``.
Every ratio is measured against baselines measured in the same run, on this machine.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.metadata
import json
import os
import platform
import shlex
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from common import print_table, spread  # noqa: E402

ROOT = HERE.parent.parent
QUICK = {  # minimal sizes (the smoke test)
    "convert": "--frames 6 --repeats 1 --naive-objects 8 --shard-size 8 --workers 1",
    "parts": "--frames 6 --rounds 1 --workers 2",
    "stream": "--frames 4 --repeat 2 --shard-size 16 --naive-samples 16 --workers 1 --repeats 1",
    "train": "--samples 32 --cache-epochs 1 --workers 0",
    "memory": "--lines 100,200 --plan-lines 500 --stream-lines 100 --stream-samples 200 --every 50 --workers 1 --shard-size 64",
    "append": "--frames 4 --base-samples 2000 --history 2 --repeats 1 --workers 1",
    "remote": "--frames 6 --shard-size 8 --workers 1 --latency-ms 30 --rounds 1",
    "eval_memory": "--lines 2000,8000",
}
SMALL = {"remote": "--frames 60 --shard-size 32 --latency-ms 30"}  # make bench's size: bench-remote sweeps more


def _load(path: Path, name: str):
    """Import ``path`` under its own module name (its folder on sys.path), so spawn pools
    can pickle its functions by name."""
    if str(path.parent) not in sys.path:
        sys.path.insert(0, str(path.parent))
    return importlib.import_module(path.stem)


def machine() -> dict:
    info = {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(), "python": platform.python_version()}
    # the installed version, not ``import torch``: a process that has loaded torch makes its
    # pools spawn instead of fork (executors.pool_context), and every conversion timed
    # after it would pay its workers' imports as no `monobev-data convert` run does
    try:
        info["torch"] = importlib.metadata.version("torch")
    except importlib.metadata.PackageNotFoundError:
        info["torch"] = None
    try:
        info["load_avg_at_start"] = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        pass
    return info


def _train_cache(argv: list[str]) -> dict:
    return _load(HERE / "train_cache.py", "train_cache").main(argv)


def summarize(results: dict) -> list[dict]:
    """One row per ratio: benchmark, what it is, measured (from each contender's best
    time), goal, met, and where the benchmark pairs its rounds, the ratio's spread over them."""
    rows = []
    for r in results.get("convert", {}).get("rows", []):
        rows.append({"benchmark": f"convert {r['dataset']}", "ratio_is": "ours time / decode floor",
                     "measured": r["ours_vs_floor"], "goal": "<= 1.25", "met": r["ours_vs_floor"] <= 1.25,
                     "per_round": spread(r.get("ours_vs_floor_rounds", []))})
        for peer in ("litdata", "mds"):
            v = r.get(f"{peer}_vs_ours")
            if v is not None:
                rows.append({"benchmark": f"convert {r['dataset']}", "ratio_is": f"{peer} time / ours", "measured": v,
                             "goal": ">= 1.0", "met": v >= 1.0 if isinstance(v, (int, float)) else ""})
        if "ours_vs_fast_floor" in r:
            rows.append({"benchmark": f"convert {r['dataset']}", "ratio_is": "ours time / fastest same-pixel decode floor",
                         "measured": r["ours_vs_fast_floor"], "goal": "(info)", "met": "",
                         "per_round": spread(r.get("ours_vs_fast_floor_rounds", []))})
            rows.append({"benchmark": f"convert {r['dataset']}",
                         "ratio_is": f"the same, fixed costs apart (ours {r['ours_fixed_s']} s, floor {r['floor_fixed_s']} s, "
                                     f"start-up {r['startup_s']} s)",
                         "measured": r["less_fixed"], "goal": f"<= {r['goal_less_fixed']}", "met": r["met_less_fixed"]})
        rows.append({"benchmark": f"convert {r['dataset']}", "ratio_is": "ours obj/s / naive obj/s",
                     "measured": r["naive_vs_ours"], "goal": "(info)", "met": ""})
    for r in results.get("parts", {}).get("rows", []):
        one = r["shards"] < r["workers"]  # the common case for a small split: the parts must pay there
        rows.append({"benchmark": "convert parts",
                     "ratio_is": f"time every task whole / with parts, {r['shards']} shard{'s' * (r['shards'] != 1)}, "
                                 f"{r['workers']} workers (median of {r['rounds']})",
                     "measured": r["ratio"], "goal": "> 1.0" if one else "(info)", "met": r["ratio"] > 1.0 if one else "",
                     "per_round": spread(r["ratio_rounds"])})
    for r in results.get("stream", {}).get("raw_rows", []):
        rows.append({"benchmark": "stream raw", "ratio_is": r["ratio_is"], "measured": r["ratio"], "goal": r["goal"], "met": r["met"]})
    for r in results.get("stream", {}).get("rows", []):
        if r.get("unavailable"):
            rows.append({"benchmark": "stream", "ratio_is": f"ours / {r['loader']}", "measured": f"unavailable: {r['unavailable']}",
                         "goal": r.get("goal", ">= 1.0"), "met": ""})
        elif "ratio" in r:
            rows.append({"benchmark": "stream", "ratio_is": r["ratio_is"] + " samples/s", "measured": r["ratio"],
                         "goal": r.get("goal", "(info)"), "met": r.get("met", ""), "per_round": spread(r.get("rounds", []))})
    for name, d in results.get("stream", {}).get("pixels", {}).items():  # the own-decode rows' crops against ours
        rows.append({"benchmark": "stream pixels", "ratio_is": f"{name}: mean abs difference from our crops (max {d['max_abs']})",
                     "measured": d["mean_abs"], "goal": "(info)", "met": ""})
    t = results.get("train")
    if t:
        rows.append({"benchmark": "train", "ratio_is": "epoch w/o cache / with cache", "measured": t["ratio"],
                     "goal": ">= 20", "met": t["ratio"] >= 20})
    for r in results.get("append", {}).get("rows", []):
        rows.append({"benchmark": "versions", "ratio_is": r["what"], "measured": r["ratio"], "goal": r["goal"],
                     "met": r["met"], "per_round": spread(r.get("rounds", []))})
    for r in results.get("remote", {}).get("rows", []):
        where = f"remote {r['latency_ms']:g} ms"
        rows.append({"benchmark": where, "ratio_is": f"{r['loader']} / local samples/s, epoch {r['epoch']}",
                     "measured": r["s3/local samples/s"], "goal": ">= 0.97" if r["epoch"] == 2 else ">= 0.90",
                     "met": r["s3/local samples/s"] >= (0.97 if r["epoch"] == 2 else 0.90) if r["loader"] == "s3 cached" else ""})
        if r["loader"] == "s3 cached":  # where the CPU goes: the workers' per sample, and the server's on the same cores
            rows.append({"benchmark": where, "ratio_is": f"workers' CPU per sample, s3 cached / local, epoch {r['epoch']}",
                         "measured": r["workers CPU/sample s3/local"], "goal": "(info)", "met": ""})
            rows.append({"benchmark": where, "ratio_is": f"cores moto + proxy used, s3 cached, epoch {r['epoch']}",
                         "measured": r["server cores"], "goal": "(info)", "met": ""})
    for r in results.get("remote", {}).get("peer_rows", []):
        where = f"remote {r['latency_ms']:g} ms"
        rows.append({"benchmark": where, "ratio_is": f"ours (s3 cached) / {r['peer']} samples/s, epoch {r['epoch']}",
                     "measured": r["ours/peer samples/s"], "goal": r["goal"], "met": r["met"], "per_round": spread(r["rounds"])})
        rows.append({"benchmark": where, "ratio_is": f"workers' CPU per sample, ours (s3 cached) / {r['peer']}, epoch {r['epoch']}",
                     "measured": r["workers CPU/sample ours/peer"], "goal": "(info)", "met": ""})
        rows.append({"benchmark": where, "ratio_is": f"first batch ours (s3 cached) / {r['peer']}, epoch {r['epoch']}",
                     "measured": r["first batch ours/peer"], "goal": r["first_goal"], "met": r["first_met"],
                     "per_round": spread(r["first_rounds"])})
        if r["epoch"] == 1 and "open+first ours/peer" in r:
            rows.append({"benchmark": where, "ratio_is": f"dataset built + first batch, ours (s3 cached) / {r['peer']}, epoch 1",
                         "measured": r["open+first ours/peer"], "goal": r["first_goal"],
                         "met": r["open_first_met"], "per_round": spread(r["open_first_rounds"])})
    for note in results.get("remote", {}).get("notes", {}).values():
        rows.append({"benchmark": "remote", "ratio_is": note, "measured": "", "goal": "", "met": ""})
    for r in results.get("memory", {}).get("rows", []):
        rows.append({"benchmark": "memory", "ratio_is": f"{r['what']}: {r['to']} / {r['from']}", "measured": r["ratio"],
                     "goal": r["goal"], "met": r["met"]})
    for r in results.get("eval_memory", {}).get("rows", []):
        rows.append({"benchmark": "memory", "ratio_is": f"{r['what']}: {r['to']} / {r['from']}", "measured": r["ratio"],
                     "goal": r["goal"], "met": r["met"]})
    return rows


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("bench_out"))
    # parts right after convert: both time pools, which fork only before torch is loaded (train)
    ap.add_argument("--only", default="convert,parts,stream,train,memory,append,remote,eval_memory")
    ap.add_argument("--quick", action="store_true", help="minimal sizes (smoke run; ratios mean little)")
    for name in QUICK:
        ap.add_argument(f"--{name}", default="", help=f"extra flags for the {name} benchmark (quoted)")
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    mods = {"convert": "convert_speed.py", "parts": "parts_speed.py", "stream": "stream_speed.py", "memory": "memory.py",
            "append": "append_speed.py", "remote": "remote_speed.py", "eval_memory": "eval_memory.py"}
    results, seconds = {}, {}
    info = machine()
    for name in a.only.split(","):
        args = shlex.split(QUICK[name] if a.quick else SMALL.get(name, "")) + shlex.split(getattr(a, name))
        print(f"\n=== {name} {' '.join(args)}", flush=True)
        t = time.perf_counter()
        results[name] = _train_cache(args) if name == "train" else _load(HERE / mods[name], f"bench_{name}").main(args)
        seconds[name] = round(time.perf_counter() - t, 1)
    rows = summarize(results)
    print(f"\nmachine: {info['platform']}, {info['cpu_count']} CPUs, python {info['python']}, torch {info['torch']}")
    print_table(rows, ["benchmark", "ratio_is", "measured", "goal", "met", "per_round"])
    out = {"machine": info, "seconds": seconds, "table": rows, "results": results,
           "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    (a.out / "bench.json").write_text(json.dumps(out, indent=2, default=str))
    print(f"wrote {a.out / 'bench.json'}")
    return out


if __name__ == "__main__":
    main()
