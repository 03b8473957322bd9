"""Conversion as a plan: a deterministic assignment of source frames to shard tasks.

Frames are never split across shards; a shard closes once it holds ``shard_size``
candidate objects. KITTI units are frame ids; SAV units are byte ranges of annotation
files, found by streaming them once, so planning a million lines keeps only one small
tuple per shard in memory.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass

from ... import __version__
from ..sources import fields, kitti
from ..storage.store import Store

DEFAULT_SHARD_SIZE = 4096  # ~100-200 MB of 224x224 JPEG crops: the range object stores and readers like


@dataclass(frozen=True)
class Options:
    """What shapes the output (stored in the manifest and in each task's fingerprint)."""

    dataset: str  # "kitti" | "sav"
    classes: tuple[str, ...] | None = None  # None: every labeled class (KITTI)
    shard_size: int = DEFAULT_SHARD_SIZE
    on_error: str = "fail"  # "fail" | "skip"
    image_format: str = "jpg"
    quality: int = 95

    def __post_init__(self):
        if self.dataset not in ("kitti", "sav"):
            raise ValueError(f"dataset {self.dataset!r} not supported (allowed: kitti, sav)")
        if self.on_error not in ("fail", "skip"):
            raise ValueError(f"on_error {self.on_error!r} not allowed (fail or skip)")
        if self.image_format not in ("jpg", "png"):
            raise ValueError(f"image format {self.image_format!r} not supported (allowed: jpg, png)")
        if not 1 <= self.quality <= 100:
            raise ValueError(f"quality {self.quality} outside 1..100")
        if self.shard_size < 1:
            raise ValueError(f"shard size {self.shard_size} must be >= 1")
        if self.classes is not None:
            bad = [c for c in self.classes if c not in kitti.LABELED_CLASSES]
            if bad:
                raise ValueError(f"unknown class {bad[0]!r} (allowed: {', '.join(kitti.LABELED_CLASSES)})")

    def to_json(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}


@dataclass(frozen=True)
class Task:
    """One shard. KITTI ``units``: frame ids. SAV ``units``: (annotation file relative to
    SRC, first byte, end byte, first 0-based line) ranges, read in order."""

    split: str
    index: int
    units: tuple
    planned: int  # candidate objects, for progress and balancing

    def fingerprint(self, opts: Options) -> str:
        """Identifies the work: a resumed run keeps a shard only if this matches."""
        text = json.dumps({"split": self.split, "index": self.index, "units": self.units,
                           "options": opts.to_json(), "tool_version": __version__}, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()


def _cut(units_with_counts, split: str, shard_size: int) -> list[Task]:
    tasks, cur, n = [], [], 0
    for unit, count in units_with_counts:
        cur.append(unit)
        n += count
        if n >= shard_size:
            tasks.append(Task(split, len(tasks), tuple(cur), n))
            cur, n = [], 0
    if cur or not tasks:
        tasks.append(Task(split, len(tasks), tuple(cur), n))
    return tasks


# --- KITTI -------------------------------------------------------------------------------

def _count_candidates(data, allowed: set[str]) -> int:
    """Objects a label file will yield, counted cheaply (first token only)."""
    if isinstance(data, Exception):
        return 0  # the task reports the missing file, with its name
    text = data.removeprefix(fields.UTF8_BOM).decode("utf-8", "replace")  # a count only: the task reports bad bytes
    return sum(1 for ln in text.splitlines() if (t := ln.split()) and t[0] in allowed)


def plan_kitti(src: Store, splits: dict[str, list[str]], opts: Options, batch: int = 512) -> list[Task]:
    allowed = set(opts.classes or kitti.LABELED_CLASSES)
    tasks = []
    for split in sorted(splits):
        frames = splits[split]

        def counts():
            for i in range(0, len(frames), batch):
                chunk = frames[i:i + batch]
                got = src.read_many([kitti.frame_names(f)["label"] for f in chunk])
                for f in chunk:
                    yield f, _count_candidates(got[kitti.frame_names(f)["label"]], allowed)

        tasks += _cut(counts(), split, opts.shard_size)
    return tasks


# --- SAV ---------------------------------------------------------------------------------

def sav_frame_groups(src: Store, rel: str):
    """Stream one annotation file: yield ((rel, start, end, first_line), lines) per run of
    consecutive lines with the same frontal frame. Only byte offsets are kept."""
    with src.open(rel, "rb", block_size=1 << 22) as f:
        start = pos = line_no = first = n = 0
        cur = None
        for raw in f:
            if raw.strip():
                frame = (raw.removeprefix(fields.UTF8_BOM) if line_no == 0 else raw).split(b",", 1)[0].strip()
                if frame != cur:
                    if n:
                        yield (rel, start, pos, first), n
                    start, first, n, cur = pos, line_no, 0, frame
                n += 1
            pos += len(raw)
            line_no += 1
        if n:
            yield (rel, start, pos, first), n


def _merge_ranges(units: tuple) -> tuple:
    """Adjacent byte ranges of the same file -> one range (keeps the plan small)."""
    out: list[tuple] = []
    for rel, a, b, first in units:
        if out and out[-1][0] == rel and out[-1][2] == a:
            out[-1] = (rel, out[-1][1], b, out[-1][3])
        else:
            out.append((rel, a, b, first))
    return tuple(out)


def plan_sav(src: Store, files: list[str], split: str, opts: Options) -> list[Task]:
    groups = (g for rel in files for g in sav_frame_groups(src, rel))
    return [Task(t.split, t.index, _merge_ranges(t.units), t.planned) for t in _cut(groups, split, opts.shard_size)]
