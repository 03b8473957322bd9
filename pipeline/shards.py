"""The shard format writer: deterministic tar shards, Parquet tables, sidecars, the manifest.

Reproducible like WebDataset's TarWriter and MosaicML Streaming's index.json, but with
fixed metadata: members in sorted order, mtime 0, uid/gid 0, no user names, mode 0444,
so the same samples give byte-identical files. Every file is written to a temporary name
and renamed into place; the manifest is written last, only after every shard is complete.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import tarfile
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from monobev_data import schemas

FORMAT = "monobev-shards"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
REJECTS = "rejects.jsonl"


def shard_stem(split: str, index: int) -> str:
    return f"{split}-{index:06d}"


def dumps(obj) -> bytes:
    """Canonical JSON bytes: sorted keys, no NaN (not JSON), UTF-8."""
    return json.dumps(obj, sort_keys=True, allow_nan=False, separators=(",", ":"), ensure_ascii=False).encode()


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while b := f.read(chunk):
            h.update(b)
    return h.hexdigest()


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary sibling and an atomic rename."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


class ShardWriter:
    """Writes one shard: ``<stem>.tar`` (samples) and ``<stem>.parquet`` (one row each).

    ``add(sample, files)``: ``sample`` is the schema dict, ``files`` maps extensions
    (``"front.jpg"``, ``"top.jpg"``) to bytes; ``<key>.json`` is added from the sample.
    ``close()`` commits both files atomically and returns the manifest's shard record.
    """

    def __init__(self, out_dir: Path, split: str, index: int, *, validate: bool = True):
        self.out_dir = Path(out_dir)
        self.split, self.stem = split, shard_stem(split, index)
        self.tar_path = self.out_dir / f"{self.stem}.tar"
        self.table_path = self.out_dir / f"{self.stem}.parquet"
        self._tmp = self.out_dir / f".{self.stem}.tar.tmp-{os.getpid()}"
        self._file = open(self._tmp, "wb")
        self._tar = tarfile.open(fileobj=self._file, mode="w", format=tarfile.PAX_FORMAT)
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
        if self._validate:
            schemas.validate(sample, schemas.SAMPLE_SCHEMA)
        self._keys.add(key)
        members = {f"{key}.{ext}": data for ext, data in files.items()}
        members[f"{key}.json"] = dumps(sample)
        for name in sorted(members):
            self._member(name, members[name])
        self._rows.append({**sample, "shard": f"{self.stem}.tar"})

    def abort(self) -> None:
        self._tar.close()
        self._file.close()
        self._tmp.unlink(missing_ok=True)

    def close(self) -> dict:
        self._tar.close()
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        os.replace(self._tmp, self.tar_path)
        table = pa.Table.from_pylist(self._rows, schema=schemas.arrow_schema())
        buf = pa.BufferOutputStream()
        pq.write_table(table, buf, compression="zstd")
        atomic_write_bytes(self.table_path, buf.getvalue().to_pybytes())
        record = {
            "split": self.split, "name": self.tar_path.name, "samples": len(self._rows),
            "bytes": self.tar_path.stat().st_size, "sha256": sha256_file(self.tar_path),
            "table": {"name": self.table_path.name, "rows": table.num_rows,
                      "bytes": self.table_path.stat().st_size, "sha256": sha256_file(self.table_path)},
        }
        return record


def write_manifest(out_dir: Path, manifest: dict) -> None:
    """Validate and commit ``manifest.json`` (pretty, sorted keys): the run's commit point."""
    schemas.validate(manifest, schemas.MANIFEST_SCHEMA)
    text = json.dumps(manifest, sort_keys=True, indent=2, allow_nan=False) + "\n"
    atomic_write_bytes(Path(out_dir) / MANIFEST, text.encode())


def read_manifest(out_dir: Path) -> dict:
    path = Path(out_dir) / MANIFEST
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no manifest (not a monobev-shards folder, or its conversion did not finish)")
    m = json.loads(path.read_text())
    if m.get("format") != FORMAT:
        raise ValueError(f"{path}: format {m.get('format')!r} is not {FORMAT!r}")
    if m.get("version") != FORMAT_VERSION:
        raise ValueError(f"{path}: format version {m.get('version')!r} not supported (this reader reads {FORMAT_VERSION})")
    return m
