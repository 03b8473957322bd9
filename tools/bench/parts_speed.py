"""What the run's last shards as parts pay: a conversion with them against every task whole.

    python tools/bench/parts_speed.py --frames 200 --workers 2 --rounds 5

The same synthetic KITTI source (``--frames``), converted by the local pool of
``--workers`` processes (a) as ``monobev-data convert`` runs it, the last ``--workers``
shards cut into parts (``convert.parts``), and (b) with every task run whole
(``Run.tail_parts=False``), in each shard layout of ``--shards``: 1 (fewer shards than
workers: a small split at the default shard size, e.g. KITTI val) and a few (the shard size
chosen from the source's object count so the plan has that many; the row says how many it
got). Each round runs (a) and
(b) back to back, their order alternating from round to round; the ratio is
time(whole) / time(parts) of each round (> 1: the parts pay), reported as the median and
the range over ``--rounds``, with each way's median CPU seconds (driver and workers: what
the parts cost) and, per round, the CPU seconds other processes took meanwhile
(``others_cpu_s``, from /proc/stat; on a shared machine the parts' gain shrinks as other
work takes the second core). Both must write the
same bytes: every round's shard and table sha256s are compared with the first's.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import print_table, spread  # noqa: E402


def _median(xs: list[float]) -> float:
    r = sorted(xs)
    return r[len(r) // 2] if len(r) % 2 else (r[len(r) // 2 - 1] + r[len(r) // 2]) / 2


def _cpu() -> float:
    t = os.times()  # the pool's workers count once the pool has waited for them, as it does
    return t.user + t.system + t.children_user + t.children_system


def _machine_busy() -> float | None:
    """CPU seconds every process on this machine has used so far (Linux: /proc/stat), or None."""
    try:
        with open("/proc/stat") as f:
            user, nice, system, _idle, _iowait, irq, softirq, steal = (int(x) for x in f.readline().split()[1:9])
    except (OSError, ValueError):
        return None
    return (user + nice + system + irq + softirq + steal) / os.sysconf("SC_CLK_TCK")


def _convert(src: Path, out: Path, shard_size: int, workers: int, tail_parts: bool) -> tuple[float, float, float | None, dict]:
    """(wall seconds, CPU seconds of this process and its workers, CPU seconds other
    processes took meanwhile (None: not known), the manifest)."""
    from monobev_data.pipeline.convert import Options, convert_kitti

    t, c, m = time.perf_counter(), _cpu(), _machine_busy()
    manifest = convert_kitti(str(src), str(out), Options("kitti", shard_size=shard_size), workers=workers,
                             progress=False, tail_parts=tail_parts).manifest
    wall, used, busy = time.perf_counter() - t, _cpu() - c, _machine_busy()
    return wall, used, None if m is None or busy is None else max(0.0, busy - m - used), manifest


def _written(manifest: dict) -> list[tuple]:
    """What must not depend on how the shards were run: each shard's and table's sha256."""
    return [(s["name"], s["sha256"], s["table"]["sha256"]) for s in manifest["shards"]]


def bench_layout(src: Path, tmp: Path, shard_size: int, workers: int, rounds: int) -> dict:
    times, cpu, others = {"parts": [], "whole": []}, {"parts": [], "whole": []}, []
    ratios, first, manifest = [], None, None
    load = os.getloadavg()[0]
    for r in range(rounds):
        order = ("parts", "whole") if r % 2 == 0 else ("whole", "parts")
        got, other = {}, 0.0
        for way in order:
            out = tmp / f"out-{shard_size}-{way}-{r}"
            got[way], used, busy, manifest = _convert(src, out, shard_size, workers, way == "parts")
            cpu[way].append(round(used, 3))
            other = None if busy is None or other is None else other + busy
            written = _written(manifest)
            if first is None:
                first = written
            if written != first:
                raise AssertionError(f"shard size {shard_size}, round {r}: {way} wrote other bytes than the first run")
            shutil.rmtree(out)
        for way in times:
            times[way].append(round(got[way], 3))
        ratios.append(round(got["whole"] / got["parts"], 3))
        others.append(None if other is None else round(other, 2))
    return {"shards": len(manifest["shards"]), "shard_size": shard_size, "objects": manifest["samples"],
            "workers": workers, "rounds": rounds, "parts_s": times["parts"], "whole_s": times["whole"],
            "parts_median_s": round(_median(times["parts"]), 3), "whole_median_s": round(_median(times["whole"]), 3),
            "parts_cpu_median_s": round(_median(cpu["parts"]), 3), "whole_cpu_median_s": round(_median(cpu["whole"]), 3),
            "ratio": round(_median(ratios), 3), "ratio_rounds": ratios, "same_bytes": True,
            "others_cpu_s": others, "load_1min": [round(load, 2), round(os.getloadavg()[0], 2)]}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=200, help="synthetic KITTI frames")
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--shards", default="1,3", help="shard layouts to time: shards in the plan (comma-separated)")
    ap.add_argument("--rounds", type=int, default=5, help="paired rounds per layout (order alternating)")
    ap.add_argument("--json", type=Path, help="write the result here")
    a = ap.parse_args(argv)
    from monobev_data.pipeline.defaults import DEFAULT_SHARD_SIZE
    from monobev_data.pipeline.synth.writers import write_kitti

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        src = tmp / "src"
        write_kitti(src, a.frames, 0, workers=max(1, a.workers))
        *_, probe = _convert(src, tmp / "probe", DEFAULT_SHARD_SIZE, 1, True)  # the object count, and warm file caches
        objects = probe["samples"]
        shutil.rmtree(tmp / "probe")
        rows = []
        for n in (int(x) for x in a.shards.split(",")):
            # a shard closes once it holds shard_size objects: ceil(objects / n) gives n shards
            # (frames are not split, so a shard may run over; the row says how many it got)
            size = DEFAULT_SHARD_SIZE if n <= 1 else max(1, math.ceil(objects / n))
            rows.append({"frames": a.frames, **bench_layout(src, tmp, size, a.workers, a.rounds)})
    for r in rows:
        r["per_round"] = spread(r["ratio_rounds"])
    print_table(rows, ["frames", "shards", "objects", "workers", "rounds", "parts_median_s", "whole_median_s", "ratio",
                       "per_round", "parts_cpu_median_s", "whole_cpu_median_s", "others_cpu_s", "same_bytes"])
    result = {"benchmark": "parts", "rows": rows}
    if a.json:
        a.json.write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
