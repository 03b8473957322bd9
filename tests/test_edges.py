"""Issue 27's edges beyond a conversion's inputs: a dataset's own files that are not regular
or not bounded, documents nested too deep, values that do not fit, storage that stalls,
secrets that must stay where they are. Each case through the real CLI where a user meets
it: one line, exit 1, no traceback (docs/reliability.md)."""

from __future__ import annotations

import contextlib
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
    if r.exception is not None and not isinstance(r.exception, SystemExit):
        return 99, f"{type(r.exception).__name__}: {r.exception}"  # escaped the CLI's error handling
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


# --- item 13: secrets stay where they are -------------------------------------------------
SENTINEL = "sentinel-secret-4f7c2a"
SECRETS = {"AWS_SECRET_ACCESS_KEY": SENTINEL, "AWS_SESSION_TOKEN": SENTINEL + "-token", "AWS_ACCESS_KEY_ID": "AKIA" + SENTINEL}


class _StopAfterInit(Exception):
    pass


def _ray_init_kwargs(monkeypatch, forward: bool) -> dict:
    """What run_ray hands ray.init, with a stand-in ``ray`` module (no cluster is started)."""
    import sys
    import types

    from monobev_data.pipeline.convert import executors as E
    from monobev_data.pipeline.storage.store import Store

    seen = {}

    def init(**kw):
        seen.update(kw)
        raise _StopAfterInit

    monkeypatch.setitem(sys.modules, "ray", types.SimpleNamespace(is_initialized=lambda: False, init=init))
    for k, v in {**SECRETS, "AWS_ENDPOINT_URL": "http://127.0.0.1:9", "AWS_DEFAULT_REGION": "eu-west-3",
                 "AWS_METADATA_SERVICE_TIMEOUT": "1"}.items():
        monkeypatch.setenv(k, v)
    with pytest.raises(_StopAfterInit):
        E.run_ray(Store("/tmp/a"), Store("/tmp/b"), [], None, 1, None, None, None, forward)
    return seen


def test_ray_runtime_env_carries_no_credentials_by_default(monkeypatch):
    env = _ray_init_kwargs(monkeypatch, forward=False)["runtime_env"]["env_vars"]
    assert SENTINEL not in json.dumps(env)
    assert {"AWS_ENDPOINT_URL": "http://127.0.0.1:9", "AWS_DEFAULT_REGION": "eu-west-3",
            "AWS_METADATA_SERVICE_TIMEOUT": "1"}.items() <= env.items()


def test_ray_runtime_env_carries_credentials_only_when_asked(monkeypatch):
    env = _ray_init_kwargs(monkeypatch, forward=True)["runtime_env"]["env_vars"]
    assert SECRETS.items() <= env.items()


def test_ray_forward_credentials_says_where_they_become_visible():
    code, output = _run("convert", "kitti", "-h")
    assert code == 0 and "--ray-forward-credentials" in output
    assert "runtime_env" in output and "whoever can list its jobs" in " ".join(output.split())
    code, output = _run("convert", "kitti", "src", "out", "--ray-forward-credentials")
    assert code == 2 and "only with --executor ray" in output


def test_a_sentinel_secret_appears_in_nothing_written_or_printed(tmp_path, monkeypatch):
    for k, v in SECRETS.items():
        monkeypatch.setenv(k, v)
    src = kitti_tree(tmp_path / "kitti", {"000000": [car(10, 10, 60, 50)], "000001": ["Car 0 0 oops"]})
    out = tmp_path / "out"
    printed = []
    for args in (["convert", "kitti", src, out, "--workers", 1, "--on-error", "skip"],
                 ["verify", out], ["log", out], ["head", out, "-n", 1],
                 ["convert", "kitti", src, "s3://no-such-bucket/x", "--workers", 1, "--io-timeout", 0.5]):
        monkeypatch.setenv("AWS_ENDPOINT_URL", "http://127.0.0.1:9")  # refused: the last one's error message
        printed.append(_run(*args)[1])
    assert "error: " in printed[-1]
    written = [p.read_bytes() for p in out.rglob("*") if p.is_file()]
    assert len(written) > 4  # manifest, version record, shard, table, rejects
    for blob in written + [s.encode() for s in printed]:
        assert SENTINEL.encode() not in blob


# --- item 7: one storage budget per command, botocore's timeouts inside it -----------------
@pytest.fixture
def stoppable_s3(monkeypatch):
    """A moto S3 server in its own process (so ``kill -STOP`` can stall it) with a bucket."""
    import signal
    import socket
    import subprocess
    import sys
    import time

    pytest.importorskip("moto.server")
    boto3 = pytest.importorskip("boto3")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    endpoint = f"http://127.0.0.1:{port}"
    for k, v in {"AWS_ENDPOINT_URL": endpoint, "AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing",
                 "AWS_DEFAULT_REGION": "us-east-1"}.items():
        monkeypatch.setenv(k, v)
    try:
        deadline = time.monotonic() + 30
        while True:
            try:
                boto3.client("s3", endpoint_url=endpoint).create_bucket(Bucket="stall")
                break
            except Exception:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        yield proc
    finally:
        os.kill(proc.pid, signal.SIGCONT)
        proc.terminate()
        proc.wait(timeout=10)


