"""KITTI object labels and calibration: pure parsers (a line in, a typed record out).

Label line (15 fields, 16 in result files with a trailing score)::

    type truncated occluded alpha x1 y1 x2 y2 h w l x y z rotation_y [score]

bbox in pixels of image_2; h w l in metres (that order); x y z the bottom centre of the
box in camera coordinates (x right, y down, z forward); angles in radians.
"""

from __future__ import annotations

from dataclasses import dataclass

from collections.abc import Iterator
from typing import BinaryIO

from ..errors import InputError
from ..storage.files import bounded_lines
from .fields import decode_line, finite_floats, text_lines

# The object benchmark's layout below its root (posix, relative to SRC).
IMAGE_DIR, LABEL_DIR, CALIB_DIR = "training/image_2", "training/label_2", "training/calib"
SPLIT_DIR = "ImageSets"  # NAME.txt: one frame id a line

CLASSES = ("Car", "Van", "Truck", "Pedestrian", "Person_sitting", "Cyclist", "Tram", "Misc", "DontCare")
LABELED_CLASSES = tuple(c for c in CLASSES if c != "DontCare")

# KITTI devkit difficulty levels, the one table (the evaluator uses it too):
# min box height (px), max occlusion, max truncation. ``difficulty`` keeps a box only
# strictly above the min height, as mmdetection3d/OpenPCDet infos do; the C++ devkit's
# evaluator also counts a box of exactly that height (kitti_eval's protocol "devkit").
DIFFICULTY_LEVELS = ((40.0, 0, 0.15), (25.0, 1, 0.30), (25.0, 2, 0.50))
DIFFICULTY_NAMES = ("easy", "moderate", "hard")


@dataclass(frozen=True)
class KittiObject:
    """One label (or result) line. ``line`` is the 0-based line number in its file."""

    cls: str
    truncated: float
    occluded: int
    alpha: float
    bbox: tuple[float, float, float, float]  # x1 y1 x2 y2, px
    dimensions_hwl: tuple[float, float, float]  # m
    location: tuple[float, float, float]  # bottom centre, camera frame, m
    rotation_y: float  # rad
    score: float | None = None
    line: int = 0

    @property
    def height_px(self) -> float:
        return self.bbox[3] - self.bbox[1]


_NUMERIC = ("truncated", "occluded", "alpha", "x1", "y1", "x2", "y2", "h", "w", "l", "x", "y", "z", "rotation_y")


def parse_label_line(line: str, path: str = "<label>", index: int = 0, *, result: bool = False) -> KittiObject:
    """Parse one label line (``result=True``: a 16-field result line with a score).

    ``index`` is the 0-based line number; errors name ``path:index+1``.
    Raises :class:`InputError` for a wrong field count, a field that is not a finite
    number (:mod:`.fields` grammar), an unknown class, an inverted box, or (for labeled
    classes) non-positive dimensions, truncation outside [0, 1] or occlusion outside 0..3.
    Result lines may give -1 for truncation and occlusion: detectors write ``-1 -1``
    (OpenPCDet does) and the devkit ignores both fields in result files.
    """
    lineno = index + 1
    fields = line.split()
    want = (16,) if result else (15, 16)
    if len(fields) not in want:
        raise InputError(path, lineno, f"expected {' or '.join(map(str, want))} fields, got {len(fields)}")
    cls = fields[0]
    if cls not in CLASSES:
        raise InputError(path, lineno, f"unknown class {cls!r} (allowed: {', '.join(CLASSES)})")
    names = _NUMERIC + (("score",) if len(fields) == 16 else ())
    v = finite_floats(fields[1:], names, path, lineno)
    trunc, occ, alpha, x1, y1, x2, y2, h, w, l, x, y, z, ry = v[:14]
    if x2 < x1 or y2 < y1:
        raise InputError(path, lineno, f"inverted box ({x1}, {y1}, {x2}, {y2}): need x1 <= x2 and y1 <= y2")
    if cls != "DontCare":
        # A result line may give -1 for either: the devkit ignores both there.
        or_unknown = " (or -1 in a result line)" if result else ""
        if not (result and occ == -1) and (occ != int(occ) or not 0 <= occ <= 3):
            raise InputError(path, lineno, f"occluded must be 0, 1, 2 or 3{or_unknown}, got {fields[2]!r}")
        if not (result and trunc == -1) and not 0.0 <= trunc <= 1.0:
            raise InputError(path, lineno, f"truncated must lie in [0, 1]{or_unknown}, got {fields[1]!r}")
        if min(h, w, l) <= 0:
            raise InputError(path, lineno, f"dimensions h w l must be positive, got ({h}, {w}, {l})")
        if x2 == x1 or y2 == y1:
            raise InputError(path, lineno, f"degenerate box ({x1}, {y1}, {x2}, {y2}) has zero area")
    return KittiObject(
        cls=cls, truncated=trunc, occluded=int(occ), alpha=alpha, bbox=(x1, y1, x2, y2),
        dimensions_hwl=(h, w, l), location=(x, y, z), rotation_y=ry,
        score=v[14] if len(v) == 15 else None, line=index,
    )


