"""Conversion, verification and streaming against a real S3 endpoint on loopback (moto server)."""

import json

import fsspec
import pytest
import webdataset as wds
from typer.testing import CliRunner

from builders import car, kitti_tree, sav_folder, sav_line, tars, tree_bytes
from monobev_data.pipeline.cli import app
from monobev_data.pipeline.format.stream import open_dataset, register_webdataset_fsspec

runner = CliRunner()


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture
def kitti_src(tmp_path):
    frames = {f"{i:06d}": [car(5 + i, 5, 60 + i, 50), car(70, 10, 120, 60, cls="Van", z=40.0 + i)] for i in range(6)}
    return kitti_tree(tmp_path / "kitti", frames)


def test_convert_to_s3_same_bytes_as_local_and_verified(kitti_src, tmp_path, s3_bucket):
    local, remote = tmp_path / "local", f"{s3_bucket}/kitti-out"
    assert run("convert", "kitti", kitti_src, local, "--shard-size", 4, "--workers", 2).exit_code == 0
    r = run("convert", "kitti", kitti_src, remote, "--shard-size", 4, "--workers", 2)
    assert r.exit_code == 0, r.output
    fs = fsspec.filesystem("s3")
    here = tree_bytes(local)
    there = {p[len(remote) - 4:]: fs.cat_file(p) for p in sorted(fs.find(remote[5:]))}
    assert set(there) == set(here)  # the lock and the staging area are gone once the run ends
    for n in here:
        if not n.startswith("_versions/"):
            assert there[n] == here[n], n
    rec_here, rec_there = (json.loads(x["_versions/00000001.json"]) for x in (here, there))
    assert set(rec_there["etags"]) == {s["name"] for s in json.loads(here["manifest.json"])["shards"]}
    for rec in (rec_here, rec_there):  # the records differ in their time and the uploads' ETags only
        for k in ("time", "digest", "etags"):
            rec.pop(k)
    assert rec_here == rec_there
    r = run("verify", remote)
    assert r.exit_code == 0 and "ok: version 1, 7 files checked" in r.output, r.output
    # corrupt one shard in the bucket: verify names it and fails
    m = json.loads(here["manifest.json"])
    fs.pipe_file(f"{remote[5:]}/{m['shards'][1]['name']}", b"not a tar")
    fs.rm_file(f"{remote[5:]}/{m['shards'][2]['table']['name']}")
    r = run("verify", remote)
    assert r.exit_code == 1
    assert f"corrupt: {m['shards'][1]['name']}" in r.output and f"missing: {m['shards'][2]['table']['name']}" in r.output


def test_convert_from_s3_source(tmp_path, s3_bucket):
    src = sav_folder(tmp_path / "sav", [sav_line(f"{i:06d}.jpg", f"{i:06d}_b.jpg", vid=v) for i in range(3) for v in range(2)])
    fs = fsspec.filesystem("s3")
    fs.put(str(src) + "/", f"{s3_bucket[5:]}/sav-src/", recursive=True)
    r = run("convert", "sav", f"{s3_bucket}/sav-src", tmp_path / "out", "--workers", 1)
    assert r.exit_code == 0, r.output
    ref = tmp_path / "ref"
    assert run("convert", "sav", src, ref, "--workers", 1).exit_code == 0
    assert tars(tmp_path / "out")[0].read_bytes() == tars(ref)[0].read_bytes()
    r = run("convert", "sav", f"{s3_bucket}/sav-src/annotations.txt", tmp_path / "out2", "--workers", 1)
    assert r.exit_code == 0 and tars(tmp_path / "out2")[0].read_bytes() == tars(ref)[0].read_bytes()
    r = run("convert", "sav", f"{s3_bucket}/no-such-prefix", tmp_path / "out3")
    assert r.exit_code == 1 and "no such annotation file or folder" in r.output


def test_stream_and_stock_webdataset_from_s3(kitti_src, s3_bucket):
    remote = f"{s3_bucket}/kitti-stream"
    assert run("convert", "kitti", kitti_src, remote, "--shard-size", 5, "--workers", 1).exit_code == 0
    keys = sorted(x["__key__"] for x in open_dataset(remote))
    assert len(keys) == 12 and keys[0] == "kitti_000000_000"
    first = next(iter(open_dataset(remote)))
    assert first["front"].shape == (224, 224, 3) and first["json"]["dataset"] == "kitti"
    register_webdataset_fsspec()
    m = json.loads(fsspec.filesystem("s3").cat_file(f"{remote[5:]}/manifest.json"))
    stock = list(wds.WebDataset(f"{remote}/{m['shards'][0]['name']}", shardshuffle=False))
    assert [s["__key__"] for s in stock] == keys[:len(stock)] and json.loads(stock[0]["json"])["key"] == keys[0]
    r = run("head", remote, "-n", 3)
    assert r.exit_code == 0 and [json.loads(ln)["key"] for ln in r.output.splitlines()] == keys[:3]


