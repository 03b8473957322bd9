"""Where files live: a local folder or an fsspec URL (s3://, gs://, file://, memory://).

S3 goes through s3fs with the standard AWS configuration (``AWS_ENDPOINT_URL``,
credentials, region), so MinIO, S3 and R2 all work. Writes are atomic: locally
:func:`.files.atomic_write`; on object stores a single upload of a finished local file (an
object appears whole or not at all). Transient errors are retried with exponential backoff
within the command's :class:`IoBudget`, which every Store of the command shares.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import fsspec
from fsspec.implementations.local import LocalFileSystem

from .files import MAX_FILE_BYTES, RefusedFile, atomic_write, exclusive_write, open_regular, read_regular

# How long a command may wait on storage without progress (connection refused, timeouts,
# 5xx, a stalled server), in seconds: an unreachable store fails within this, not after
# minutes. The CLI's --io-timeout sets it.
DEFAULT_IO_TIMEOUT_S = 10.0
BACKOFF_S = 0.25
CONNECT_TIMEOUT_S = 3.0
_AWS_DEFAULTS = {"AWS_METADATA_SERVICE_TIMEOUT": "1", "AWS_METADATA_SERVICE_NUM_ATTEMPTS": "1"}
_PERMANENT = (RefusedFile, FileNotFoundError, FileExistsError, PermissionError, IsADirectoryError, NotADirectoryError)


# A forked child (a DataLoader worker, a pool worker) inherits the parent's remote clients.
# Were it to drop them, aiohttp would close their connections, and closing a socket removes
# it from the parent's epoll set, which the fork shares: the parent's next request on that
# kept-alive connection then waits a whole read timeout for an answer it is never told of.
# So each child keeps what it inherited, unused (fsspec builds the child its own clients),
# until it exits; the parent lets go of its hold once the fork is done.
_INHERITED: list = []


def _filesystem_classes() -> list[type]:
    """Every fsspec filesystem class defined so far (each has its instance cache). Walked from
    the base class: fsspec's own registry of them (``spec._registered_classes``) exists only
    from 2026.9, and the project accepts older fsspec."""
    seen, todo = {fsspec.AbstractFileSystem}, [fsspec.AbstractFileSystem]
    while todo:
        for sub in todo.pop().__subclasses__():
            if sub not in seen:
                seen.add(sub)
                todo.append(sub)
    return list(seen)


def _hold_inherited_clients() -> None:
    _INHERITED[:] = [fs for cls in _filesystem_classes() if not issubclass(cls, LocalFileSystem)
                     for fs in list(getattr(cls, "_cache", {}).values())]


if hasattr(os, "register_at_fork"):
    os.register_at_fork(before=_hold_inherited_clients, after_in_parent=_INHERITED.clear)


class IoBudget:
    """How long a command waits on storage without progress, over all its operations.

    The clock starts with the first attempt that fails and stops at the next success: an
    operation that fails retries only within what is left, so ten failing operations in a
    row wait ``seconds`` in all, not ten times that. Plain data (pickled to pool workers and
    Ray tasks, which each count their own waits from a fresh copy)."""

    def __init__(self, seconds: float = DEFAULT_IO_TIMEOUT_S):
        if not (isinstance(seconds, (int, float)) and seconds > 0):
            raise ValueError(f"io timeout {seconds!r} must be a number of seconds > 0")
        self.seconds = float(seconds)
        self.stalled_since: float | None = None

    def __getstate__(self):
        return {"seconds": self.seconds, "stalled_since": None}  # another process: its own clock

    def failed(self, attempt_started: float) -> None:
        if self.stalled_since is None:
            self.stalled_since = attempt_started

    def progressed(self) -> None:
        self.stalled_since = None

    def left(self, now: float | None = None) -> float:
        if self.stalled_since is None:
            return self.seconds
        return self.seconds - ((time.monotonic() if now is None else now) - self.stalled_since)


def s3_options(budget: IoBudget) -> dict:
    """s3fs options: botocore's own retries off and its timeouts inside the budget, so that
    ours are the only retries and a stalled server ends an attempt within the budget. The
    instance-metadata lookup for credentials (AWS_METADATA_SERVICE_*) gets one short attempt
    unless the user configured it."""
    return {"config_kwargs": {"connect_timeout": min(CONNECT_TIMEOUT_S, budget.seconds), "read_timeout": budget.seconds,
                              "retries": {"max_attempts": 1, "mode": "standard"}},
            # no cached listings: a file's size and ETag are always the store's, never a stale copy
            "use_listings_cache": False,
            # part of s3fs's instance-cache key: a changed endpoint never reuses an old client
            "endpoint_url": os.environ.get("AWS_ENDPOINT_URL_S3") or os.environ.get("AWS_ENDPOINT_URL")}


# botocore's data (the S3 service model, the endpoint rules: JSON files) parsed once per
# process and kept by its loader. s3fs makes each filesystem its own session, and each
# session a loader of its own, so every DataLoader worker parsed the files again before its
# first request. One loader, shared by our sessions, is what a forked worker inherits.
_LOADERS: dict = {}  # botocore data path -> its loader


def _share_botocore_data(fs) -> None:
    """Give a new s3fs filesystem a session whose data loader is the process's shared one
    (unless the filesystem has a session already or session options of its own)."""
    if getattr(fs, "session", True) is not None or getattr(fs, "kwargs", None):
        return
    from aiobotocore.session import AioSession

    session = AioSession()
    path = session.get_config_variable("data_path")
    if path in _LOADERS:
        session.register_component("data_loader", _LOADERS[path])
    else:
        _LOADERS[path] = session.get_component("data_loader")
    fs.session = session


def _transient(exc: BaseException) -> bool:
    if isinstance(exc, _PERMANENT):
        return False
    name = type(exc).__name__
    if "Credential" in name or name in ("ParamValidationError", "InvalidRegionError"):
        return False  # retrying does not bring credentials
    return isinstance(exc, (OSError, ConnectionError, TimeoutError)) or type(exc).__module__.startswith(("botocore", "aiohttp"))


def _like(e: BaseException, message: str) -> OSError:
    """An error of ``e``'s kind (FileNotFoundError stays one) carrying ``message``."""
    if isinstance(e, OSError) and type(e).__module__ == "builtins":  # botocore's take other arguments
        try:
            return type(e)(message)
        except TypeError:  # a subclass with another signature
            pass
        for kind in (FileNotFoundError, PermissionError, FileExistsError):
            if isinstance(e, kind):
                return kind(message)
    return OSError(message)


