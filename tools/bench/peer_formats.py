"""The peers of the stream benchmarks: MosaicML Streaming (MDS) and LitData, written from
our shards' bytes and read back, from a local folder (``stream_speed.py``) or from S3
(``remote_speed.py``).

Every peer stores the same three columns per sample (front and top JPEG bytes, the JSON
annotation as text), uncompressed, and hands each stored sample to ``transform`` (the
stream benchmark's decode + augment + tensors), so that only the readers differ.

"Own decode" (``write_*_own``, issue 32): each peer stores and decodes the front crop the way
its docs show a user: the crop's .jpg file opened with ``PIL.Image.open(path)`` and handed to
MDS's ``jpeg`` column or LitData's JPEG serializer (both keep a file-backed ``JpegImageFile``'s
bytes as they are; ``stored_as_is`` checks it), read back as a PIL image (MDS) or a CHW
tensor (LitData's ``_decode_image_tensor``: torchvision's ``decode_jpeg``), and turned into
the HWC uint8 array the transform takes (``mds_front_array``, ``litdata_front_array``).
Both packages are optional (``.[bench]``): ``available()`` names the ones importable.
(Not ``peers.py``: the repository root is itself a package, importable under its checkout
folder's name, and a checkout named ``peers`` shadowed the module.)
"""

from __future__ import annotations

import importlib.util
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

import numpy as np

MODULES = {"mds": "streaming", "litdata": "litdata"}


def available() -> list[str]:
    """The peers whose package is installed (no import: streaming imports torch and more)."""
    return [p for p, mod in MODULES.items() if importlib.util.find_spec(mod) is not None]


def shard_items(url: str) -> Iterator[tuple[bytes, bytes, str]]:
    """(front JPEG, top JPEG, JSON text) of every sample of our shards at ``url``, in manifest order."""
    from monobev_data.pipeline.format.stream import open_dataset

    for it in open_dataset(url, decode=False):
        get = lambda suffix: next(v for k, v in it.items() if k.endswith(suffix))  # noqa: E731
        yield get(".front.jpg"), get(".top.jpg"), get(".json").decode()


def write_mds(out: Path, items: Iterable[tuple[bytes, bytes, str]], size_limit: int = 1 << 26) -> Path:
    """An MDS folder (``index.json`` + ``shard.*.mds``) of ``items``; a shard closes before it passes ``size_limit`` bytes."""
    from streaming import MDSWriter

    with MDSWriter(out=str(out), columns={"front": "bytes", "top": "bytes", "json": "str"}, compression=None,
                   size_limit=size_limit) as w:
        for front, top, js in items:
            w.write({"front": front, "top": top, "json": js})
    return out


def write_litdata(out: Path, items: Iterable[tuple[bytes, bytes, str]], chunk_size: int | None = None,
                  chunk_bytes: int | None = 1 << 26) -> Path:
    """A LitData folder (``index.json`` + ``chunk-*.bin``, what ``litdata.optimize`` writes) of
    ``items``: ``chunk_size`` samples per chunk, else chunks of ``chunk_bytes``."""
    from litdata.streaming.writer import BinaryWriter

    w = BinaryWriter(str(out), chunk_size=chunk_size, chunk_bytes=None if chunk_size else chunk_bytes)
    for i, (front, top, js) in enumerate(items):
        w.add_item(i, {"front": front, "top": top, "json": js})
    w.done()
    w.merge()
    return out


def write_crop_files(folder: Path, items: Iterable[tuple[bytes, bytes, str]]) -> list[tuple[Path, str]]:
    """(front .jpg file, JSON text) per sample: the image files a user's dataset starts from."""
    folder.mkdir(parents=True, exist_ok=True)
    files = []
    for i, (front, _top, js) in enumerate(items):
        path = folder / f"{i:07d}.jpg"
        path.write_bytes(front)
        files.append((path, js))
    return files


