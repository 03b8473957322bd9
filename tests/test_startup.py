"""A run's fixed cost: each command imports what it needs when it runs. ``-V`` and
``--help`` load none of the heavy libraries, ``convert`` neither matplotlib nor torch."""

from __future__ import annotations

import json
import subprocess
import sys

from builders import car, kitti_tree

HEAVY = ("matplotlib", "torch", "numpy", "cv2", "pyarrow", "fsspec", "tqdm")

# Runs the CLI as its entry point does, in a fresh interpreter, then names the heavy
# libraries that were loaded.
PROBE = """
import json, sys
from monobev_data.pipeline.cli import main
argv, heavy = json.loads(sys.argv[1]), set(json.loads(sys.argv[2]))
sys.argv = ["monobev-data", *argv]
try:
    main()
except SystemExit as e:
    code = e.code or 0
else:
    code = 0
print(json.dumps({"code": code, "loaded": sorted({m.split(".")[0] for m in sys.modules} & heavy)}))
"""


def loaded(*argv) -> set[str]:
    p = subprocess.run([sys.executable, "-c", PROBE, json.dumps([str(a) for a in argv]), json.dumps(HEAVY)],
                       capture_output=True, text=True, timeout=300)
    out = json.loads(p.stdout.strip().splitlines()[-1])
    assert out["code"] == 0, p.stderr
    return set(out["loaded"])


def test_version_and_help_load_no_heavy_library():
    for argv in (["-V"], ["--help"], ["convert", "kitti", "--help"], ["train", "stage1", "--help"], ["show", "--help"]):
        assert loaded(*argv) == set(), argv


def test_convert_loads_neither_matplotlib_nor_torch(tmp_path):
    src = kitti_tree(tmp_path / "k", {"000000": [car(5, 5, 50, 50)], "000001": [car(20, 10, 90, 60)]})
    got = loaded("convert", "kitti", src, tmp_path / "out", "--workers", 1, "-q")
    assert (tmp_path / "out" / "manifest.json").is_file()
    assert {"numpy", "cv2", "pyarrow"} <= got  # it did convert
    assert not got & {"matplotlib", "torch"}
