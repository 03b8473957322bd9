"""Check a shard dataset against its manifest: hashes, sample counts, table rows, stray files."""

from __future__ import annotations

import re
import tarfile
from dataclasses import dataclass, field

import pyarrow.parquet as pq

from . import manifest as S
from ..storage.files import sha256_stream
from ..storage.store import Store

_OURS = re.compile(r"^.+-\d{6}\.(tar|parquet|done\.json)$")


@dataclass
class Report:
    checked: int = 0
    missing: list[str] = field(default_factory=list)
    corrupt: list[str] = field(default_factory=list)  # "name: reason"
    extra: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not (self.missing or self.corrupt or self.extra)


def _count_samples(f) -> int:
    """Distinct keys in a tar stream (a sample is the members sharing a key)."""
    keys, last = 0, None
    with tarfile.open(fileobj=f, mode="r|") as tf:
        for m in tf:
            key = m.name.split(".", 1)[0]
            if key != last:
                keys, last = keys + 1, key
    return keys


def verify(url: str, *, deep: bool = True) -> Report:
    """Re-hash every listed shard and table; count samples (``deep``) and table rows."""
    out = Store(url)
    m = S.read_manifest(out)
    rep = Report()
    listed = {S.MANIFEST, S.REJECTS}
    for shard in m["shards"]:
        for name, size, sha in ((shard["name"], shard["bytes"], shard["sha256"]),
                                (shard["table"]["name"], shard["table"]["bytes"], shard["table"]["sha256"])):
            listed.add(name)
            rep.checked += 1
            if not out.exists(name):
                rep.missing.append(name)
                continue
            with out.open(name, "rb") as f:
                got, n = sha256_stream(f)
            if n != size:
                rep.corrupt.append(f"{name}: {n} bytes, manifest says {size}")
            elif got != sha:
                rep.corrupt.append(f"{name}: sha256 {got[:12]}... does not match the manifest's {sha[:12]}...")
            elif name.endswith(".tar") and deep:
                with out.open(name, "rb") as f:
                    try:
                        k = _count_samples(f)
                    except tarfile.TarError as e:
                        rep.corrupt.append(f"{name}: unreadable tar ({e})")
                        continue
                if k != shard["samples"]:
                    rep.corrupt.append(f"{name}: {k} samples, manifest says {shard['samples']}")
            elif name.endswith(".parquet"):
                with out.open(name, "rb") as f:
                    rows = pq.ParquetFile(f).metadata.num_rows
                if rows != shard["samples"] or rows != shard["table"]["rows"]:
                    rep.corrupt.append(f"{name}: {rows} rows, manifest says {shard['samples']}")
        listed.add(S.sidecar_name(shard["name"][:-4]))
    rep.extra = [n for n in out.listdir() if _OURS.match(n) and n not in listed]
    return rep
