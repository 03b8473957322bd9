"""What every command shares: one error idiom and the conversion summary.

Errors, one idiom for every command:

* usage errors (an option's value, a missing argument) are Typer's: exit 2 with its
  message; commands raise :class:`typer.BadParameter` for values they check themselves;
* everything a command meets at run time - bad input data (:class:`InputError`, naming
  file and line), a missing file, a refused format or setting (``ValueError``), an I/O
  failure (a full disk, an unreachable bucket) - ends as ``error: <one line>`` on stderr
  and exit 1, never a traceback.
"""

from __future__ import annotations

import contextlib
import importlib
import multiprocessing
import os
import signal
import threading
from enum import Enum
from typing import Annotated, Optional, get_args

import typer

from .. import progress
from ..defaults import IO_TIMEOUT_HELP

EXIT_FAILED = 1
HELP_WIDTH = 100  # help text wraps at the terminal's width, at most this


class lazy:
    """A module imported on its first attribute access.

    A command module names what its commands use (NumPy, OpenCV, pyarrow, matplotlib, the
    converter) with this, so building the app - ``-V``, ``--help``, any one command - loads
    only what the command that runs needs: ``convert`` never loads matplotlib or torch."""

    def __init__(self, name: str, package: str | None = None):
        self._name, self._package = name, package

    def __getattr__(self, attr: str):
        return getattr(importlib.import_module(self._name, self._package), attr)


def new_app(help: str, **kw) -> typer.Typer:
    """A command group as every one of ours is made: plain-text help (it reads the same
    piped, in a log and at 80 columns), ``-h``, no tracebacks for the user."""
    return typer.Typer(help=help, no_args_is_help=True, pretty_exceptions_enable=False, rich_markup_mode=None,
                       context_settings={"help_option_names": ["-h", "--help"], "max_content_width": HELP_WIDTH}, **kw)


def _metavar(param) -> str:
    """A value's placeholder in help: N, NUMBER, PATH, TEXT, or the choices."""
    d = param.type_descriptor
    if d.is_choice:
        return "[" + "|".join(str(getattr(c, "value", c)) for c in d.choices or ()) + "]"
    base = get_args(d.annotation)[0] if d.is_list else d.annotation
    return {int: "N", float: "NUMBER"}.get(base, "PATH" if d.is_path else "TEXT")


def tidy_help(command):
    """Give every parameter of ``command`` and its subcommands a plain placeholder:
    ``SRC`` for an argument (Typer writes ``{src} <str>``), ``N``/``TEXT``/... for an option
    (``<int range>``, ``<list[str]>``). Returns ``command``."""
    for p in command.params:
        if getattr(p, "param_type_name", "") == "argument":
            name = p.name.upper()
            p.metavar = name
            p._usage_display_name = lambda name=name, p=p: name + ("..." if p.nargs != 1 else "")
            p.display_type_rich = lambda ctx: None
        elif p.metavar is None and not getattr(p, "is_flag", False) and hasattr(p, "type_descriptor"):
            p.metavar = _metavar(p)
    for sub in getattr(command, "commands", {}).values():
        tidy_help(sub)
    return command


def default_workers() -> int:
    """The one default for every --workers: the CPU cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def choices(name: str, *values: str) -> type[Enum]:
    """A str Enum of option values for Typer (which shows them as ``[a|b]`` and refuses others)."""
    return Enum(name, {v: v for v in values}, type=str)


def default_loader_workers() -> int:
    """--workers of the torch commands (DataLoader processes per rank): the same policy, the
    cores shared among the ranks torchrun starts on this node."""
    return max(1, default_workers() // max(1, int(os.environ.get("LOCAL_WORLD_SIZE", "1"))))


Workers = Annotated[Optional[int], typer.Option(min=1, help="Worker processes (default: the CPU cores this process may use).")]
IoTimeout = Annotated[float, typer.Option("--io-timeout", min=0.1, help=IO_TIMEOUT_HELP)]
Quiet = Annotated[bool, typer.Option("--quiet", "-q", help="No progress output.")]


@contextlib.contextmanager
def terminate_as_interrupt():
    """SIGTERM (``kill PID``, a scheduler's stop) handled as Ctrl-C is: the worker processes
    get SIGINT (Ctrl-C reaches them through the process group, SIGTERM does not), and this
    process a KeyboardInterrupt, so they stop at once and the run ends with its one line."""
    if threading.current_thread() is not threading.main_thread():
        yield  # signal handlers belong to the main thread
        return

    def on_term(signum, frame):
        for child in multiprocessing.active_children():
            with contextlib.suppress(OSError):
                os.kill(child.pid, signal.SIGINT)
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, on_term)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def one_line(e: BaseException) -> str:
    """An exception as one line (multi-line library messages keep their first line)."""
    text = str(e).strip() or type(e).__name__
    return text.splitlines()[0]


@contextlib.contextmanager
def fail():
    """Turn expected failures into ``error: <one line>`` on stderr and ``typer.Exit(1)``."""
    try:
        yield
    except (ValueError, OSError) as e:  # InputError is a ValueError; FileNotFoundError an OSError
        typer.echo(f"error: {one_line(e)}", err=True)
        raise typer.Exit(EXIT_FAILED) from None


def plural(n: int, word: str) -> str:
    """``1 shard``, ``2 shards``."""
    return f"{n} {word}{'' if n == 1 else 's'}"


def report(out: str, rep, resume: bool = False) -> None:
    """The short summary printed after a conversion (``rep``: a :class:`~..convert.run.Report`)."""
    m = rep.manifest
    if rep.staged_before and not resume:
        typer.echo(f"note: {plural(rep.staged_before, 'shard')} an earlier run staged in {out} were redone "
                   "(--resume keeps those whose inputs and options still match)", err=True)
    if rep.operation == "none":
        why = (f"every frame of SRC is committed already ({plural(rep.skipped_duplicates, 'frame')} skipped)"
               if rep.skipped_duplicates else "the run gave exactly the committed shards")
        typer.echo(f"nothing to commit: {why}; {out} stays at version {m.get('commit', 0)}")
        return
    splits = ", ".join(f"{k}: {plural(v['samples'], 'sample')} in {plural(v['shards'], 'shard')}"
                       for k, v in sorted(m["splits"].items()))
    typer.echo(f"{m['dataset']}: {plural(m['samples'], 'sample')} ({splits}) -> {out}, version {m['commit']} ({rep.operation})")
    if resume:
        typer.echo(f"resume: kept {plural(rep.kept, 'finished shard')}, wrote {rep.written}")
    if rep.skipped_duplicates:
        typer.echo(f"skipped {plural(rep.skipped_duplicates, 'frame')} already committed (--on-duplicate skip)")
    oor, rej = m["out_of_range"], m["rejected"]
    fields = ", ".join(f"{k} {v}" for k, v in oor.items() if k != "samples" and v)
    typer.echo(f"rejected: {plural(rej['objects'], 'object')}, {plural(rej['files'], 'file')}; "
               f"out of range: {plural(oor['samples'], 'sample')}" + (f" ({fields})" if fields else ""))
