"""One writer per shard folder: ``OUT/_lock.json``, there only while a run writes.

Local folders: an exclusive ``flock`` on the file, which the kernel releases when the
process dies, so a killed run never leaves a stale lock (only, after kill -9, the file,
which the next run takes over). The holder removes the file before it lets go; a run that
took a lock on a file another holder removed meanwhile sees it and tries again. Object
stores: the file is created with a conditional put (``If-None-Match: *``) and deleted at
the end; a run killed with kill -9 leaves it, and the next one is refused with the
holder's name until the user passes ``--break-lock``. The file says who holds it (host,
pid, start time, command). ``wait=True`` waits for the holder to finish instead of failing.

The commit point itself does not rely on the lock: a version record is created only if
its number is free (:func:`..format.versions.create_record`).
"""

from __future__ import annotations

import contextlib
import datetime as dt
import fcntl
import json
import os
import socket
import sys
import time

from .layout import LOCK
from ..storage.files import MAX_DOCUMENT_BYTES
from ..storage.store import Store

POLL_S = 1.0  # how often a waiting writer looks again (object stores)


def _holder() -> bytes:
    return json.dumps({"host": socket.gethostname(), "pid": os.getpid(),
                       "since": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
                       "command": " ".join(sys.argv)}, sort_keys=True).encode()


def _describe(data: bytes) -> str:
    try:
        h = json.loads(data)
        return f"host {h['host']}, pid {h['pid']}, since {h['since']}"
    except (ValueError, KeyError, TypeError):
        return "holder unknown"


def _busy(where: str, holder: str, hint: str) -> ValueError:
    return ValueError(f"{where}: another conversion is writing this folder ({holder}); {hint}")


def _flock(path: str, where: str, wait: bool) -> int:
    """An fd of ``path`` holding its exclusive flock, on the file that is at ``path`` now."""
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
            except BlockingIOError:
                raise _busy(where, _describe(os.pread(fd, 4096, 0)),
                            "wait for it to finish (--retry-on-conflict waits, then writes on top of it)") from None
            try:
                same = os.stat(path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                return fd
        except BaseException:
            os.close(fd)
            raise
        os.close(fd)  # the holder removed that file as it let go: lock the one there now


@contextlib.contextmanager
def writer_lock(out: Store, *, break_lock: bool = False, wait: bool = False):
    """Hold OUT's writer lock for the ``with`` block; ValueError (one line) if another holds
    it (``wait``: wait until it does not). The file is removed when the block ends."""
    out.makedirs()
    where = out.display(LOCK)
    if out.local:
        path = out.path(LOCK)
        fd = _flock(path, where, wait)
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, _holder(), 0)
            yield
        finally:
            with contextlib.suppress(OSError):  # never hide the block's own error
                os.unlink(path)  # before the flock goes: a run waiting on this file tries again
            os.close(fd)
        return
    while not out.create(LOCK, _holder()):
        if break_lock:
            out.write_bytes(LOCK, _holder())
            break
        if not wait:
            raise _busy(where, _describe(out.read_bytes(LOCK, MAX_DOCUMENT_BYTES)),
                        "if that run is no longer alive, rerun with --break-lock; --retry-on-conflict waits for it")
        time.sleep(POLL_S)
    ok = False
    try:
        yield
        ok = True
    finally:
        try:
            out.rm(LOCK)
        except Exception:
            if ok:
                raise  # the block succeeded: a lock left behind is worth an error
            # else the block's own error is the one the user sees, never the release's