def retry(fn, *args, where: str = "", budget: IoBudget | None = None, backoff: float = BACKOFF_S, **kwargs):
    """Call ``fn``; retry transient errors with exponential backoff within ``budget`` (what
    is left of it: see :class:`IoBudget`). A failure that is not already an ``OSError`` or
    ``ValueError`` (botocore's, aiohttp's) is re-raised as ``OSError("<where>: <reason>")``,
    so every storage failure reaches the user as one line naming the file or URL."""
    budget = IoBudget() if budget is None else budget
    attempt = 0
    while True:
        started = time.monotonic()
        try:
            out = fn(*args, **kwargs)
            budget.progressed()
            return out
        except BaseException as e:  # noqa: BLE001 - re-raised unless transient
            wait = backoff * 2**attempt
            if _transient(e):
                budget.failed(started)
            if not _transient(e) or budget.left() < wait:
                if isinstance(e, ValueError) or not isinstance(e, Exception):
                    raise
                reason = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
                if isinstance(e, OSError) and (not where or where in reason or ("/" in reason and not _transient(e))):
                    raise  # already names its file (a transient one gets the budget's note too)
                gave_up = f" (gave up after {budget.seconds:g} s; --io-timeout sets it)" if _transient(e) else ""
                raise _like(e, f"{where or 'storage'}: {reason}{gave_up}") from e
            time.sleep(wait)
            attempt += 1


