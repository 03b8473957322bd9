"""The README's stock-reader snippet runs as written, on a KITTI and an SAV folder."""

from __future__ import annotations

import json
import re

import pytest

from conftest import ROOT
from monobev_data.pipeline import convert as C


def _snippet() -> str:
    text = (ROOT / "README.md").read_text()
    m = re.search(r"<!-- readers-snippet -->\n```python\n(.*?)```", text, re.S)
    assert m, "README.md lost its readers snippet"
    return m.group(1)


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    """Multi-shard KITTI and SAV folders of the synthetic generator (first shards without any
    out-of-range value: what broke Hugging Face's inference)."""
    from monobev_data.pipeline.synth.writers import write_kitti, write_sav

    d = tmp_path_factory.mktemp("readers")
    write_kitti(d / "k", 16, seed=1, size=(320, 120), workers=1)
    write_sav(d / "s", 6, seed=2, size=(320, 180), workers=1)
    C.convert_kitti(d / "k", d / "out/kitti", C.Options("kitti", shard_size=3), workers=1, progress=False)
    C.convert_sav(d / "s", d / "out/sav", C.Options("sav", shard_size=4), workers=1, progress=False)
    return d


def test_readme_readers_snippet(folders, monkeypatch):
    for mod in ("duckdb", "polars", "datasets", "webdataset"):
        pytest.importorskip(mod)
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_DATASETS_CACHE", str(folders / "hf"))
    monkeypatch.chdir(folders)
    k = json.loads((folders / "out/kitti/manifest.json").read_text())
    s = json.loads((folders / "out/sav/manifest.json").read_text())
    assert len(k["shards"]) >= 4 and len(s["shards"]) >= 3
    ns: dict = {}
    exec(compile(_snippet(), "README.md", "exec"), ns)  # noqa: S102 - our own README
    nk, n = k["samples"], k["samples"] + s["samples"]
    assert ns["table"].num_rows == nk and ns["table"].schema.field("distance").type == "double"
    assert ns["lazy"].count_rows() == n
    assert len(ns["cars"]) == sum(1 for r in ns["table"].to_pylist() if r["class"] == "Car")
    assert ns["far"].height == sum(1 for r in ns["table"].to_pylist() if r["location"][2] > 30)
    assert ns["hf_rows"].num_rows == nk and "members" in ns["hf_rows"].column_names
    crops = ns["hf_crops"]
    assert crops.num_rows == n and crops[0]["front.jpg"].size == (224, 224)
    assert crops[0]["json"]["location"] is not None and crops[-1]["json"]["dataset"] == "sav"
    assert crops[-1]["top.jpg"].size == (224, 224) and crops[0]["top.jpg"] is None  # SAV's top crops kept, KITTI has none
    assert crops[-1]["json"]["distance"] is not None and crops[0]["json"]["P2"] is not None
    samples = list(ns["stream"])
    assert len(samples) == n and samples[0]["front.jpg"].shape == (224, 224, 3) and "top.jpg" in samples[-1]
    assert ns["manifest"]["version"] == 3 and ns["manifest"]["samples"] == nk


@pytest.mark.parametrize("first", ["kitti", "sav"])
def test_hugging_faces_one_liner_on_any_folder_in_either_order(folders, monkeypatch, first):
    datasets = pytest.importorskip("datasets")
    import glob

    from monobev_data import hf_features

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_DATASETS_CACHE", str(folders / f"hf_{first}"))
    order = ["kitti", "sav"] if first == "kitti" else ["sav", "kitti"]
    urls = [str(folders / "out" / d) for d in order]
    tars = [t for u in urls for t in sorted(glob.glob(f"{u}/shards/*.tar"))]
    for data_files, feature_urls in ((tars, urls), (sorted(glob.glob(f"{urls[0]}/shards/*.tar")), urls[:1])):
        ds = datasets.load_dataset("webdataset", data_files=data_files, features=hf_features(*feature_urls), split="train")
        want = sum(json.loads((folders / "out" / d / "manifest.json").read_text())["samples"]
                   for d in order[:len(feature_urls)])
        assert ds.num_rows == want
        rows = ds.to_list()
        assert all(isinstance(r["json"]["out_of_range"], list) for r in rows)
        assert {r["json"]["dataset"] for r in rows} == set(order[:len(feature_urls)])
        sav = [r for r in rows if r["json"]["dataset"] == "sav"]
        assert all(r["top.jpg"] is not None and r["json"]["yaw_deg"] is not None for r in sav)
    with pytest.raises(ValueError, match="at least one dataset"):
        hf_features()
