"""Where files live: a local folder or an fsspec URL (s3://, gs://, file://, memory://).

S3 goes through s3fs with the standard AWS configuration (``AWS_ENDPOINT_URL``,
credentials, region), so MinIO, S3 and R2 all work. Writes are atomic: locally
:func:`.files.atomic_write`; on object stores a single upload of a finished local file (an
object appears whole or not at all). Transient errors are retried with exponential backoff.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import fsspec
from fsspec.implementations.local import LocalFileSystem

from .files import atomic_write

RETRIES = 5
BACKOFF_S = 0.5


def _transient(exc: BaseException) -> bool:
    if isinstance(exc, (FileNotFoundError, PermissionError, IsADirectoryError, NotADirectoryError)):
        return False
    return isinstance(exc, (OSError, ConnectionError, TimeoutError)) or type(exc).__module__.startswith(("botocore", "aiohttp"))


def retry(fn, *args, retries: int = RETRIES, backoff: float = BACKOFF_S, **kwargs):
    """Call ``fn`` and retry transient errors with exponential backoff."""
    for attempt in range(retries + 1):
        try:
            return fn(*args, **kwargs)
        except BaseException as e:  # noqa: BLE001 - re-raised unless transient
            if attempt == retries or not _transient(e):
                raise
            time.sleep(backoff * 2**attempt)


def is_url(text: str) -> bool:
    return "://" in str(text)


class Store:
    """A root folder on some filesystem; names are posix paths relative to it."""

    def __init__(self, url):
        url = str(url)
        if is_url(url):
            self.fs, root = fsspec.core.url_to_fs(url)
        else:
            self.fs, root = LocalFileSystem(), os.path.abspath(url)
        self.local = isinstance(self.fs, LocalFileSystem)
        self.root = root.rstrip("/")
        self.url = url

    def __repr__(self) -> str:
        return f"Store({self.url!r})"

    def path(self, name: str = "") -> str:
        return f"{self.root}/{name}" if name else self.root

    def display(self, name: str = "") -> str:
        """The name as a user would type it (URL or local path), for messages."""
        base = self.url.rstrip("/") if not self.local or is_url(self.url) else self.root
        return f"{base}/{name}" if name else base

    # reads ---------------------------------------------------------------------------
    def exists(self, name: str) -> bool:
        return retry(self.fs.exists, self.path(name))

    def isdir(self, name: str = "") -> bool:
        return retry(self.fs.isdir, self.path(name))

    def read_bytes(self, name: str) -> bytes:
        return retry(self.fs.cat_file, self.path(name))

    def read_range(self, name: str, start: int, end: int) -> bytes:
        return retry(self.fs.cat_file, self.path(name), start=start, end=end)

    def read_many(self, names: list[str]) -> dict[str, bytes | Exception]:
        """Concurrent reads where the filesystem supports it; missing files map to the error."""
        if not names:
            return {}
        got = retry(self.fs.cat, [self.path(n) for n in names], on_error="return")
        return {n: got.get(self.path(n), FileNotFoundError(self.path(n))) for n in names}

    def open(self, name: str, mode: str = "rb", **kw):
        return self.fs.open(self.path(name), mode, **kw)

    def size(self, name: str) -> int:
        return retry(self.fs.size, self.path(name))

    def listdir(self, name: str = "") -> list[str]:
        """Names (relative to the root) directly under ``name``, sorted."""
        if not self.isdir(name):
            return []
        base = self.path(name).rstrip("/")
        out = retry(self.fs.ls, base, detail=False)
        return sorted(p.rstrip("/")[len(self.root) + 1:] for p in out if p.rstrip("/") != base)

    def find(self, name: str = "") -> list[str]:
        """Every file under ``name``, recursively, relative to the root, sorted."""
        out = retry(self.fs.find, self.path(name))
        return sorted(p[len(self.root) + 1:] for p in out)

    # writes --------------------------------------------------------------------------
    def makedirs(self) -> None:
        if self.local:
            if os.path.exists(self.root) and not os.path.isdir(self.root):
                raise NotADirectoryError(f"{self.root}: exists and is not a folder")
            os.makedirs(self.root, exist_ok=True)

    def put_file(self, local: Path, name: str) -> None:
        """Move (local) or upload (remote) a finished file into place, atomically."""
        if self.local:
            os.replace(local, self.path(name))
        else:
            retry(self.fs.put_file, str(local), self.path(name))
            os.unlink(local)

    def write_bytes(self, name: str, data: bytes) -> None:
        if self.local:
            atomic_write(self.path(name), data)
        else:
            retry(self.fs.pipe_file, self.path(name), data)

    def rm(self, name: str) -> None:
        try:
            retry(self.fs.rm_file, self.path(name))
        except FileNotFoundError:
            pass
