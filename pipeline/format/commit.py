"""The commit protocol every writer shares (``convert``, the Python writer API).

A commit of version N, once every new shard and table is staged (schemas/README.md,
Commit protocol):

1. the commit's rejects (if any) are staged as one content-addressed file;
2. (first commit into a format version 2 folder) its manifest is recorded as version 0;
3. **the commit point**: ``_versions/N.json`` is created if and only if it does not exist
   (:func:`.versions.create_record`): the version now exists, and no other writer can
   commit N;
4. publishing (:func:`publish`): every file N adds moves to its name, every file N
   removes moves to ``_history/``, ``manifest.json`` is replaced in one atomic write, and
   the staging area's own files are removed.

A run that fails or is killed before step 3 changes nothing a reader sees. One killed in
step 4 leaves version N committed and ``manifest.json`` still at N-1, which every reader
reads consistently (a listed file is looked for at its name, then in the history, then in
the staging area); the next writer, ``verify --repair`` and ``vacuum`` finish the publish
first (:func:`roll_forward`). Publishing only moves files and is idempotent. Nothing is
ever deleted but the staging area's own files, and (object stores) tars a run uploaded
that no version lists.

For tests, ``MONOBEV_FAULT_STEP=K`` kills the process (SIGKILL) just before the K-th
mutation of a commit, and ``MONOBEV_FAULT_TRACE=FILE`` appends each mutation's label to FILE.
"""

from __future__ import annotations

import hashlib
import json
import os
import signal

from ..storage.files import MAX_DOCUMENT_BYTES, canonical_json, read_document
from ..storage.store import Store
from . import layout as L
from . import manifest as M
from . import versions as V

FAULT_STEP_ENV = "MONOBEV_FAULT_STEP"
FAULT_TRACE_ENV = "MONOBEV_FAULT_TRACE"


class _Steps:
    """Counts the mutations of a commit; the fault-injection hook (see the module docstring)."""

    def __init__(self):
        self.n = 0
        at = os.environ.get(FAULT_STEP_ENV)
        self.kill_at = int(at) if at else None
        self.trace = os.environ.get(FAULT_TRACE_ENV)

    def __call__(self, label: str) -> None:
        self.n += 1
        if self.trace:
            with open(self.trace, "a") as f:
                f.write(f"{self.n} {label}\n")
        if self.n == self.kill_at:
            os.kill(os.getpid(), signal.SIGKILL)


def stage_rejects(out: Store, number: int, lines: bytes) -> dict | None:
    """Stage a commit's rejects (JSON lines) under their content-addressed name; their record."""
    if not lines:
        return None
    sha = hashlib.sha256(lines).hexdigest()
    name = L.rejects_name(f"v{number:08d}", sha)
    out.write_bytes(L.staged(name), lines)
    return {"name": name, "lines": lines.count(b"\n"), "bytes": len(lines), "sha256": sha}


def commit(out: Store, *, base: dict | None, shards: list[dict], rejects: bytes, keep_rejects: list[dict],
           operation: str, command: dict, options: dict, dataset: str, tool_version: str, normalization: dict,
           top_box_frames: dict, etags: dict | None = None) -> dict | None:
    """Commit the version after ``base`` (the committed manifest, None for a new folder)
    listing ``shards`` (staged or committed already) and the rejects files ``keep_rejects``
    plus one holding ``rejects``. Returns its manifest, or None if it would list exactly
    what ``base`` does (no new version: staged copies of listed files still replace the
    ones in place, which repairs damaged files). :class:`.versions.CommitConflict` if
    another writer committed that version first."""
    steps = _Steps()
    number = V.version_of(base) + 1 if base is not None else 1
    new_rejects = stage_rejects(out, number, rejects)
    shards = [{**s, "commit": s.get("commit", number)} for s in shards]
    manifest = M.build_manifest(dataset=dataset, commit=number, shards=shards,
                                rejects=keep_rejects + ([new_rejects] if new_rejects else []), options=options,
                                tool_version=tool_version, normalization=normalization, top_box_frames=top_box_frames)
    if base is not None and base["version"] >= M.FORMAT_VERSION and _same(manifest, base):
        _place_staged(out, base, steps)
        clean_staging(out, base, steps)
        return None
    if base is not None and base["version"] < M.FORMAT_VERSION and not out.exists(L.version_name(0)):
        steps("record version 0")
        V.create_record(out, V.build_record(0, base, None, operation="import", command={"name": "import"}))
    record = V.build_record(number, manifest, base, operation=operation, command=command, etags=etags)
    steps(f"record version {number}")
    V.create_record(out, record)  # the commit point
    publish(out, record, steps)
    return manifest


