"""Shard samples your own code makes (another dataset's crops, your own captures) into the
format ``convert`` writes: the same shards, tables, names, lock, checks and commit.

::

    from monobev_data import writer, crop_sample

    with writer("out/mine", dataset="kitti", split="train") as w:   # committed when the block ends
        for ...:
            w.add(sample, {"front.jpg": jpeg_bytes})    # or w.add(sample, front=crop_bgr)

``sample`` is the canonical sample dict (``schemas/sample.v2.json``: every field, None where
the samples have no value); :func:`crop_sample` builds one from KITTI-convention values
(camera-frame 3D box, pixel box, calibration), computing the boxes, targets, difficulty and
out-of-range names as ``convert kitti`` does. ``dataset`` names the label conventions the
samples follow (``kitti``: a camera-frame 3D box; ``sav``: distance and yaw). A sample that
does not match the schema, repeats a key, or whose crop is not a 224x224 JPEG/PNG of the
writer's format is refused with one ValueError line naming its key; the rest of the run
goes on. If the block raises, nothing is committed (what was staged stays for nothing:
the next commit into the folder removes it).
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from ... import __version__, schemas
from ..errors import InputError
from ..format import commit as K
from ..format import manifest as M
from ..format.lock import writer_lock
from ..format.shards import ShardWriter, json_doc
from ..format.tables import checked_table
from ..geometry import targets as T
from ..sources import crops, images, kitti
from ..sources.discover import DEFAULT_SPLIT, check_split_name
from ..storage.store import Store
from .plan import DEFAULT_SHARD_SIZE, Options
from .run import DUPLICATE_POLICIES, check_append, committed_state, first_indices
from .samples import kitti_key, kitti_sample

CROP_SIZE = 224


class DatasetWriter:
    """See the module docstring. ``append``: add to the committed dataset (else replace its
    shard list); ``on_duplicate``: a key the dataset has committed, ``fail`` (refused) or
    ``skip`` (``add`` returns False)."""

    def __init__(self, out, *, dataset: str, split: str | None = None, shard_size: int = DEFAULT_SHARD_SIZE,
                 image_format: str = "jpg", quality: int = 95, append: bool = False, on_duplicate: str = "fail",
                 break_lock: bool = False, retry_on_conflict: bool = False):
        self.opts = Options(dataset, shard_size=shard_size, image_format=image_format, quality=quality)
        if on_duplicate not in DUPLICATE_POLICIES:
            raise ValueError(f"on_duplicate {on_duplicate!r} not allowed (fail or skip)")
        self.out, self.split = Store(str(out)), None if split is None else check_split_name(split)
        self.append, self.on_duplicate = append, on_duplicate
        self._lock = writer_lock(self.out, break_lock=break_lock, wait=retry_on_conflict)
        self._writers: dict[str, ShardWriter] = {}
        self._open: dict[str, tuple[int, Counter]] = {}  # split -> (samples, out-of-range tally) of its open shard
        self._records: list[dict] = []
        self._keys: set[str] = set()
        self._committed_keys: dict[str, int] = {}
        self.manifest: dict | None = None  # once committed
        self.skipped = 0

    # --- the run ------------------------------------------------------------------------------
    def __enter__(self) -> DatasetWriter:
        committed_state(self.out)  # a folder of someone else's files is refused before the lock file is made
        self._lock.__enter__()
        try:
            self.committed = K.roll_forward(self.out, committed_state(self.out))
            if self.append:
                check_append(self.out, self.committed, self.opts)
                self._committed_keys = _keys(self.out, self.committed)
            elif self.committed is not None and self.committed["dataset"] != self.opts.dataset:
                raise ValueError(f"{self.out.display()} holds a {self.committed['dataset']} dataset; "
                                 f"this writer writes {self.opts.dataset}: write into another folder")
            self._next = first_indices(self.committed if self.append else None)
            K.write_journal(self.out, self.committed, self._command())
        except BaseException:
            self._lock.__exit__(None, None, None)
            raise
        return self

    def __exit__(self, kind, exc, tb) -> None:
        try:
            if kind is None:
                self.commit()
            else:
                for w in self._writers.values():
                    w.abort()
        finally:
            self._lock.__exit__(kind, exc, tb)

    def _command(self) -> dict:
        return {"name": "writer", "options": self.opts.to_json(), "append": self.append, "on_duplicate": self.on_duplicate}

    # --- samples ------------------------------------------------------------------------------
    def add(self, sample: dict, files: dict[str, bytes] | None = None, *, front: np.ndarray | None = None,
            top: np.ndarray | None = None) -> bool:
        """Add one sample with its crops: encoded (``files``, e.g. ``{"front.jpg": ...}``) or
        as (224, 224, 3) uint8 BGR arrays (``front``, ``top``), encoded here. True if
        added; False if ``on_duplicate="skip"`` left it out. ValueError (one line) if refused."""
        key = sample.get("key") if isinstance(sample, dict) else None
        where = f"sample {key!r}" if isinstance(key, str) else "sample"
        if not isinstance(sample, dict):
            raise ValueError(f"{where}: not a dict (got {type(sample).__name__})")
        files = dict(files or {})
        ext = self.opts.image_format
        for name, img in (("front", front), ("top", top)):
            if img is not None:
                files[f"{name}.{ext}"] = images.encode_image(img, ext, self.opts.quality)
        self._check(sample, files, where)
        if key in self._committed_keys:
            if self.on_duplicate == "skip":
                self.skipped += 1
                return False
            raise ValueError(f"{key}: already committed in version {self._committed_keys[key]} of {self.out.display()} "
                             "(on_duplicate='skip' leaves such samples out)")
        self._keys.add(key)
        split = sample["split"]
        w = self._writers.get(split)
        if w is None:
            index = self._next.get(split, 0)
            self._next[split] = index + 1
            w = self._writers[split] = ShardWriter(self.out, split, index, validate="none")  # checked above
            self._open[split] = (0, Counter())
        w.add(sample, files)
        n, tally = self._open[split]
        if sample["out_of_range"]:
            tally.update(sample["out_of_range"])
            tally["samples"] += 1
        self._open[split] = (n + 1, tally)
        if n + 1 >= self.opts.shard_size:
            self._close(split)
        return True

    def _check(self, sample: dict, files: dict[str, bytes], where: str) -> None:
        errs = schemas.errors(json_doc(sample), schemas.load(schemas.SAMPLE_SCHEMA))
        if errs:
            raise ValueError(f"{where}: does not match the sample schema: {errs[0]}")
        missing = sorted(set(schemas.load(schemas.SAMPLE_SCHEMA)["properties"]) - set(sample))
        if missing:
            raise ValueError(f"{where}: has no field {missing[0]!r} (give None where the samples have no value)")
        if sample["dataset"] != self.opts.dataset:
            raise ValueError(f"{where}: dataset {sample['dataset']!r}, this writer writes {self.opts.dataset!r}")
        if self.split is not None and sample["split"] != self.split:
            raise ValueError(f"{where}: split {sample['split']!r}, this writer writes split {self.split!r}")
        try:
            check_split_name(sample["split"])
        except ValueError as e:
            raise ValueError(f"{where}: {e}") from None
        if sample["key"] in self._keys:
            raise ValueError(f"{where}: key given twice in this run (keys must be unique)")
        ext = self.opts.image_format
        need = {f"front.{ext}"} | ({f"top.{ext}"} if sample["dataset"] == "sav" else set())
        if set(files) != need:
            raise ValueError(f"{where}: crops {sorted(files)}, this writer stores {sorted(need)}")
        for name, data in sorted(files.items()):
            try:
                fmt, w, h = images.image_size(data, f"{where} {name}")
            except InputError as e:
                raise ValueError(str(e)) from None
            if fmt != ext or (w, h) != (CROP_SIZE, CROP_SIZE):
                raise ValueError(f"{where}: {name} is a {w}x{h} {fmt.upper()}, crops are {CROP_SIZE}x{CROP_SIZE} {ext.upper()}")

    def _close(self, split: str) -> None:
        w = self._writers.pop(split)
        _, tally = self._open.pop(split)
        written = w.close()
        self._records.append(M.shard_record(written, fingerprint=written["sha256"], rejected={"objects": 0, "files": 0},
                                            dontcare=0, out_of_range=tally))

    def commit(self) -> dict:
        """Close the open shards and commit them as a new version; its manifest."""
        for split in sorted(self._writers):
            self._close(split)
        base = self.committed
        shards = (list(base["shards"]) if self.append and base is not None else []) + self._records
        op = "append" if self.append and base is not None else "replace" if base is not None else "create"
        m = K.commit(self.out, base=base, shards=shards, rejects=b"",
                     keep_rejects=list(base["rejects"]) if self.append and base is not None else [],
                     operation=op, command=self._command(), options=self.opts.to_json(), dataset=self.opts.dataset,
                     tool_version=__version__, normalization=T.NORMALIZATION, top_box_frames=T.TOP_BOX_FRAMES)
        self.manifest = m if m is not None else base
        return self.manifest


def _keys(out: Store, committed: dict | None) -> dict[str, int]:
    """key -> the version that committed it, of every committed sample."""
    if committed is None:
        return {}
    got = {}
    for s in committed["shards"]:
        for k in checked_table(out, s["table"], ["key"]).column("key").to_pylist():
            got[k] = s.get("commit", 0)
    return got


def writer(out, **kw) -> DatasetWriter:
    """A :class:`DatasetWriter` (use it as a context manager; see the module docstring)."""
    return DatasetWriter(out, **kw)


def crop_sample(*, key: str | None = None, frame: str, cls: str, bbox, image_size, dimensions_hwl, location,
                rotation_y: float, P2, split: str = DEFAULT_SPLIT, source: str = "", object_index: int = 0,
                truncated: float = 0.0, occluded: int = 0, alpha: float | None = None) -> tuple[dict, tuple]:
    """(sample dict, crop window) of one object in KITTI's conventions: ``bbox`` (x1, y1, x2,
    y2) px in a frame of ``image_size`` (w, h); ``dimensions_hwl`` m; ``location`` the box's
    bottom centre in the camera frame, m; ``rotation_y`` rad; ``P2`` the 3x4 projection
    (12 values). ``alpha`` defaults to ``rotation_y - atan2(x, z)``. Cut the crop with
    ``crop(image, window)`` (the same window rule as ``convert kitti``)."""
    w, h = image_size
    if alpha is None:
        alpha = rotation_y - float(np.arctan2(location[0], location[2]))
    obj = kitti.KittiObject(cls, float(truncated), int(occluded), float(alpha), tuple(map(float, bbox)),
                            tuple(map(float, dimensions_hwl)), tuple(map(float, location)), float(rotation_y), None,
                            int(object_index))
    window = crops.kitti_window(obj.bbox, w, h)
    why = crops.window_error(window)
    if why:
        raise ValueError(f"object {object_index} of frame {frame!r}: {why}")
    sample = kitti_sample(obj, frame=frame, split=split, source=source or frame, image_size=(w, h), P2=list(P2),
                          window=window)
    sample["key"] = key or kitti_key(frame, int(object_index))
    return sample, window


def crop(image: np.ndarray, window) -> np.ndarray:
    """(H, W, 3) image -> its (224, 224, 3) crop of ``window`` (bilinear, as ``convert``)."""
    return crops.crop(image, window)
