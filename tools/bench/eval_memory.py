"""Peak memory of reading KITTI result files (issue 27 item 12: eval-kitti took 2.5 GB for
one 27 MB file of 300,000 lines): the parse must stream, so peak RSS grows with the arrays
it keeps, never with a list of Python objects per line.

    python tools/bench/eval_memory.py --lines 30000,120000

For each size and reader a fresh child process imports the evaluator, parses a 10-line
file (what loads lazily is then in the baseline), records its RSS, parses one result file
of that many lines and records its peak RSS (``VmHWM``, reset after the imports). Readers: the stream
(:func:`read_annos`, as eval-kitti does) and, for contrast, the whole file parsed into a
list of objects (eval-kitti before). Ratios, all within this run: the stream's peak growth
/ file size per size, the whole-file growth / the stream's, and the stream's growth at the
largest size / at the smallest over the line ratio (1.0: linear in the lines).
"""

from __future__ import annotations

import argparse
import json
import random
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import print_table  # noqa: E402

GOAL_PER_FILE_BYTE = 3.0  # peak growth / file size


def write_results(path: Path, lines: int, seed: int = 0) -> int:
    rnd = random.Random(seed)
    with open(path, "w") as f:
        for _ in range(lines):
            x1, y1 = rnd.uniform(0, 1100), rnd.uniform(0, 300)
            f.write(f"Car -1 -1 {rnd.uniform(-3, 3):.2f} {x1:.2f} {y1:.2f} {x1 + 80:.2f} {y1 + 50:.2f} 1.50 1.60 3.90 "
                    f"{rnd.uniform(-20, 20):.2f} 1.60 {rnd.uniform(5, 60):.2f} {rnd.uniform(-3, 3):.2f} {rnd.random():.4f}\n")
    return path.stat().st_size


_CHILD = """
import json, sys
from monobev_data.pipeline.eval.kitti_eval import Annos
from monobev_data.pipeline.eval.kitti_files import read_annos
from monobev_data.pipeline.sources.kitti import parse_label_file
def status_mb(key):
    with open("/proc/self/status") as f:
        return next(int(l.split()[1]) for l in f if l.startswith(key + ":")) / 1024
path, how, warm = sys.argv[1:4]
read_annos(warm, result=True)  # first use: whatever loads lazily is in the baseline
with open("/proc/self/clear_refs", "w") as f:
    f.write("5")  # resets the peak (VmHWM) to the current RSS: the imports' peak is not the parse's
base = status_mb("VmRSS")
if how == "stream":
    a = read_annos(path, result=True)
else:  # the whole file, then a list of objects (eval-kitti before the stream)
    a = Annos.from_objects(parse_label_file(open(path, "rb").read(), path, result=True))
peak = status_mb("VmHWM")
print(json.dumps({"objects": len(a), "base_mb": base, "peak_mb": peak}))
"""


def measure(path: Path, how: str, warm: Path) -> dict:
    out = subprocess.run([sys.executable, "-c", _CHILD, str(path), how, str(warm)], capture_output=True, text=True,
                         check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--lines", default="30000,120000", help="comma-separated result-file sizes (lines)")
    a = ap.parse_args(argv)
    sizes = [int(x) for x in a.lines.split(",")]
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        warm = Path(tmp) / "warm.txt"
        write_results(warm, 10)
        for n in sizes:
            p = Path(tmp) / f"r{n}.txt"
            size = write_results(p, n)
            growth = {how: max(0.0, (m := measure(p, how, warm))["peak_mb"] - m["base_mb"]) for how in ("stream", "whole")}
            runs.append({"lines": n, "file_mb": round(size / 2**20, 2), "peak_growth_mb": round(growth["stream"], 1),
                         "whole_file_growth_mb": round(growth["whole"], 1),
                         "growth_per_file_byte": round(growth["stream"] * 2**20 / size, 2),
                         "whole_vs_stream": round(growth["whole"] / growth["stream"], 1) if growth["stream"] else None})
    rows = [{"what": f"eval-kitti parse, {r['lines']} lines", "to": "peak RSS growth", "from": "file size",
             "ratio": r["growth_per_file_byte"], "goal": f"<= {GOAL_PER_FILE_BYTE:g}",
             "met": r["growth_per_file_byte"] <= GOAL_PER_FILE_BYTE} for r in runs]
    rows += [{"what": f"eval-kitti parse, {r['lines']} lines", "to": "whole-file parse growth", "from": "stream growth",
              "ratio": r["whole_vs_stream"], "goal": "(info)", "met": ""} for r in runs]
    if len(runs) > 1 and runs[0]["peak_growth_mb"] > 0:
        lin = (runs[-1]["peak_growth_mb"] / runs[0]["peak_growth_mb"]) / (runs[-1]["lines"] / runs[0]["lines"])
        rows.append({"what": "eval-kitti parse, largest vs smallest", "to": "growth ratio", "from": "line ratio",
                     "ratio": round(lin, 2), "goal": "<= 1.25 (linear or better)", "met": lin <= 1.25})
    print_table(runs, ["lines", "file_mb", "peak_growth_mb", "whole_file_growth_mb", "growth_per_file_byte"])
    print_table(rows, ["what", "to", "from", "ratio", "goal", "met"])
    return {"runs": runs, "rows": rows}


if __name__ == "__main__":
    main()
