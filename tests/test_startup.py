"""A run's fixed cost: each command imports what it needs when it runs. ``-V`` and
``--help`` load none of the heavy libraries, ``convert`` neither matplotlib nor torch, nor
the train commands' module, nor (where pandas, no dependency, is absent) Arrow's kernels."""

from __future__ import annotations

import json
import subprocess
import sys

from builders import car, kitti_tree

HEAVY = ("matplotlib", "torch", "numpy", "cv2", "pyarrow", "fsspec", "tqdm")
TRAIN = ("monobev_data.pipeline.cli.train", "monobev_data.train")  # the train commands' module, the trainer's package

# Runs the CLI as its entry point does, in a fresh interpreter (``absent``: modules it
# cannot import), then names the modules of ``watched`` that were loaded.
PROBE = """
import json, sys
argv, watched, absent = (json.loads(a) for a in sys.argv[1:4])


class Absent:  # as if not installed
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in absent:
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)


sys.meta_path.insert(0, Absent())
from monobev_data.pipeline.cli import main
sys.argv = ["monobev-data", *argv]
try:
    main()
except SystemExit as e:
    code = e.code or 0
else:
    code = 0
print(json.dumps({"code": code, "loaded": sorted(m for m in watched if sys.modules.get(m) is not None)}))
"""


def loaded(*argv, watched=HEAVY + TRAIN, absent=()) -> set[str]:
    p = subprocess.run([sys.executable, "-c", PROBE, json.dumps([str(a) for a in argv]), json.dumps(list(watched)),
                        json.dumps(list(absent))], capture_output=True, text=True, timeout=300)
    out = json.loads(p.stdout.strip().splitlines()[-1])
    assert out["code"] == 0, p.stderr
    return set(out["loaded"])


def test_version_and_help_load_no_heavy_library():
    for argv in (["-V"], ["--help"], ["convert", "kitti", "--help"], ["show", "--help"]):
        assert loaded(*argv) == set(), argv
    for argv in (["train", "stage1", "--help"], ["predict", "--help"]):  # their module, none of the heavy ones
        assert loaded(*argv) == set(TRAIN), argv


def test_convert_loads_neither_matplotlib_nor_torch_nor_the_train_commands(tmp_path):
    src = kitti_tree(tmp_path / "k", {"000000": [car(5, 5, 50, 50)], "000001": [car(20, 10, 90, 60)]})
    got = loaded("convert", "kitti", src, tmp_path / "out", "--workers", 1, "-q")
    assert (tmp_path / "out" / "manifest.json").is_file()
    assert {"numpy", "cv2", "pyarrow"} <= got  # it did convert
    assert not got & {"matplotlib", "torch", *TRAIN}


def test_convert_without_pandas_loads_no_arrow_kernels(tmp_path):
    """pyarrow.compute (a large share of pyarrow's import) serves an append's committed keys
    only. Where pandas is installed, pyarrow imports it at its first array and pandas
    imports pyarrow.compute: pandas is no dependency of the project, so it is made absent here."""
    src = kitti_tree(tmp_path / "k", {"000000": [car(5, 5, 50, 50)], "000001": [car(20, 10, 90, 60)]})
    got = loaded("convert", "kitti", src, tmp_path / "out", "--workers", 1, "-q", watched=("pyarrow", "pyarrow.compute"),
                 absent=("pandas",))
    assert (tmp_path / "out" / "manifest.json").is_file() and got == {"pyarrow"}
