"""Data integrity: a failed or killed re-run never harms a committed dataset, one writer at
a time, readers refuse what the manifest does not promise, resume never keeps stale work."""

from __future__ import annotations

import fcntl
import json
import os
import signal
import subprocess
import sys
import tarfile
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from builders import car, kitti_tree, rows, sav_folder, sav_line, tars, tree_bytes
from monobev_data.pipeline.cli import app
from monobev_data.pipeline.errors import InputError
from monobev_data.pipeline.format.stream import open_dataset

runner = CliRunner()
CLI = [sys.executable, "-m", "monobev_data"]


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


def keys_and_bytes(url) -> list[tuple]:
    return [(x["__key__"], x["front"].tobytes(), json.dumps(x["json"], sort_keys=True)) for x in open_dataset(str(url))]


@pytest.fixture
def kitti(tmp_path):
    frames = {f"{i:06d}": [car(5 + i, 5, 60 + i, 50), car(70, 10, 120, 60, cls="Van", z=30.0 + i)] for i in range(6)}
    return kitti_tree(tmp_path / "k", frames)


@pytest.fixture
def committed(kitti, tmp_path):
    out = tmp_path / "out"
    r = run("convert", "kitti", kitti, out, "--workers", 1, "--shard-size", 4)
    assert r.exit_code == 0, r.output
    return out


# --- a failing or killed re-run leaves the committed dataset as it was -------------------

def test_failing_rerun_keeps_the_committed_dataset(kitti, committed):
    before, samples = tree_bytes(committed), keys_and_bytes(committed)
    (kitti / "training/label_2/000003.txt").write_text(car(5, 5, 60, 50).replace("1.60 3.90", "1.60 x"))
    r = run("convert", "kitti", kitti, committed, "--workers", 1, "--shard-size", 2)  # other options, bad data
    assert r.exit_code == 1 and "label_2/000003.txt:1:" in r.output
    assert run("verify", committed).exit_code == 0
    assert keys_and_bytes(committed) == samples
    after = tree_bytes(committed)
    assert {k: v for k, v in after.items() if not k.startswith("_staging/")} == before
    # an option typo is refused before anything is touched
    r = run("convert", "kitti", kitti, committed, "--executor", "rey")
    assert r.exit_code == 2 and "'rey' is not one of" in r.output
    assert run("verify", committed).exit_code == 0 and keys_and_bytes(committed) == samples


@pytest.mark.slow
def test_killed_rerun_keeps_the_committed_dataset(tmp_path):
    lines = [sav_line(f"{i:06d}.jpg", f"{i:06d}_b.jpg", vid=v) for i in range(30) for v in range(3)]
    src = sav_folder(tmp_path / "src", lines, size=(320, 180))
    out = tmp_path / "out"
    assert run("convert", "sav", src, out, "--shard-size", 9, "--workers", 1).exit_code == 0
    samples = keys_and_bytes(out)
    cmd = CLI + ["convert", "sav", str(src), str(out), "--shard-size", "3", "--workers", "2", "--quality", "70"]
    for delay in (0.8, 1.6, 2.4, 3.2):
        p = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(delay)
        if p.poll() is not None:
            break
        os.killpg(p.pid, signal.SIGKILL)
        p.wait()
        if (out / "_versions/00000002.json").exists():
            assert run("verify", out, "--repair").exit_code == 0  # killed past its commit point: finished
            assert json.loads((out / "manifest.json").read_text())["options"]["quality"] == 70
            break  # a new committed version, also whole
        assert run("verify", out).exit_code == 0  # uncommitted files are noted, not errors
        assert keys_and_bytes(out) == samples
        assert len(rows(out)) == 90  # a stock reader of tables/ sees the committed rows only


