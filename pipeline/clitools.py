"""Shared CLI plumbing: bad input ends as one line on stderr and an exit code, never a traceback."""

from __future__ import annotations

import contextlib
from pathlib import Path

import typer

from .errors import InputError


@contextlib.contextmanager
def fail():
    """Turn expected failures into ``error: <one line>`` and ``typer.Exit``.

    Bad data (InputError) exits 1; bad arguments (FileNotFoundError, ValueError) exit 2;
    other I/O failures (permissions, a full disk, an unreachable bucket) exit 1.
    """
    try:
        yield
    except InputError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(1) from None
    except (FileNotFoundError, NotADirectoryError, ValueError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    except OSError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(1) from None


def report(out: Path, manifest: dict) -> None:
    """The short summary printed after a conversion."""
    splits = ", ".join(f"{k}: {v['samples']} samples in {v['shards']} shards" for k, v in sorted(manifest["splits"].items()))
    oor = manifest["out_of_range"]
    typer.echo(f"{manifest['dataset']}: {manifest['samples']} samples ({splits}) -> {out}")
    typer.echo(f"rejected: {manifest['rejected']}  out of range: {oor['samples']} samples "
               f"({', '.join(f'{k} {v}' for k, v in oor.items() if k != 'samples' and v)})")
