"""Conversion as a plan: a deterministic assignment of source frames to shard tasks.

Frames are never split across shards; a shard closes once it holds ``shard_size``
candidate objects. KITTI units are frame ids; SAV units are byte ranges of annotation
files, found by streaming them once, so planning a million lines keeps only one small
tuple per shard in memory.

Each task also carries a digest of its inputs, taken while planning reads them anyway:
the label or annotation bytes it will parse, and the size and modification time (object
stores: ETag) of every image and calibration file it will open. A task's fingerprint
covers the digest, so ``--resume`` redoes every shard whose inputs changed since.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections import OrderedDict
from dataclasses import asdict, dataclass
from typing import NamedTuple

from ... import __version__
from ..sources import fields, images, kitti
from ..storage.files import bounded_lines
from ..storage.store import Store

from ..defaults import DEFAULT_SHARD_SIZE  # noqa: E402 (re-exported)


@dataclass(frozen=True)
class Options:
    """What shapes the output (stored in the manifest and in each task's fingerprint)."""

    dataset: str  # "kitti" | "sav"
    classes: tuple[str, ...] | None = None  # None: every labeled class (KITTI)
    shard_size: int = DEFAULT_SHARD_SIZE
    on_error: str = "fail"  # "fail" | "skip"
    image_format: str = "jpg"
    quality: int = 95
    max_pixels: int = images.DEFAULT_MAX_PIXELS  # larger source frames are refused, from their header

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
        if self.max_pixels < 1:
            raise ValueError(f"max_pixels {self.max_pixels} must be >= 1")
        if self.classes is not None:
            bad = [c for c in self.classes if c not in kitti.LABELED_CLASSES]
            if bad:
                raise ValueError(f"unknown class {bad[0]!r} (allowed: {', '.join(kitti.LABELED_CLASSES)})")

    def to_json(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}


class SavRange(NamedTuple):
    """A run of lines of one SAV annotation file, the unit an SAV task reads."""

    rel: str  # the annotation file, relative to SRC
    start: int  # its first byte
    end: int  # the byte after its last
    first_line: int  # the 0-based line number at ``start``


class Read(NamedTuple):
    """What planning read of a source file for one unit (and stages for its task)."""

    rel: str  # the file, relative to SRC
    start: int  # the first byte read
    data: bytes
    whole: bool  # the whole file (a KITTI label), else a range (SAV lines)


class Planned(NamedTuple):
    """One unit as planning saw it (see :func:`_cut`)."""

    unit: object  # a KITTI frame id or a :class:`SavRange`
    objects: int  # candidate objects, for progress and shard sizes
    digest: bytes  # of its inputs (the module docstring)
    read: Read | None  # what planning read for it, or None (a missing file: its task reports it)


class Span(NamedTuple):
    """A staged piece of a source file: where it came from and where it lies in the staged object."""

    rel: str
    start: int  # its first byte in the source file
    offset: int  # its first byte in the staged object
    length: int
    whole: bool


class Staged(NamedTuple):
    """Where planning staged a task's source bytes: an object in OUT's staging area, and its spans."""

    name: str  # relative to OUT
    spans: tuple[Span, ...]


@dataclass(frozen=True)
class Task:
    """One shard. KITTI ``units``: frame ids. SAV ``units``: :class:`SavRange` runs, read in order."""

    split: str
    index: int
    units: tuple
    planned: int  # candidate objects, for progress and balancing
    inputs: str = ""  # sha256 of what the task reads (see the module docstring)
    # The units cut into consecutive runs (:func:`.parts.cut`), so that the last shards of a
    # run keep every worker busy (see the module .parts); () where planning was given no cut.
    # They partition ``units`` and do not change the output, so the fingerprint ignores them.
    parts: tuple = ()
    # Where planning staged the label/annotation bytes it read for this task, so the task
    # reads each source file no second time.
    cache: Staged | None = None

    def fingerprint(self, opts: Options) -> str:
        """Identifies the work: a resumed run keeps a shard only if this matches."""
        text = json.dumps({"split": self.split, "index": self.index, "units": self.units, "inputs": self.inputs,
                           "options": opts.to_json(), "tool_version": __version__}, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()


def _staged_bytes(read: list[Read]) -> tuple[bytes, tuple[Span, ...]]:
    """(blob, spans) of what a task's planning read, in order; adjacent pieces of one file
    become one span."""
    spans: list[Span] = []
    blob = bytearray()
    for r in read:
        last = spans[-1] if spans else None
        if last and last.rel == r.rel and not r.whole and not last.whole and last.start + last.length == r.start:
            spans[-1] = last._replace(length=last.length + len(r.data))
        else:
            spans.append(Span(rel=r.rel, start=r.start, offset=len(blob), length=len(r.data), whole=r.whole))
        blob += r.data
    return bytes(blob), tuple(spans)


def _cut(units, split: str, shard_size: int, merge=tuple, stage=None, start: int = 0, parts=None) -> list[Task]:
    """:class:`Planned` units in order -> tasks, numbered from ``start`` (an append
    continues its split's numbering).
    ``merge``: how a run of units is stored (SAV: adjacent byte ranges joined).
    ``stage(split, index, blob) -> name``: keeps a task's read bytes for it (see Task.cache).
    ``parts(units, counts, merge) -> runs``: cuts a task's units into its ``Task.parts``
    (:func:`.parts.cut`, which the committed run passes in); None: none."""
    tasks, cur, counts, read, n, h = [], [], [], [], 0, hashlib.sha256()

    def close():
        cache, index = None, start + len(tasks)
        if stage is not None and read:
            blob, spans = _staged_bytes(read)
            cache = Staged(name=stage(split, index, blob), spans=spans)
        tasks.append(Task(split=split, index=index, units=merge(tuple(cur)), planned=n, inputs=h.hexdigest(),
                          parts=parts(cur, counts, merge) if parts else (), cache=cache))

    for p in units:
        cur.append(p.unit)
        counts.append(p.objects)
        if p.read is not None:
            read.append(p.read)
        n += p.objects
        h.update(p.digest)
        if n >= shard_size:
            close()
            cur, counts, read, n, h = [], [], [], 0, hashlib.sha256()
    if cur or not tasks:
        close()
    return tasks


class InputStats:
    """``stats(rel)`` -> bytes naming a source file's version: size and mtime (ns) locally,
    size and ETag on object stores (one listing per folder, the last few kept), or
    ``missing``. Cheap enough to take for every file a plan touches."""

    def __init__(self, src: Store, folders: int = 4):
        self.src, self.folders = src, folders
        self._listings: OrderedDict[str, dict] = OrderedDict()

    def __call__(self, rel: str) -> bytes:
        if self.src.local:
            try:
                st = os.stat(self.src.path(rel))
            except (OSError, ValueError):  # missing, or not a path (a NUL byte): the task says which
                return b"missing;"
            return f"{rel}:{st.st_size}:{st.st_mtime_ns};".encode()
        folder = rel.rsplit("/", 1)[0] if "/" in rel else ""
        if folder not in self._listings:
            self._listings[folder] = self.src.listdir_detail(folder)
            while len(self._listings) > self.folders:
                self._listings.popitem(last=False)
        info = self._listings[folder].get(rel)
        if info is None:
            return b"missing;"
        version = info.get("ETag") or info.get("etag") or info.get("LastModified") or info.get("mtime") or info.get("created")
        return f"{rel}:{info.get('size')}:{version};".encode()


# --- KITTI -------------------------------------------------------------------------------

def _count_candidates(data, allowed: set[str]) -> int:
    """Objects a label file will yield, counted cheaply (first token only)."""
    if isinstance(data, Exception):
        return 0  # the task reports the missing file, with its name
    text = data.removeprefix(fields.UTF8_BOM).decode("utf-8", "replace")  # a count only: the task reports bad bytes
    return sum(1 for ln in text.splitlines() if (t := ln.split()) and t[0] in allowed)


def plan_kitti(src: Store, splits: dict[str, list[str]], opts: Options, batch: int = 512, stage=None,
               first: dict[str, int] | None = None, parts=None) -> list[Task]:
    """Tasks of every split's frames, in split order; ``first``: split -> its first shard index;
    ``stage``, ``parts``: see :func:`_cut`."""
    allowed = set(opts.classes or kitti.LABELED_CLASSES)
    stats = InputStats(src)
    tasks = []
    for split in sorted(splits):
        frames = splits[split]

        def units():
            for i in range(0, len(frames), batch):
                chunk = frames[i:i + batch]
                got = src.read_many([kitti.frame_names(f)["label"] for f in chunk])
                for f in chunk:
                    names = kitti.frame_names(f)
                    label = got[names["label"]]
                    ok = isinstance(label, bytes)
                    digest = hashlib.sha256(label if ok else b"missing").digest()
                    yield Planned(unit=f, objects=_count_candidates(label, allowed),
                                  digest=digest + stats(names["image"]) + stats(names["calib"]),
                                  read=Read(rel=names["label"], start=0, data=label, whole=True) if ok else None)

        tasks += _cut(units(), split, opts.shard_size, stage=stage, start=(first or {}).get(split, 0), parts=parts)
    return tasks


# --- SAV ---------------------------------------------------------------------------------

def sav_frame_groups(src: Store, rel: str, stats: InputStats | None = None):
    """Stream one annotation file: yield a :class:`Planned` :class:`SavRange` per run of
    consecutive lines with the same frontal frame. Only byte offsets are kept; the digest
    covers the run's bytes and the versions (``stats``) of the frames it names."""
    stats = stats or InputStats(src)
    ann_dir = rel.rsplit("/", 1)[0] + "/" if "/" in rel else ""

    def digest(h, frames: set[bytes]) -> bytes:
        for name in sorted(frames):
            h.update(stats(ann_dir + name.decode("utf-8", "replace")))
        return h.digest()

    with src.open(rel, "rb", block_size=1 << 22) as f:
        start = pos = line_no = first = n = 0
        cur, h, frames, raws = None, hashlib.sha256(), set(), []
        for raw in bounded_lines(f, src.display(rel)):
            if raw.strip():
                parts = (raw.removeprefix(fields.UTF8_BOM) if line_no == 0 else raw).split(b",", 2)
                frame = parts[0].strip()
                if frame != cur:
                    if n:
                        yield _group(rel, start, pos, first, n, digest(h, frames), raws)
                    start, first, n, cur, h, frames, raws = pos, line_no, 0, frame, hashlib.sha256(), set(), []
                frames.update(x.strip() for x in parts[:2])
                n += 1
            if n:
                raws.append(raw)
            h.update(raw)
            pos += len(raw)
            line_no += 1
        if n:
            yield _group(rel, start, pos, first, n, digest(h, frames), raws)


def _group(rel: str, start: int, end: int, first: int, n: int, digest: bytes, raws: list[bytes]) -> Planned:
    return Planned(unit=SavRange(rel=rel, start=start, end=end, first_line=first), objects=n, digest=digest,
                   read=Read(rel=rel, start=start, data=b"".join(raws), whole=False))


def _merge_ranges(units: tuple[SavRange, ...]) -> tuple[SavRange, ...]:
    """Adjacent byte ranges of the same file -> one range (keeps the plan small)."""
    out: list[SavRange] = []
    for u in units:
        if out and out[-1].rel == u.rel and out[-1].end == u.start:
            out[-1] = out[-1]._replace(end=u.end)
        else:
            out.append(u)
    return tuple(out)


def plan_sav(src: Store, files: list[str], split: str, opts: Options, stage=None, first: int = 0,
             keep=None, parts=None) -> list[Task]:
    """Tasks of the annotation files' frame groups, numbered from ``first``; ``keep(group)``
    (an append's duplicate check) may leave groups out; ``stage``, ``parts``: see :func:`_cut`."""
    stats = InputStats(src)
    groups = (g for rel in files for g in sav_frame_groups(src, rel, stats))
    if keep is not None:
        groups = filter(keep, groups)
    return _cut(groups, split, opts.shard_size, _merge_ranges, stage, start=first, parts=parts)
