"""The shard format writer: deterministic tar shards, Parquet tables, sidecars, the manifest.

Reproducible like WebDataset's TarWriter and MosaicML Streaming's index.json, but with
fixed metadata: members in sorted order, mtime 0, uid/gid 0, no user names, mode 0444,
so the same samples give byte-identical files. Each file is finished under a temporary
name and then renamed (local) or uploaded whole (object store); the per-shard sidecar
``<stem>.done.json`` follows its shard, and the manifest is written last, after every shard.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import tarfile
import tempfile
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from monobev_data import schemas

from .storage import Store

FORMAT = "monobev-shards"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
REJECTS = "rejects.jsonl"
SIDECAR_VERSION = 1


def shard_stem(split: str, index: int) -> str:
    return f"{split}-{index:06d}"


def sidecar_name(stem: str) -> str:
    return f"{stem}.done.json"


def dumps(obj) -> bytes:
    """Canonical JSON bytes: sorted keys, no NaN (not JSON), UTF-8."""
    return json.dumps(obj, sort_keys=True, allow_nan=False, separators=(",", ":"), ensure_ascii=False).encode()


def sha256_stream(f, chunk: int = 1 << 20) -> tuple[str, int]:
    """(sha256 hex, bytes) of a binary file object, read in chunks."""
    h, n = hashlib.sha256(), 0
    while b := f.read(chunk):
        h.update(b)
        n += len(b)
    return h.hexdigest(), n


class _HashingWriter:
    """A write-only file that hashes what passes through, so a shard is never re-read."""

    def __init__(self, f):
        self._f, self.sha, self.size = f, hashlib.sha256(), 0

    def write(self, b) -> int:
        self.sha.update(b)
        self.size += len(b)
        return self._f.write(b)

    def tell(self) -> int:
        return self.size


class ShardWriter:
    """Writes one shard: ``<stem>.tar`` (samples) and ``<stem>.parquet`` (one row each).

    ``add(sample, files)``: ``sample`` is the schema dict, ``files`` maps extensions
    (``"front.jpg"``, ``"top.jpg"``) to bytes; ``<key>.json`` is added from the sample.
    ``close()`` commits both files and returns the manifest's shard record.
    ``validate``: "first" checks the first sample of the shard against the schema (the
    samples are built by one code path, tested against it in full), "all" every sample.
    """

    def __init__(self, out: Store, split: str, index: int, *, validate: str = "first"):
        self.out = out
        self.split, self.stem = split, shard_stem(split, index)
        self.tar_name, self.table_name = f"{self.stem}.tar", f"{self.stem}.parquet"
        stage = out.root if out.local else tempfile.gettempdir()
        fd, tmp = tempfile.mkstemp(prefix=f".{self.stem}.tar.tmp-", dir=stage)
        self._tmp = Path(tmp)
        self._file = os.fdopen(fd, "wb")
        self._hashed = _HashingWriter(self._file)
        self._tar = tarfile.open(fileobj=self._hashed, mode="w", format=tarfile.PAX_FORMAT)
        self._rows: list[dict] = []
        self._keys: set[str] = set()
        self._validate = validate

    def _member(self, name: str, data: bytes) -> None:
        info = tarfile.TarInfo(name)
        info.size, info.mtime, info.mode = len(data), 0, 0o444
        info.uid = info.gid = 0
        info.uname = info.gname = ""
        self._tar.addfile(info, io.BytesIO(data))

    def add(self, sample: dict, files: dict[str, bytes]) -> None:
        key = sample["key"]
        assert key not in self._keys, f"duplicate key {key} in shard {self.stem}"
        if self._validate == "all" or (self._validate == "first" and not self._rows):
            schemas.validate(sample, schemas.SAMPLE_SCHEMA)
        self._keys.add(key)
        members = {f"{key}.{ext}": data for ext, data in files.items()}
        members[f"{key}.json"] = dumps(sample)
        for name in sorted(members):
            self._member(name, members[name])
        self._rows.append({**sample, "shard": self.tar_name})

    def abort(self) -> None:
        self._tar.close()
        self._file.close()
        self._tmp.unlink(missing_ok=True)

    def close(self) -> dict:
        self._tar.close()
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        tar_sha, tar_bytes = self._hashed.sha.hexdigest(), self._hashed.size
        assert tar_bytes == self._tmp.stat().st_size, "tar bytes written and hashed disagree"
        table = pa.Table.from_pylist(self._rows, schema=schemas.arrow_schema())
        buf = pa.BufferOutputStream()
        pq.write_table(table, buf, compression="zstd")
        table_bytes = buf.getvalue().to_pybytes()
        self.out.put_file(self._tmp, self.tar_name)
        self.out.write_bytes(self.table_name, table_bytes)
        return {
            "split": self.split, "name": self.tar_name, "samples": len(self._rows),
            "bytes": tar_bytes, "sha256": tar_sha,
            "table": {"name": self.table_name, "rows": table.num_rows, "bytes": len(table_bytes),
                      "sha256": hashlib.sha256(table_bytes).hexdigest()},
        }


def write_manifest(out: Store, manifest: dict) -> None:
    """Validate and commit ``manifest.json`` (pretty, sorted keys): the run's commit point."""
    schemas.validate(manifest, schemas.MANIFEST_SCHEMA)
    out.write_bytes(MANIFEST, (json.dumps(manifest, sort_keys=True, indent=2, allow_nan=False) + "\n").encode())


def read_manifest(out: Store) -> dict:
    """The manifest of a shard folder or URL; clear errors for a missing or foreign one."""
    where = out.display(MANIFEST)
    try:
        m = json.loads(out.read_bytes(MANIFEST))
    except FileNotFoundError:
        raise FileNotFoundError(f"{where}: no manifest (not a monobev-shards dataset, or its conversion did not finish)") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{where}: not valid JSON ({e.msg} at line {e.lineno})") from None
    if not isinstance(m, dict) or m.get("format") != FORMAT:
        raise ValueError(f"{where}: format {m.get('format') if isinstance(m, dict) else None!r} is not {FORMAT!r}")
    if m.get("version") != FORMAT_VERSION:
        raise ValueError(f"{where}: format version {m.get('version')!r} not supported (this reader reads {FORMAT_VERSION})")
    return m