def _same(a: dict, b: dict) -> bool:
    """Whether two manifests list the same content (their version numbers aside)."""
    strip = ("commit", "digest")
    shards = lambda m: [{k: v for k, v in s.items() if k != "commit"} for s in m["shards"]]  # noqa: E731
    return shards(a) == shards(b) and {k: v for k, v in a.items() if k not in strip + ("shards",)} == \
        {k: v for k, v in b.items() if k not in strip + ("shards",)}


def _place_staged(out: Store, manifest: dict, steps) -> set[str]:
    """Move every staged file that ``manifest`` lists to its name (replacing what is there:
    the same name is the same content, so this repairs a damaged copy); their names."""
    listed = {f["name"] for f in M.listed_files(manifest)}
    placed = {n[len(L.STAGING) + 1:] for n in staged_files(out)} & listed
    for name in sorted(placed):
        steps(f"move {L.staged(name)}")
        out.move(L.staged(name), name)
    return placed


def publish(out: Store, record: dict, steps=None) -> None:
    """Make committed version ``record`` the current one (idempotent; see the module docstring)."""
    steps = steps or _Steps()
    placed = _place_staged(out, record["manifest"], steps)
    for name in record["added"]:
        if name in placed or out.exists(name):
            continue  # in place already: an upload to its final name, or a publish resumed
        if not out.exists(L.attic(name)):
            raise FileNotFoundError(f"{out.display(name)}: listed by version {record['number']} but neither in "
                                    f"{L.STAGING}/ nor in {L.HISTORY}/ (the commit's files were removed)")
        steps(f"move {L.attic(name)}")
        out.move(L.attic(name), name)
    for name in record["removed"]:
        if out.exists(name):
            steps(f"retire {name}")
            out.move(name, L.attic(name))
    steps("manifest")
    M.write_manifest(out, record["manifest"])
    clean_staging(out, record["manifest"], steps)


def roll_forward(out: Store, current: dict | None) -> dict | None:
    """Finish publishing every committed version newer than ``current`` (the manifest
    ``manifest.json`` holds, None if none); the manifest that is current afterwards."""
    n = V.version_of(current) if current is not None else 0
    while out.exists(L.version_name(n + 1)):
        record = V.read_record(out, n + 1)
        publish(out, record)
        current, n = record["manifest"], n + 1
    return current


def pending(out: Store, current: dict | None) -> int | None:
    """The number of a committed version that is not published yet (newer than ``current``), if any."""
    n = V.version_of(current) + 1 if current is not None else 1
    return n if out.exists(L.version_name(n)) else None


def uploads(out: Store) -> list[str]:
    """Tars that (object store) tasks uploaded straight to their final names, by their notes."""
    names = []
    for note in out.listdir(f"{L.STAGING}/tasks"):
        if note.endswith(".upload.json"):
            try:
                names.append(read_document(out.read_bytes(note, MAX_DOCUMENT_BYTES), out.display(note), versions=(1,))["name"])
            except (ValueError, KeyError, FileNotFoundError):
                continue  # torn: its task never uploaded (the note is written first)
    return names


def staged_files(out: Store) -> list[str]:
    """Files in the staging area that a run of ours made (names relative to OUT), sorted."""
    return [n for n in out.find(L.STAGING) if L.STAGED_NAMES.match(n[len(L.STAGING) + 1:])]


def clean_staging(out: Store, current: dict | None, steps=None) -> None:
    """Remove what runs of ours left in the staging area, and uploaded tars that ``current``
    (the current manifest, None if none) does not list; anything else there (a user's file)
    stays, and so does the folder then."""
    steps = steps or _Steps()
    listed = {f["name"] for f in M.listed_files(current)} if current is not None else set()
    for name in uploads(out):
        if name not in listed and out.exists(name):
            steps(f"remove upload {name}")
            out.rm(name)
    for name in staged_files(out):
        steps(f"remove {name}")
        out.rm(name)
    if out.local:
        _remove_empty_folders(out.path(L.STAGING))


def _remove_empty_folders(top: str) -> None:
    """Remove ``top`` and the folders under it that are empty, deepest first."""
    for root, _, _ in sorted(os.walk(top), key=lambda w: -w[0].count(os.sep)):
        try:
            os.rmdir(root)
        except OSError:  # not empty: a file that is not ours stays, and its folders with it
            pass


def write_journal(out: Store, base: dict | None, command: dict) -> None:
    """The staging area's proof that it is ours: which run, on which version."""
    doc = {"format": "monobev-journal", "version": 1, "base": V.version_of(base) if base else None,
           "since": V.now(), "command": command}
    out.write_bytes(L.staged("journal.json"), canonical_json(doc))


def upload_note(out: Store, stem: str, name: str) -> None:
    """Object stores: note (before the upload) that a task puts its tar at its final name."""
    out.write_bytes(L.upload_name(stem), json.dumps({"version": 1, "name": name}, sort_keys=True).encode())
