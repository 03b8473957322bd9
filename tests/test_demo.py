"""`monobev-data demo` at a tiny setting: what it leaves on disk and what it prints."""

from __future__ import annotations

from pathlib import Path

import torch
from typer.testing import CliRunner

from monobev_data.pipeline.cli import app


def _du(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def test_demo_is_small_and_says_where_it_ended(tmp_path):
    out = tmp_path / "d"
    r = CliRunner().invoke(app, ["demo", "--out", str(out), "--kitti-frames", "6", "--sav-frames", "4", "--workers", "1",
                                 "--epochs", "6"])
    assert r.exit_code == 0, r.output
    lines = r.output.strip().splitlines()
    assert lines[-1].startswith("done in ") and lines[-1].endswith(f" s, pictures in {out / 'pictures'}"), lines[-1]
    for label in ("stage 0 (KITTI+SAV)", "stage 1 (SAV)", "stage 1 (KITTI)", "stage 2 (KITTI)"):
        assert f"{label}: " in r.output, label
    # per-epoch lines condensed to each run's first and last epoch
    assert sum(" epoch " in ln and " train " in ln for ln in lines) == 2 * 4, r.output
    assert len(lines) < 75, len(lines)
    # one checkpoint left, the demo's model, weights only; nothing else of that size
    kept = sorted(p.relative_to(out).as_posix() for p in out.rglob("*.pt"))
    assert kept == ["runs/kitti_stage2/best.pt"], kept
    assert not {"optimizer", "resume"} & set(torch.load(out / kept[0], weights_only=True))
    assert _du(out) < 70e6, _du(out)
