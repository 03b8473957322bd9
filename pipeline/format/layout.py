"""Where every file of a shard folder lives (format version 3; schemas/README.md, Layout).

::

    OUT/manifest.json                            the current version: every shard, table, rejects file and count
    OUT/shards/<split>-NNNNNN-<sha12>.tar        the current version's WebDataset tar shards
    OUT/tables/<split>-NNNNNN-<sha12>.parquet    their Parquet tables: a folder of Parquet only
    OUT/rejects/<split>-NNNNNN-<sha12>.jsonl     the rejected objects and frames of each commit that added shards
    OUT/_versions/NNNNNNNN.json                  one immutable record per commit (the commit point; its full listing)
    OUT/_history/{shards,tables,rejects}/...     files of earlier versions the current one no longer lists
    OUT/_staging/                                a run in progress (or a failed one, for --resume)
    OUT/_lock.json                               the writer's lock (who, since when)

Every data file is named by its content (the first 12 hex digits of its sha256), so a file
name means one content forever. The current version's files are at their names, so stock
readers that glob ``shards/`` or open ``tables/`` see exactly what ``manifest.json`` lists;
a file that a newer version no longer lists moves to ``_history/`` under the same name and
stays until ``monobev-data vacuum`` deletes it. A reader looks for a listed file at its
name, then in ``_history/``, then in ``_staging/`` (:func:`locations`), so a reader of an
older version keeps reading while newer versions are committed.
"""

from __future__ import annotations

import re

MANIFEST = "manifest.json"
SHARDS_DIR = "shards"
TABLES_DIR = "tables"
REJECTS_DIR = "rejects"
VERSIONS_DIR = "_versions"
HISTORY = "_history"
STAGING = "_staging"
LOCK = "_lock.json"
LEGACY_REJECTS = "rejects.jsonl"  # format version 2: one rejects file at the top
DATA_DIRS = (SHARDS_DIR, TABLES_DIR, REJECTS_DIR)
HASH_CHARS = 12  # of the sha256 in a file name: 48 bits, never equal for two files of one folder

# What a writer may create in the staging area (and so may remove again): nothing else there is touched.
_STEM = r"[A-Za-z0-9_-]+-\d{6}"
_SHA = rf"[0-9a-f]{{{HASH_CHARS}}}"
_BASE = {"shards": rf"{_STEM}-{_SHA}\.tar", "tables": rf"{_STEM}-{_SHA}\.parquet", "rejects": rf"v\d{{8}}-{_SHA}\.jsonl",
         "tasks": rf"{_STEM}\.(done|upload)\.json", "plan": rf"{_STEM}\.src"}
# each folder's names, and the temporary siblings our writers make of them (``.<name>.tmp-XXXX``;
# the shard writer's tar is ``.<stem>.tar.tmp-XXXX`` before its hash is known)
_TMP_OF = {**_BASE, "shards": rf"{_BASE['shards']}|{_STEM}\.tar"}
_IN = {d: rf"({b}|\.({_TMP_OF[d]})\.tmp-[A-Za-z0-9_]+)" for d, b in _BASE.items()}
STAGED_NAMES = re.compile(r"^((journal\.json|\.journal\.json\.tmp-[A-Za-z0-9_]+)|"
                          + "|".join(rf"{d}/{p}" for d, p in _IN.items()) + ")$")
# Our atomic writes' temporary names beside the top-level documents (storage.files.atomic_open).
TOP_TEMPORARY = re.compile(r"^\.(manifest\.json|_lock\.json)\.tmp-.+$")


def shard_stem(split: str, index: int) -> str:
    return f"{split}-{index:06d}"


def shard_name(stem: str, sha256: str) -> str:
    return f"{SHARDS_DIR}/{stem}-{sha256[:HASH_CHARS]}.tar"


def table_name(stem: str, sha256: str) -> str:
    return f"{TABLES_DIR}/{stem}-{sha256[:HASH_CHARS]}.parquet"


def rejects_name(stem: str, sha256: str) -> str:
    return f"{REJECTS_DIR}/{stem}-{sha256[:HASH_CHARS]}.jsonl"


def version_name(number: int) -> str:
    return f"{VERSIONS_DIR}/{number:08d}.json"


VACUUMED = f"{VERSIONS_DIR}/vacuumed.json"  # the versions whose files a vacuum deleted
_VERSION_FILE = re.compile(r"^\d{8}\.json$")


def version_number(name: str) -> int | None:
    """The number of a version record's file name (``_versions/00000003.json`` -> 3), else None."""
    base = name.rsplit("/", 1)[-1]
    return int(base[:8]) if _VERSION_FILE.match(base) else None


def staged(name: str) -> str:
    """Where a run keeps ``name`` until its commit."""
    return f"{STAGING}/{name}"


def attic(name: str) -> str:
    """Where ``name`` lives once no current version lists it."""
    return f"{HISTORY}/{name}"


def locations(name: str) -> tuple[str, ...]:
    """Where a listed file may be, in the order readers look: its name (the current
    version's files), the history (an older version's), the staging area (a version whose
    commit is still being published)."""
    return (name, attic(name), staged(name))


def sidecar_name(stem: str) -> str:
    """A finished task's proof (fingerprint, shard record, rejects), in the staging area."""
    return f"{STAGING}/tasks/{stem}.done.json"


def upload_name(stem: str) -> str:
    """Object stores: the note a task leaves before it uploads its tar to its final name."""
    return f"{STAGING}/tasks/{stem}.upload.json"


def tar_staging(local: bool, name: str) -> str:
    """Where a run writes the tar ``name`` before its commit: the staging area on a local
    folder (the commit's rename is free), the final name on an object store (a copy there
    would write every byte twice; the name's hash keeps committed files safe, and the
    task's upload note lets a later run remove it if it is never committed)."""
    return staged(name) if local else name