def write_mds_own(out: Path, files: Iterable[tuple[Path, str]], size_limit: int = 1 << 26) -> Path:
    """MDS as its docs store images: a ``jpeg`` column fed PIL images (file-backed, so their
    bytes are kept; an in-memory one is re-encoded at Pillow's default quality), a ``json`` column."""
    import json

    from PIL import Image
    from streaming import MDSWriter

    with MDSWriter(out=str(out), columns={"front": "jpeg", "json": "json"}, compression=None, size_limit=size_limit) as w:
        for path, js in files:
            with Image.open(path) as im:
                w.write({"front": im, "json": json.loads(js)})
    return out


def write_litdata_own(out: Path, files: Iterable[tuple[Path, str]], chunk_bytes: int = 1 << 26) -> Path:
    """LitData as its docs store images (what ``optimize`` does with an ``fn`` returning
    ``Image.open(path)``): the JPEG serializer, which keeps a file-backed image's bytes."""
    from litdata.streaming.writer import BinaryWriter
    from PIL import Image

    w = BinaryWriter(str(out), chunk_bytes=chunk_bytes)
    for i, (path, js) in enumerate(files):
        with Image.open(path) as im:
            w.add_item(i, {"front": im, "json": js})
    w.done()
    w.merge()
    return out


def mds_front_array(image) -> np.ndarray:
    """MDS's ``jpeg`` column gives a lazy ``PIL.Image``: decoded here, by Pillow, to HWC RGB uint8."""
    return np.array(image if image.mode == "RGB" else image.convert("RGB"))  # writable, as every other decoder's


def litdata_front_array(image) -> np.ndarray:
    """LitData's JPEG serializer gives a CHW uint8 tensor (older releases a PIL image): HWC, contiguous."""
    if hasattr(image, "permute"):
        return np.ascontiguousarray(image.permute(1, 2, 0).numpy())
    return mds_front_array(image)


def litdata_decoder(jpeg: bytes) -> str:
    """Which decoder LitData's JPEG serializer runs on ``jpeg``: Pillow for a JPEG with EXIF (to
    apply its orientation), else torchvision's (0.2.76 imports it for those, with no Pillow fallback)."""
    from litdata.streaming import serializers

    if getattr(serializers, "_jpeg_has_exif_app1", lambda _: False)(jpeg):
        return "Pillow (the JPEG has EXIF)"
    if importlib.util.find_spec("torchvision") is None:
        return "none: torchvision is not installed (LitData 0.2.76's JPEG serializer imports it)"
    import torchvision

    return f"torchvision {torchvision.__version__} decode_jpeg"


def stored_as_is(folder: Path, fronts: list[bytes]) -> bool:
    """Whether a peer folder's data files hold each of ``fronts`` unchanged (no re-encode);
    a search of every file per front: pass a few."""
    blob = b"".join(p.read_bytes() for p in sorted(Path(folder).rglob("*")) if p.suffix in (".mds", ".bin"))
    return all(f in blob for f in fronts)


def own_pixels(url: str, decoded: dict[str, Callable[[int], np.ndarray]], n: int) -> dict:
    """Mean and largest absolute difference of the first ``n`` front crops as each peer
    decodes them (``decoded[name](i)``: HWC uint8) against ours; and, for scale, of ours
    re-encoded by Pillow at quality 75 (its default: what both peers store for an image that
    is not a file-backed JPEG, MDS for any such image) and 95 (LitData's docs' advice), decoded again."""
    import io

    from monobev_data.pipeline.format.stream import open_dataset
    from PIL import Image

    ours = []
    for it in open_dataset(url, images=("front",)):
        ours.append(it["front"])
        if len(ours) == n:
            break

    def diff(arrays) -> dict:
        d = [np.abs(a.astype(np.int16) - o.astype(np.int16)) for a, o in zip(arrays, ours)]
        return {"mean_abs": round(float(np.mean([x.mean() for x in d])), 4), "max_abs": int(max(x.max() for x in d))}

    def reencoded(quality: int):
        for o in ours:
            buf = io.BytesIO()
            Image.fromarray(o).save(buf, format="JPEG", quality=quality)
            yield np.asarray(Image.open(buf).convert("RGB"))

    out = {}
    for name, get in decoded.items():
        arrays = [get(i) for i in range(len(ours))]
        bad = next(((a.shape, a.dtype) for a, o in zip(arrays, ours) if a.shape != o.shape or a.dtype != np.uint8), None)
        if bad:
            raise ValueError(f"{name} decoded a front crop as {bad[0]} {bad[1]}; ours are {ours[0].shape} uint8, "
                             "and only like arrays can be compared")
        out[name] = diff(arrays)
    for q in (75, 95):
        out[f"ours re-encoded, quality {q}"] = diff(reencoded(q))
    return out


