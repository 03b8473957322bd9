"""Finding the inputs of a source tree: KITTI split lists and frames, SAV annotation files.

Directory walking only (the thin I/O edge); every listing is sorted.
"""

from __future__ import annotations

import os

from ..storage.store import Store, is_url
from . import kitti

SAV_PATTERN = ".txt"


def kitti_splits(src: Store, split_names: list[str] | None, split_files: list | None) -> dict[str, list[str]]:
    """Split name -> sorted frame ids. Default: every labeled frame, split 'training'."""
    out: dict[str, list[str]] = {}
    for name in split_names or []:
        rel = f"{kitti.SPLIT_DIR}/{name}.txt"
        if not src.exists(rel):
            raise FileNotFoundError(f"{src.display(rel)}: no such split list (--split {name} reads SRC/ImageSets/{name}.txt)")
        out[name] = kitti.parse_split_list(src.read_bytes(rel).decode(), src.display(rel))
    for p in split_files or []:
        s = Store(p)
        stem = s.root.rsplit("/", 1)[-1].rsplit(".", 1)[0]
        try:
            text = s.fs.cat_file(s.root).decode()
        except FileNotFoundError:
            raise FileNotFoundError(f"{p}: no such split file") from None
        if stem in out:
            raise ValueError(f"split {stem!r} given twice")
        out[stem] = kitti.parse_split_list(text, str(p))
    if not out:
        out["training"] = list_kitti_frames(src)
    return out


def list_kitti_frames(src: Store) -> list[str]:
    """Every frame id with a label under SRC/training/label_2, sorted."""
    d = kitti.LABEL_DIR
    if not src.isdir(d):
        raise FileNotFoundError(f"{src.display(d)}: no such folder (expected a KITTI object tree with {d})")
    return sorted(n.rsplit("/", 1)[-1][:-4] for n in src.listdir(d) if n.endswith(".txt"))


def sav_source(src: str) -> tuple[Store, list[str]]:
    """(root store, annotation files relative to it, sorted). SRC is a file or a folder."""
    s = Store(src)
    if s.fs.isfile(s.root):
        if is_url(s.url):
            parent, name = s.url.rstrip("/").rsplit("/", 1)
        else:
            parent, name = os.path.dirname(s.root), os.path.basename(s.root)
        return Store(parent), [name]
    if not s.isdir():
        raise FileNotFoundError(f"{src}: no such annotation file or folder")
    files = [n for n in s.find() if n.endswith(SAV_PATTERN) and not n.rsplit("/", 1)[-1].startswith(".")]
    if not files:
        raise FileNotFoundError(f"{src}: no annotation files (*{SAV_PATTERN}) found under it")
    return s, files
