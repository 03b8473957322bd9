"""``manifest.json``: the current version's full listing (format version 3).

A manifest lists every shard (its tar, table and counts), every rejects file, the totals
and the format's constants, and carries a digest of its own content (``digest``: sha256 of
its canonical JSON without that field), so a changed byte anywhere is refused on read and
by ``verify``. Its totals are functions of the shard records (:func:`totals`), which
``verify`` recomputes. Version records (:mod:`.versions`) embed the manifest of their
version, so ``manifest.json`` is a copy of the newest record's and an open costs one read.

Version 2 manifests (no versions, one ``rejects.jsonl``) and version 1 ones (flat files)
are still read, but never in a folder that has version records unless it is that folder's
version 0: a version 3 folder cannot be weakened into an older format by editing its
manifest (:func:`.versions.read_version`).
"""

from __future__ import annotations

import hashlib
from collections import Counter

from monobev_data import schemas

from ..storage.files import MAX_DOCUMENT_BYTES, canonical_json, pretty_json, read_document
from ..storage.store import Store
from .layout import MANIFEST

FORMAT = "monobev-shards"
FORMAT_VERSION = 3
READABLE_VERSIONS = (1, 2, 3)
SIDECAR_VERSION = 3
OUT_OF_RANGE_KEYS = ("X", "Y", "Z", "W", "L", "H", "top_box", "samples")
# What an append must share with the committed dataset: what the samples mean and how
# their crops are encoded. (Options that only shape the packing or the error policy may differ.)
COMPATIBLE = ("dataset", "sample_schema", "normalization", "top_box_frames")
COMPATIBLE_OPTIONS = ("image_format", "quality")


def digest_of(doc: dict) -> str:
    """sha256 of ``doc``'s canonical JSON without its ``digest`` field."""
    return hashlib.sha256(canonical_json({k: v for k, v in doc.items() if k != "digest"})).hexdigest()


def totals(shards: list[dict], rejects: list[dict]) -> dict:
    """Every total a version 3 manifest holds, from its shard records and rejects files."""
    splits: dict[str, dict] = {}
    oor: Counter = Counter()
    for s in shards:
        d = splits.setdefault(s["split"], {"samples": 0, "shards": 0})
        d["samples"] += s["samples"]
        d["shards"] += 1
        oor.update(s["out_of_range"])
    return {"splits": dict(sorted(splits.items())), "samples": sum(s["samples"] for s in shards),
            "rejected": {"objects": sum(s["rejected"]["objects"] for s in shards),
                         "files": sum(s["rejected"]["files"] for s in shards)},
            "rejects_lines": sum(r["lines"] for r in rejects),
            "out_of_range": {k: oor.get(k, 0) for k in OUT_OF_RANGE_KEYS},
            "dontcare": sum(s["dontcare"] for s in shards)}


def shard_record(written: dict, *, fingerprint: str, rejected: dict, dontcare: int, out_of_range: dict) -> dict:
    """A manifest's record of one shard: what its writer wrote (:meth:`.shards.ShardWriter.close`:
    split, index, name, samples, bytes, sha256, table) and what its task met. The one place
    a record is made (its ``commit`` is set when it is committed)."""
    return {**{k: written[k] for k in ("split", "index", "name", "samples", "bytes", "sha256", "table")},
            "fingerprint": fingerprint, "rejected": {"objects": rejected["objects"], "files": rejected["files"]},
            "dontcare": dontcare, "out_of_range": dict(sorted(out_of_range.items()))}


def build_manifest(*, dataset: str, commit: int, shards: list[dict], rejects: list[dict], options: dict,
                   tool_version: str, normalization: dict, top_box_frames: dict) -> dict:
    """A version 3 manifest: the listing, its totals and its digest. Shards in (split, index)
    order, rejects files by name, so equal content gives equal bytes."""
    shards = sorted(shards, key=lambda s: (s["split"], s["index"], s["name"]))
    rejects = sorted(rejects, key=lambda r: r["name"])
    t = totals(shards, rejects)
    m = {"format": FORMAT, "version": FORMAT_VERSION, "commit": commit, "dataset": dataset,
         "tool_version": tool_version, "sample_schema": "monobev-sample/2",
         "splits": t["splits"], "shards": shards, "samples": t["samples"],
         "normalization": normalization, "top_box_frames": top_box_frames,
         "rejected": t["rejected"], "rejects": rejects, "out_of_range": t["out_of_range"], "dontcare": t["dontcare"],
         "options": options, "integrity": {"members": "crc32", "manifest": "sha256"}}
    m["digest"] = digest_of(m)
    return m


