"""One frame's sample rows straight from a native source folder, without converting it
(for pictures of a source tree: ``monobev-data show SRC``)."""

from __future__ import annotations

from typing import NamedTuple

from ..sources import crops, images, kitti, sav
from ..sources.discover import read_source, sav_source
from ..storage.files import bounded_lines
from ..storage.store import IoBudget, Store
from .samples import kitti_sample, sav_sample


class SourceFrame(NamedTuple):
    """One frame of a source tree: its sample rows (as the converter would write them),
    the encoded frontal image and, for SAV, the encoded bird's-eye frame its annotation
    lines name (the second field; the first line's where lines disagree) and that
    frame's path relative to SRC. KITTI has no bird's-eye frame: both are None."""

    rows: list[dict]
    image: bytes
    birdseye: bytes | None = None
    birdseye_path: str | None = None


def frame_rows_from_source(src: str, frame: str, annotation: str | None = None,
                           budget: IoBudget | None = None) -> SourceFrame:
    """One frame of a KITTI root or an SAV folder (``frame``: a KITTI id, or an SAV frontal
    frame path relative to SRC). ``annotation``: SAV only, the annotation file (relative to
    SRC, a sample's ``source``) to search, instead of every file under SRC."""
    store = Store(src, budget)
    if store.isdir(kitti.LABEL_DIR):
        names = kitti.frame_names(frame)
        objs = [o for o in kitti.parse_label_file(read_source(store, names["label"]), store.display(names["label"]))
                if o.cls != "DontCare"]
        P2 = kitti.parse_calib(read_source(store, names["calib"]), store.display(names["calib"]))["P2"]
        data = read_source(store, names["image"])
        h, w = images.decode_image(data, store.display(names["image"])).shape[:2]
        rows = [kitti_sample(o, frame=frame, split="source", source=names["label"], image_size=(w, h), P2=P2,
                             window=crops.kitti_window(o.bbox, w, h)) for o in objs]
        return SourceFrame(rows, data)
    root, files = sav_source(src, budget)
    if annotation is not None:
        if annotation not in files:
            raise FileNotFoundError(f"{src}: no annotation file {annotation!r} under it")
        files = [annotation]
    for rel in files:
        ann_dir = rel.rsplit("/", 1)[0] + "/" if "/" in rel else ""
        with root.open(rel, "rb") as f:  # streamed: annotation files can hold a million lines
            objs = [sav.parse_sav_line(t, root.display(rel), i) for i, t in sav.iter_lines(bounded_lines(f, root.display(rel)), path=root.display(rel))
                    if (ann_dir + t.split(",", 1)[0].strip()) == frame]
        if objs:
            data = read_source(root, ann_dir + objs[0].frame, confined=True)
            h, w = images.decode_image(data, root.display(ann_dir + objs[0].frame)).shape[:2]
            rows = [sav_sample(o, frame=frame, split="source", source=rel, image_size=(w, h),
                               window=crops.sav_window(o.front_rel, w, h)) for o in objs]
            bev_path = ann_dir + objs[0].birdseye
            return SourceFrame(rows, data, read_source(root, bev_path, confined=True), bev_path)
    raise ValueError(f"{src}: no annotation names frame {frame!r}")
