"""Top-level commands on a shard dataset: `verify`, `head`, `log` and `vacuum`."""

from __future__ import annotations

import json
from typing import Annotated, Optional

import typer

from ..defaults import DEFAULT_IO_TIMEOUT_S
from .common import IoTimeout, fail, lazy, plural

vac = lazy("..format.vacuum", __package__)
V = lazy("..format.versions", __package__)
verify_ = lazy("..format.verify", __package__)
stores = lazy("..storage.store", __package__)

Url = Annotated[str, typer.Argument(help="A shard dataset: folder or URL holding manifest.json.")]
Version = Annotated[Optional[int], typer.Option("--version", min=0, help="Read this version (default: the current one; `monobev-data log` lists them).")]


def verify_cmd(url: Url, shallow: Annotated[bool, typer.Option("--shallow", help="Hashes and table rows only; do not read the tars' members.")] = False,
               version: Version = None,
               repair: Annotated[bool, typer.Option("--repair", help="First finish publishing a commit that a killed run left unfinished.")] = False,
               io_timeout: IoTimeout = DEFAULT_IO_TIMEOUT_S):
    """Check every shard, table and rejects file against the manifest and its digest; report missing, corrupt and extra files."""
    with fail():
        rep = verify_.verify(url, deep=not shallow, version=version, repair=repair, budget=stores.IoBudget(io_timeout))
    if rep.repaired is not None:
        typer.echo(f"repaired: finished publishing version {rep.repaired}", err=True)
    for kind, names in (("missing", rep.missing), ("corrupt", rep.corrupt), ("extra", rep.extra)):
        for n in names:
            typer.echo(f"{kind}: {n}", err=True)
    if rep.unpublished is not None:
        typer.echo(f"unfinished: version {rep.unpublished} is committed but a killed run did not finish publishing it "
                   "(readers see the version before); `monobev-data verify --repair` finishes it", err=True)
    if rep.uncommitted:
        typer.echo(f"note: {len(rep.uncommitted)} file(s) of an uncommitted run (in progress, or failed: "
                   "--resume continues it, the next commit removes them), not part of the dataset", err=True)
    typer.echo(f"{'ok' if rep.ok else 'FAILED'}: version {rep.version}, {rep.checked} files checked, {len(rep.missing)} missing, "
               f"{len(rep.corrupt)} corrupt, {len(rep.extra)} extra")
    if not rep.ok:
        raise typer.Exit(1)


def head_cmd(url: Url, n: Annotated[int, typer.Option("-n", min=0, help="How many samples.")] = 5,
             split: Annotated[Optional[str], typer.Option(help="Only this split.")] = None, version: Version = None,
             io_timeout: IoTimeout = DEFAULT_IO_TIMEOUT_S):
    """Print the first N samples' JSON, one per line (streamed; images are not decoded)."""
    from ..format.stream import open_dataset  # torch: loaded only by the commands that read

    with fail():
        ds = open_dataset(url, split=split, decode=False, images=(), version=version, io_timeout=io_timeout)
        for i, item in enumerate(ds):
            if i >= n:
                break
            name = next(k for k in item if isinstance(k, str) and k.endswith(".json"))
            typer.echo(json.dumps(json.loads(item[name]), sort_keys=True))


def log_cmd(url: Url, io_timeout: IoTimeout = DEFAULT_IO_TIMEOUT_S):
    """The dataset's history: one line per version, newest first."""
    with fail():
        out = stores.Store(url, stores.IoBudget(io_timeout))
        current = V.version_of(V.read_version(out))
        numbers = V.numbers(out)
        gone = V.vacuumed(out)
        records = [V.read_record(out, n) for n in reversed(numbers)]
    if not records:
        typer.echo(f"version {current} (format version 2: no history recorded yet)")
    for r in records:
        added = sum(1 for n in r["added"] if n.endswith(".tar"))
        removed = sum(1 for n in r["removed"] if n.endswith(".tar"))
        flags = " (current)" if r["number"] == current else " (vacuumed)" if r["number"] in gone else ""
        typer.echo(f"version {r['number']:<4} {r['time'] or '-':25} {r['operation']:8} +{added}/-{removed} shards  "
                   f"{plural(r['samples'], 'sample')}{flags}")


def vacuum_cmd(url: Url,
               keep: Annotated[Optional[int], typer.Option(min=1, help="Keep the newest N versions (the current one included).")] = None,
               older_than: Annotated[Optional[str], typer.Option(help="Keep versions younger than this (e.g. 7d, 12h; units s, m, h, d, w).")] = None,
               yes: Annotated[bool, typer.Option("--yes", help="Delete (without it: list what would be deleted).")] = False,
               break_lock: Annotated[bool, typer.Option(help="Object stores: take OUT's lock even if a killed run's lock file is there.")] = False,
               io_timeout: IoTimeout = DEFAULT_IO_TIMEOUT_S):
    """Delete the files of versions no longer kept (a dry run unless --yes). Readers pinned to such a version lose it."""
    if keep is None and older_than is None:
        raise typer.BadParameter("give --keep N and/or --older-than DURATION", param_hint="'--keep'")
    try:
        age = vac.parse_duration(older_than) if older_than is not None else None
    except ValueError as e:
        raise typer.BadParameter(str(e), param_hint="'--older-than'") from None
    with fail():
        p = vac.vacuum(url, keep, age, delete=yes, break_lock=break_lock, budget=stores.IoBudget(io_timeout))
    mb = p.bytes / 1e6
    if not p.dropped:
        typer.echo(f"nothing to vacuum: every version is kept ({', '.join(map(str, p.retained))})")
        return
    what = "deleted" if yes else "would delete"
    for name, _ in p.files if not yes else []:
        typer.echo(f"would delete {name}")
    typer.echo(f"{what} {plural(len(p.files), 'file')} ({mb:.1f} MB) of versions {', '.join(map(str, p.dropped))}; "
               f"kept versions {', '.join(map(str, p.retained))}" + ("" if yes else " (rerun with --yes to delete)"))
