"""Top-level commands on a shard dataset: `verify` and `head`."""

from __future__ import annotations

import json
from typing import Annotated

import typer

from ..format.verify import verify
from .common import fail

Url = Annotated[str, typer.Argument(help="A shard dataset: folder or URL holding manifest.json.")]


def verify_cmd(url: Url, shallow: Annotated[bool, typer.Option("--shallow", help="Hashes and table rows only; do not count tar samples.")] = False):
    """Re-hash every shard and table, check counts against the manifest, report missing, extra and corrupt files."""
    with fail():
        rep = verify(url, deep=not shallow)
    for kind, names in (("missing", rep.missing), ("corrupt", rep.corrupt), ("extra", rep.extra)):
        for n in names:
            typer.echo(f"{kind}: {n}", err=True)
    if rep.uncommitted:
        typer.echo(f"note: {len(rep.uncommitted)} file(s) of an uncommitted run (in progress, or failed: "
                   "--resume continues it, a new run removes them), not part of the dataset", err=True)
    typer.echo(f"{'ok' if rep.ok else 'FAILED'}: {rep.checked} files checked, {len(rep.missing)} missing, "
               f"{len(rep.corrupt)} corrupt, {len(rep.extra)} extra")
    if not rep.ok:
        raise typer.Exit(1)


def head_cmd(url: Url, n: Annotated[int, typer.Option("-n", min=0, help="How many samples.")] = 5,
             split: Annotated[str | None, typer.Option(help="Only this split.")] = None):
    """Print the first N samples' JSON, one per line (streamed; images are not decoded)."""
    from ..format.stream import open_dataset  # torch: loaded only by the commands that read

    with fail():
        ds = open_dataset(url, split=split, decode=False, images=())
        for i, item in enumerate(ds):
            if i >= n:
                break
            name = next(k for k in item if isinstance(k, str) and k.endswith(".json"))
            typer.echo(json.dumps(json.loads(item[name]), sort_keys=True))
