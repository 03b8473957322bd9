"""The README's stock-reader snippet runs as written, on a KITTI and an SAV folder."""

from __future__ import annotations

import re

import pytest

from builders import car, kitti_tree, sav_folder, sav_line
from conftest import ROOT
from monobev_data.pipeline import convert as C


def _snippet() -> str:
    text = (ROOT / "README.md").read_text()
    m = re.search(r"<!-- readers-snippet -->\n```python\n(.*?)```", text, re.S)
    assert m, "README.md lost its readers snippet"
    return m.group(1)


def test_readme_readers_snippet(tmp_path, monkeypatch):
    for mod in ("duckdb", "polars", "datasets", "webdataset"):
        pytest.importorskip(mod)
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_DATASETS_CACHE", str(tmp_path / "hf"))
    frames = {f"{i:06d}": [car(5, 5, 60, 50, z=20.0 + 5 * i), car(70, 10, 120, 60, cls="Van", z=40.0)] for i in range(4)}
    C.convert_kitti(kitti_tree(tmp_path / "k", frames), tmp_path / "out/kitti", C.Options("kitti", shard_size=3),
                    workers=1, progress=False)
    lines = [sav_line(f"{i:06d}.jpg", f"{i:06d}_b.jpg", vid=v) for i in range(3) for v in range(2)]
    C.convert_sav(sav_folder(tmp_path / "s", lines), tmp_path / "out/sav", C.Options("sav", shard_size=4),
                  workers=1, progress=False)
    monkeypatch.chdir(tmp_path)
    ns: dict = {}
    exec(compile(_snippet(), "README.md", "exec"), ns)  # noqa: S102 - our own README
    assert ns["table"].num_rows == 8 and ns["table"].schema.field("distance").type == "double"
    assert ns["lazy"].count_rows() == 8 + 6
    assert len(ns["cars"]) == 4 and all(len(loc) == 3 for _, loc in ns["cars"])
    assert ns["far"].height == 4 + 1  # the Vans at 40 m and the Car at 35 m
    assert ns["hf_rows"].num_rows == 8 and "members" in ns["hf_rows"].column_names
    crops = ns["hf_crops"]
    assert crops.num_rows == 14 and crops[0]["front.jpg"].size == (224, 224)
    assert crops[0]["json"]["location"] is not None and crops[-1]["json"]["dataset"] == "sav"
    samples = list(ns["stream"])
    assert len(samples) == 14 and samples[0]["front.jpg"].shape == (224, 224, 3) and "top.jpg" in samples[-1]
    assert ns["manifest"]["version"] == 3 and ns["manifest"]["samples"] == 8
