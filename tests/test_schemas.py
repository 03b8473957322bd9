"""The schema files are the contract: the validator, the Arrow schema, stock readers."""

import json

import pyarrow as pa
import pytest

from builders import car, kitti_tree, tars
from monobev_data import schemas
from monobev_data.pipeline import convert as C


def test_every_field_documents_unit_or_type():
    props = schemas.load(schemas.SAMPLE_SCHEMA)["properties"]
    assert {"key", "dataset", "split", "frame", "object_index", "class", "image_size", "front_box_px", "front_box",
            "top_box", "location", "dimensions_hwl", "rotation_y", "alpha", "truncated", "occluded", "difficulty",
            "distance", "yaw_deg", "target", "target_mask", "P2"} <= set(props)
    for name, p in props.items():
        assert p["description"] and p["x-arrow"], name
    assert props["rotation_y"]["x-unit"] == "rad" and props["location"]["x-unit"] == "m" and props["yaw_deg"]["x-unit"] == "deg"
    assert props["target"]["x-shape"] == [8] and props["P2"]["x-shape"] == [12]


def test_arrow_schema_is_derived_from_the_file():
    s = schemas.arrow_schema()
    doc = schemas.load(schemas.SAMPLE_SCHEMA)
    assert s.names == sorted(doc["properties"]) + list(doc["x-table-columns"])
    assert s.names[-4:] == ["shard", "members", "member_bytes", "member_crc32"] == list(schemas.table_columns())
    assert s.field("target").type == pa.list_(pa.float64()) and s.field("object_index").type == pa.int64()
    assert s.field("member_crc32").type == pa.list_(pa.int64()) and not s.field("shard").nullable
    assert s.metadata[b"monobev.sample_schema"] == b"monobev-sample/2"


def test_optional_fields_are_absent_never_null():
    """Version 2: a field a dataset lacks is left out of <key>.json, so one field never has
    two types across datasets (Hugging Face infers one type per column)."""
    doc = schemas.load(schemas.SAMPLE_SCHEMA)
    optional = {k for k, p in doc["properties"].items() if p.get("x-optional")}
    assert optional == set(doc["properties"]) - set(doc["required"])
    assert {"distance", "yaw_deg", "location", "rotation_y", "P2"} <= optional
    for k in optional:
        assert "null" not in (doc["properties"][k]["type"] if isinstance(doc["properties"][k]["type"], list)
                              else [doc["properties"][k]["type"]]), k


@pytest.mark.parametrize("mutate, message", [
    (lambda d: d.pop("key"), "missing field 'key'"),
    (lambda d: d.update(extra=1), "unexpected field 'extra'"),
    (lambda d: d.update(target=[0.0] * 7), r"\$.target: 7 items < 8"),
    (lambda d: d.update(difficulty=3), r"\$.difficulty: 3 not in"),
    (lambda d: d.update(key="a.b"), "does not match"),
    (lambda d: d.update(object_index=True), "expected integer, got bool"),
    (lambda d: d.update(top_box="x"), r"\$.top_box: expected array, got str"),
    (lambda d: d.update(distance=None), r"\$.distance: expected number, got NoneType"),
])
def test_validator_rejects(mutate, message, tmp_path):
    src = kitti_tree(tmp_path / "k", {"000000": [car(5, 5, 50, 50)]})
    C.convert_kitti(src, tmp_path / "o", C.Options("kitti"), workers=1, progress=False)
    import tarfile
    with tarfile.open(tars(tmp_path / "o")[0]) as tf:
        sample = json.loads(tf.extractfile("kitti_000000_000.json").read())
    schemas.validate(sample, schemas.SAMPLE_SCHEMA)
    mutate(sample)
    with pytest.raises(ValueError, match=message):
        schemas.validate(sample, schemas.SAMPLE_SCHEMA)


def test_hugging_face_datasets_reads_the_shards(tmp_path, monkeypatch):
    datasets = pytest.importorskip("datasets")
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_DATASETS_CACHE", str(tmp_path / "hf"))
    src = kitti_tree(tmp_path / "k", {"000000": [car(5, 5, 50, 50), car(60, 10, 120, 60)]})
    C.convert_kitti(src, tmp_path / "o", C.Options("kitti"), workers=1, progress=False)
    ds = datasets.load_dataset("webdataset", data_files={"train": [str(p) for p in tars(tmp_path / "o")]}, split="train",
                               cache_dir=str(tmp_path / "hf"))
    assert ds.num_rows == 2 and ds[1]["__key__"] == "kitti_000000_001"
    assert ds[0]["front.jpg"].size == (224, 224) and ds[0]["json"]["class"] == "Car"


def test_shard_writer_validates_per_its_setting(tmp_path):
    from monobev_data.pipeline.format.shards import ShardWriter
    from monobev_data.pipeline.storage.store import Store

    src = kitti_tree(tmp_path / "k", {"000000": [car(5, 5, 50, 50)]})
    C.convert_kitti(src, tmp_path / "o", C.Options("kitti"), workers=1, progress=False)
    import tarfile
    with tarfile.open(tars(tmp_path / "o")[0]) as tf:
        good = json.loads(tf.extractfile("kitti_000000_000.json").read())
    bad = {**good, "key": "second", "difficulty": 7}
    w = ShardWriter(Store(str(tmp_path)), "x", 0, validate="all")
    w.add(good, {})
    with pytest.raises(ValueError, match="difficulty"):
        w.add(bad, {})
    w.abort()
    w = ShardWriter(Store(str(tmp_path)), "y", 0)  # "first": the first sample is checked
    with pytest.raises(ValueError, match="difficulty"):
        w.add({**bad, "key": "first"}, {})
    w.abort()
    assert not list(tmp_path.rglob(".*tmp*"))


def test_the_format_page_documents_every_field():
    from conftest import ROOT

    page = (ROOT / "schemas" / "README.md").read_text()
    doc = schemas.load(schemas.SAMPLE_SCHEMA)
    for name in list(doc["properties"]) + list(doc["x-table-columns"]):
        assert f"| `{name}` |" in page, name
    for name in schemas.load(schemas.MANIFEST_SCHEMA)["required"]:
        assert f"`{name}`" in page, name
    for formula in ("X = x / 40", "Z = (z - 50) / 50", "u = x / 40", "v = 1 - z / 50", "int(rel * size)", "floor(x1)"):
        assert formula in page, formula


def test_code_cites_the_format_page_not_a_file_outside_the_repository():
    from conftest import ROOT

    hits = [f"{p.relative_to(ROOT)}:{i}" for top in ("pipeline", "train", "schemas") for p in (ROOT / top).rglob("*.py")
            for i, line in enumerate(p.read_text().splitlines(), 1)
            if "SPEC" in line or "shared/data" in line or "../shared" in line]
    assert not hits, hits