def test_random_access_from_s3(kitti_src, s3_bucket, tmp_path):
    import numpy as np

    remote, local = f"{s3_bucket}/kitti-at", tmp_path / "local"
    for out in (remote, local):
        assert run("convert", "kitti", kitti_src, out, "--shard-size", 5, "--workers", 1).exit_code == 0
    there, here = open_dataset(remote), list(open_dataset(local))
    for i in (0, 5, 11):
        x = there[i]
        assert x["__key__"] == here[i]["__key__"] and np.array_equal(x["front"], here[i]["front"])


@pytest.fixture
def proxy(s3_bucket, monkeypatch):
    """The bench's network model (tools/bench/netproxy.py) between the code and the moto server."""
    import os
    import sys
    from pathlib import Path

    import s3fs

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools" / "bench"))
    from netproxy import NetProxy

    p = NetProxy(os.environ["AWS_ENDPOINT_URL"], latency=0.002, bandwidth=0).start()
    s3fs.S3FileSystem.clear_instance_cache()  # a filesystem keeps the endpoint it was made with
    monkeypatch.setenv("AWS_ENDPOINT_URL", p.url)
    yield p
    p.stop()
    s3fs.S3FileSystem.clear_instance_cache()


def test_netproxy_forwards_and_counts(kitti_src, s3_bucket, proxy):
    remote = f"{s3_bucket}/kitti-proxy"
    assert run("convert", "kitti", kitti_src, remote, "--shard-size", 5, "--workers", 1).exit_code == 0
    proxy.reset()
    keys = [x["__key__"] for x in open_dataset(remote)]
    s = proxy.stats()
    assert len(keys) == 12 and s["requests"] >= 3 and s["methods"].get("GET", 0) >= 3
    m = json.loads(fsspec.filesystem("s3").cat_file(f"{remote[5:]}/manifest.json"))
    got = {path.rsplit("/", 1)[-1] for path, n in s["paths"].items() if n}
    assert {x["name"].rsplit("/", 1)[-1] for x in m["shards"]} <= got and s["max_concurrency"] >= 1
    assert s["connections"] < s["requests"]  # kept alive across requests, as S3 does and moto does not


def test_a_stalled_server_fails_the_prefetching_stream_within_the_io_timeout(kitti_src, s3_bucket, proxy, monkeypatch):
    remote = f"{s3_bucket}/kitti-stall"
    assert run("convert", "kitti", kitti_src, remote, "--shard-size", 5, "--workers", 1).exit_code == 0
    ds = open_dataset(remote, io_timeout=1)  # the manifest read before the server stalls
    assert ds.prefetch_bytes > 0  # an object store prefetches by default
    proxy.stall = True
    with pytest.raises(OSError, match=r"kitti-stall/.*\.(tar|parquet)?.*no data for 1 s \(a stalled fetch"):
        next(iter(ds))


def test_forked_workers_leave_the_parents_kept_alive_connection_working(kitti_src, s3_bucket, proxy):
    """DataLoader workers fork from a process whose S3 client holds a kept-alive connection
    (the proxy keeps them, as S3 does). A child that dropped the inherited client closed that
    socket and took it out of the parent's (shared) epoll set, so the parent's next open sent
    its request and waited a whole read timeout before a new connection: 10 s an open."""
    remote = f"{s3_bucket}/kitti-fork"
    assert run("convert", "kitti", kitti_src, remote, "--shard-size", 5, "--workers", 1).exit_code == 0
    # a wide budget: one of five full CI runs saw a worker's first read make no progress for
    # 3 s (not reproduced since). Both opens need the same one (it is part of the S3 client's
    # options: another would be another client, on a new connection)
    ds = open_dataset(remote, io_timeout=10)
    assert sum(ds.loader(batch_size=4, num_workers=2, collate_fn=len)) == 12  # two forked workers read it all
    proxy.reset()
    again = open_dataset(remote, io_timeout=10)
    assert len(again) == 12
    assert proxy.stats()["connections"] == 0  # the open reused the parent's connection: it still works