def clean_mds_shared_memory() -> None:
    """MDS keeps its per-dataset state in named shared memory, which a killed run leaves behind."""
    try:
        from streaming.base.util import clean_stale_shared_memory

        clean_stale_shared_memory()
    except Exception:  # noqa: BLE001 - best effort; a fresh local dir avoids the clash anyway
        pass


def mds_dataset(transform: Callable[[dict], dict], **kw):
    """``streaming.StreamingDataset(**kw)`` whose items are ``transform(stored sample)``
    (MDS has no transform argument: its docs subclass ``__getitem__``)."""
    from streaming import StreamingDataset

    class MDSItems(StreamingDataset):
        def __getitem__(self, i):
            return transform(super().__getitem__(i))

    return MDSItems(**kw)


MDS_FORK_NOTE = ("mds: the S3 client that fetched index.json in the main process (StreamingDataset.__init__) stays on "
                 "each stream's downloader and is inherited by every forked DataLoader worker with its open keep-alive "
                 "connection (its __getstate__ drops it only when pickled, for spawn), so two workers can share one "
                 "socket (a run through the proxy failed on garbled samples; MDS checks no hash by default). moto alone "
                 "closes every connection, so it cannot show there. The bench drops that client in each worker "
                 "(worker_init_fn), as spawn would")


def mds_fresh_client(_worker_id: int) -> None:
    """DataLoader ``worker_init_fn`` for MDS over S3: each worker makes its own S3 client (see ``MDS_FORK_NOTE``)."""
    import torch.utils.data

    for stream in torch.utils.data.get_worker_info().dataset.streams:
        downloader = getattr(stream, "_downloader", None)
        if hasattr(downloader, "_s3_client"):
            downloader._s3_client = None


def litdata_dataset(input_dir: str, transform: Callable[[dict], dict], **kw):
    import litdata

    return litdata.StreamingDataset(input_dir, transform=transform, **kw)


LITDATA_HTTP_NOTE = ("litdata: its chunk GETs go through obstore with client options of its own, which replace obstore's "
                     "environment (AWS_ALLOW_HTTP) and lack allow_http, so an http:// endpoint fails every chunk "
                     "(reqwest BadScheme); the bench adds allow_http=True to those options "
                     "(litdata.streaming.downloader._OBSTORE_CLIENT_OPTIONS), nothing else")


def litdata_allow_http() -> None:
    """Let LitData's obstore path use a plain-http endpoint (see ``LITDATA_HTTP_NOTE``); its
    workers fork after this and inherit it. Real S3 is https and needs none of it."""
    from litdata.streaming import downloader

    downloader._OBSTORE_CLIENT_OPTIONS["allow_http"] = True


def data_files(folder: Path) -> tuple[int, int]:
    """(shards or chunks, their bytes) of a peer's folder: what an epoch downloads, its index aside."""
    data = [p for p in Path(folder).rglob("*") if p.is_file() and p.suffix in (".mds", ".bin")]
    return len(data), sum(p.stat().st_size for p in data)