def _read_local_or_error(path: str, limit: int) -> bytes | Exception:
    try:
        return read_regular(path, limit=limit)
    except (OSError, ValueError) as e:  # missing, a folder, not a path (NUL): the caller decides
        return e


def is_url(text: str) -> bool:
    return "://" in str(text)


class Store:
    """A root folder on some filesystem; names are posix paths relative to it.

    Every operation retries transient errors within the I/O budget (:func:`retry`) and fails
    with an error naming the file as the user would type it (:meth:`display`).
    """

    def __init__(self, url, budget: IoBudget | None = None):
        url = str(url)
        self.budget = IoBudget() if budget is None else budget
        if is_url(url):
            options = {}
            s3 = url.startswith(("s3://", "s3a://"))
            if s3:
                options = s3_options(self.budget)
                for k, v in _AWS_DEFAULTS.items():
                    os.environ.setdefault(k, v)
            self.fs, root = fsspec.core.url_to_fs(url, **options)
            if s3:
                self.fs.retries = 1  # s3fs's own retry loop would repeat a stalled read: ours bound it
                _share_botocore_data(self.fs)
        else:
            self.fs, root = LocalFileSystem(), os.path.abspath(url)
        self.local = isinstance(self.fs, LocalFileSystem)
        self.root = root.rstrip("/")
        self.url = url

    def at(self, url) -> "Store":
        """Another location of the same command: it shares this store's budget."""
        return Store(url, self.budget)

    def __repr__(self) -> str:
        return f"Store({self.url!r})"

    def path(self, name: str = "") -> str:
        return f"{self.root}/{name}" if name else self.root

    def display(self, name: str = "") -> str:
        """The name as a user would type it (URL or local path), for messages."""
        base = self.url.rstrip("/") if not self.local or is_url(self.url) else self.root
        return f"{base}/{name}" if name else base

    def _retry(self, fn, name: str, *args, **kwargs):
        return retry(fn, *args, where=self.display(name), budget=self.budget, **kwargs)

    # reads ---------------------------------------------------------------------------
    def exists(self, name: str) -> bool:
        return self._retry(self.fs.exists, name, self.path(name))

    def isdir(self, name: str = "") -> bool:
        return self._retry(self.fs.isdir, name, self.path(name))

    def isfile(self, name: str = "") -> bool:
        return self._retry(self.fs.isfile, name, self.path(name))

    def read_bytes(self, name: str, limit: int = MAX_FILE_BYTES) -> bytes:
        """The whole file, at most ``limit`` bytes (locally: regular files only; see
        :func:`.files.read_regular`)."""
        if self.local:  # the converter's hot path: fsspec's file object is a large share of a small read (docs/benchmarks.md)
            return self._retry(read_regular, name, self.path(name), self.display(name), limit)
        return self._retry(self.fs.cat_file, name, self.path(name))

    def read_range(self, name: str, start: int, end: int) -> bytes:
        return self._retry(self.fs.cat_file, name, self.path(name), start=start, end=end)

    def read_many(self, names: list[str], limit: int = MAX_FILE_BYTES) -> dict[str, bytes | Exception]:
        """Concurrent reads where the filesystem supports it; missing (or refused) files map to the error."""
        if not names:
            return {}
        if self.local:  # fsspec's cat costs several plain reads of a small file (docs/benchmarks.md)
            return {n: _read_local_or_error(self.path(n), limit) for n in names}
        got = self._retry(self.fs.cat, names[0], [self.path(n) for n in names], on_error="return")
        return {n: got.get(self.path(n), FileNotFoundError(self.path(n))) for n in names}

    def open(self, name: str, mode: str = "rb", **kw):
        """A file object; a local one for reading is a regular file (:func:`.files.open_regular`)."""
        if self.local and mode == "rb":
            return self._retry(open_regular, name, self.path(name), self.display(name))
        return self._retry(self.fs.open, name, self.path(name), mode, **kw)

    def info(self, name: str) -> dict:
        """fsspec's info of a file: ``size``, and on object stores its ``ETag``."""
        return self._retry(self.fs.info, name, self.path(name))

    @staticmethod
    def etag(info: dict) -> str | None:
        """The ETag in an :meth:`info` (object stores), else None."""
        tag = info.get("ETag") or info.get("etag")
        return tag.strip('"') if isinstance(tag, str) else None

    def size(self, name: str) -> int:
        return self._retry(self.fs.size, name, self.path(name))

    def listdir(self, name: str = "") -> list[str]:
        """Names (relative to the root) directly under ``name``, sorted."""
        return sorted(self.listdir_detail(name))

    def listdir_detail(self, name: str = "") -> dict[str, dict]:
        """{name relative to the root: fsspec info (size, mtime or ETag, type)} directly under ``name``."""
        if not self.isdir(name):
            return {}
        base = self.path(name).rstrip("/")
        out = self._retry(self.fs.ls, name, base, detail=True)
        return {d["name"].rstrip("/")[len(self.root) + 1:]: d for d in out if d["name"].rstrip("/") != base}

    def find(self, name: str = "") -> list[str]:
        """Every file under ``name``, recursively, relative to the root, sorted."""
        out = self._retry(self.fs.find, name, self.path(name))
        return sorted(p[len(self.root) + 1:] for p in out)

    # writes --------------------------------------------------------------------------
    def makedirs(self, name: str = "") -> None:
        """Create ``name`` (local folders; object stores have no folders to make)."""
        if self.local:
            path = self.path(name)
            if os.path.exists(path) and not os.path.isdir(path):
                raise NotADirectoryError(f"{self.display(name)}: exists and is not a folder")
            os.makedirs(path, exist_ok=True)

    def put_file(self, local: Path, name: str) -> None:
        """Move (local) or upload (remote) a finished file into place, atomically."""
        if self.local:
            os.replace(local, self.path(name))
        else:
            self._retry(self.fs.put_file, name, str(local), self.path(name))
            os.unlink(local)

    def write_bytes(self, name: str, data: bytes) -> None:
        if self.local:
            os.makedirs(os.path.dirname(self.path(name)), exist_ok=True)
            atomic_write(self.path(name), data)
        else:
            self._retry(self.fs.pipe_file, name, self.path(name), data)

    def create(self, name: str, data: bytes) -> bool:
        """Write ``name`` whole, only if it does not exist (S3: a conditional put; local: a
        finished temporary file hard-linked to the name, which fails if it exists, so the
        file never appears torn); False if it did exist."""
        if self.local:
            path = self.path(name)
            os.makedirs(os.path.dirname(path), exist_ok=True)
            return exclusive_write(path, data)
        try:
            self._retry(self.fs.pipe_file, name, self.path(name), data, mode="create")
        except FileExistsError:
            return False
        return True

    def move(self, src: str, dst: str) -> None:
        """Rename ``src`` to ``dst``, replacing it (object stores: a server-side copy, then a
        delete); local folders above ``dst`` are made."""
        if self.local:
            os.makedirs(os.path.dirname(self.path(dst)), exist_ok=True)
            os.replace(self.path(src), self.path(dst))
        else:
            self._retry(self.fs.mv, src, self.path(src), self.path(dst))

    def rm(self, name: str) -> None:
        try:
            self._retry(self.fs.rm_file, name, self.path(name))
        except FileNotFoundError:
            pass

    def rm_tree(self, name: str) -> None:
        """Remove the folder ``name`` and everything under it (gone already is fine)."""
        try:
            if self.isdir(name):
                self._retry(self.fs.rm, name, self.path(name), recursive=True)
        except FileNotFoundError:
            pass