def parse_label_file(data: bytes | str, path: str = "<label>", *, result: bool = False) -> list[KittiObject]:
    """Every non-blank line of a label file, its bytes as read or its text (an empty file
    is valid: no objects). Decoding follows :func:`.fields.text_lines`."""
    return [parse_label_line(ln, path, i, result=result) for i, ln in enumerate(text_lines(data, path)) if ln.strip()]


def iter_label_file(f: BinaryIO, path: str = "<label>", *, result: bool = False) -> Iterator[KittiObject]:
    """:func:`parse_label_file` of a binary stream, one line at a time (a result file of
    millions of detections is never held whole; each line at most the line cap)."""
    i = 0
    for raw in bounded_lines(f, path):
        # a bare '\r' breaks a line too, as in text_lines (readline splits at '\n' only)
        for part in raw.splitlines() if b"\r" in raw.rstrip(b"\r\n") else (raw,):
            ln = decode_line(part, path, i + 1)
            if ln.strip():
                yield parse_label_line(ln, path, i, result=result)
            i += 1


def parse_calib(data: bytes | str, path: str = "<calib>") -> dict[str, list[float]]:
    """Calib file (bytes or text) -> {key: floats}; requires ``P2`` with 12 values (row-major 3x4)."""
    out: dict[str, list[float]] = {}
    seen: dict[str, int] = {}
    for i, ln in enumerate(text_lines(data, path)):
        if not ln.strip():
            continue
        key, sep, rest = ln.partition(":")
        if not sep:
            raise InputError(path, i + 1, f"expected 'KEY: values', got {ln[:40]!r}")
        key = key.strip()
        if key in seen:  # which one would a reader take? none silently
            raise InputError(path, i + 1, f"{key} given twice (first at line {seen[key]}); a calib file has one line per key")
        seen[key] = i + 1
        out[key] = finite_floats(rest.split(), key, path, i + 1)
    p2 = out.get("P2")
    if p2 is None:
        raise InputError(path, None, "no P2 line")
    if len(p2) != 12:
        raise InputError(path, None, f"P2 has {len(p2)} values, expected 12")
    if _singular(p2):
        raise InputError(path, seen["P2"], "P2 is singular (its left 3x3 block has no inverse): not a camera projection")
    return out


def _singular(p: list[float]) -> bool:
    """Whether the left 3x3 block of a row-major 3x4 matrix is singular, relative to its scale."""
    a, b, c, d, e, f, g, h, k = p[0:3] + p[4:7] + p[8:11]
    det = a * (e * k - f * h) - b * (d * k - f * g) + c * (d * h - e * g)
    scale = max(map(abs, (a, b, c, d, e, f, g, h, k)))
    return scale == 0 or abs(det) <= 1e-12 * scale**3


def difficulty(height_px: float, occluded: int, truncated: float) -> int:
    """KITTI devkit difficulty: 0 easy, 1 moderate, 2 hard, -1 ignored.

    Heights must be strictly above the minimum, as in mmdetection3d/OpenPCDet infos and
    their evaluators (``height <= 40`` is not easy); the C++ devkit drops only ``height < 40``.
    """
    for level, (min_h, max_occ, max_trunc) in enumerate(DIFFICULTY_LEVELS):
        if height_px > min_h and occluded <= max_occ and truncated <= max_trunc:
            return level
    return -1


def parse_split_list(data: bytes | str, path: str = "<split>") -> list[str]:
    """A split file (bytes or text): one frame id a line (e.g. ``000123``); returns the ids sorted, unique."""
    ids = []
    for i, ln in enumerate(text_lines(data, path)):
        s = ln.strip()
        if not s:
            continue
        if not (s.isascii() and s.isdigit()):
            raise InputError(path, i + 1, f"frame id must be digits, got {s!r}")
        ids.append(s)
    return sorted(set(ids))


def frame_names(frame: str) -> dict[str, str]:
    """The three files of a training frame, relative to the KITTI root (posix)."""
    return {"image": f"{IMAGE_DIR}/{frame}.png", "label": f"{LABEL_DIR}/{frame}.txt", "calib": f"{CALIB_DIR}/{frame}.txt"}
