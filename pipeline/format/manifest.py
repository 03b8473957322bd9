"""The layout of a shard folder and its commit point, ``manifest.json``.

``OUT/<split>-NNNNNN.tar`` and ``.parquet`` (the shard and its table), the per-shard sidecar
``<split>-NNNNNN.done.json`` that a finished task leaves (its hashes, count and rejects),
``OUT/rejects.jsonl`` and ``OUT/manifest.json``: written last, it lists every shard with its
bytes and sha256. A reader trusts only what the manifest lists.
"""

from __future__ import annotations

from monobev_data import schemas

from ..storage.files import pretty_json, read_document
from ..storage.store import Store

FORMAT = "monobev-shards"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
REJECTS = "rejects.jsonl"
SIDECAR_VERSION = 1


def shard_stem(split: str, index: int) -> str:
    return f"{split}-{index:06d}"


def sidecar_name(stem: str) -> str:
    return f"{stem}.done.json"


def write_manifest(out: Store, manifest: dict) -> None:
    """Validate and commit ``manifest.json`` (pretty, sorted keys): the run's commit point."""
    schemas.validate(manifest, schemas.MANIFEST_SCHEMA)
    out.write_bytes(MANIFEST, pretty_json(manifest))


def read_manifest(out: Store) -> dict:
    """The manifest of a shard folder or URL; clear errors for a missing or foreign one."""
    where = out.display(MANIFEST)
    try:
        data = out.read_bytes(MANIFEST)
    except FileNotFoundError:
        raise FileNotFoundError(f"{where}: no manifest (not a monobev-shards dataset, or its conversion did not finish)") from None
    return read_document(data, where, format=FORMAT, versions=(FORMAT_VERSION,))
