"""The file idioms every writer and reader shares, written once.

* :func:`atomic_open` / :func:`atomic_write`: a local file appears whole or not at all
  (temporary sibling, fsync, ``os.replace``); :func:`exclusive_write` the same, only if
  the file does not exist yet (a commit point). Object stores get the same guarantee from a
  single upload of a finished file (:meth:`.store.Store.put_file`).
* :func:`sha256_stream`, :func:`sha256_file` and :class:`HashingWriter`: sha256 in
  1 MiB chunks, or while writing so a file is never read back to hash it.
* :func:`open_regular` / :func:`read_regular` / :func:`bounded_lines`: every local read
  of a file the user or a stranger supplies (inputs, manifests, records) opens regular
  files only (a FIFO would block, ``/dev/zero`` never ends) and reads at most a cap
  (:data:`MAX_FILE_BYTES`, :data:`MAX_DOCUMENT_BYTES`, :data:`MAX_LINE_BYTES`), refusing
  with :class:`RefusedFile`; see docs/reliability.md.
* :func:`canonical_json`: the one JSON encoding of the format (sorted keys, no NaN, UTF-8).
* :func:`check_document` / :func:`read_document`: every versioned document (manifest,
  sidecar, checkpoint, feature index, stream state) is checked the same way, with one
  error shape: ``ValueError("<where>: <what is wrong> (<what is allowed>)")``.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import stat
import tempfile
from collections.abc import Callable, Collection, Iterator
from pathlib import Path
from typing import BinaryIO, NoReturn

CHUNK = 1 << 20
# Caps of what one read takes into memory (docs/reliability.md): a whole input file (label,
# calib, image, split list, result file), a JSON document of ours (manifest, version
# record, sidecar, lock), one line of a streamed text file (SAV annotations). Far above
# any real file of the kind, far below what would exhaust a machine.
MAX_FILE_BYTES = 256 << 20
MAX_DOCUMENT_BYTES = 64 << 20
MAX_LINE_BYTES = 1 << 20


class RefusedFile(OSError):
    """A file that is not read: not a regular file, or above the cap for its kind. Its
    message names the file; ``reason`` is the rest (for errors that name it themselves)."""

    def __init__(self, where: str, reason: str):
        self.where, self.reason = str(where), reason
        super().__init__(f"{where}: {reason}")

    def __reduce__(self):  # crosses process boundaries (pool workers) intact
        return (type(self), (self.where, self.reason))


_KINDS = {stat.S_ISFIFO: "a FIFO", stat.S_ISCHR: "a character device", stat.S_ISBLK: "a block device",
          stat.S_ISSOCK: "a socket"}


def _open_fd(path: str | os.PathLike, where: str) -> tuple[int, int]:
    """(descriptor, size) of a regular file, open for reading, from one ``fstat``."""
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    try:
        st = os.fstat(fd)
        if stat.S_ISDIR(st.st_mode):
            raise IsADirectoryError(f"{where}: is a folder, not a file")
        if not stat.S_ISREG(st.st_mode):
            kind = next((k for test, k in _KINDS.items() if test(st.st_mode)), "not a plain file")
            raise RefusedFile(where, f"not a regular file ({kind}); only regular files are read")
        os.set_blocking(fd, True)
        return fd, st.st_size
    except BaseException:
        os.close(fd)
        raise


def open_regular(path: str | os.PathLike, where: str | None = None) -> BinaryIO:
    """``open(path, "rb")`` of a regular file (symlinks followed); :class:`RefusedFile` for a
    FIFO, device or socket, decided before any read (the open does not block on a FIFO)."""
    fd, size = _open_fd(path, str(path) if where is None else where)
    try:
        f = os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise
    f.size = size  # as fsspec's files have it
    return f


def _too_big(where: str, size: int | str, limit: int) -> RefusedFile:
    return RefusedFile(where, f"{size} bytes, above the cap of {limit} bytes for this kind of file")


def read_regular(path: str | os.PathLike, where: str | None = None, limit: int = MAX_FILE_BYTES) -> bytes:
    """The bytes of a regular file (:func:`open_regular`), at most ``limit`` of them: a
    larger one is refused before it is read (or, growing meanwhile, after ``limit`` + 1).
    Read from the descriptor: no file object (whose opening would stat the file again)."""
    where = str(path) if where is None else where
    fd, size = _open_fd(path, where)
    try:
        if size > limit:
            raise _too_big(where, size, limit)
        chunks, n, ask = [], 0, size + 1  # its size and one byte more: the end is seen in the next read
        while n <= limit and (b := os.read(fd, min(ask, limit + 1 - n))):
            chunks.append(b)
            n, ask = n + len(b), CHUNK
    finally:
        os.close(fd)
    if n > limit:
        raise _too_big(where, f"more than {limit}", limit)
    return b"".join(chunks)


def bounded_lines(f: BinaryIO, where: str, limit: int = MAX_LINE_BYTES) -> Iterator[bytes]:
    """The lines of a binary stream (keeping their ends), each at most ``limit`` bytes: a
    longer one (a binary file, or no newline in gigabytes) is refused, naming its line."""
    if not isinstance(f, io.BufferedIOBase):  # fsspec's files: readline() without a size
        f = io.BufferedReader(f, CHUNK)
    n = 0
    while raw := f.readline(limit + 1):
        n += 1
        if len(raw) > limit and not raw.endswith(b"\n"):
            raise RefusedFile(f"{where}:{n}", f"line longer than {limit} bytes (the cap for one line)")
        yield raw


def named(e: OSError, where: str) -> OSError:
    """``e`` naming ``where`` if it names no file (a full disk: ENOSPC, EFBIG, EDQUOT from a
    write or a flush), so the user learns which file could not be written; else ``e``."""
    if e.filename is not None or e.errno is None or where in str(e):
        return e
    return type(e)(e.errno, e.strerror, where)


def raise_named(e: OSError, where: str) -> NoReturn:
    """Raise ``e`` :func:`named` ``where`` (chained to ``e`` where that made a new error)."""
    n = named(e, where)
    if n is e:
        raise e
    raise n from e


@contextlib.contextmanager
def naming_errors(where: str) -> Iterator[None]:
    """An OSError raised in the block, re-raised :func:`named` ``where``."""
    try:
        yield
    except OSError as e:
        raise_named(e, where)


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike) -> Iterator[BinaryIO]:
    """``with atomic_open(p) as f: f.write(...)``: ``p`` is replaced only if the block succeeds.

    The temporary file sits beside ``p`` (same filesystem, so the rename is atomic) and
    is fsynced before the rename, so a crash never leaves a torn file under ``p``.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.tmp-", dir=path.parent)
    try:
        with naming_errors(str(path)), os.fdopen(fd, "wb") as f:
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
    """A write-only file wrapper that hashes and counts what passes through; a write's
    OSError is raised :func:`named` ``where`` (the file's name for the user)."""

    def __init__(self, f: BinaryIO, where: str):
        self._f, self.where, self.sha, self.size = f, where, hashlib.sha256(), 0

    def write(self, b) -> int:
        self.sha.update(b)
        self.size += len(b)
        try:
            return self._f.write(b)
        except OSError as e:  # no context manager per write: this is the shard writer's hot path
            raise_named(e, self.where)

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
    except RecursionError:
        raise ValueError(f"{where}: JSON nested too deeply to be a document of ours") from None


def read_document(data: bytes, where: str, *, versions: Collection[int], format: str | None = None) -> dict:
    """:func:`parse_json` then :func:`check_document`."""
    return check_document(parse_json(data, where), where, versions=versions, format=format)
