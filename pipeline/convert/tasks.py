"""One shard task: read its frames, decode each once, crop every object, write the shard.
(The run's last shards may instead be written from parts: :mod:`.parts`.)

I/O goes through :class:`~monobev_data.pipeline.storage.Store` (local folder or fsspec URL),
so the same function runs in a local process pool and as a Ray task.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import asdict, dataclass, field

from ..errors import InputError
from ..format.layout import shard_stem
from ..format.shards import ShardWriter
from ..sources import crops, discover, fields, images, kitti, sav
from ..storage.store import IoBudget, Store
from .plan import Options, Staged, Task
from .samples import kitti_sample, sav_sample


@dataclass
class TaskResult:
    record: dict  # the manifest's shard record
    rejects: list[dict] = field(default_factory=list)
    out_of_range: dict = field(default_factory=dict)
    dontcare: int = 0
    etag: str | None = None  # object stores: the tar's ETag after its upload

    def to_json(self) -> dict:
        return asdict(self)


class Rejects:
    """Collects rejects (``--on-error skip``) or raises the first one (``fail``)."""

    def __init__(self, on_error: str, stem: str):
        self.on_error, self.stem, self.items = on_error, stem, []

    def __call__(self, err: InputError) -> None:
        if self.on_error == "fail":
            raise err
        self.items.append({**err.to_reject(), "shard": self.stem})


class Inputs:
    """A task's view of SRC: the label/annotation bytes its planning staged in OUT (so each
    source file is read once: see ``Task.cache``), everything else from SRC itself."""

    def __init__(self, src: Store, out_url: str | None, cache: Staged | None):
        self.src, self.display = src, src.display
        self._out, self._blob = out_url, None
        self._name = cache.name if cache else None
        self._spans = {s.rel: s for s in cache.spans} if cache else {}

    def _staged(self) -> bytes:
        if self._blob is None:
            self._blob = self.src.at(self._out).read_bytes(self._name)
        return self._blob

    def read(self, name: str, confined: bool = False) -> bytes:
        """A whole source file (:class:`InputError` naming it if missing or unreadable)."""
        span = self._spans.get(name)
        if span is not None and span.whole:
            return self._staged()[span.offset:span.offset + span.length]
        return discover.read_source(self.src, name, confined=confined)

    def read_range(self, name: str, start: int, end: int) -> bytes:
        span = self._spans.get(name)
        if span is not None and span.start <= start and end <= span.start + span.length:
            at = span.offset + start - span.start
            return self._staged()[at:at + end - start]
        return self.src.read_range(name, start, end)


def _tally(counter: Counter, sample: dict) -> None:
    for name in sample["out_of_range"]:
        counter[name] += 1
    if sample["out_of_range"]:
        counter["samples"] += 1


def _kitti_frame(src: Inputs, frame: str, split: str, opts: Options, reject, writer, oor: Counter, report) -> int:
    """Convert one KITTI frame; returns its DontCare count, reports its candidate objects."""
    names = kitti.frame_names(frame)
    label_path = src.display(names["label"])
    objs, dontcare = [], 0
    allowed = set(opts.classes or kitti.LABELED_CLASSES)
    for i, line in enumerate(fields.text_lines(src.read(names["label"]), label_path)):
        if not line.strip():
            continue
        try:
            obj = kitti.parse_label_line(line, label_path, i)
        except InputError as e:
            reject(e)
            continue
        if obj.cls == "DontCare":
            dontcare += 1
        elif obj.cls in allowed:
            objs.append(obj)
    if not objs:
        return dontcare  # nothing to crop: no need to decode the image
    P2 = kitti.parse_calib(src.read(names["calib"]), src.display(names["calib"]))["P2"]
    img, rgb = images.decode_frame(src.read(names["image"]), src.display(names["image"]), max_pixels=opts.max_pixels)
    h, w = img.shape[:2]
    for obj in objs:
        window = crops.kitti_window(obj.bbox, w, h)
        why = crops.window_error(window)
        if why:
            reject(InputError(label_path, obj.line + 1, why))
            continue
        sample = kitti_sample(obj, frame=frame, split=split, source=names["label"], image_size=(w, h), P2=P2, window=window)
        crop = images.encode_image(crops.crop(img, window), opts.image_format, opts.quality, rgb=rgb)
        writer.add(sample, {f"front.{opts.image_format}": crop})
        _tally(oor, sample)
    report(len(objs))
    return dontcare


def _sav_group(src: Inputs, rel: str, objs: list[sav.SavObject], split: str, opts: Options, reject, writer, oor: Counter) -> None:
    """Objects of consecutive lines sharing a frontal frame: each frame is decoded once."""
    ann_dir = rel.rsplit("/", 1)[0] + "/" if "/" in rel else ""
    ann_path = src.display(rel)
    decoded: dict[str, object] = {}

    def frame(name: str):
        if name not in decoded:
            try:
                decoded[name] = images.decode_image(src.read(ann_dir + name, confined=True), src.display(ann_dir + name),
                                                    max_pixels=opts.max_pixels)
            except InputError as e:
                decoded[name] = e
        return decoded[name]

    for o in objs:
        front, top = frame(o.frame), frame(o.birdseye)
        bad = next(((what, f) for what, f, img in (("frontal", o.frame, front), ("bird's-eye", o.birdseye, top)) if isinstance(img, InputError)), None)
        if bad:
            reject(InputError(ann_path, o.line + 1, f"{bad[0]} frame {bad[1]}: {decoded[bad[1]].reason}"))
            continue
        fh, fw = front.shape[:2]
        th, tw = top.shape[:2]
        window, top_window = crops.sav_window(o.front_rel, fw, fh), crops.sav_window(o.top_rel, tw, th)
        why = crops.window_error(window) or crops.window_error(top_window)
        if why:
            reject(InputError(ann_path, o.line + 1, why))
            continue
        sample = sav_sample(o, frame=ann_dir + o.frame, split=split, source=rel, image_size=(fw, fh), window=window)
        ext = opts.image_format
        writer.add(sample, {
            f"front.{ext}": images.encode_image(crops.crop(front, window), ext, opts.quality),
            f"top.{ext}": images.encode_image(crops.crop(top, top_window), ext, opts.quality),
        })
        _tally(oor, sample)


def _sav_groups(src: Inputs, units: tuple, reject):
    """Yield (rel, [SavObject]) per run of lines with the same frontal frame."""
    for u in units:
        rel = u.rel
        data = src.read_range(rel, u.start, u.end)
        group: list[sav.SavObject] = []
        for i, obj in sav.parse_lines(data.splitlines(keepends=True), src.display(rel), u.first_line):
            if isinstance(obj, InputError):
                reject(obj)
                continue
            if group and obj.frame != group[0].frame:
                yield rel, group
                group = []
            group.append(obj)
        if group:
            yield rel, group


def convert_units(src: Inputs, units: tuple, split: str, opts: Options, reject, sink, oor: Counter, report) -> int:
    """Convert ``units`` (frames or annotation ranges) into ``sink.add(sample, files)``,
    in order; returns the DontCare count."""
    dontcare = 0
    if opts.dataset == "kitti":
        for frame in units:
            try:
                dontcare += _kitti_frame(src, frame, split, opts, reject, sink, oor, report)
            except InputError as e:
                reject(e)
    else:
        for rel, group in _sav_groups(src, units, reject):
            _sav_group(src, rel, group, split, opts, reject, sink, oor)
            report(len(group))
    return dontcare


def run_task(src_url: str, out_url: str, task: Task, opts: Options, report=None,
             budget: IoBudget | None = None) -> TaskResult:
    """Convert one shard task: its tar and its table, staged (see ``format.manifest``).

    Arguments are plain data (URLs, dataclasses), so this runs in any process or on Ray.
    ``report(n)``: called after each frame with the objects it held (progress).
    With ``on_error='fail'`` the first bad input raises :class:`InputError` and nothing
    of this shard is written. ``budget``: the storage wait this task may spend (its copy).
    """
    report = report or (lambda n: None)
    budget = IoBudget() if budget is None else budget
    src, out = Inputs(Store(src_url, budget), out_url, task.cache), Store(out_url, budget)
    reject = Rejects(opts.on_error, shard_stem(task.split, task.index))
    oor: Counter = Counter()
    writer = ShardWriter(out, task.split, task.index)
    try:
        dontcare = convert_units(src, task.units, task.split, opts, reject, writer, oor, report)
    except BaseException:
        writer.abort()
        raise
    return TaskResult(writer.close(), reject.items, dict(oor), dontcare, writer.etag)
