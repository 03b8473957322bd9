"""The tar format the shards use, one definition for the writer and the reader: headers
with the format's fixed metadata and their checksums, the member blocks, the archive's end,
and the per-member digest that table rows store. Pure bytes in, bytes out."""

from __future__ import annotations

import tarfile
import zlib

import numpy as np

try:  # zlib's CRC-32 with SIMD, the same values (docs/benchmarks.md, "Behind the code")
    from zlib_ng.zlib_ng import crc32 as _crc32
except ImportError:  # no zlib-ng wheel for this platform
    from zlib import crc32 as _crc32

BLOCK, RECORD = 512, 20 * 512  # tar block; tarfile pads an archive to whole records
_NUL = b"\0"


def _byte_sum(piece: bytes) -> int:
    # Adler-32's low 16 bits are 1 + the byte sum mod 65521: exact for up to 256 bytes
    return (zlib.adler32(piece) & 0xFFFF) - 1


def header_checksum(hdr: bytes) -> int:
    """The ustar checksum of a 512-byte header: the sum of its bytes, the checksum field
    (bytes 148-155) counted as eight spaces. Summed by zlib's Adler-32 rather than ``sum()``:
    a reader checks every header of every shard."""
    return _byte_sum(hdr[:148]) + _byte_sum(hdr[156:412]) + _byte_sum(hdr[412:BLOCK]) + 8 * 32


def tar_header(name: str, size: int) -> bytes:
    """The header block(s) of a regular member with the format's fixed metadata (mode 0444,
    uid/gid 0, mtime 0, no user names): exactly what ``tarfile`` writes in PAX format.

    An ASCII name of at most 100 characters gets a plain ustar header, built here (tarfile's
    header code is a visible share of a conversion); any other name goes through tarfile for
    its PAX record (tests/test_format.py checks both against tarfile byte for byte).
    """
    raw = name.encode("ascii", "replace")
    if len(raw) > 100 or not name.isascii():
        info = tarfile.TarInfo(name)
        info.size, info.mtime, info.mode, info.uid, info.gid, info.uname, info.gname = size, 0, 0o444, 0, 0, "", ""
        return info.tobuf(tarfile.PAX_FORMAT, "utf-8", "surrogateescape")
    buf = b"".join((raw.ljust(100, _NUL), b"0000444\0", b"0000000\0", b"0000000\0", b"%011o\0" % size,
                    b"00000000000\0", b"        ", b"0", _NUL * 100, b"ustar\x0000", _NUL * 80, _NUL * 155)).ljust(BLOCK, _NUL)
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
    at most 100 characters; sizes below 8**11), built at once with numpy, so a reader can
    afford to compare every shard's headers with the writer's."""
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
    end = members_end + 2 * BLOCK
    return end + (-end % RECORD)


def tar_member(name: str, data: bytes) -> bytes:
    """One member's blocks: its header, its data, zeros to the next 512-byte boundary."""
    return b"".join((tar_header(name, len(data)), data, _NUL * (-len(data) % BLOCK)))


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
