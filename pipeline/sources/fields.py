"""Text of annotation files: the one text decoder and the one number grammar for KITTI and SAV.

Every parser entry point reads its lines through :func:`text_lines` (a whole file) or
:func:`decode_line` (one streamed line), so every file gets the same rules: UTF-8, a
byte-order mark allowed at the very start (Windows editors write one), no NUL bytes, line
breaks ``\\n``, ``\\r\\n`` or ``\\r``; an offending line is named as ``file:line``.
"""

from __future__ import annotations

import math
import re

from ..errors import InputError

UTF8_BOM = b"\xef\xbb\xbf"
_BREAKS = re.compile(r"\r\n|\r|\n")  # the breaks bytes.splitlines knows, so str and bytes agree
# Decimal or exponent notation, ASCII digits only. Python's float() also takes '3_4.38'
# (read as 34.38), 'infinity', 'nan' and non-ASCII digits: none of them is a number here.
# Every value is stored as float32 (the tables, the tensors): a larger one would become inf.
FLOAT32_MAX = 3.4028234663852886e38
_NUMBER = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")


def decode_line(raw: bytes | str, path: str, lineno: int) -> str:
    """One line (without or with its line break) -> its text, without the break.

    ``lineno`` is 1-based; at line 1 a UTF-8 byte-order mark is dropped. Raises
    :class:`InputError` ``path:lineno`` for bytes that are not UTF-8 and for NUL bytes.
    """
    if isinstance(raw, bytes):
        if lineno == 1:
            raw = raw.removeprefix(UTF8_BOM)
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError as e:
            raise InputError(path, lineno, f"not UTF-8 text: byte 0x{raw[e.start]:02x} at column {e.start + 1}") from None
    else:
        text = raw.removeprefix("\ufeff") if lineno == 1 else raw
    col = text.find("\x00")
    if col >= 0:
        raise InputError(path, lineno, f"NUL byte at column {col + 1} (a binary file?)")
    return text.rstrip("\r\n")


def text_lines(data: bytes | str, path: str) -> list[str]:
    """A whole text file (bytes as read, or text) -> its lines, by the rules of :func:`decode_line`."""
    if isinstance(data, bytes):
        raw: list = data.splitlines()
    else:
        raw = _BREAKS.split(data)
        if raw and raw[-1] == "":
            raw.pop()
    return [decode_line(r, path, i + 1) for i, r in enumerate(raw)]


def parse_number(text: str) -> float | None:
    """``text`` as a float if it is a number in decimal or exponent notation, else None.

    Non-finite results (``1e999``) come back as they are; the caller decides."""
    return float(text) if _NUMBER.fullmatch(text) else None


def finite_floats(fields, names, path: str, lineno: int) -> list[float]:
    """Parse text fields as finite floats a float32 holds; the error names the field, its
    text and the line.

    ``names``: one per field, or a string ``p`` naming field ``j`` ``p[j]`` (calib rows)."""
    # the per-line fast path (a label file is ~15 fields a line): every field valid
    if all(map(_NUMBER.fullmatch, fields)):
        out = list(map(float, fields))
        if all(map(math.isfinite, out)) and max(map(abs, out), default=0.0) <= FLOAT32_MAX:
            return out
    if isinstance(names, str):
        names = [f"{names}[{j}]" for j in range(len(fields))]
    out = []
    for name, text in zip(names, fields):
        v = parse_number(text)
        if v is None:
            if text.strip().lower().lstrip("+-") in ("nan", "inf", "infinity"):
                raise InputError(path, lineno, f"field '{name}' is not finite: {text!r}")
            raise InputError(path, lineno, f"field '{name}' is not a number: {text!r}")
        if not math.isfinite(v):
            raise InputError(path, lineno, f"field '{name}' is not finite: {text!r}")
        if abs(v) > FLOAT32_MAX:
            raise InputError(path, lineno, f"field '{name}' is beyond what a float32 holds (|value| <= 3.4e38): {text!r}")
        out.append(v)
    return out
