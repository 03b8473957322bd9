"""Conversion as a plan of independent shard tasks, and the runner that executes them.

``plan_kitti`` / ``plan_sav`` assign source frames to shards deterministically (frames are
never split across shards; a shard closes once it holds ``shard_size`` candidate objects).
``run_task`` converts one shard: each frame is decoded once, every object is cropped from
it, and the shard and its table are committed atomically. ``convert`` runs the plan on a
process pool and writes ``rejects.jsonl`` and, last, ``manifest.json``.
"""

from __future__ import annotations

import json
import os
from collections import Counter
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path

from tqdm import tqdm

from . import __version__, crops, images, kitti, sav
from . import shards as S
from . import targets as T
from .errors import InputError
from .samples import kitti_sample, sav_sample

DEFAULT_SHARD_SIZE = 4096  # ~100-200 MB of 224x224 JPEG crops per shard (issue 4: object-store sized)
SAV_PATTERN = "*.txt"


@dataclass(frozen=True)
class Options:
    """What shapes the output (stored in the manifest)."""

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


@dataclass(frozen=True)
class Task:
    """One shard. KITTI ``units``: frame ids. SAV ``units``: (annotation file relative to
    SRC, first byte, end byte, first 0-based line) ranges, read in order."""

    split: str
    index: int
    units: tuple
    planned: int  # candidate objects, for progress


@dataclass
class TaskResult:
    record: dict
    rejects: list[dict] = field(default_factory=list)
    out_of_range: dict = field(default_factory=dict)
    dontcare: int = 0


# --- planning ------------------------------------------------------------------------

def _cut(units_with_counts, split: str, shard_size: int, start: int = 0) -> list[Task]:
    tasks, cur, n = [], [], 0
    for unit, count in units_with_counts:
        cur.append(unit)
        n += count
        if n >= shard_size:
            tasks.append(Task(split, start + len(tasks), tuple(cur), n))
            cur, n = [], 0
    if cur or not tasks:
        tasks.append(Task(split, start + len(tasks), tuple(cur), n))
    return tasks


def kitti_splits(src: Path, split_names: list[str] | None, split_files: list[Path] | None) -> dict[str, list[str]]:
    """Split name -> sorted frame ids. Default: every labeled frame, split 'training'."""
    out: dict[str, list[str]] = {}
    for name in split_names or []:
        p = Path(src) / "ImageSets" / f"{name}.txt"
        if not p.is_file():
            raise FileNotFoundError(f"{p}: no such split list (--split {name} reads SRC/ImageSets/{name}.txt)")
        out[name] = kitti.parse_split_list(p.read_text(), str(p))
    for p in split_files or []:
        p = Path(p)
        if not p.is_file():
            raise FileNotFoundError(f"{p}: no such split file")
        if p.stem in out:
            raise ValueError(f"split {p.stem!r} given twice")
        out[p.stem] = kitti.parse_split_list(p.read_text(), str(p))
    if not out:
        out["training"] = kitti.list_training_frames(Path(src))
    return out


def _kitti_candidates(label: Path, classes) -> int:
    """Objects a label file will yield, counted cheaply (first token only)."""
    try:
        text = label.read_text(errors="replace")
    except OSError:
        return 0
    allowed = set(classes or kitti.LABELED_CLASSES)
    return sum(1 for ln in text.splitlines() if ln.split()[:1] and ln.split()[0] in allowed)


def plan_kitti(src: Path, splits: dict[str, list[str]], opts: Options) -> list[Task]:
    tasks = []
    for split in sorted(splits):
        counts = ((f, _kitti_candidates(kitti.frame_paths(src, f)["label"], opts.classes)) for f in splits[split])
        tasks += _cut(counts, split, opts.shard_size)
    return tasks


def sav_annotation_files(src: Path) -> tuple[Path, list[str]]:
    """(root, annotation files relative to root, sorted). SRC is a file or a folder."""
    src = Path(src)
    if src.is_file():
        return src.parent, [src.name]
    if not src.is_dir():
        raise FileNotFoundError(f"{src}: no such annotation file or folder")
    files = sorted(p.relative_to(src).as_posix() for p in src.rglob(SAV_PATTERN) if p.is_file())
    if not files:
        raise FileNotFoundError(f"{src}: no annotation files ({SAV_PATTERN}) found under it")
    return src, files


def _sav_frame_groups(root: Path, rel: str):
    """Stream one annotation file: yield ((rel, start, end, first_line), lines) per run of
    consecutive lines with the same frontal frame. Only byte offsets are kept."""
    with open(root / rel, "rb") as f:
        start, line_no, first, cur, n = 0, 0, 0, None, 0
        pos = 0
        for raw in f:
            frame = raw.split(b",", 1)[0].strip()
            if raw.strip():
                if cur is not None and frame != cur:
                    yield (rel, start, pos, first), n
                    start, first, n = pos, line_no, 0
                if cur is None or frame != cur:
                    cur = frame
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


