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
import tarfile
import tempfile
import zlib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from monobev_data import schemas

from ..storage.files import HashingWriter, canonical_json, naming_errors
from ..storage.store import Store
from .commit import upload_note
from .layout import SHARDS_DIR, TABLES_DIR, shard_name, shard_stem, staged, table_name, tar_staging


try:  # zlib's CRC-32, with SIMD: 0.3 instead of 5.2 us on a 20 KB crop (measured), the same values
    from zlib_ng.zlib_ng import crc32 as _crc32
except ImportError:  # no zlib-ng wheel for this platform
    from zlib import crc32 as _crc32

_BLOCK, _RECORD = 512, 20 * 512  # tar block; tarfile pads an archive to whole records
_NUL = b"\0"


def _byte_sum(piece: bytes) -> int:
    # Adler-32's low 16 bits are 1 + the byte sum mod 65521: exact for up to 256 bytes
    return (zlib.adler32(piece) & 0xFFFF) - 1


def header_checksum(hdr: bytes) -> int:
    """The ustar checksum of a 512-byte header: the sum of its bytes, the checksum field
    (bytes 148-155) counted as eight spaces. Three zlib calls take 0.4 us here, ``sum()``
    over the bytes 2.2 us; a SAV sample has three headers."""
    return _byte_sum(hdr[:148]) + _byte_sum(hdr[156:412]) + _byte_sum(hdr[412:_BLOCK]) + 8 * 32


def tar_header(name: str, size: int) -> bytes:
    """The header block(s) of a regular member with the format's fixed metadata (mode 0444,
    uid/gid 0, mtime 0, no user names): exactly what ``tarfile`` writes in PAX format.

    An ASCII name of at most 100 characters gets a plain ustar header, built here (tarfile
    costs ~6% of a conversion on headers alone); any other name goes through tarfile for
    its PAX record (tests/test_format.py checks both against tarfile byte for byte).
    """
    raw = name.encode("ascii", "replace")
    if len(raw) > 100 or not name.isascii():
        info = tarfile.TarInfo(name)
        info.size, info.mtime, info.mode, info.uid, info.gid, info.uname, info.gname = size, 0, 0o444, 0, 0, "", ""
        return info.tobuf(tarfile.PAX_FORMAT, "utf-8", "surrogateescape")
    buf = b"".join((raw.ljust(100, _NUL), b"0000444\0", b"0000000\0", b"0000000\0", b"%011o\0" % size,
                    b"00000000000\0", b"        ", b"0", _NUL * 100, b"ustar\x0000", _NUL * 80, _NUL * 155)).ljust(_BLOCK, _NUL)
    return buf[:148] + b"%06o\0" % header_checksum(buf) + buf[155:]


def _blank_header() -> np.ndarray:
    """(512,) uint8: :func:`tar_header` with its name, size and checksum fields blank (the
    checksum as the 8 spaces it is summed as)."""
    t = np.frombuffer(tar_header("x", 0), np.uint8).copy()
    t[:100], t[124:136], t[148:156] = 0, 0, ord(" ")
    return t


_BLANK_HEADER = _blank_header()


def _octal_fields(values: np.ndarray, digits: int) -> np.ndarray:
    """(M,) ints -> (M, digits) uint8 ASCII octal, zero-padded (as b"%0<digits>o" writes them)."""
    shifts = 3 * np.arange(digits - 1, -1, -1)
    return ((values[:, None] >> shifts) & 7 | 48).astype(np.uint8)


def tar_headers(names: list[str], sizes: np.ndarray) -> bytes:
    """``b"".join(tar_header(n, s) for n, s in zip(names, sizes))`` for plain names (ASCII,
    at most 100 characters; sizes below 8**11), built at once: 0.24 instead of 1.6 us a
    header, what lets a reader compare a shard's headers with the writer's."""
    name_field = np.array(names, dtype="S100").view(np.uint8).reshape(-1, 100)
    size_field = _octal_fields(np.asarray(sizes, np.int64), 11)
    headers = np.tile(_BLANK_HEADER, (len(names), 1))
    headers[:, :100], headers[:, 124:135] = name_field, size_field
    checksum = int(_BLANK_HEADER.sum()) + name_field.sum(1, dtype=np.int64) + size_field.sum(1, dtype=np.int64)
    headers[:, 148:154], headers[:, 154:156] = _octal_fields(checksum, 6), (0, ord(" "))
    return headers.tobytes()


def tar_end(members_end: int) -> int:
    """The archive's size once :class:`TarWriter` closes it after ``members_end`` bytes of
    members: two zero blocks, then zeros to a whole 10240-byte record."""
    end = members_end + 2 * _BLOCK
    return end + (-end % _RECORD)


def tar_member(name: str, data: bytes) -> bytes:
    """One member's blocks: its header, its data, zeros to the next 512-byte boundary."""
    return b"".join((tar_header(name, len(data)), data, _NUL * (-len(data) % _BLOCK)))


class TarWriter:
    """A tar archive written to a binary file from :func:`tar_member` blocks, as tarfile
    would write it (each member padded to 512 bytes; two zero blocks at the end, then zeros
    to a whole 10240-byte record)."""

    def __init__(self, f):
        self.f, self.offset = f, 0

    def add_raw(self, chunk: bytes) -> None:
        """Whole members as :func:`tar_member` makes them (their blocks, concatenated)."""
        self.f.write(chunk)
        self.offset += len(chunk)

    def close(self) -> None:
        pad = tar_end(self.offset) - self.offset
        self.f.write(_NUL * pad)
        self.offset += pad


def member_digest(data: bytes) -> int:
    """What a table row stores per tar member and readers check: its CRC-32 (zlib's
    polynomial and values). It catches any changed byte at a fraction of sha256's cost; the
    table that holds it is sha256-checked against the manifest."""
    return _crc32(data)


def warm_arrow() -> None:
    """Make the process's first Arrow conversion now: where pandas is installed, pyarrow
    imports it on the first one (0.2-0.4 s measured, pyarrow's pandas shim), which a driver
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
        self._hashed = HashingWriter(self._file)
        self._tar = TarWriter(self._hashed)
        self._rows: list[dict] = []  # rows of samples added one by one, not yet in _tables
        self._tables: list[pa.Table] = []  # the rows before them, in order (rows_table's)
        self._keys: set[str] = set()
        self._validate = validate
        self.etag: str | None = None  # object stores: the uploaded tar's ETag, once closed (resume compares it)

    def _where(self) -> str:
        return self.out.display(staged(f"{SHARDS_DIR}/{self.stem}.tar"))

    def add(self, sample: dict, files: dict[str, bytes]) -> None:
        with naming_errors(self._where()):
            self._add(sample, files)

    def _add(self, sample: dict, files: dict[str, bytes]) -> None:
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
        with naming_errors(self._where()):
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
            with naming_errors(self._where()):
                self._tar.close()
                self._file.flush()
            tar_sha, tar_bytes = self._hashed.sha.hexdigest(), self._hashed.size
            name = shard_name(self.stem, tar_sha)
            # the tar's fsync (9-10 ms for an 11 MB shard here, measured) waits on the disk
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
