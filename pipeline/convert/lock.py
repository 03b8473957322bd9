"""One writer per shard folder: ``OUT/_lock.json``.

Local folders: an exclusive ``flock`` on the file, which the kernel releases when the
process dies, so a killed run never leaves a stale lock. Object stores: the file is
created with a conditional put (``If-None-Match: *``) and deleted at the end; a run killed
with kill -9 leaves it, and the next one is refused with the holder's name until the user
passes ``--break-lock``. The file says who holds it (host, pid, start time, command).
"""

from __future__ import annotations

import contextlib
import datetime as dt
import fcntl
import json
import os
import socket
import sys

from ..format.manifest import LOCK
from ..storage.store import Store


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


@contextlib.contextmanager
def writer_lock(out: Store, *, break_lock: bool = False):
    """Hold OUT's writer lock for the ``with`` block; ValueError (one line) if another holds it."""
    out.makedirs()
    where = out.display(LOCK)
    if out.local:
        fd = os.open(out.path(LOCK), os.O_RDWR | os.O_CREAT, 0o644)
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                raise ValueError(f"{where}: another conversion is writing this folder "
                                 f"({_describe(os.pread(fd, 4096, 0))}); wait for it to finish") from None
            os.ftruncate(fd, 0)
            os.pwrite(fd, _holder(), 0)
            try:
                yield
            finally:
                os.ftruncate(fd, 0)  # not held any more; the kernel drops the flock on close
        finally:
            os.close(fd)
        return
    if not out.create(LOCK, _holder()):
        if not break_lock:
            raise ValueError(f"{where}: another conversion holds this folder's lock ({_describe(out.read_bytes(LOCK))}); "
                             "if that run is no longer alive, rerun with --break-lock")
        out.write_bytes(LOCK, _holder())
    try:
        yield
    finally:
        out.rm(LOCK)
