"""The writer's own tar headers and the reader's own tar parser agree with tarfile, byte for byte."""

from __future__ import annotations

import io
import os
import random
import tarfile
import zlib

import pytest

from monobev_data.pipeline.format.reader import MalformedTar, TarStream
from monobev_data.pipeline.format.tar import TarWriter, header_checksum, member_digest, tar_end, tar_header, tar_headers, tar_member

MEMBERS = [("a.json", b"{}"), ("kitti_000000_000.front.jpg", b"\xff" * 511), ("b.top.png", b"x" * 512),
           ("c.json", b"y" * 513), ("e" * 100, b""), ("f" * 101 + ".json", b"z" * 7), ("sav_caf\u00e9_0000001.json", b"1")]


def stock(members) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w", format=tarfile.PAX_FORMAT) as tf:
        for name, data in members:
            info = tarfile.TarInfo(name)
            info.size, info.mtime, info.mode, info.uid, info.gid, info.uname, info.gname = len(data), 0, 0o444, 0, 0, "", ""
            tf.addfile(info, io.BytesIO(data))
    return buf.getvalue()


def ours(members) -> bytes:
    buf = io.BytesIO()
    w = TarWriter(buf)
    for name, data in members:
        w.add_raw(tar_member(name, data))
    w.close()
    return buf.getvalue()


@pytest.mark.parametrize("n", [0, 1, 3, len(MEMBERS)])
def test_writer_is_tarfile_byte_for_byte(n):
    assert ours(MEMBERS[:n]) == stock(MEMBERS[:n])
    assert tar_header("x.json", 5) == stock([("x.json", b"12345")])[:512]


def test_many_members_cross_record_boundaries_alike():
    members = [(f"k{i:04d}.json", b"q" * (i * 37 % 1500)) for i in range(60)]
    assert ours(members) == stock(members)


def test_members_made_apart_and_appended_are_the_same_archive():
    # workers make a part's members (tar_member), the driver appends the part at once
    buf = io.BytesIO()
    w = TarWriter(buf)
    w.add_raw(b"".join(tar_member(n, d) for n, d in MEMBERS))
    w.close()
    assert buf.getvalue() == stock(MEMBERS)


@pytest.mark.parametrize("data", [b"", b"a", b"x" * 511, os.urandom(20_000), os.urandom(1 << 20)])
def test_member_digest_is_zlibs_crc32(data):
    # the tables store zlib's CRC-32 whichever implementation computed it
    assert member_digest(data) == zlib.crc32(data)


def test_parser_reads_what_both_write():
    data = ours(MEMBERS)
    t = TarStream(io.BytesIO(data))
    got = []
    while (m := t.next()) is not None:
        got.append((m[0], t.data(m[1])))
    assert got == MEMBERS


@pytest.mark.parametrize("damage, message", [
    (lambda b: b[:200] + bytes([b[200] ^ 1]) + b[201:], "header checksum mismatch at byte 0"),
    (lambda b: b[:700], "unexpected end of data"),
    (lambda b: b[:512 * 3] + b"\x00" * 100, "unexpected end of data"),
])
def test_parser_refuses_damage(damage, message):
    t = TarStream(io.BytesIO(damage(ours(MEMBERS[:3]))))
    with pytest.raises(MalformedTar, match=message):
        while (m := t.next()) is not None:
            t.data(m[1])


def test_parser_refuses_members_the_format_never_writes():
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tf:
        d = tarfile.TarInfo("adir")
        d.type = tarfile.DIRTYPE
        tf.addfile(d)
    with pytest.raises(MalformedTar, match="only regular files belong in a shard"):
        TarStream(io.BytesIO(buf.getvalue())).next()


# --- ShardWriter: a shard written sample by sample, or from parts made elsewhere -----------

def _samples(tmp_path, n: int = 7) -> list[dict]:
    """Canonical sample dicts (every schema field) of a real conversion's ``n`` objects."""
    import json

    from builders import car, kitti_tree, tars
    from monobev_data import schemas
    from monobev_data.pipeline import convert as C

    src = kitti_tree(tmp_path / "k", {"000000": [car(5 + 9 * i, 5, 50 + 9 * i, 60) for i in range(n)]})
    C.convert_kitti(src, tmp_path / "o", C.Options("kitti"), workers=1, progress=False)
    props = schemas.load(schemas.SAMPLE_SCHEMA)["properties"]
    with tarfile.open(tars(tmp_path / "o")[0]) as tf:
        docs = [json.loads(tf.extractfile(m).read()) for m in tf.getmembers() if m.name.endswith(".json")]
    assert len(docs) == n
    return [{k: d.get(k) for k in props} for d in docs]


