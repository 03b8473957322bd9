"""The peers of the stream benchmarks: MosaicML Streaming (MDS) and LitData, written from
our shards' bytes and read back, from a local folder (``stream_speed.py``) or from S3
(``remote_speed.py``).

Every peer stores the same three columns per sample (front and top JPEG bytes, the JSON
annotation as text), uncompressed, and hands each stored sample to ``transform`` (the
stream benchmark's decode + augment + tensors), so that only the readers differ.
Both packages are optional (``.[bench]``): ``available()`` names the ones importable.
(Not ``peers.py``: the repository root is itself a package, importable under its checkout
folder's name, and a checkout named ``peers`` shadowed the module.)
"""

from __future__ import annotations

import importlib.util
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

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
