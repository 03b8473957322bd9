"""The writer's own tar headers and the reader's own tar parser agree with tarfile, byte for byte."""

from __future__ import annotations

import io
import os
import tarfile
import zlib

import pytest

from monobev_data.pipeline.format.reader import MalformedTar, TarStream
from monobev_data.pipeline.format.shards import TarWriter, member_digest, tar_header, tar_member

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