BUDGET = 2.0


def _timed(*args) -> tuple[int, str, float]:
    import time

    t0 = time.monotonic()
    code, output = _run(*args)
    return code, output, time.monotonic() - t0


def test_a_stalled_store_fails_each_command_within_its_budget(stoppable_s3, tmp_path):
    import signal

    src = kitti_tree(tmp_path / "kitti", {f: [car(10, 10, 60, 50)] for f in ("000000", "000001")})
    code, output = _run("convert", "kitti", src, "s3://stall/ds", "--workers", 1, "--quiet")
    assert code == 0, output
    import monobev_data.pipeline.format.stream  # noqa: F401 - imported before the clock runs (torch: seconds)

    os.kill(stoppable_s3.pid, signal.SIGSTOP)  # the server accepts connections and never answers
    for args in (["verify", "s3://stall/ds"], ["head", "s3://stall/ds", "-n", 1], ["log", "s3://stall/ds"],
                 ["stats", "s3://stall/ds"], ["convert", "kitti", src, "s3://stall/other", "--workers", 1, "--quiet"]):
        code, output, took = _timed(*args, "--io-timeout", BUDGET)
        assert code == 1 and "Traceback" not in output, (args, output)
        assert _last(output).startswith("error: s3://stall/") and f"gave up after {BUDGET:g} s" in _last(output), (args, output)
        assert took < 3 * BUDGET + 4, (args, took)  # before: botocore's 60 s read timeout, per operation


