"""A real 2-process torchrun (gloo, CPU) stage-1 run on tiny synthetic shards."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from monobev_data.pipeline.convert import Options, convert_sav

pytestmark = pytest.mark.torchrun

synth_io = pytest.importorskip("monobev_data.pipeline.synth.writers")


def _torchrun() -> str | None:
    exe = Path(sys.executable).with_name("torchrun")
    return str(exe) if exe.exists() else shutil.which("torchrun")


def test_torchrun_two_ranks(tmp_path):
    torchrun = _torchrun()
    if torchrun is None:
        pytest.skip("torchrun not installed")
    synth_io.write_sav(tmp_path / "sav", 6, seed=5, size=(320, 180))
    # several shards, so each rank streams its own (uneven) share
    m = convert_sav(tmp_path / "sav", tmp_path / "sh", Options("sav", shard_size=3), progress=False).manifest
    out = tmp_path / "run"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    with socket.socket() as sock:  # a free port: parallel test runs must not share a rendezvous
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    cmd = [torchrun, "--nproc_per_node", "2", "--master_addr", "127.0.0.1", "--master_port", str(port), "--no-python", sys.executable, "-m",
           "monobev_data", "train", "stage1", "--data", str(tmp_path / "sh"), "--val-data", str(tmp_path / "sh"),
           "--out", str(out), "--backbone", "resnet18", "--cache-features", "--standardize-features",
           "--epochs", "2", "--batch-size", "2", "--lr", "0.003", "--device", "cpu"]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=150)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]

    metrics = [json.loads(ln) for ln in (out / "metrics.jsonl").read_text().splitlines()]
    assert len(metrics) == 2 and all(x["world_size"] == 2 for x in metrics)  # only rank 0 wrote lines
    per_rank = m["samples"] // 2 // 2  # cached: every rank takes N // world rows, in batches of 2
    assert [x["epoch_steps"] for x in metrics] == [per_rank, per_rank]
    ck = torch.load(out / "last.pt", weights_only=True)
    assert ck["step"] == 2 * per_rank and ck["epoch"] == 2
    assert sorted(p.name for p in out.iterdir()) == ["best.pt", "config.json", "features", "last.pt", "loss.png",
                                                     "metrics.jsonl"]
    # both ranks extracted their share of the cache
    assert {p.name.split("-")[1] for p in (out / "features").glob("train-*.index.parquet")} == {"r000", "r001"}
    assert r.stdout.count("stage 1 (SAV) epoch") == 2  # logging on rank 0 only


def test_torchrun_backbone_two_ranks(tmp_path):
    """`train backbone` (BR-1 end to end, streamed crops) under a real 2-process torchrun."""
    torchrun = _torchrun()
    if torchrun is None:
        pytest.skip("torchrun not installed")
    synth_io.write_sav(tmp_path / "sav", 6, seed=7, size=(320, 180))
    convert_sav(tmp_path / "sav", tmp_path / "sh", Options("sav", shard_size=3), progress=False)
    out = tmp_path / "bb"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    cmd = [torchrun, "--nproc_per_node", "2", "--master_addr", "127.0.0.1", "--master_port", str(port), "--no-python",
           sys.executable, "-m", "monobev_data", "train", "backbone", "--data", str(tmp_path / "sh"), "--out", str(out),
           "--image-size", "32", "--epochs", "2", "--batch-size", "2", "--workers", "0", "--device", "cpu"]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=150)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    metrics = [json.loads(ln) for ln in (out / "metrics.jsonl").read_text().splitlines()]
    assert len(metrics) == 2 and all(x["world_size"] == 2 and x["stage"] == 0 for x in metrics)
    assert metrics[1]["steps"] == 2 * metrics[0]["epoch_steps"] > 0  # both epochs ran in full on both ranks
    sd = torch.load(out / "backbone.pt", weights_only=True)
    import torchvision

    torchvision.models.resnet18(num_classes=sd["fc.weight"].shape[0]).load_state_dict(sd, strict=True)
    assert r.stdout.count("stage 0 (SAV) epoch") == 2  # logging on rank 0 only