def test_a_second_writer_is_refused_with_one_line(kitti, committed):
    assert not (committed / "_lock.json").exists()  # there only while a run writes
    fd = os.open(committed / "_lock.json", os.O_RDWR | os.O_CREAT)
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    os.pwrite(fd, json.dumps({"host": "elsewhere", "pid": 4242, "since": "2026-12-14T00:00:00+00:00"}).encode(), 0)
    try:
        r = run("convert", "kitti", kitti, committed, "--workers", 1, "--shard-size", 4)
    finally:
        os.close(fd)
    err = [ln for ln in r.output.splitlines() if ln.startswith("error:")]
    assert r.exit_code == 1 and len(err) == 1 and "another conversion is writing this folder (host elsewhere, pid 4242" in err[0]
    assert run("convert", "kitti", kitti, committed, "--workers", 1, "--shard-size", 4).exit_code == 0  # released: fine
    assert not (committed / "_lock.json").exists()


def test_a_run_of_another_dataset_kind_is_refused(committed, tmp_path):
    src = sav_folder(tmp_path / "s", [sav_line("000000.jpg", "000000_b.jpg")])
    before = tree_bytes(committed)
    r = run("convert", "sav", src, committed, "--workers", 1)
    assert r.exit_code == 1 and "holds a kitti dataset; this run writes sav" in r.output
    assert tree_bytes(committed) == before


# --- stale files and stale work ------------------------------------------------------------

def test_reconvert_with_another_shard_size_leaves_no_stale_files(kitti, committed):
    r = run("convert", "kitti", kitti, committed, "--workers", 1, "--shard-size", 2)
    assert r.exit_code == 0, r.output
    m = json.loads((committed / "manifest.json").read_text())
    listed = {n for s in m["shards"] for n in (s["name"], s["table"]["name"])}
    on_disk = {str(p.relative_to(committed)) for d in ("shards", "tables") for p in (committed / d).iterdir()}
    assert on_disk == listed and len(m["shards"]) == 6
    history = {str(p.relative_to(committed / "_history")) for p in (committed / "_history").rglob("*") if p.is_file()}
    assert len(history) == 6 and not history & listed  # version 1's files: there until a vacuum
    assert len(rows(committed)) == 12 == m["samples"]  # the stock reader sees each row once
    assert not (committed / "_staging").exists() and run("verify", committed).exit_code == 0


def test_resume_redoes_a_shard_whose_input_changed(kitti, committed):
    lab = kitti / "training/label_2/000002.txt"
    lab.write_text(lab.read_text().replace("32.00", "33.00"))  # Van of frame 2: z 32 -> 33 m
    assert "33.00" in lab.read_text()
    r = run("convert", "kitti", kitti, committed, "--workers", 1, "--shard-size", 4, "--resume")
    assert r.exit_code == 0, r.output
    van = next(x for x in rows(committed) if x["key"] == "kitti_000002_001")
    assert van["location"][2] == 33.0
    img = kitti / "training/image_2/000005.png"  # an image edit is seen through its size and mtime
    m0 = json.loads((committed / "manifest.json").read_text())
    data = img.read_bytes()
    img.write_bytes(data)  # same bytes, new mtime
    os.utime(img, ns=(time.time_ns(), time.time_ns() + 10**9))
    assert run("convert", "kitti", kitti, committed, "--workers", 1, "--shard-size", 4, "--resume").exit_code == 0
    m1 = json.loads((committed / "manifest.json").read_text())
    assert [s["fingerprint"] for s in m1["shards"]][:-1] == [s["fingerprint"] for s in m0["shards"]][:-1]
    assert m1["shards"][-1]["fingerprint"] != m0["shards"][-1]["fingerprint"]


def test_shards_and_tables_are_readable_by_others(committed):
    for p in list(committed.rglob("*.tar")) + list(committed.rglob("*.parquet")) + [committed / "manifest.json"]:
        assert p.stat().st_mode & 0o044 == 0o044, p


# --- readers refuse what the manifest does not promise ---------------------------------------

