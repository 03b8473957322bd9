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
import os
from enum import Enum
from typing import Annotated, Optional

import typer

from .. import progress

EXIT_FAILED = 1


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
Quiet = Annotated[bool, typer.Option("--quiet", "-q", help="No progress output.")]


@contextlib.contextmanager
def quiet(on: bool):
    """Silence every progress bar of the command while on."""
    old, progress.QUIET = progress.QUIET, on or progress.QUIET
    try:
        yield
    finally:
        progress.QUIET = old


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


def report(out: str, manifest: dict) -> None:
    """The short summary printed after a conversion."""
    splits = ", ".join(f"{k}: {v['samples']} samples in {v['shards']} shards" for k, v in sorted(manifest["splits"].items()))
    oor = manifest["out_of_range"]
    typer.echo(f"{manifest['dataset']}: {manifest['samples']} samples ({splits}) -> {out}")
    typer.echo(f"rejected: {manifest['rejected']}  out of range: {oor['samples']} samples "
               f"({', '.join(f'{k} {v}' for k, v in oor.items() if k != 'samples' and v)})")
