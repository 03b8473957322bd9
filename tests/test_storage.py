"""Stores: local and fsspec URLs behave alike; retries only for transient errors, within a budget."""

import time

import pytest

from monobev_data.pipeline.storage import store as storage
from monobev_data.pipeline.storage.store import IoBudget, Store, retry


def test_retry_transient_then_success():
    calls = []

    def flaky():
        calls.append(1)
        if len(calls) < 3:
            raise ConnectionError("reset by peer")
        return "ok"

    assert retry(flaky, backoff=0) == "ok" and len(calls) == 3


def test_retry_gives_up_within_its_budget_and_never_retries_missing_files():
    calls = []

    def missing():
        calls.append(1)
        raise FileNotFoundError("nope")

    with pytest.raises(FileNotFoundError):
        retry(missing, backoff=0)
    assert len(calls) == 1

    def down():
        calls.append(1)
        raise TimeoutError("slow")

    t0 = time.monotonic()
    with pytest.raises(TimeoutError):
        retry(down, budget=IoBudget(0.3), backoff=0.05)
    assert 1 + 2 <= len(calls) <= 1 + 4  # 0.05, 0.1 fit in 0.3 s; 0.2 more would not
    assert time.monotonic() - t0 < 2


class BotocoreLikeError(Exception):
    """What botocore raises: not an OSError (its module is faked below)."""


BotocoreLikeError.__module__ = "botocore.exceptions"


def test_remote_errors_become_one_oserror_naming_the_url(monkeypatch):
    def refused():
        raise BotocoreLikeError("Could not connect to the endpoint URL: http://127.0.0.1:9/x\nmore")

    with pytest.raises(OSError, match=r"^s3://b/x: Could not connect to the endpoint URL: http://127.0.0.1:9/x \(gave up after 0.2 s"):
        retry(refused, where="s3://b/x", budget=IoBudget(0.2), backoff=0.05)

    class NoCredentialsError(Exception):
        pass

    NoCredentialsError.__module__ = "botocore.exceptions"
    calls = []

    def nocreds():
        calls.append(1)
        raise NoCredentialsError("Unable to locate credentials")

    with pytest.raises(OSError, match="^s3://b: Unable to locate credentials$"):
        retry(nocreds, where="s3://b", budget=IoBudget(5))
    assert len(calls) == 1  # never retried: waiting brings no credentials
    with pytest.raises(ValueError, match="io timeout 0 must be a number of seconds > 0"):
        IoBudget(0)


@pytest.mark.parametrize("kind", ["path", "file_url", "memory"])
def test_store_round_trip(tmp_path, kind):
    url = {"path": str(tmp_path / "s"), "file_url": f"file://{tmp_path}/s", "memory": f"memory://{tmp_path.name}/s"}[kind]
    s = Store(url)
    s.makedirs()
    if kind == "memory":
        s.fs.makedirs(s.root, exist_ok=True)
    s.write_bytes("a.bin", b"hello world")
    assert s.read_bytes("a.bin") == b"hello world" and s.read_range("a.bin", 6, 11) == b"world"
    assert s.exists("a.bin") and not s.exists("b.bin") and s.size("a.bin") == 11
    got = s.read_many(["a.bin", "b.bin"])
    assert got["a.bin"] == b"hello world" and isinstance(got["b.bin"], FileNotFoundError)
    if s.local:  # a folder, or a name no path can hold, is an error value too (local reads skip fsspec)
        (tmp_path / "s/d").mkdir()
        got = s.read_many(["d", "x\0y"])
        assert isinstance(got["d"], OSError) and isinstance(got["x\0y"], ValueError)
        (tmp_path / "s/d").rmdir()
    assert s.listdir() == ["a.bin"]
    s.rm("a.bin")
    s.rm("a.bin")  # removing what is gone is fine
    assert not s.exists("a.bin")
    if s.local:
        assert not [p for p in (tmp_path / "s").iterdir()]  # no temporary files left behind


def test_display_names_are_what_the_user_typed(tmp_path):
    assert Store(str(tmp_path)).display("x/y.txt") == f"{tmp_path}/x/y.txt"
    assert Store("memory://bucket/pre").display("a") == "memory://bucket/pre/a"
    assert storage.is_url("s3://b/p") and not storage.is_url("/data/kitti")