def plan_sav(src: Path, split: str, opts: Options) -> tuple[Path, list[Task]]:
    root, files = sav_annotation_files(src)
    groups = (g for rel in files for g in _sav_frame_groups(root, rel))
    tasks = _cut(groups, split, opts.shard_size)
    return root, [Task(t.split, t.index, _merge_ranges(t.units), t.planned) for t in tasks]


# --- one shard task ---------------------------------------------------------------------

class _Rejects:
    """Collects rejects (``--on-error skip``) or raises the first one (``fail``)."""

    def __init__(self, on_error: str):
        self.on_error, self.items = on_error, []

    def __call__(self, err: InputError) -> None:
        if self.on_error == "fail":
            raise err
        self.items.append(err.to_reject())


def _read(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise InputError(str(path), None, "file not found") from None
    except OSError as e:
        raise InputError(str(path), None, f"unreadable: {e.strerror}") from None


def _count_out_of_range(counter: Counter, sample: dict) -> None:
    for name in sample["out_of_range"]:
        counter[name] += 1
    if sample["out_of_range"]:
        counter["samples"] += 1


def _kitti_frame(src: Path, frame: str, split: str, opts: Options, reject, writer, oor: Counter) -> int:
    paths = kitti.frame_paths(src, frame)
    label_text = _read(paths["label"]).decode("utf-8", errors="replace")
    objs, dontcare = [], 0
    allowed = set(opts.classes or kitti.LABELED_CLASSES)
    for i, line in enumerate(label_text.splitlines()):
        if not line.strip():
            continue
        try:
            obj = kitti.parse_label_line(line, str(paths["label"]), i)
        except InputError as e:
            reject(e)
            continue
        if obj.cls == "DontCare":
            dontcare += 1
        elif obj.cls in allowed:
            objs.append(obj)
    if not objs:
        return dontcare
    P2 = kitti.parse_calib(_read(paths["calib"]).decode("utf-8", errors="replace"), str(paths["calib"]))["P2"]
    img = images.decode_image(_read(paths["image"]), str(paths["image"]))
    h, w = img.shape[:2]
    source = paths["label"].relative_to(src).as_posix()
    for obj in objs:
        window = crops.kitti_window(obj.bbox, w, h)
        why = crops.window_error(window)
        if why:
            reject(InputError(str(paths["label"]), obj.line + 1, why))
            continue
        sample = kitti_sample(obj, frame=frame, split=split, source=source, image_size=(w, h), P2=P2, window=window)
        front = images.encode_image(crops.crop(img, window), opts.image_format, opts.quality)
        writer.add(sample, {f"front.{opts.image_format}": front})
        _count_out_of_range(oor, sample)
    return dontcare


def _sav_group(root: Path, rel: str, objs: list[sav.SavObject], split: str, opts: Options, reject, writer, oor: Counter) -> None:
    """Objects of consecutive lines sharing a frontal frame: decode both frames once."""
    ann_dir = (root / rel).parent
    source = rel
    frame_rel = (Path(rel).parent / objs[0].frame).as_posix()
    try:
        front_img = images.decode_image(_read(ann_dir / objs[0].frame), str(ann_dir / objs[0].frame))
    except InputError as e:
        for o in objs:
            reject(InputError(str(root / rel), o.line + 1, f"frontal frame {o.frame}: {e.reason}"))
        return
    top_imgs: dict[str, object] = {}
    fh, fw = front_img.shape[:2]
    for o in objs:
        if o.birdseye not in top_imgs:
            try:
                top_imgs[o.birdseye] = images.decode_image(_read(ann_dir / o.birdseye), str(ann_dir / o.birdseye))
            except InputError as e:
                top_imgs[o.birdseye] = e
        top = top_imgs[o.birdseye]
        if isinstance(top, InputError):
            reject(InputError(str(root / rel), o.line + 1, f"bird's-eye frame {o.birdseye}: {top.reason}"))
            continue
        window = crops.sav_window(o.front_rel, fw, fh)
        th, tw = top.shape[:2]
        top_window = crops.sav_window(o.top_rel, tw, th)
        why = crops.window_error(window) or crops.window_error(top_window)
        if why:
            reject(InputError(str(root / rel), o.line + 1, why))
            continue
        sample = sav_sample(o, frame=frame_rel, split=split, source=source, image_size=(fw, fh), window=window)
        ext = opts.image_format
        writer.add(sample, {
            f"front.{ext}": images.encode_image(crops.crop(front_img, window), ext, opts.quality),
            f"top.{ext}": images.encode_image(crops.crop(top, top_window), ext, opts.quality),
        })
        _count_out_of_range(oor, sample)


def _sav_units(root: Path, units: tuple, reject):
    """Yield (rel, [SavObject]) per run of lines with the same frontal frame."""
    for rel, start, end, first in units:
        path = root / rel
        with open(path, "rb") as f:
            f.seek(start)
            data = f.read(end - start)
        group: list[sav.SavObject] = []
        for i, text in sav.iter_lines(data.splitlines(keepends=True), first):
            try:
                obj = sav.parse_sav_line(text, str(path), i)
            except InputError as e:
                reject(e)
                continue
            if group and obj.frame != group[0].frame:
                yield rel, group
                group = []
            group.append(obj)
        if group:
            yield rel, group


def run_task(src: str, out: str, task: Task, opts: Options) -> TaskResult:
    """Convert one shard task; commits ``<split>-NNNNNN.{tar,parquet}``. Picklable args only."""
    src_p, out_p = Path(src), Path(out)
    reject = _Rejects(opts.on_error)
    oor: Counter = Counter()
    dontcare = 0
    writer = S.ShardWriter(out_p, task.split, task.index)
    try:
        if opts.dataset == "kitti":
            for frame in task.units:
                try:
                    dontcare += _kitti_frame(src_p, frame, task.split, opts, reject, writer, oor)
                except InputError as e:
                    reject(e)
        else:
            for rel, group in _sav_units(src_p, task.units, reject):
                _sav_group(src_p, rel, group, task.split, opts, reject, writer, oor)
    except BaseException:
        writer.abort()
        raise
    return TaskResult(writer.close(), reject.items, dict(oor), dontcare)


# --- the whole run ---------------------------------------------------------------------

def _worker_init() -> None:
    import cv2

    cv2.setNumThreads(1)  # one process per core already


def execute(src: Path, out: Path, tasks: list[Task], opts: Options, workers: int = 1, progress: bool = True) -> list[TaskResult]:
    """Run every task (in a spawn process pool when workers > 1); results in plan order."""
    results: dict[int, TaskResult] = {}
    total = sum(t.planned for t in tasks)
    with tqdm(total=total, unit="obj", desc=f"convert {opts.dataset}", disable=not progress, leave=False) as bar:
        if workers <= 1 or len(tasks) <= 1:
            for i, t in enumerate(tasks):
                results[i] = run_task(str(src), str(out), t, opts)
                bar.update(t.planned)
        else:
            import multiprocessing as mp

            with ProcessPoolExecutor(min(workers, len(tasks)), mp_context=mp.get_context("spawn"), initializer=_worker_init) as pool:
                futs = {pool.submit(run_task, str(src), str(out), t, opts): i for i, t in enumerate(tasks)}
                try:
                    for fut in as_completed(futs):
                        results[futs[fut]] = fut.result()
                        bar.update(tasks[futs[fut]].planned)
                except BaseException:
                    for f in futs:
                        f.cancel()
                    raise
    return [results[i] for i in range(len(tasks))]


def build_manifest(dataset: str, results: list[TaskResult], opts: Options) -> dict:
    shards = [r.record for r in results]
    splits: dict[str, dict] = {}
    for s in shards:
        d = splits.setdefault(s["split"], {"samples": 0, "shards": 0})
        d["samples"] += s["samples"]
        d["shards"] += 1
    oor: Counter = Counter()
    for r in results:
        oor.update(r.out_of_range)
    return {
        "format": S.FORMAT, "version": S.FORMAT_VERSION, "dataset": dataset,
        "tool_version": __version__, "sample_schema": "monobev-sample/1",
        "splits": splits, "shards": shards, "samples": sum(s["samples"] for s in shards),
        "normalization": T.NORMALIZATION, "top_box_frames": T.TOP_BOX_FRAMES,
        "rejected": sum(len(r.rejects) for r in results),
        "out_of_range": {k: oor.get(k, 0) for k in (*T.TARGET_NAMES[:6], "top_box", "samples")},
        "dontcare": sum(r.dontcare for r in results),
        "options": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(opts).items()},
    }


