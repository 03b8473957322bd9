"""SAV (surround vehicles awareness, GTA V) annotation lines: a pure parser and a streamer.

One vehicle a line, comma separated (the SAV sample line)::

    004190.jpg, 004190_b.jpg, 000694048, 004067225593, 20.367, 229.760,
    0.535, 0.503, 0.618, 0.544, 0.549, 0.021, 0.679, 0.190

= frontal frame, bird's-eye frame, vehicle id, model hash, distance (m), yaw (degrees),
frontal box x_min y_min x_max y_max, bird's-eye box x_min y_min x_max y_max, both relative
to their frame (0..1). Frame paths are relative to the annotation file's folder.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import PurePosixPath

from ..errors import InputError
from .fields import decode_line, finite_floats

N_FIELDS = 14
_BOX_NAMES = ("front_x_min", "front_y_min", "front_x_max", "front_y_max", "top_x_min", "top_y_min", "top_x_max", "top_y_max")


@dataclass(frozen=True)
class SavObject:
    """One annotation line. ``line`` is its 0-based line number in the file."""

    frame: str  # frontal frame path, relative to the annotation folder (posix)
    birdseye: str
    vehicle_id: str
    model_hash: str
    distance: float  # m
    yaw_deg: float  # degrees, as annotated
    front_rel: tuple[float, float, float, float]  # relative to the frontal frame
    top_rel: tuple[float, float, float, float]  # relative to the bird's-eye frame
    line: int = 0


def _safe_relpath(text: str, path: str, lineno: int, what: str) -> str:
    """A frame path must stay inside the annotation folder's tree: no absolute paths, no '..'."""
    p = PurePosixPath(text.replace("\\", "/"))
    if not text or p.is_absolute() or ".." in p.parts or (p.parts and p.parts[0].endswith(":")):
        raise InputError(path, lineno, f"{what} path {text!r} escapes the source folder")
    return str(p)


def parse_sav_line(line: str, path: str = "<annotations>", index: int = 0) -> SavObject:
    """Parse one annotation line; ``index`` is 0-based, errors name ``path:index+1``.

    Raises :class:`InputError` for a wrong field count, non-numeric, NaN or infinite
    values, boxes outside [0, 1], inverted or zero-area boxes, a negative distance, or a
    frame path that escapes the source folder.
    """
    lineno = index + 1
    fields = [f.strip() for f in line.split(",")]
    if len(fields) != N_FIELDS:
        raise InputError(path, lineno, f"expected {N_FIELDS} comma-separated fields, got {len(fields)}")
    frame = _safe_relpath(fields[0], path, lineno, "frontal frame")
    birdseye = _safe_relpath(fields[1], path, lineno, "bird's-eye frame")
    values = finite_floats(fields[4:], ("distance", "yaw") + _BOX_NAMES, path, lineno)
    distance, yaw = values[:2]
    if distance < 0:
        raise InputError(path, lineno, f"distance must be >= 0 m, got {distance}")
    boxes = (tuple(values[2:6]), tuple(values[6:10]))
    for which, (x1, y1, x2, y2) in zip(("frontal", "bird's-eye"), boxes):
        if min(x1, y1, x2, y2) < 0 or max(x1, y1, x2, y2) > 1:
            raise InputError(path, lineno, f"{which} box {x1, y1, x2, y2} leaves the relative range [0, 1]")
        if x2 < x1 or y2 < y1:
            raise InputError(path, lineno, f"{which} box {x1, y1, x2, y2} is inverted: need min <= max")
        if x2 == x1 or y2 == y1:
            raise InputError(path, lineno, f"{which} box {x1, y1, x2, y2} has zero area")
    return SavObject(frame, birdseye, fields[2], fields[3], distance, yaw, boxes[0], boxes[1], line=index)


def iter_lines(stream, start_line: int = 0, path: str = "<annotations>") -> Iterator[tuple[int, str]]:
    """(0-based line number, text) of a binary or text stream, blank lines skipped.

    Decodes each line on its own (:func:`.fields.decode_line`: UTF-8, a byte-order mark
    at the file's first line, no NUL) so a byte range of a huge file can be streamed;
    the first bad line raises :class:`InputError`.
    """
    for i, raw in enumerate(stream, start=start_line):
        text = decode_line(raw, path, i + 1)
        if text.strip():
            yield i, text


def parse_lines(stream, path: str, start_line: int = 0) -> Iterator[tuple[int, SavObject | InputError]]:
    """(0-based line number, record or the line's error) for every non-blank line.

    A line that cannot be decoded or parsed yields its :class:`InputError` and the stream
    goes on, so ``--on-error skip`` drops just that line.
    """
    for i, raw in enumerate(stream, start=start_line):
        try:
            text = decode_line(raw, path, i + 1)
            if text.strip():
                yield i, parse_sav_line(text, path, i)
        except InputError as e:
            yield i, e
