"""Text fields of annotation lines: one number parser for KITTI and SAV."""

from __future__ import annotations

import math

from ..errors import InputError


def finite_floats(fields, names, path: str, lineno: int) -> list[float]:
    """Parse text fields as finite floats; the error names the field, its text and the line."""
    out = []
    for name, text in zip(names, fields):
        try:
            v = float(text)
        except ValueError:
            raise InputError(path, lineno, f"field '{name}' is not a number: {text!r}") from None
        if not math.isfinite(v):
            raise InputError(path, lineno, f"field '{name}' is not finite: {text!r}")
        out.append(v)
    return out
