"""The layout of a shard folder and its commit point, ``manifest.json`` (format version 2).

::

    OUT/manifest.json                            the commit point: every shard, table and count
    OUT/rejects.jsonl                            the rejected objects of the committed run
    OUT/shards/<split>-NNNNNN-<sha12>.tar        WebDataset tar shards
    OUT/tables/<split>-NNNNNN-<sha12>.parquet    one Parquet table per shard: a folder of Parquet only
    OUT/_staging/                                a run in progress (or a failed one, for --resume):
        tasks/<split>-NNNNNN.done.json           finished tasks (fingerprint, shard record, rejects)
        tables/..., shards/...                   their tables (and, on local folders, tars),
                                                 moved into tables/ and shards/ at the commit
    OUT/_lock.json                               the writer's lock (who, since when)

File names carry the first 12 hex digits of their sha256, so a run never overwrites a file
that a committed manifest lists: it adds its own, swaps the manifest atomically, then
removes what the new manifest no longer lists. Readers trust only what the manifest lists.
On object stores a run's tars go straight to their final names (see :func:`tar_staging`):
until the commit, a folder glob over shards/ can see them; the manifest never does.
Version 1 folders (shards and tables flat in OUT, ``<split>-NNNNNN.tar``) are still read.
"""

from __future__ import annotations

import re

from monobev_data import schemas

from ..storage.files import pretty_json, read_document
from ..storage.store import Store

FORMAT = "monobev-shards"
FORMAT_VERSION = 2
READABLE_VERSIONS = (1, 2)
MANIFEST = "manifest.json"
REJECTS = "rejects.jsonl"
SHARDS_DIR = "shards"
TABLES_DIR = "tables"
STAGING = "_staging"
LOCK = "_lock.json"
SIDECAR_VERSION = 2
HASH_CHARS = 12  # of the sha256 in a file name: 48 bits, never equal for two shards of one folder


def shard_stem(split: str, index: int) -> str:
    return f"{split}-{index:06d}"


def shard_name(stem: str, sha256: str) -> str:
    return f"{SHARDS_DIR}/{stem}-{sha256[:HASH_CHARS]}.tar"


def table_name(stem: str, sha256: str) -> str:
    return f"{TABLES_DIR}/{stem}-{sha256[:HASH_CHARS]}.parquet"


def staged(name: str) -> str:
    """Where a run keeps ``name`` until its commit."""
    return f"{STAGING}/{name}"


def sidecar_name(stem: str) -> str:
    return f"{STAGING}/tasks/{stem}.done.json"


def tar_staging(out: Store, name: str) -> str:
    """Where a run writes the tar ``name`` before its commit: the staging area on a local
    folder (the commit's rename is free), the final name on an object store (a copy there
    would write every byte twice; the name's hash keeps committed files safe)."""
    return staged(name) if out.local else name


def write_manifest(out: Store, manifest: dict) -> None:
    """Validate and commit ``manifest.json`` (pretty, sorted keys): the run's commit point."""
    schemas.validate(manifest, schemas.MANIFEST_SCHEMA)
    out.write_bytes(MANIFEST, pretty_json(manifest))


def read_manifest(out: Store) -> dict:
    """The manifest of a shard folder or URL (version 1 or 2), checked against its schema.

    Shard and table names must be plain names inside OUT (the schema's patterns), so a
    manifest from a stranger cannot point a reader elsewhere. Errors name the file.
    """
    where = out.display(MANIFEST)
    try:
        data = out.read_bytes(MANIFEST)
    except FileNotFoundError:
        raise FileNotFoundError(f"{where}: no manifest (not a monobev-shards dataset, or its conversion did not finish)") from None
    m = read_document(data, where, format=FORMAT, versions=READABLE_VERSIONS)
    errs = schemas.errors(m, schemas.load(schemas.MANIFEST_SCHEMAS[m["version"]]))
    if errs:
        raise ValueError(f"{where}: not a valid version {m['version']} manifest: {errs[0]}")
    names = [n for s in m["shards"] for n in (s["name"], s["table"]["name"])]
    if len(set(names)) != len(names):
        raise ValueError(f"{where}: a shard or table is listed twice")
    return m


