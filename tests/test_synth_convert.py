"""The converter accepts the synthetic generator's output unchanged, with zero rejects."""

import json

from monobev_data.pipeline import convert as C
from monobev_data.pipeline.synth.writers import write_kitti, write_sav


def test_synthetic_sets_convert_with_zero_rejects(tmp_path):
    write_kitti(tmp_path / "k", 8, seed=3, size=(621, 188))
    write_sav(tmp_path / "s", 4, seed=4, size=(480, 270))
    mk = C.convert_kitti(tmp_path / "k", tmp_path / "ko", C.Options("kitti"), splits=["train", "val"], workers=1, progress=False).manifest
    ms = C.convert_sav(tmp_path / "s", tmp_path / "so", C.Options("sav"), workers=1, progress=False).manifest
    assert mk["rejected"] == ms["rejected"] == {"objects": 0, "files": 0}
    assert mk["splits"]["train"]["samples"] > 0 and mk["splits"]["val"]["samples"] > 0 and ms["samples"] > 0
    assert mk["rejects"] == ms["rejects"] == [] and not (tmp_path / "ko/rejects").exists()
    labels = sum(1 for p in (tmp_path / "k/training/label_2").glob("*.txt") for ln in p.read_text().splitlines() if not ln.startswith("DontCare"))
    assert mk["samples"] == labels  # every labeled object became a sample
    lines = sum(1 for ln in (tmp_path / "s/annotations.txt").read_text().splitlines() if ln.strip())
    assert ms["samples"] == lines
    assert json.loads((tmp_path / "so/manifest.json").read_text())["shards"][0]["samples"] == lines