def test_permission_errors_fail_at_once():
    calls = []

    def read_only():
        calls.append(1)
        raise PermissionError("read-only file system: /out/_lock.json")

    with pytest.raises(PermissionError, match="read-only"):
        retry(read_only, budget=IoBudget(5))
    assert len(calls) == 1


def test_one_budget_bounds_a_run_of_failing_operations_as_a_whole():
    """Operations that fail one after another share the budget: the second one does not
    start its own (issue 27 item 7: 'head' waited 3 x the budget against a refused port)."""
    budget = IoBudget(0.4)
    calls = []

    def refused():
        calls.append(1)
        raise ConnectionRefusedError("connection refused")

    attempts = []
    for _ in range(4):
        with pytest.raises(OSError, match=r"gave up after 0.4 s"):
            retry(refused, where="s3://b/x", budget=budget, backoff=0.05)
        attempts.append(len(calls))
        calls.clear()
    assert attempts[0] > 1 and attempts[1:] == [1, 1, 1]  # the budget is spent: no retries of their own
    retry(lambda: None, budget=budget)  # a success: the next failure has the whole budget again
    assert budget.left() == 0.4


@pytest.mark.parametrize("fsspec_registry", [True, False], ids=["fsspec>=2026.9", "older fsspec"])
def test_a_fork_holds_every_cached_remote_client_whatever_the_fsspec_version(monkeypatch, fsspec_registry):
    """Before a fork the store collects the remote filesystems fsspec has cached, so the child
    keeps (and never closes) their sockets. fsspec lists its classes only from 2026.9
    (``spec._registered_classes``); with an older one (s3fs 2026.6 in the bench extras) the
    hold found nothing, and every open after a DataLoader epoch waited a read timeout."""
    import fsspec.spec
    from fsspec.implementations.memory import MemoryFileSystem

    if not fsspec_registry:
        monkeypatch.delattr(fsspec.spec, "_registered_classes", raising=False)
    remote = MemoryFileSystem()  # cached by fsspec as an S3 client would be
    local = fsspec.filesystem("file")
    storage._hold_inherited_clients()
    try:
        assert any(fs is remote for fs in storage._INHERITED)
        assert not any(fs is local for fs in storage._INHERITED)  # local files hold no sockets
    finally:
        storage._INHERITED.clear()


def test_s3_stores_share_one_botocore_data_loader_so_a_forked_worker_parses_nothing(monkeypatch):
    """Each s3fs filesystem makes a botocore session, and each session parsed the S3 model
    and endpoint rules again: a fresh DataLoader worker's first request cost 0.3 s of CPU.
    Our stores' sessions share the process's loader (a fork inherits it, warm)."""
    pytest.importorskip("s3fs")
    monkeypatch.setenv("AWS_ENDPOINT_URL", "http://127.0.0.1:9")  # nothing is requested
    a = Store("s3://bucket-a", IoBudget(5)).fs
    b = Store("s3://bucket-b", IoBudget(7)).fs  # other timeouts: another filesystem and session
    assert a is not b and a.session is not b.session
    assert a.session.get_component("data_loader") is b.session.get_component("data_loader")


def test_a_local_read_stats_its_file_once(tmp_path, monkeypatch):
    """read_regular: one fstat decides the kind and the size (it took three)."""
    import os

    from monobev_data.pipeline.storage import files

    data = os.urandom(3000)
    (tmp_path / "f").write_bytes(data)
    (tmp_path / "empty").write_bytes(b"")
    calls, real = [], os.fstat
    monkeypatch.setattr(os, "fstat", lambda fd: calls.append(fd) or real(fd))
    assert files.read_regular(tmp_path / "f") == data and len(calls) == 1
    assert files.read_regular(tmp_path / "empty") == b""
    with pytest.raises(files.RefusedFile, match="3000 bytes, above the cap of 2999 bytes"):
        files.read_regular(tmp_path / "f", limit=2999)
    assert files.read_regular(tmp_path / "f", limit=3000) == data
    with files.open_regular(tmp_path / "f") as f:
        assert f.size == 3000 and f.read() == data
    assert len(calls) == 5  # one per open