def check_manifest(m: dict, where: str) -> dict:
    """``m`` (parsed) if it is a valid manifest of a readable version: its schema, plain
    names listed once, and (version 3) its digest and every total. ValueError naming ``where``."""
    errs = schemas.errors(m, schemas.load(schemas.MANIFEST_SCHEMAS[m["version"]]))
    if errs:
        raise ValueError(f"{where}: not a valid version {m['version']} manifest: {errs[0]}")
    names = [n for s in m["shards"] for n in (s["name"], s["table"]["name"])]
    if m["version"] >= 3:
        names += [r["name"] for r in m["rejects"]]
    if len(set(names)) != len(names):
        raise ValueError(f"{where}: a shard, table or rejects file is listed twice")
    if m["version"] < 3:
        return m
    if m["digest"] != digest_of(m):
        raise ValueError(f"{where}: content does not match its digest (the manifest was changed or is corrupt)")
    t = totals(m["shards"], m["rejects"])
    for k in ("splits", "samples", "rejected", "out_of_range", "dontcare"):
        if m[k] != t[k]:
            raise ValueError(f"{where}: '{k}' is {m[k]!r}, its shard records add up to {t[k]!r}")
    if t["rejects_lines"] != t["rejected"]["objects"] + t["rejected"]["files"]:
        raise ValueError(f"{where}: its rejects files hold {t['rejects_lines']} lines, its shards "
                         f"{t['rejected']['objects'] + t['rejected']['files']} rejects")
    for s in m["shards"]:
        if s["table"]["rows"] != s["samples"]:
            raise ValueError(f"{where}: shard {s['name']} lists {s['samples']} samples, its table {s['table']['rows']} rows")
    return m


def parse_manifest(data: bytes, where: str) -> dict:
    """Manifest bytes -> the checked manifest (:func:`check_manifest`)."""
    return check_manifest(read_document(data, where, format=FORMAT, versions=READABLE_VERSIONS), where)


def write_manifest(out: Store, manifest: dict) -> None:
    """Replace ``manifest.json`` (pretty, sorted keys) in one atomic write."""
    schemas.validate(manifest, schemas.MANIFEST_SCHEMA)
    out.write_bytes(MANIFEST, pretty_json(manifest))


def read_manifest(out: Store) -> dict:
    """The current manifest of a shard folder or URL, checked (:func:`check_manifest`).

    Shard and table names must be plain names inside OUT (the schema's patterns), so a
    manifest from a stranger cannot point a reader elsewhere. Errors name the file. Readers
    go through :func:`.versions.read_version`, which also refuses an older format's
    manifest in a folder with version records.
    """
    where = out.display(MANIFEST)
    try:
        data = out.read_bytes(MANIFEST, MAX_DOCUMENT_BYTES)
    except FileNotFoundError:
        raise FileNotFoundError(f"{where}: no manifest (not a monobev-shards dataset, or its conversion did not finish)") from None
    return parse_manifest(data, where)


def listed_files(m: dict) -> list[dict]:
    """Every file a manifest lists, as {name, bytes, sha256} (shards, tables, rejects)."""
    files = []
    for s in m["shards"]:
        files.append({"name": s["name"], "bytes": s["bytes"], "sha256": s["sha256"]})
        files.append({k: s["table"][k] for k in ("name", "bytes", "sha256")})
    if m["version"] >= 3:
        files += [{k: r[k] for k in ("name", "bytes", "sha256")} for r in m["rejects"]]
    elif m["version"] == 2:
        files.append({k: m["rejects"][k] for k in ("name", "bytes", "sha256")})
    return files


def rejects_files(m: dict) -> list[dict]:
    """The rejects files a manifest lists ({name, lines, bytes, sha256}); version 2: its one
    ``rejects.jsonl``."""
    if m["version"] >= 3:
        return list(m["rejects"])
    if m["version"] == 2:
        return [dict(m["rejects"])]
    return []