def test_a_refused_store_waits_one_budget_in_all(tmp_path, monkeypatch):
    """Every operation of a command draws on one budget: ``head`` gave up after about 3x it."""
    monkeypatch.setenv("AWS_ENDPOINT_URL", "http://127.0.0.1:9")
    for k, v in {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing", "AWS_DEFAULT_REGION": "us-east-1"}.items():
        monkeypatch.setenv(k, v)
    import s3fs  # noqa: F401 - imported before the clock runs
    import monobev_data.pipeline.format.stream  # noqa: F401

    from monobev_data.pipeline.storage import store

    slept, real_sleep = [], store.time.sleep

    def sleep(s):  # the waits between attempts: with one budget they add up to at most it
        slept.append(s)
        real_sleep(s)

    monkeypatch.setattr(store.time, "sleep", sleep)
    code, output = _run("head", "s3://nowhere/ds", "--io-timeout", 1.5)
    assert code == 1 and "gave up after 1.5 s" in _last(output), output
    assert slept and sum(slept) <= 1.5 + 1e-6, slept  # before: each operation waited a budget of its own


@pytest.mark.parametrize("command", ["verify", "head", "log", "stats", "show", "vacuum", "convert kitti", "convert sav",
                                     "train backbone", "train stage1", "train stage2", "predict", "eval"])
def test_every_storage_command_takes_io_timeout(command):
    code, output = _run(*command.split(), "-h")
    assert code == 0 and "--io-timeout" in output, output


def test_the_lock_release_never_masks_the_first_error(monkeypatch):
    from monobev_data.pipeline.format.lock import writer_lock
    from monobev_data.pipeline.storage.store import Store

    def release_fails(self, name):
        raise RuntimeError("release failed")

    out = Store("memory://lockmask/ds")
    monkeypatch.setattr(Store, "rm", release_fails)
    with pytest.raises(ValueError, match="^the block's own error$"):
        with writer_lock(out):
            raise ValueError("the block's own error")
    with pytest.raises(RuntimeError, match="release failed"):  # after a success it is the error
        with writer_lock(Store("memory://lockmask/other")):
            pass


# --- item 12: eval-kitti parses result files as a stream --------------------------------
def test_result_files_are_parsed_as_a_stream_of_packed_rows(tmp_path):
    import io

    import numpy as np

    from monobev_data.pipeline.eval.kitti_eval import Annos
    from monobev_data.pipeline.sources.kitti import iter_label_file

    line = b"Car -1 -1 0.10 10.00 20.00 90.00 70.00 1.50 1.60 3.90 1.00 1.60 20.00 -1.55 0.9\n"
    a = Annos.from_objects(iter_label_file(io.BytesIO(line * 3 + b"\n" + line.replace(b"0.9\n", b"0.5\r")), "r.txt", result=True))
    assert len(a) == 4 and a.bbox.shape == (4, 4) and a.location.shape == (4, 3)  # a generator, consumed once
    assert np.allclose(a.score, [0.9, 0.9, 0.9, 0.5]) and list(a.name) == ["Car"] * 4
    bad = line * 2 + b"Car 1 2\n"
    with pytest.raises(Exception, match=r"^r\.txt:3: expected 16 fields, got 3$"):
        Annos.from_objects(iter_label_file(io.BytesIO(bad), "r.txt", result=True))


def test_eval_kitti_refuses_a_result_file_that_is_a_fifo(tmp_path):
    gt, pred = tmp_path / "label_2", tmp_path / "pred"
    gt.mkdir()
    pred.mkdir()
    (gt / "000000.txt").write_text(car(10, 10, 60, 50) + "\n")
    os.mkfifo(pred / "000000.txt")
    code, output = _run("eval-kitti", gt, pred, "--out", tmp_path / "res.json")
    assert code == 1 and "Traceback" not in output
    assert _last(output) == f"error: {pred}/000000.txt: not a regular file (a FIFO); only regular files are read"


# --- item 11: Ctrl-C at start-up, SIGTERM ----------------------------------------------------
_CTRL_C_DURING_IMPORTS = """
import builtins
real = builtins.__import__
def hook(name, *a, **k):
    if name == "typer" or name.startswith("typer."):
        raise KeyboardInterrupt  # as if Ctrl-C landed while the command's modules load
    return real(name, *a, **k)
builtins.__import__ = hook
from monobev_data.pipeline.cli import main
main()
"""


def test_ctrl_c_during_start_up_is_one_line():
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-c", _CTRL_C_DURING_IMPORTS, "--help"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 130 and "Traceback" not in r.stderr, r.stderr
    assert r.stderr.strip() == "interrupted while starting: nothing was done"


def _children(pid: int) -> set[int]:
    out = set()
    for task in Path(f"/proc/{pid}/task").iterdir():
        with contextlib.suppress(FileNotFoundError):
            out |= {int(c) for c in (task / "children").read_text().split()}
    return out


def _cmdline(pid: int) -> bytes:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except FileNotFoundError:
        return b""


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state != "Z"


@pytest.mark.slow  # a real conversion, killed
def test_sigterm_stops_the_convert_workers_with_the_driver(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    from builders import sav_folder, sav_line

    lines = [sav_line(f"{i:06d}.jpg", f"{i:06d}_b.jpg", vid=v) for i in range(60) for v in range(3)]
    src = sav_folder(tmp_path / "src", lines, size=(320, 180))
    p = subprocess.Popen([sys.executable, "-m", "monobev_data", "convert", "sav", str(src), str(tmp_path / "out"),
                          "--shard-size", "9", "--workers", "2"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        workers: set[int] = set()
        while len(workers) < 2 and p.poll() is None and time.monotonic() < deadline:
            workers = {c for c in _children(p.pid) if b"resource_tracker" not in _cmdline(c)}
            time.sleep(0.05)
        assert p.poll() is None and len(workers) >= 2, "the run ended before its workers could be seen"
        time.sleep(0.3)  # the workers are converting
        p.send_signal(signal.SIGTERM)
        _, err = p.communicate(timeout=30)
        left = [w for w in workers if _alive(w)]  # the driver has ended: its pool's workers with it
    finally:
        if p.poll() is None:
            p.kill()
    assert not left, left  # before: the driver died and its workers ran on for seconds
    assert p.returncode == 130 and "Traceback" not in err, err
    assert err.strip().splitlines()[-1].rsplit("\r", 1)[-1].startswith("interrupted: ")


@pytest.mark.parametrize("code", ["ENOSPC", "EFBIG"])
def test_a_full_disk_names_the_file_and_leaves_no_partial_file(tmp_path, monkeypatch, code):
    import errno

    from monobev_data.pipeline.storage import files

    class FillingDisk:  # the shard's file, on a disk that fills up during the first shard
        def __init__(self, f):
            self.f, self.size = f, 0

        def write(self, b):
            if self.size + len(b) > 4000:
                raise OSError(getattr(errno, code), os.strerror(getattr(errno, code)))
            self.size += len(b)
            return self.f.write(b)

    real = files.HashingWriter.__init__
    monkeypatch.setattr(files.HashingWriter, "__init__", lambda self, f, where: real(self, FillingDisk(f), where))
    src = kitti_tree(tmp_path / "kitti", {f: [car(10, 10, 60, 50)] for f in ("000000", "000001")})
    out = tmp_path / "out"
    code_, output = _run("convert", "kitti", src, out, "--workers", 1, "--quiet")
    assert code_ == 1 and "Traceback" not in output
    assert _last(output) == (f"error: [Errno {getattr(errno, code)}] {os.strerror(getattr(errno, code))}: "
                             f"'{out}/_staging/shards/train-000000.tar'")
    assert not (out / "manifest.json").exists()
    assert [p.name for p in out.rglob("*.tmp-*")] == []  # the partial shard is not left taking the space


def test_the_help_shows_the_storage_layers_default_budget():
    from monobev_data.pipeline.defaults import DEFAULT_IO_TIMEOUT_S as shown  # the CLI's (imports nothing)
    from monobev_data.pipeline.storage.store import IoBudget

    assert shown == IoBudget().seconds  # two layers of one rank: the constant is kept in both
    code, output = _run("convert", "kitti", "-h")
    assert code == 0 and f"default: {shown}" in " ".join(output.split()), output
