"""The shard writer: deterministic tar shards with a Parquet table beside each.

Reproducible like WebDataset's TarWriter and MosaicML Streaming's index.json, but with
fixed metadata: members in sorted order, mtime 0, uid/gid 0, no user names, mode 0444,
so the same samples give byte-identical files. Each file is finished under a temporary
name and then renamed (local) or uploaded whole (object store). The layout, the sidecars
and the manifest are :mod:`.manifest`'s.
"""

from __future__ import annotations

import hashlib
import io
import os
import tarfile
import tempfile
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from monobev_data import schemas

from ..storage.files import HashingWriter, canonical_json
from ..storage.store import Store
from .manifest import shard_stem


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
        self._hashed = HashingWriter(self._file)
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
        if key in self._keys:
            raise ValueError(f"duplicate sample key {key!r} in shard {self.stem}: keys must be unique")
        if self._validate == "all" or (self._validate == "first" and not self._rows):
            schemas.validate(sample, schemas.SAMPLE_SCHEMA)
        self._keys.add(key)
        members = {f"{key}.{ext}": data for ext, data in files.items()}
        members[f"{key}.json"] = canonical_json(sample)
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
        if tar_bytes != self._tmp.stat().st_size:
            raise OSError(f"{self._tmp}: {self._tmp.stat().st_size} bytes on disk, {tar_bytes} written: the disk lost data")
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
