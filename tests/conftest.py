"""Shared fixtures: the real sample data in ../shared/data (skipped cleanly where absent)."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
KITTI_SAMPLE = SHARED / "kitti_sample"
KITTI_SPLITS = SHARED / "kitti_splits"
SAV_SAMPLE = SHARED / "sav_sample"


def _need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"real sample data not present at {path}")
    return path


@pytest.fixture
def kitti_root() -> Path:
    return _need(KITTI_SAMPLE)


@pytest.fixture
def kitti_splits_dir() -> Path:
    return _need(KITTI_SPLITS)


@pytest.fixture
def sav_root() -> Path:
    return _need(SAV_SAMPLE)
