"""Peak RSS of conversion at growing sizes and RSS of the streaming reader over a long epoch
(issue 7, item 4; both must stay flat).

    python tools/bench/memory.py --lines 1000,3000,9000 --stream-samples 6000

* conversion: ``convert_memory.main`` (a fresh ``convert sav`` process per size; peak RSS of
  the largest process); ratio = peak RSS at the largest size / at the smallest.
* streaming: a child process iterates ``open_dataset`` (decode=True, one process) over
  ``--stream-samples`` samples (epochs repeat over a ``--stream-lines`` dataset) and records
  its VmRSS every ``--every`` samples; ratio = last / first recorded RSS (the first after
  ``--every`` samples, so imports and the first shard are in the baseline).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import convert_memory  # noqa: E402
from common import print_table, write_sav_lines  # noqa: E402

GOAL_FLAT = 1.25  # "flat": growth of the largest over the smallest


def _vm_rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return 0.0


def stream_child(url: str, samples: int, every: int) -> list[dict]:
    """Run in the child: iterate the reader, return [(samples seen, RSS MB)]."""
    from monobev_data.pipeline.format.stream import open_dataset

    ds = open_dataset(url)
    out, n, epoch = [], 0, 0
    while n < samples:
        ds.set_epoch(epoch)
        for item in ds:
            assert item["front"].shape == (224, 224, 3)
            n += 1
            if n % every == 0:
                out.append({"samples": n, "rss_mb": round(_vm_rss_mb(), 1)})
            if n >= samples:
                break
        epoch += 1
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--lines", default="1000,3000,9000", help="conversion sizes (annotation lines)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--shard-size", type=int, default=1024)
    ap.add_argument("--plan-lines", type=int, default=50_000)
    ap.add_argument("--stream-lines", type=int, default=3000, help="samples in the streamed dataset")
    ap.add_argument("--stream-samples", type=int, default=6000, help="samples the reader delivers in all")
    ap.add_argument("--every", type=int, default=500)
    ap.add_argument("--child", nargs=3, metavar=("URL", "SAMPLES", "EVERY"), help=argparse.SUPPRESS)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    if a.child:
        print(json.dumps(stream_child(a.child[0], int(a.child[1]), int(a.child[2]))))
        return {}

    conv_rows = convert_memory.main(["--lines", a.lines, "--workers", str(a.workers), "--shard-size", str(a.shard_size),
                                     "--plan-lines", str(a.plan_lines)])
    conv_ratio = conv_rows[-1]["peak_rss_mb"] / conv_rows[0]["peak_rss_mb"]

    from monobev_data.pipeline.convert import Options, convert_sav

    with tempfile.TemporaryDirectory() as tmp:
        src = write_sav_lines(Path(tmp) / "src", a.stream_lines)
        url = str(Path(tmp) / "shards")
        convert_sav(str(src), url, Options("sav", shard_size=a.shard_size), workers=a.workers, progress=False)
        out = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--child", url, str(a.stream_samples), str(a.every)],
                             capture_output=True, text=True)
        if out.returncode != 0:
            raise RuntimeError(f"stream child failed: {out.stderr[-2000:]}")
        trace = json.loads(out.stdout.strip().splitlines()[-1])
    stream_ratio = trace[-1]["rss_mb"] / trace[0]["rss_mb"]
    print("streaming reader RSS (one process, decode=True):")
    print_table(trace, ["samples", "rss_mb"])
    summary = [
        {"what": "convert peak RSS", "from": f"{conv_rows[0]['lines']} lines", "to": f"{conv_rows[-1]['lines']} lines",
         "mb_from": conv_rows[0]["peak_rss_mb"], "mb_to": conv_rows[-1]["peak_rss_mb"], "ratio": round(conv_ratio, 3)},
        {"what": "stream RSS", "from": f"{trace[0]['samples']} samples", "to": f"{trace[-1]['samples']} samples",
         "mb_from": trace[0]["rss_mb"], "mb_to": trace[-1]["rss_mb"], "ratio": round(stream_ratio, 3)},
    ]
    for r in summary:
        r["goal"], r["met"] = f"<= {GOAL_FLAT}", r["ratio"] <= GOAL_FLAT
    print_table(summary, ["what", "from", "to", "mb_from", "mb_to", "ratio", "goal", "met"])
    result = {"benchmark": "memory", "convert": conv_rows, "stream": trace, "rows": summary}
    if a.json:
        a.json.write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
