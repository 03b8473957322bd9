"""What a run trained on: each dataset's URL, version and content digest, and the top-view frame.

A run records them in ``config.json`` and every checkpoint (``TrainConfig.datasets`` and
``TrainConfig.top_frame``). The content digest (:func:`..format.versions.shards_digest`: the
sha256 of every file the version lists) is what the feature cache is keyed on and what a
``--resume`` must match, so a dataset re-converted in place with other labels is never
trained on through stale features. The frame says in which bird's-eye window BR-3 learned
its top boxes: a checkpoint's boxes are only meaningful on data in the same frame.
"""

from __future__ import annotations

from monobev_data.pipeline.format.versions import identity_of, public_url, read_version
from monobev_data.pipeline.geometry.targets import KITTI_TOP_FRAME, SAV_TOP_FRAME
from monobev_data.pipeline.storage.store import DEFAULT_IO_TIMEOUT_S, IoBudget, Store

# the top-view frame of each converted dataset's top boxes (pipeline/convert/samples.py)
DATASET_FRAMES = {"kitti": KITTI_TOP_FRAME, "sav": SAV_TOP_FRAME}
DATASET_LABELS = {"kitti": "KITTI", "sav": "SAV"}


def versions_for(urls: list[str], version) -> list[int | None]:
    """One version per URL from an int/None (the same for all) or a list (one each)."""
    if isinstance(version, (list, tuple)):
        if len(version) != len(urls):
            raise ValueError(f"{len(version)} versions for {len(urls)} datasets: give one version per URL")
        return list(version)
    return [version] * len(urls)


def data_records(urls: list[str], version=None, io_timeout: float = DEFAULT_IO_TIMEOUT_S) -> list[dict]:
    """``[{url, version, digest, dataset}]`` of the versions of ``urls`` that a reader opens
    now (``version``: None for the current one, an int, or one per URL), their manifests
    read within one ``io_timeout`` budget. Where a stream is open, :func:`stream_records`
    has them without reading again."""
    budget = IoBudget(io_timeout)
    return [_record(url, read_version(Store(url, budget), v)) for url, v in zip(urls, versions_for(urls, version))]


def stream_records(ds) -> list[dict]:
    """:func:`data_records` of what an open stream (:class:`..pipeline.format.stream.ShardStream`)
    reads, from the manifests it holds."""
    return [_record(u, m) for u, m in zip(ds.urls, ds.manifests)]


def _record(url: str, manifest: dict) -> dict:
    return {**identity_of(public_url(url), manifest), "dataset": manifest.get("dataset")}


def frame_of(records: list[dict]) -> str | None:
    """The top-view frame(s) of these datasets, ``+``-joined when they differ; None if unknown."""
    frames = sorted({DATASET_FRAMES.get(r.get("dataset")) for r in records} - {None})
    return "+".join(frames) or None


def label_of(records: list[dict]) -> str:
    """``SAV``, ``KITTI``, ``KITTI+SAV``: the datasets by name, for log lines."""
    return "+".join(sorted({DATASET_LABELS.get(r.get("dataset"), str(r.get("dataset"))) for r in records}))


def frame_fits(trained: str | None, data: str | None) -> bool:
    """True if every frame of ``data`` is one ``trained`` learned (unknown on either side: True)."""
    if trained is None or data is None:
        return True
    return set(data.split("+")) <= set(trained.split("+"))


def check_frame(checkpoint, trained: str | None, records: list[dict], what: str) -> None:
    """ValueError (one line, with what to run instead) if a checkpoint whose BR-3 learned
    top boxes in frame ``trained`` would be used (``what``) on data in another frame."""
    data = frame_of(records)
    if frame_fits(trained, data):
        return
    urls = " ".join(f"--data {r['url']}" for r in records)
    raise ValueError(f"{checkpoint}: its BR-3 learned top boxes in the {trained} frame, the data is in the {data} "
                     f"frame, so {what} would use boxes in the wrong window: fine-tune stage 1 into it first "
                     f"(`monobev-data train stage1 --init {checkpoint} {urls} --out RUN_DIR`) and use RUN_DIR/best.pt")


def describe(records: list[dict]) -> list[str]:
    """One line per dataset: ``data: URL version N digest 0123456789ab``."""
    return [f"data: {r['url']} version {r['version']} digest {r['digest'][:16]}" for r in records]