def finish(out: Path, dataset: str, results: list[TaskResult], opts: Options) -> dict:
    """Write rejects.jsonl, then commit the manifest (the last file written)."""
    rejects = b"".join(json.dumps(r, sort_keys=True).encode() + b"\n" for res in results for r in res.rejects)
    S.atomic_write_bytes(Path(out) / S.REJECTS, rejects)
    manifest = build_manifest(dataset, results, opts)
    S.write_manifest(out, manifest)
    return manifest


def prepare_out(out: Path) -> None:
    """Create OUT; drop an old manifest first, so a failing run never leaves one behind."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / S.MANIFEST).unlink(missing_ok=True)


def convert_kitti(src, out, opts: Options, *, splits=None, split_files=None, workers: int = 1, progress: bool = True) -> dict:
    """KITTI object tree -> shards. Returns the manifest. Raises InputError on bad data
    with ``on_error='fail'``, FileNotFoundError/ValueError for bad arguments."""
    src, out = Path(src), Path(out)
    frames = kitti_splits(src, splits, split_files)
    tasks = plan_kitti(src, frames, opts)
    prepare_out(out)
    return finish(out, "kitti", execute(src, out, tasks, opts, workers, progress), opts)


def convert_sav(src, out, opts: Options, *, split: str = "train", workers: int = 1, progress: bool = True) -> dict:
    """SAV annotation file or folder -> shards. Returns the manifest."""
    root, tasks = plan_sav(Path(src), split, opts)
    prepare_out(Path(out))
    return finish(Path(out), "sav", execute(root, Path(out), tasks, opts, workers, progress), opts)


def default_workers() -> int:
    return os.cpu_count() or 1