def _written(tmp_path, name: str, fill) -> tuple[dict, bytes, bytes]:
    """(record, tar bytes, table bytes) of a shard that ``fill(writer)`` filled."""
    from monobev_data.pipeline.format.layout import staged, tar_staging
    from monobev_data.pipeline.format.shards import ShardWriter
    from monobev_data.pipeline.storage.store import Store

    out = Store(str(tmp_path / name))
    w = ShardWriter(out, "training", 0)
    fill(w)
    rec = w.close()
    return rec, out.read_bytes(tar_staging(out.local, rec["name"])), out.read_bytes(staged(rec["table"]["name"]))


def test_a_shard_from_parts_is_the_shard_written_sample_by_sample(tmp_path):
    """Parts encoded elsewhere (a worker's), in any split and mixed with samples added one by
    one, give the same tar, the same table bytes and the same record."""
    from monobev_data.pipeline.format.shards import encode_sample

    samples = _samples(tmp_path)
    files = [{"front.jpg": bytes([i]) * (100 + 37 * i)} for i in range(len(samples))]

    def by_sample(w):
        for s, f in zip(samples, files):
            w.add(s, f)

    def in_parts(w):
        enc = [encode_sample(s, f) for s, f in zip(samples, files)]
        w.add_part([(k, c) for k, c, _ in enc[:3]], [r for *_, r in enc[:3]])
        w.add(samples[3], files[3])
        w.add_part([(k, c) for k, c, _ in enc[4:]], [r for *_, r in enc[4:]])

    a, b = _written(tmp_path, "a", by_sample), _written(tmp_path, "b", in_parts)
    assert a == b and a[0]["samples"] == a[0]["table"]["rows"] == len(samples)
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pq.read_table(pa.BufferReader(b[2]))
    assert table.column("shard").to_pylist() == [b[0]["name"]] * len(samples)
    assert table.column("key").to_pylist() == [s["key"] for s in samples]


def test_a_part_must_match_its_rows_and_keys_stay_unique(tmp_path):
    from monobev_data.pipeline.format.shards import ShardWriter, encode_sample
    from monobev_data.pipeline.storage.store import Store

    s = _samples(tmp_path, 2)
    key, chunk, row = encode_sample(s[0], {})
    w = ShardWriter(Store(str(tmp_path / "w")), "training", 0)
    with pytest.raises(ValueError, match="a part of 1 samples with 0 table rows"):
        w.add_part([(key, chunk)], [])
    w.add_part([(key, chunk)], [row])
    with pytest.raises(ValueError, match=f"duplicate sample key '{key}'"):
        w.add_part([(key, chunk)], [row])
    w.abort()
    assert not list((tmp_path / "w").rglob(".*tmp*"))


def test_a_failed_fsync_fails_the_close_and_leaves_nothing(tmp_path, monkeypatch):
    """The tar is synced in a thread while the table is built; its failure is the close's."""
    from monobev_data.pipeline.format.shards import ShardWriter
    from monobev_data.pipeline.storage.store import Store

    s = _samples(tmp_path, 1)
    w = ShardWriter(Store(str(tmp_path / "w")), "training", 0)
    w.add(s[0], {"front.jpg": b"x"})

    def lost(fd):
        raise OSError(5, "Input/output error")

    monkeypatch.setattr(os, "fsync", lost)
    with pytest.raises(OSError, match="Input/output error"):
        w.close()
    monkeypatch.undo()
    assert [p for p in (tmp_path / "w").rglob("*") if p.is_file()] == []


@pytest.mark.parametrize("seed", range(6))
def test_header_checksum_is_the_byte_sum(seed):
    # the reader and tar_header take the sum from Adler-32 pieces; tar's definition is the sum
    hdr = bytes(random.Random(seed).choice((0, 255, 48, 7)) for _ in range(512))
    if seed == 0:
        hdr = b"\xff" * 512  # the largest sum of every piece
    assert header_checksum(hdr) == sum(hdr[:148]) + sum(hdr[156:]) + 8 * 32
    stock_hdr = stock([("a.json", b"{}")])[:512]
    assert header_checksum(stock_hdr) == int(stock_hdr[148:154], 8)


def test_headers_built_at_once_are_tar_headers_byte_for_byte():
    rng = random.Random(1)
    names = ["a.json", "k" * 95 + ".json", *(f"s{i}_{'x' * rng.randrange(80)}.front.jpg" for i in range(50))]
    sizes = [0, 8 ** 11 - 1, *(rng.choice([1, 511, 512, 513, rng.randrange(1 << 24)]) for _ in range(50))]
    assert tar_headers(names, sizes) == b"".join(tar_header(n, s) for n, s in zip(names, sizes))


@pytest.mark.parametrize("members", [0, 1, 3, len(MEMBERS)])
def test_tar_end_is_the_closed_archives_size(members):
    body = b"".join(tar_member(n, d) for n, d in MEMBERS[:members])
    assert tar_end(len(body)) == len(ours(MEMBERS[:members])) == len(stock(MEMBERS[:members]))
