"""Smoke runs of the benchmark scripts at tiny sizes, so none rots (no timing assertions)."""

import json
import runpy
import sys
from pathlib import Path

TOOLS = Path(__file__).resolve().parents[1] / "tools" / "bench"


def run_tool(name: str, *args: str):
    sys.path.insert(0, str(TOOLS))
    try:
        mod = runpy.run_path(str(TOOLS / name), run_name="bench")
        return mod["main"](list(args))
    finally:
        sys.path.remove(str(TOOLS))


def test_convert_memory_smoke(tmp_path):
    rows = run_tool("convert_memory.py", "--lines", "200,400", "--plan-lines", "2000", "--workers", "1", "--json", str(tmp_path / "m.json"))
    assert [r["lines"] for r in rows] == [200, 400] and all(r["peak_rss_mb"] > 0 for r in rows)
    assert json.loads((tmp_path / "m.json").read_text())["rows"] == rows
