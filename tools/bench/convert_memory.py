"""Peak RSS of `convert sav` at growing annotation sizes (issue 4: it must stay flat).

    python tools/bench/convert_memory.py --lines 10000,50000,200000 --workers 2

Each size is converted by a fresh `monobev-data convert sav` process; the peak RSS of the
largest process (parent or worker) is reported with its ratio to the smallest size.
Also times planning alone on a --plan-lines annotation file (bounded memory, seconds).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import cli, print_table, run_child, timed, write_sav_lines  # noqa: E402


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--lines", default="10000,50000,200000", help="comma-separated annotation line counts")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--shard-size", type=int, default=4096)
    ap.add_argument("--plan-lines", type=int, default=1_000_000, help="annotation lines for the planning-only timing")
    ap.add_argument("--json", type=Path, help="write the rows here")
    a = ap.parse_args(argv)
    sizes = [int(s) for s in a.lines.split(",")]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in sizes:
            src = write_sav_lines(Path(tmp) / f"src{n}", n)
            wall, rss = run_child(cli() + ["convert", "sav", str(src), str(Path(tmp) / f"out{n}"), "--workers", str(a.workers),
                                           "--shard-size", str(a.shard_size)])
            rows.append({"lines": n, "wall_s": round(wall, 1), "lines_per_s": round(n / wall), "peak_rss_mb": round(rss)})
        from monobev_data.pipeline.convert import plan

        src = plan.Store(str(write_sav_lines(Path(tmp) / "plan", a.plan_lines, frames=2)))
        t, tasks = timed(plan.plan_sav, src, ["annotations.txt"], "train", plan.Options("sav", shard_size=a.shard_size))
        for r in rows:
            r["rss_vs_smallest"] = round(r["peak_rss_mb"] / rows[0]["peak_rss_mb"], 2)
    print_table(rows, ["lines", "wall_s", "lines_per_s", "peak_rss_mb", "rss_vs_smallest"])
    print(f"planning {a.plan_lines} lines: {t:.2f} s, {len(tasks)} shard tasks")
    if a.json:
        a.json.write_text(json.dumps({"rows": rows, "plan_s": t}, indent=2))
    return rows


if __name__ == "__main__":
    main()
