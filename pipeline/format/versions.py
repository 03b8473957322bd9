"""A dataset's history: one immutable record per commit, ``_versions/NNNNNNNN.json``.

A record holds its number and parent, the time, the operation (``create``, ``append``,
``replace``; ``import`` for the version 0 of a format version 2 folder), the command's
options, the files it added and removed, and the full manifest of its version, so a pinned
read costs one read however long the history. Creating the record is the commit point: it
is written create-if-absent (a local hard link, an S3 conditional put), so of two writers
that would commit the same number exactly one wins (:func:`create_record`).

Version 2 folders are version 0 of their history: their manifest is read as it is, and the
first commit into such a folder records it as version 0 first.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import re

from monobev_data import schemas

from ..storage.files import MAX_DOCUMENT_BYTES, canonical_json, check_document, parse_json
from ..storage.store import Store
from . import manifest as M
from .layout import VACUUMED, VERSIONS_DIR, version_name, version_number

RECORD_FORMAT = "monobev-version"
RECORD_VERSION = 1
OPERATIONS = ("create", "append", "replace", "import")
_USERINFO = re.compile(r"(://)[^/@]*@")


class CommitConflict(ValueError):
    """Another writer committed the version this one was about to (raised by :func:`create_record`)."""


def now() -> str:
    return dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")


def public_url(url: str) -> str:
    """``url`` without user info (``s3://key:secret@bucket`` -> ``s3://bucket``): a record never holds a secret."""
    return _USERINFO.sub(r"\1", str(url))


def shards_digest(manifest: dict) -> str:
    """sha256 over the (name, sha256) of every file a manifest lists, sorted: equal for two
    versions that list the same bytes."""
    files = sorted((f["name"], f["sha256"]) for f in M.listed_files(manifest))
    return hashlib.sha256(canonical_json(files)).hexdigest()


def identity_of(url: str, manifest: dict) -> dict:
    """``{url, version, digest}`` of the version ``manifest`` of the dataset at ``url``: what
    a stream records of what it reads (:meth:`.stream.ShardStream.identity`)."""
    return {"url": url, "version": version_of(manifest), "digest": shards_digest(manifest)}


def build_record(number: int, manifest: dict, parent: dict | None, *, operation: str, command: dict,
                 time: str | None = None, etags: dict | None = None) -> dict:
    """The record of version ``number``, whose manifest is ``manifest`` and whose parent
    version's manifest is ``parent`` (None for the first)."""
    if operation not in OPERATIONS:
        raise ValueError(f"operation {operation!r} not one of {', '.join(OPERATIONS)}")
    now_files = {f["name"] for f in M.listed_files(manifest)}
    old_files = {f["name"] for f in M.listed_files(parent)} if parent else set()
    rec = {"format": RECORD_FORMAT, "version": RECORD_VERSION, "number": number,
           "parent": None if parent is None else version_of(parent), "time": time or now(), "operation": operation,
           "command": command, "tool_version": manifest["tool_version"],
           "added": sorted(now_files - old_files), "removed": sorted(old_files - now_files),
           "samples": manifest["samples"], "samples_before": parent["samples"] if parent else 0,
           "shards": len(manifest["shards"]), "shards_digest": shards_digest(manifest),
           "etags": dict(sorted((etags or {}).items())), "manifest": manifest}
    rec["digest"] = M.digest_of(rec)
    return rec


def version_of(manifest: dict) -> int:
    """The version number a manifest describes: its ``commit`` (format 3), else 0."""
    return manifest.get("commit", 0) if manifest["version"] >= 3 else 0


def create_record(out: Store, record: dict) -> None:
    """Commit: create ``_versions/<number>.json`` if and only if it does not exist yet.
    :class:`CommitConflict` if another writer created it first."""
    name = version_name(record["number"])
    if not out.create(name, canonical_json(record)):
        raise CommitConflict(f"{out.display(name)}: version {record['number']} was committed by another writer "
                             "while this run was writing (nothing of this run is committed)")


def parse_record(data: bytes, where: str) -> dict:
    """Record bytes -> the checked record (its digest, and its manifest as any manifest is)."""
    rec = check_document(parse_json(data, where), where, format=RECORD_FORMAT, versions=(RECORD_VERSION,))
    errs = schemas.errors(rec, schemas.load(schemas.VERSION_SCHEMA))
    if errs:
        raise ValueError(f"{where}: not a valid version record: {errs[0]}")
    if rec["digest"] != M.digest_of(rec):
        raise ValueError(f"{where}: content does not match its digest (the version record was changed or is corrupt)")
    M.check_manifest(check_document(rec.get("manifest"), f"{where}: manifest", format=M.FORMAT,
                                    versions=M.READABLE_VERSIONS), f"{where}: manifest")
    if version_of(rec["manifest"]) != rec["number"]:
        raise ValueError(f"{where}: holds the manifest of version {version_of(rec['manifest'])}, not {rec['number']}")
    return rec


def read_record(out: Store, number: int) -> dict:
    """Version ``number``'s record; FileNotFoundError (one line, with the versions there are) if none."""
    name = version_name(number)
    try:
        data = out.read_bytes(name, MAX_DOCUMENT_BYTES)
    except FileNotFoundError:
        have = numbers(out)
        span = f"versions {have[0]}-{have[-1]}" if have else "no version records"
        raise FileNotFoundError(f"{out.display(name)}: no version {number} (this dataset has {span})") from None
    return parse_record(data, out.display(name))


def numbers(out: Store) -> list[int]:
    """The version numbers recorded, ascending."""
    return sorted(n for n in map(version_number, out.listdir(VERSIONS_DIR)) if n is not None)


def vacuumed(out: Store) -> set[int]:
    """Versions whose files a vacuum deleted."""
    if not out.exists(VACUUMED):
        return set()
    doc = check_document(parse_json(out.read_bytes(VACUUMED, MAX_DOCUMENT_BYTES), out.display(VACUUMED)), out.display(VACUUMED),
                         format="monobev-vacuumed", versions=(1,))
    return set(doc["versions"])


def read_version(out: Store, version: int | None = None) -> dict:
    """The manifest of ``version`` (None: the current one, ``manifest.json``), checked."""
    if version is None:
        m = M.read_manifest(out)
        if m["version"] < M.FORMAT_VERSION and out.isdir(VERSIONS_DIR):
            _check_version_0(out, m)
        return m
    if version < 0:
        raise ValueError(f"version must be >= 0, got {version}")
    if not out.isdir(VERSIONS_DIR):
        m = M.read_manifest(out)
        if version == version_of(m):
            return m  # a version 2 folder: version 0 is its manifest
        raise FileNotFoundError(f"{out.display()}: no version {version} (this dataset has only version {version_of(m)})")
    rec = read_record(out, version)
    if version in vacuumed(out):
        raise FileNotFoundError(f"{out.display(version_name(version))}: version {version} was vacuumed "
                                "(its files are deleted; `monobev-data log` lists the versions kept)")
    return rec["manifest"]


def _check_version_0(out: Store, m: dict) -> None:
    """An older format's manifest in a folder with version records must be the folder's
    version 0 (while the first commit on a version 2 folder is published), nothing else."""
    where = out.display(M.MANIFEST)
    try:
        zero = read_record(out, 0)["manifest"]
    except FileNotFoundError:
        zero = None
    if m["version"] == 1 or zero is None or M.digest_of(zero) != M.digest_of(m):
        raise ValueError(f"{where}: a version {m['version']} manifest in a folder with version records "
                         f"({out.display(VERSIONS_DIR)}/) that is not its version 0: refused (was it replaced?)")
