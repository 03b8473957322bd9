"""The shard writer: deterministic tar shards with a Parquet table beside each.

Reproducible like WebDataset's TarWriter and MosaicML Streaming's index.json, but with
fixed metadata: members in sorted order, mtime 0, uid/gid 0, no user names, mode 0444,
so the same samples give byte-identical files. Each file is finished under a temporary
name and then renamed (local) or uploaded whole (object store). The layout, the sidecars
and the manifest are :mod:`.manifest`'s.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from monobev_data import schemas

from ..storage.files import HashingWriter, canonical_json, naming_errors
from ..storage.store import Store
from .commit import upload_note
from .layout import SHARDS_DIR, TABLES_DIR, shard_name, shard_stem, staged, table_name, tar_staging
from .tar import TarWriter, member_digest, tar_member


def warm_arrow() -> None:
    """Make the process's first Arrow conversion now: where pandas is installed, pyarrow
    imports it on the first one (pyarrow's pandas shim; a visible pause), which a driver
    can pay in a thread while its workers run instead of at its first table."""
    pa.array([0])


def json_doc(sample: dict) -> dict:
    """The ``<key>.json`` of a sample: its fields without the ones it does not have (null)."""
    return {k: v for k, v in sample.items() if v is not None}


def encode_sample(sample: dict, files: dict[str, bytes], *, validate: bool = False) -> tuple[str, bytes, dict]:
    """A sample as a shard stores it: (key, its tar members' blocks in sorted member order,
    its table row without ``shard``). Pure, so workers can run it in parallel and the
    writer only appends (:meth:`ShardWriter.add_part`). ``validate``: check the JSON
    document against the schema first."""
    doc = json_doc(sample)
    if validate:
        schemas.validate(doc, schemas.SAMPLE_SCHEMA)
    key = sample["key"]
    members = dict(files)
    members["json"] = canonical_json(doc)
    exts = sorted(members)
    chunk = b"".join(tar_member(f"{key}.{ext}", members[ext]) for ext in exts)
    row = {**sample, "members": exts, "member_bytes": [len(members[e]) for e in exts],
           "member_crc32": [member_digest(members[e]) for e in exts]}
    return key, chunk, row


_SHARD = "shard"  # the one table column a sample's row gets from its writer: the tar's name


def rows_table(rows: list[dict]) -> pa.Table:
    """Table rows as :func:`encode_sample` makes them, as Arrow: the table schema less its
    ``shard`` column, which the writer adds once the tar's content-addressed name is known."""
    schema = schemas.arrow_schema()
    return pa.Table.from_pylist(rows, schema=schema.remove(schema.get_field_index(_SHARD)))


def _with_shard(tables: list[pa.Table], name: str) -> pa.Table:
    """The shard's table: its parts' rows in order, in one chunk (so the Parquet bytes do not
    depend on how the rows were split into parts), ``shard`` = ``name`` in every row."""
    schema = schemas.arrow_schema()
    table = pa.concat_tables(tables).combine_chunks() if len(tables) > 1 else tables[0]
    at = schema.get_field_index(_SHARD)
    return table.add_column(at, schema.field(at), pa.array([name] * table.num_rows, pa.string()))


class ShardWriter:
    """Writes one shard: the tar under its content-addressed name (staged, see
    :func:`.manifest.tar_staging`) and its table (one row per sample) into the staging area;
    the commit moves them into ``shards/`` and ``tables/``.

    ``add(sample, files)``: ``sample`` is the canonical sample dict (every schema field, None
    where the dataset has none), ``files`` maps extensions (``"front.jpg"``, ``"top.jpg"``)
    to bytes; ``<key>.json`` is added from the sample. ``add_part`` appends samples that
    :func:`encode_sample` made elsewhere (a worker, which validates them), to the same
    bytes. ``close()`` finishes both files and returns the manifest's shard record.
    ``validate``: "first" checks the first sample of the shard against the schema (samples
    are built by one code path, tested in full), "all" every sample that ``add`` is given.
    The tar is built in a temporary file (local: beside its final name; object stores: the
    local temp folder, then one upload) that never outlives the writer.
    """

    def __init__(self, out: Store, split: str, index: int, *, validate: str = "first"):
        self.out = out
        self.split, self.index, self.stem = split, index, shard_stem(split, index)
        if out.local:
            out.makedirs(staged(SHARDS_DIR))
        stage = out.path(staged(SHARDS_DIR)) if out.local else tempfile.gettempdir()
        fd, tmp = tempfile.mkstemp(prefix=f".{self.stem}.tar.tmp-", dir=stage)
        self._tmp = Path(tmp)
        self._file = os.fdopen(fd, "wb")
        self._hashed = HashingWriter(self._file, self._where())
        self._tar = TarWriter(self._hashed)
        self._rows: list[dict] = []  # rows of samples added one by one, not yet in _tables
        self._tables: list[pa.Table] = []  # the rows before them, in order (rows_table's)
        self._keys: set[str] = set()
        self._validate = validate
        self.etag: str | None = None  # object stores: the uploaded tar's ETag, once closed (resume compares it)

    def _where(self) -> str:
        return self.out.display(staged(f"{SHARDS_DIR}/{self.stem}.tar"))

    def add(self, sample: dict, files: dict[str, bytes]) -> None:
        first = not self._keys
        key, chunk, row = encode_sample(sample, files, validate=self._validate == "all" or (self._validate == "first" and first))
        self._key(key)
        self._tar.add_raw(chunk)
        self._rows.append(row)

    def _key(self, key: str) -> None:
        if key in self._keys:
            raise ValueError(f"duplicate sample key {key!r} in shard {self.stem}: keys must be unique")
        self._keys.add(key)

    def _table_rows(self) -> None:
        """The rows added one by one so far, into ``_tables`` (their order kept)."""
        if self._rows:
            self._tables.append(rows_table(self._rows))
            self._rows = []

    def add_part(self, members: list[tuple[str, bytes]], rows: list[dict]) -> None:
        """Samples encoded elsewhere (a worker's part of the shard): (key, tar blocks) per
        sample and their rows, in order. The rows become Arrow now, so that a driver
        appending parts as they arrive has only the last one's left when it closes."""
        if len(members) != len(rows):
            raise ValueError(f"shard {self.stem}: a part of {len(members)} samples with {len(rows)} table rows")
        for key, _ in members:
            self._key(key)
        for _, chunk in members:
            self._tar.add_raw(chunk)
        self._table_rows()
        self._tables.append(rows_table(rows))

    def abort(self) -> None:
        """Drop the unfinished tar. Nothing more is written (a full disk would fail that
        too and hide the first error); the temporary file goes, so its space comes back."""
        with contextlib.suppress(OSError):
            self._file.close()
        self._tmp.unlink(missing_ok=True)

    def close(self) -> dict:
        try:
            self._tar.close()
            with naming_errors(self._where()):  # the writes name it themselves (HashingWriter); the flush not
                self._file.flush()
            tar_sha, tar_bytes = self._hashed.sha.hexdigest(), self._hashed.size
            name = shard_name(self.stem, tar_sha)
            # the tar's fsync waits on the disk
            # while the table is built; leaving the block waits for it, result() raises its error
            with ThreadPoolExecutor(1) as sync:
                synced = sync.submit(os.fsync, self._file.fileno())
                self._table_rows()
                table = _with_shard(self._tables or [rows_table([])], name)
                buf = pa.BufferOutputStream()
                pq.write_table(table, buf, compression="zstd")
                table_bytes = buf.getvalue().to_pybytes()
                table_sha = hashlib.sha256(table_bytes).hexdigest()
            with naming_errors(self._where()):
                synced.result()
                self._file.close()
            os.chmod(self._tmp, 0o644)  # mkstemp makes 0600: a shard must be readable by others
            if tar_bytes != self._tmp.stat().st_size:
                raise OSError(f"{self._tmp}: {self._tmp.stat().st_size} bytes on disk, {tar_bytes} written: the disk lost data")
            if not self.out.local:  # the tar goes to its final name: say so first, so a later run can remove it
                upload_note(self.out, self.stem, name)
            self.out.put_file(self._tmp, tar_staging(self.out.local, name))
            if not self.out.local:
                self.etag = self.out.etag(self.out.info(name))
        finally:
            self._file.close()
            self._tmp.unlink(missing_ok=True)  # gone already after a successful move
        tname = table_name(self.stem, table_sha)
        if self.out.local:
            self.out.makedirs(staged(TABLES_DIR))
        self.out.write_bytes(staged(tname), table_bytes)
        return {
            "split": self.split, "index": self.index, "name": name, "samples": table.num_rows,
            "bytes": tar_bytes, "sha256": tar_sha,
            "table": {"name": tname, "rows": table.num_rows, "bytes": len(table_bytes), "sha256": table_sha},
        }
