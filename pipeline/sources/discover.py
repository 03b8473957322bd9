"""Finding and reading the inputs of a source tree: KITTI split lists and frames, SAV
annotation files, and the rule that SAV inputs stay inside SRC.

SAV paths come from the data (a line names its frames; the walk finds annotation files
wherever the tree has them), so a SAV input must resolve, symlinks followed, inside SRC:
a symlink to ``/home/me/.ssh`` in a downloaded folder is never read. KITTI paths are
fixed by the layout and frame ids are digits only; the tree's own symlinks (``training
-> /data/kitti/training``, the usual set-up) are followed.

Directory walking and reading only (the thin I/O edge); every listing is sorted.
"""

from __future__ import annotations

import functools
import os
import re

from ..errors import InputError
from ..storage.files import RefusedFile
from ..storage.store import IoBudget, Store, is_url
from . import kitti

SAV_PATTERN = ".txt"
# A split name becomes part of shard file names (``<split>-NNNNNN-<sha12>.tar``, and their
# temporary names): a plain stem, short enough for any filesystem's 255-byte file names.
_SPLIT_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]*")
MAX_SPLIT_NAME = 64
from ..defaults import DEFAULT_SPLIT  # noqa: E402 (re-exported)


def check_split_name(name: str, what: str = "split name") -> str:
    """``name`` if it is a plain file stem (letters, digits, '_' and '-'), else ValueError."""
    if len(name) > MAX_SPLIT_NAME:
        raise ValueError(f"{what} {name[:20]!r}... is {len(name)} characters long (at most {MAX_SPLIT_NAME})")
    if not _SPLIT_NAME.fullmatch(name):
        raise ValueError(f"{what} {name!r} is not a plain name (allowed: letters, digits, '_' and '-', "
                         "starting with a letter or digit; no '/', '.' or '..')")
    return name


@functools.lru_cache(maxsize=4096)
def _realpath(folder: str) -> str:
    """realpath of a folder, cached: a conversion asks for the same few folders per frame
    (realpath costs one lstat per path component)."""
    return os.path.realpath(folder)


def check_inside(src: Store, name: str) -> None:
    """Raise :class:`InputError` if ``name`` resolves (symlinks followed) outside SRC.

    Only local folders have symlinks; object stores pass. A link that stays inside SRC
    is fine: its target is an input anyway.
    """
    if not src.local:
        return
    root = _realpath(src.root)
    folder, _, base = src.path(name).rpartition("/")
    real = _realpath(folder) + "/" + base
    if os.path.islink(real):  # the file itself a link: follow it (rare; the folders are cached)
        real = os.path.realpath(real)
    if os.path.commonpath([root, real]) != root:
        raise InputError(src.display(name), None, f"resolves to {real}, outside the source folder {root} "
                                                  "(a symlink out of SRC is not followed)")


def read_source(src: Store, name: str, *, confined: bool = False) -> bytes:
    """The bytes of an input file; :class:`InputError` naming it if it is missing,
    unreadable or, with ``confined``, resolving outside SRC (:func:`check_inside`)."""
    if confined:
        check_inside(src, name)
    try:
        return src.read_bytes(name)
    except RefusedFile as e:
        raise InputError(src.display(name), None, e.reason) from None
    except FileNotFoundError:
        raise InputError(src.display(name), None, "file not found") from None
    except OSError as e:
        raise InputError(src.display(name), None, f"unreadable: {e}") from None


def kitti_splits(src: Store, split_names: list[str] | None, split_files: list | None) -> dict[str, list[str]]:
    """Split name -> sorted frame ids. Default: every labeled frame, split :data:`DEFAULT_SPLIT`.

    Refuses a split name that is not a plain stem, a split given twice, and a frame listed
    in two splits (train/val leakage), naming the frame and both split files.
    """
    out: dict[str, list[str]] = {}
    origin: dict[str, str] = {}
    for name in split_names or []:
        check_split_name(name, "--split")
        rel = f"{kitti.SPLIT_DIR}/{name}.txt"
        if name in out:
            raise ValueError(f"split {name!r} given twice")
        if not src.exists(rel):
            raise FileNotFoundError(f"{src.display(rel)}: no such split list (--split {name} reads SRC/ImageSets/{name}.txt)")
        out[name] = kitti.parse_split_list(read_source(src, rel), src.display(rel))
        origin[name] = src.display(rel)
    for p in split_files or []:
        s = src.at(p)
        stem = check_split_name(s.root.rsplit("/", 1)[-1].rsplit(".", 1)[0], f"--split-file {p}: split name")
        try:
            data = s.read_bytes("")
        except FileNotFoundError:
            raise FileNotFoundError(f"{p}: no such split file") from None
        if stem in out:
            raise ValueError(f"split {stem!r} given twice")
        out[stem] = kitti.parse_split_list(data, str(p))
        origin[stem] = str(p)
    _check_disjoint(out, origin)
    if not out:
        out[DEFAULT_SPLIT] = list_kitti_frames(src)
    return out


def _check_disjoint(splits: dict[str, list[str]], origin: dict[str, str]) -> None:
    seen: dict[str, str] = {}
    shared: list[tuple[str, str, str]] = []
    for name in sorted(splits):
        for fid in splits[name]:
            if fid in seen:
                shared.append((fid, seen[fid], name))
            else:
                seen[fid] = name
    if shared:
        fid, a, b = min(shared)
        more = f" (and {len(shared) - 1} more)" if len(shared) > 1 else ""
        raise ValueError(f"frame {fid} is listed in two splits, {origin[a]} and {origin[b]}{more}: "
                         "a frame may belong to one split only")


def list_kitti_frames(src: Store) -> list[str]:
    """Every frame id with a label under SRC/training/label_2, sorted."""
    d = kitti.LABEL_DIR
    if not src.isdir(d):
        raise FileNotFoundError(f"{src.display(d)}: no such folder (expected a KITTI object tree with {d})")
    return sorted(n.rsplit("/", 1)[-1][:-4] for n in src.listdir(d) if n.endswith(".txt"))


def sav_source(src: str, budget: IoBudget | None = None) -> tuple[Store, list[str]]:
    """(root store, annotation files relative to it, sorted). SRC is a file or a folder.

    In a folder, an annotation file that resolves outside it (a symlink) is refused."""
    s = Store(src, budget)
    if s.fs.isfile(s.root):
        if is_url(s.url):
            parent, name = s.url.rstrip("/").rsplit("/", 1)
        else:
            parent, name = os.path.dirname(s.root), os.path.basename(s.root)
        return s.at(parent), [name]
    if not s.isdir():
        raise FileNotFoundError(f"{src}: no such annotation file or folder")
    files = [n for n in s.find() if n.endswith(SAV_PATTERN) and not n.rsplit("/", 1)[-1].startswith(".")]
    if not files:
        raise FileNotFoundError(f"{src}: no annotation files (*{SAV_PATTERN}) found under it")
    for n in files:
        check_inside(s, n)
    return s, files
