"""The file idioms every writer and reader shares, written once.

* :func:`atomic_open` / :func:`atomic_write`: a local file appears whole or not at all
  (temporary sibling, fsync, ``os.replace``); :func:`exclusive_write` the same, only if
  the file does not exist yet (a commit point). Object stores get the same guarantee from a
  single upload of a finished file (:meth:`.store.Store.put_file`).
* :func:`sha256_stream`, :func:`sha256_file` and :class:`HashingWriter`: sha256 in
  1 MiB chunks, or while writing so a file is never read back to hash it.
* :func:`canonical_json`: the one JSON encoding of the format (sorted keys, no NaN, UTF-8).
* :func:`check_document` / :func:`read_document`: every versioned document (manifest,
  sidecar, checkpoint, feature index, stream state) is checked the same way, with one
  error shape: ``ValueError("<where>: <what is wrong> (<what is allowed>)")``.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tempfile
from collections.abc import Callable, Collection, Iterator
from pathlib import Path
from typing import BinaryIO

CHUNK = 1 << 20


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike) -> Iterator[BinaryIO]:
    """``with atomic_open(p) as f: f.write(...)``: ``p`` is replaced only if the block succeeds.

    The temporary file sits beside ``p`` (same filesystem, so the rename is atomic) and
    is fsynced before the rename, so a crash never leaves a torn file under ``p``.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.tmp-", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; outputs are shared like any written file
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write(path: str | os.PathLike, data: bytes | None = None, *,
                 write: Callable[[BinaryIO], object] | None = None) -> None:
    """Write ``data`` (or call ``write(file)``) to ``path`` atomically (see :func:`atomic_open`)."""
    if (data is None) == (write is None):
        raise TypeError("atomic_write needs exactly one of data or write")
    with atomic_open(path) as f:
        if write is None:
            f.write(data)
        else:
            write(f)


def exclusive_write(path: str | os.PathLike, data: bytes) -> bool:
    """Create ``path`` holding ``data``, whole, only if it does not exist; False if it did.
    The bytes go to a temporary sibling first, which is then hard-linked to ``path`` (a
    link never replaces a file), so ``path`` never appears torn, even after a crash."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.tmp-", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        try:
            os.link(tmp, path)
        except FileExistsError:
            return False
        return True
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)


def sha256_stream(f: BinaryIO, chunk: int = CHUNK, limit: int | None = None) -> tuple[str, int]:
    """(sha256 hex, bytes read) of a binary file object, read in chunks; at most ``limit``
    bytes (a check of a file of known size reads one byte more, never an endless one)."""
    h, n = hashlib.sha256(), 0
    while b := f.read(chunk if limit is None else min(chunk, limit - n)):
        h.update(b)
        n += len(b)
    return h.hexdigest(), n


def sha256_file(path: str | os.PathLike) -> str:
    """sha256 hex of a local file."""
    with open(path, "rb") as f:
        return sha256_stream(f)[0]


class HashingWriter:
    """A write-only file wrapper that hashes and counts what passes through."""

    def __init__(self, f: BinaryIO):
        self._f, self.sha, self.size = f, hashlib.sha256(), 0

    def write(self, b) -> int:
        self.sha.update(b)
        self.size += len(b)
        return self._f.write(b)

    def tell(self) -> int:
        return self.size


# one encoder for every call: json.dumps builds a new one per call with these options
_CANONICAL = json.JSONEncoder(sort_keys=True, allow_nan=False, separators=(",", ":"), ensure_ascii=False)


def canonical_json(obj) -> bytes:
    """Canonical JSON bytes: sorted keys, compact, no NaN (not JSON), UTF-8."""
    return _CANONICAL.encode(obj).encode()


def pretty_json(obj) -> bytes:
    """Human-readable canonical JSON (sorted keys, indent 2, trailing newline)."""
    return (json.dumps(obj, sort_keys=True, indent=2, allow_nan=False) + "\n").encode()


def check_document(doc, where: str, *, versions: Collection[int], format: str | None = None) -> dict:
    """``doc`` if it is a dict of ``format`` (its "format" key) at one of ``versions``
    (its "version" key); else ValueError naming ``where``, the value found and what is read."""
    what = format or "document"
    if not isinstance(doc, dict):
        raise ValueError(f"{where}: not a {what} (expected a JSON object, got {type(doc).__name__})")
    if format is not None and doc.get("format") != format:
        raise ValueError(f"{where}: format {doc.get('format')!r} is not {format!r}")
    if doc.get("version") not in versions:
        allowed = ", ".join(str(v) for v in sorted(versions))
        raise ValueError(f"{where}: {what} version {doc.get('version')!r} not supported (this reader reads {allowed})")
    return doc


def parse_json(data: bytes, where: str):
    """JSON bytes -> value; ValueError naming ``where`` (and the line) for bytes that are
    not UTF-8 or not JSON."""
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise ValueError(f"{where}: not UTF-8 text (byte {e.start})") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"{where}:{e.lineno}: not valid JSON ({e.msg})") from None


def read_document(data: bytes, where: str, *, versions: Collection[int], format: str | None = None) -> dict:
    """:func:`parse_json` then :func:`check_document`."""
    return check_document(parse_json(data, where), where, versions=versions, format=format)
