"""A bounded local cache of verified files, content-addressed by their sha256 (torch-free).

Several processes (DataLoader workers, the ranks of one node) may share one folder:
an entry appears whole or not at all (a temporary file renamed into place), one process
at a time downloads a given entry (an ``flock`` per entry; the others wait and then read
it), and every read checks the entry's size and sha256, so a corrupted or truncated file
is dropped and fetched again. Beyond ``limit`` bytes the least recently used entries
(by modification time, which a read refreshes) are removed.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import os
from collections.abc import Callable
from pathlib import Path

from .files import atomic_write

DEFAULT_CACHE_LIMIT = 16 << 30


class FileCache:
    """``get``/``fetch`` of content-addressed entries under ``root`` (see the module docstring)."""

    def __init__(self, root: str | os.PathLike, limit: int | None = DEFAULT_CACHE_LIMIT):
        if limit is not None and (isinstance(limit, bool) or not isinstance(limit, int) or limit < 0):
            raise ValueError(f"cache_limit must be a number of bytes >= 0 (or None: no limit), got {limit!r}")
        self.root, self.limit = Path(root), limit
        self.root.mkdir(parents=True, exist_ok=True)
        (self.root / "locks").mkdir(exist_ok=True)
        self.hits = self.misses = self.dropped = 0  # this process's: for benchmarks and tests

    def path(self, sha256: str) -> Path:
        if len(sha256) != 64 or not all(c in "0123456789abcdef" for c in sha256):
            raise ValueError(f"not a sha256 digest: {sha256!r}")
        return self.root / sha256

    def get(self, sha256: str, size: int) -> bytes | None:
        """The entry's bytes if it is there and intact; a damaged one is removed (None)."""
        p = self.path(sha256)
        try:
            data = p.read_bytes()
        except FileNotFoundError:
            return None
        if len(data) != size or hashlib.sha256(data).hexdigest() != sha256:
            self.dropped += 1
            with contextlib.suppress(FileNotFoundError):
                p.unlink()
            return None
        with contextlib.suppress(FileNotFoundError):
            os.utime(p)  # most recently used
        return data

    @contextlib.contextmanager
    def _lock(self, sha256: str):
        with open(self.root / "locks" / sha256, "a") as f:
            fcntl.flock(f, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(f, fcntl.LOCK_UN)

    def fetch(self, sha256: str, size: int, download: Callable[[], bytes]) -> bytes:
        """The entry's bytes: from the cache, else ``download()`` (by one process at a time
        per entry), kept if its size and sha256 are the expected ones. Bytes that are not
        are returned uncached: the caller's own checks name what is wrong."""
        if (data := self.get(sha256, size)) is not None:
            self.hits += 1
            return data
        with self._lock(sha256):
            if (data := self.get(sha256, size)) is not None:  # another process fetched it meanwhile
                self.hits += 1
                return data
            self.misses += 1
            data = download()
            if len(data) == size and hashlib.sha256(data).hexdigest() == sha256 and (self.limit is None or size <= self.limit):
                atomic_write(self.path(sha256), data)
                self.evict(keep=sha256)
        return data

    def entries(self) -> list[tuple[float, int, Path]]:
        """(mtime, size, path) of every entry, least recently used first."""
        out = []
        for e in os.scandir(self.root):
            if e.is_file() and not e.name.startswith("."):  # temporaries are dot-files
                with contextlib.suppress(FileNotFoundError):
                    st = e.stat()
                    out.append((st.st_mtime, st.st_size, Path(e.path)))
        return sorted(out)

    def evict(self, keep: str | None = None) -> None:
        """Remove least recently used entries until the cache holds at most ``limit`` bytes."""
        if self.limit is None:
            return
        entries = self.entries()
        total = sum(n for _, n, _ in entries)
        for _, n, p in entries:
            if total <= self.limit:
                break
            if p.name == keep:
                continue
            with contextlib.suppress(FileNotFoundError):
                p.unlink()
            total -= n