def _tamper(shard: Path, member_suffix: str, change) -> None:
    """Rewrite one member of a tar in place with bytes of the same length."""
    with tarfile.open(shard) as tf:
        info = next(m for m in tf.getmembers() if m.name.endswith(member_suffix))
        offset, size = info.offset_data, info.size
    data = bytearray(shard.read_bytes())
    data[offset:offset + size] = change(bytes(data[offset:offset + size]))
    shard.write_bytes(bytes(data))


@pytest.mark.parametrize("case, change, message", [
    ("jpeg byte", lambda p: (".front.jpg", lambda b: b[:600] + bytes([b[600] ^ 0x55]) + b[601:]), "front.jpg' does not match its table row"),
    ("json value", lambda p: (".json", lambda b: b.replace(b'"Van"', b'"Car"')), "json' does not match its table row"),
])
def test_readers_refuse_a_changed_member(committed, case, change, message):
    shard = tars(committed)[0]
    suffix, fn = change(shard)
    _tamper(shard, "kitti_000001_001" + suffix if case == "json value" else suffix, fn)
    with pytest.raises(InputError, match=message):
        list(open_dataset(str(committed)))
    r = run("head", committed, "-n", 100)
    if case == "json value":  # head reads the JSON members: refused too, one line naming the shard
        assert r.exit_code == 1 and r.output.strip().splitlines()[-1].startswith(f"error: {shard}: member")
    assert len(list(open_dataset(str(committed), verify=False))) == 12  # the opt-out returns it unchecked
    assert run("verify", committed).exit_code == 1


