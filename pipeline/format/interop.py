"""Stock readers of the tar shards: the types Hugging Face ``datasets`` should give them.

``datasets.load_dataset("webdataset", data_files=tars)`` infers each column's type from the
first few samples of the first shard: a field those samples lack (SAV's ``distance`` in a
KITTI-first list, KITTI's ``P2`` in an SAV-first one), or a list they all leave empty
(``out_of_range``), comes out as null and a later shard fails to cast or loses the field
without a word. :func:`hf_features` declares every type from the sample schema instead, so
the one-liner works on any folder this tool writes, KITTI, SAV and both mixed::

    from monobev_data import hf_features
    ds = datasets.load_dataset("webdataset", data_files=tars, features=hf_features(KITTI, SAV), split="train")
"""

from __future__ import annotations

from monobev_data import schemas

from ..storage.store import Store
from .versions import read_version


def _feature(arrow: str):
    import datasets  # optional: the stock reader of the caller's choice

    scalar = {"string": "string", "int64": "int64", "float64": "float64", "bool": "bool"}
    if arrow.startswith("list<"):
        return datasets.Sequence(datasets.Value(scalar[arrow[5:-1]]))
    return datasets.Value(scalar[arrow])


def hf_features(*urls, version: int | None = None):
    """``datasets.Features`` of the tar shards of the datasets at ``urls`` (folders or URLs):
    ``__key__``, ``__url__``, ``json`` (every sample field with its schema type; a field a
    sample lacks reads as None) and one ``Image`` per crop member the datasets hold
    (``front.jpg``; SAV also ``top.jpg``; ``.png`` for PNG crops)."""
    import datasets

    if not urls:
        raise ValueError("hf_features needs at least one dataset folder or URL")
    members = set()
    for url in urls:
        m = read_version(Store(str(url)), version)
        ext = m["options"].get("image_format", "jpg") if isinstance(m.get("options"), dict) else "jpg"
        members.add(f"front.{ext}")
        if m["dataset"] == "sav":
            members.add(f"top.{ext}")
    props = schemas.load(schemas.SAMPLE_SCHEMA)["properties"]
    fields = {"__key__": datasets.Value("string"), "__url__": datasets.Value("string")}
    fields.update({name: datasets.Image() for name in sorted(members)})
    fields["json"] = {k: _feature(p["x-arrow"]) for k, p in sorted(props.items())}
    return datasets.Features(fields)
