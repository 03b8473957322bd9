"""Issue 27's edges beyond a conversion's inputs: a dataset's own files that are not regular
or not bounded, documents nested too deep, values that do not fit, storage that stalls,
secrets that must stay where they are. Each case through the real CLI where a user meets
it: one line, exit 1, no traceback (docs/reliability.md)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from typer.testing import CliRunner

from builders import car, kitti_tree
from monobev_data.pipeline.cli import app
from monobev_data.pipeline.storage.files import MAX_DOCUMENT_BYTES

runner = CliRunner()


def _run(*args) -> tuple[int, str]:
    r = runner.invoke(app, [str(a) for a in args])
    return r.exit_code, r.output


def _last(output: str) -> str:
    return output.strip().splitlines()[-1].rsplit("\r", 1)[-1].strip()


@pytest.fixture
def dataset(tmp_path) -> Path:
    src = kitti_tree(tmp_path / "kitti", {f: [car(10, 10, 60, 50)] for f in ("000000", "000001")})
    out = tmp_path / "out"
    code, output = _run("convert", "kitti", src, out, "--workers", 1, "--quiet")
    assert code == 0, output
    return out


def _shard(out: Path) -> Path:
    return out / json.loads((out / "manifest.json").read_text())["shards"][0]["name"]


# --- item 6: only regular files, read within bounds ------------------------------------
@pytest.mark.parametrize("command", ["verify", "log"])
def test_a_manifest_that_is_dev_zero_is_refused(dataset, command):
    (dataset / "manifest.json").unlink()
    (dataset / "manifest.json").symlink_to("/dev/zero")
    code, output = _run(command, dataset)
    assert code == 1 and "Traceback" not in output
    assert _last(output) == (f"error: {dataset}/manifest.json: not a regular file (a character device); "
                             "only regular files are read")


def test_a_manifest_above_the_cap_is_refused_unread(dataset):
    with open(dataset / "manifest.json", "r+b") as f:
        f.truncate(MAX_DOCUMENT_BYTES + 1)  # sparse: nothing to read if the cap holds
    code, output = _run("verify", dataset)
    assert code == 1
    assert _last(output) == (f"error: {dataset}/manifest.json: {MAX_DOCUMENT_BYTES + 1} bytes, above the cap of "
                             f"{MAX_DOCUMENT_BYTES} bytes for this kind of file")


def test_verify_of_a_dev_zero_shard_ends_and_reports_it(dataset):
    shard = _shard(dataset)
    shard.unlink()
    shard.symlink_to("/dev/zero")
    code, output = _run("verify", dataset)
    assert code == 1 and "Traceback" not in output
    assert f"corrupt: {shard.relative_to(dataset)}: not a regular file (a character device)" in output


# --- item 11: one line, never a traceback ------------------------------------------------
def test_a_deeply_nested_manifest_is_one_line(dataset):
    (dataset / "manifest.json").write_text("[" * 200_000 + "]" * 200_000)
    code, output = _run("verify", dataset)
    assert code == 1 and "Traceback" not in output and "RecursionError" not in output
    assert _last(output) == f"error: {dataset}/manifest.json: JSON nested too deeply to be a document of ours"