def test_readers_refuse_a_broken_or_short_tar(committed):
    shard = tars(committed)[1]
    data = bytearray(shard.read_bytes())
    data[200] ^= 0xFF  # inside the first member's header
    shard.write_bytes(bytes(data))
    with pytest.raises(InputError, match=rf"^{shard}: truncated or malformed tar"):
        list(open_dataset(str(committed)))
    r = run("head", committed, "-n", 100)
    assert r.exit_code == 1 and "Traceback" not in r.output and r.output.strip().splitlines()[-1].startswith(f"error: {shard}:")
    shard.write_bytes(bytes(data[: len(data) // 2]))
    with pytest.raises(InputError, match=rf"^{shard}: \d+ bytes, the manifest lists \d+"):
        list(open_dataset(str(committed)))


@pytest.mark.parametrize("edit, message", [
    (lambda m: m.pop("shards"), "missing field 'shards'"),
    (lambda m: m["shards"][0].update(name="../elsewhere.tar"), r"\$.shards\[0\].name: '../elsewhere.tar' does not match"),
    (lambda m: m["shards"][0].update(samples="many"), r"\$.shards\[0\].samples: expected integer, got str"),
    (lambda m: m["shards"].append(m["shards"][0]), "listed twice"),
])
def test_malformed_manifests_are_one_line(committed, edit, message):
    m = json.loads((committed / "manifest.json").read_text())
    edit(m)
    (committed / "manifest.json").write_text(json.dumps(m))
    for cmd in (("verify", committed), ("head", committed)):
        r = run(*cmd)
        err = [ln for ln in r.output.splitlines() if ln.startswith("error:")]
        assert r.exit_code == 1 and len(err) == 1 and "Traceback" not in r.output, r.output
        assert err[0].startswith(f"error: {committed / 'manifest.json'}: not a valid version 3 manifest") or "listed twice" in err[0]
    with pytest.raises(ValueError, match=message):
        open_dataset(str(committed))


def test_a_binary_manifest_is_one_line(committed):
    (committed / "manifest.json").write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00\xff")
    r = run("verify", committed)
    assert r.exit_code == 1 and r.output.strip() == f"error: {committed / 'manifest.json'}: not UTF-8 text (byte 0)"


def test_version_1_folders_are_still_read(committed, tmp_path):
    """A folder written by format version 1: shards and tables flat in OUT, null fields in
    the JSON, no member digests. Readers and verify take it; a run into it is refused."""
    m = json.loads((committed / "manifest.json").read_text())
    v1 = tmp_path / "v1"
    v1.mkdir()
    shards = []
    for s in m["shards"]:
        stem = f"{s['split']}-{s['index']:06d}"
        (v1 / f"{stem}.tar").write_bytes((committed / s["name"]).read_bytes())
        t = pq.read_table(committed / s["table"]["name"]).drop_columns(["members", "member_bytes", "member_crc32"])
        pq.write_table(t, v1 / f"{stem}.parquet")
        tb = (v1 / f"{stem}.parquet").read_bytes()
        import hashlib
        shards.append({"split": s["split"], "name": f"{stem}.tar", "samples": s["samples"], "bytes": s["bytes"], "sha256": s["sha256"],
                       "table": {"name": f"{stem}.parquet", "rows": s["samples"], "bytes": len(tb), "sha256": hashlib.sha256(tb).hexdigest()}})
    v1m = {k: m[k] for k in ("format", "dataset", "tool_version", "splits", "samples", "normalization", "top_box_frames",
                             "rejected", "out_of_range", "dontcare", "options")}
    v1m.update(version=1, sample_schema="monobev-sample/1", shards=shards, rejected=sum(m["rejected"].values()))
    v1m["options"] = {k: v for k, v in m["options"].items() if k != "max_pixels"}
    (v1 / "manifest.json").write_text(json.dumps(v1m))
    assert keys_and_bytes(v1) == keys_and_bytes(committed)
    assert run("verify", v1).exit_code == 0
    r = run("head", v1, "-n", 2)
    assert r.exit_code == 0 and len(r.output.splitlines()) == 2
    r = run("convert", "kitti", tmp_path / "k", v1, "--workers", 1)
    assert r.exit_code == 1 and "holds a format version 1 dataset: convert into a new folder" in r.output


# --- object storage fails fast and clean; workers die with their driver ----------------------

def test_s3_errors_are_one_line(tmp_path, s3_bucket, kitti, monkeypatch):
    r = run("convert", "kitti", kitti, "s3://no-such-bucket-here/out", "--workers", 1, "--io-timeout", 2)
    assert r.exit_code == 1 and r.output.strip().startswith("error: s3://no-such-bucket-here/out") and "Traceback" not in r.output
    s3fs = pytest.importorskip("s3fs")
    monkeypatch.setenv("AWS_ENDPOINT_URL", "http://127.0.0.1:9")  # nothing listens there
    s3fs.S3FileSystem.clear_instance_cache()  # fsspec caches instances with their endpoint
    try:
        r = run("convert", "kitti", kitti, f"{s3_bucket}/closed", "--workers", 1, "--io-timeout", 1)
    finally:
        s3fs.S3FileSystem.clear_instance_cache()
    assert r.exit_code == 1 and "gave up after 1 s" in r.output and "Traceback" not in r.output, r.output
    assert not list(Path(os.environ.get("TMPDIR", "/tmp")).glob(".train-000000.tar.tmp-*"))
    monkeypatch.undo()  # the live server again, without credentials
    for k in ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY", "AWS_SESSION_TOKEN"):
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setenv("AWS_SHARED_CREDENTIALS_FILE", str(tmp_path / "none"))
    monkeypatch.setenv("AWS_CONFIG_FILE", str(tmp_path / "none"))
    s3fs.S3FileSystem.clear_instance_cache()
    try:
        r = run("convert", "kitti", kitti, f"{s3_bucket}/nocreds", "--workers", 1)
    finally:
        s3fs.S3FileSystem.clear_instance_cache()
    err = [ln for ln in r.output.splitlines() if ln.startswith("error:")]
    assert r.exit_code == 1 and len(err) == 1 and "credentials" in err[0].lower() and "Traceback" not in r.output, r.output


def _children(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    out.append(int(d.name))
            except (OSError, IndexError, ValueError):
                pass
    return out


def _alive(pid: int) -> bool:
    try:
        return (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_killing_the_driver_ends_its_workers(tmp_path):
    lines = [sav_line(f"{i:06d}.jpg", f"{i:06d}_b.jpg", vid=v) for i in range(60) for v in range(3)]
    src = sav_folder(tmp_path / "src", lines, size=(640, 360))
    p = subprocess.Popen(CLI + ["convert", "sav", str(src), str(tmp_path / "out"), "--shard-size", "3", "--workers", "2"],
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    kids: list[int] = []
    for _ in range(200):  # until the pool is up
        time.sleep(0.05)
        kids = _children(p.pid)  # the pool's workers (forked or spawned)
        if len(kids) >= 2 or p.poll() is not None:
            break
    assert len(kids) >= 2, "the pool never started"
    p.send_signal(signal.SIGKILL)  # the driver only, as an OOM killer would
    p.wait()
    for _ in range(60):
        if not any(_alive(k) for k in kids):
            break
        time.sleep(0.1)
    assert not any(_alive(k) for k in kids)


def test_a_changed_table_is_refused_by_every_reader(committed):
    m = json.loads((committed / "manifest.json").read_text())
    table = committed / m["shards"][0]["table"]["name"]
    t = pq.read_table(table)
    pq.write_table(t.slice(0, t.num_rows - 1), table)  # a row gone
    for cmd in (("stats", committed), ("head", committed, "-n", 50), ("verify", committed)):
        r = run(*cmd)
        assert r.exit_code == 1 and "Traceback" not in r.output, (cmd, r.output)
    r = run("stats", committed)
    assert r.output.strip() == f"error: {table}: table does not match the manifest (changed or torn)"


def test_a_bad_split_name_is_refused_before_out_is_touched(tmp_path):
    src = sav_folder(tmp_path / "s", [sav_line("000000.jpg", "000000_b.jpg")])
    out = tmp_path / "out"
    r = run("convert", "sav", src, out, "--split", "x" * 300)
    assert r.exit_code == 1 and r.output.strip() == "error: split name 'xxxxxxxxxxxxxxxxxxxx'... is 300 characters long (at most 64)"
    assert not out.exists()
    (tmp_path / ("y" * 70 + ".txt")).write_text("000000\n")
    r = run("convert", "kitti", kitti_tree(tmp_path / "k", {"000000": [car(5, 5, 60, 50)]}), out,
            "--split-file", tmp_path / ("y" * 70 + ".txt"))
    assert r.exit_code == 1 and "is 70 characters long (at most 64)" in r.output and not out.exists()


def test_the_interrupt_line_counts_every_staged_shard(tmp_path, monkeypatch):
    """Ctrl-C while the driver has not yet taken a finished task: the count is what --resume keeps."""
    from monobev_data.pipeline.convert import run as R

    src = kitti_tree(tmp_path / "k", {f"{i:06d}": [car(5, 5, 60, 50)] for i in range(4)})
    real = R.run_local

    def interrupted(src_, out_, todo, opts, workers, done, progress):
        for t in todo[:3]:  # three tasks finish (their sidecars are written) ...
            real(src_, out_, [t], opts, 1, lambda *a: None, progress)
        raise KeyboardInterrupt  # ... before the driver records any of them

    monkeypatch.setattr(R, "run_local", interrupted)
    r = run("convert", "kitti", src, tmp_path / "out", "--workers", 1, "--shard-size", 1)
    assert r.exit_code == 130 and "interrupted: 3 of 4 shards finished and kept" in r.output
    monkeypatch.setattr(R, "run_local", real)
    r = run("convert", "kitti", src, tmp_path / "out", "--workers", 1, "--shard-size", 1, "--resume")
    assert r.exit_code == 0 and "resume: kept 3 finished shards, wrote 1" in r.output, r.output
