"""The general writer: samples made by a user's code, in the format convert writes."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

import monobev_data
from builders import rows
from monobev_data.pipeline.cli import app
from monobev_data.pipeline.sources import kitti


def _frame_samples(root, frame: str, split: str = "train"):
    """(sample, crop) of every labeled object of a KITTI frame, the way a user would build them."""
    t = root / "training"
    img = cv2.imread(str(t / "image_2" / f"{frame}.png"))
    P2 = kitti.parse_calib((t / "calib" / f"{frame}.txt").read_bytes(), "calib")["P2"]
    out = []
    for i, line in enumerate((t / "label_2" / f"{frame}.txt").read_text().splitlines()):
        o = kitti.parse_label_line(line, "label", i)
        if o.cls == "DontCare":
            continue
        sample, window = monobev_data.crop_sample(
            frame=frame, split=split, source=f"training/label_2/{frame}.txt", object_index=i, cls=o.cls, bbox=o.bbox,
            image_size=(img.shape[1], img.shape[0]), dimensions_hwl=o.dimensions_hwl, location=o.location,
            rotation_y=o.rotation_y, alpha=o.alpha, truncated=o.truncated, occluded=o.occluded, P2=P2)
        out.append((sample, monobev_data.crop(img, window)))
    return out


def test_the_writer_writes_what_convert_writes(kitti_root, tmp_path):
    r = CliRunner().invoke(app, ["convert", "kitti", str(kitti_root), str(tmp_path / "conv"), "--workers", "1"])
    assert r.exit_code == 0, r.output
    with monobev_data.writer(tmp_path / "mine", dataset="kitti", split="train") as w:
        for f in sorted(p.stem for p in (kitti_root / "training/label_2").glob("*.txt")):
            for sample, crop in _frame_samples(kitti_root, f):
                assert w.add(sample, front=crop)
    a, b = (json.loads((tmp_path / d / "manifest.json").read_text()) for d in ("conv", "mine"))
    assert [s["sha256"] for s in a["shards"]] == [s["sha256"] for s in b["shards"]]  # the same tar, byte for byte
    assert [s["table"]["sha256"] for s in a["shards"]] == [s["table"]["sha256"] for s in b["shards"]]
    assert a["samples"] == b["samples"] == 10 and b["out_of_range"] == a["out_of_range"]
    assert CliRunner().invoke(app, ["verify", str(tmp_path / "mine")]).exit_code == 0
    assert len(list(monobev_data.open_dataset(str(tmp_path / "mine")))) == 10 == len(rows(tmp_path / "mine"))
    log = CliRunner().invoke(app, ["log", str(tmp_path / "mine")]).output
    assert "version 1" in log and "create" in log


@pytest.fixture
def samples(kitti_root):
    return _frame_samples(kitti_root, "000001")


def _refused(tmp_path, samples, edit, message):
    (sample, crop), *_ = samples
    sample = dict(sample)
    files = edit(sample, crop)
    with monobev_data.writer(tmp_path / "o", dataset="kitti") as w:
        with pytest.raises(ValueError, match=message) as e:
            w.add(sample, files if isinstance(files, dict) else None, front=None if isinstance(files, dict) else crop)
        assert "\n" not in str(e.value)
        w.add(*samples[1][:1], front=samples[1][1])  # the run goes on
    return json.loads((tmp_path / "o" / "manifest.json").read_text())


@pytest.mark.parametrize("edit, message", [
    (lambda s, c: s.pop("target"), r"^sample 'kitti_000001_000': does not match the sample schema: \$: missing field 'target'"),
    (lambda s, c: s.pop("P2"), r"has no field 'P2' \(give None where the samples have no value\)"),
    (lambda s, c: s.update(object_index="3"), r"\$.object_index: expected integer, got str"),
    (lambda s, c: s.update(key="a.b"), r"key.*does not match"),
    (lambda s, c: s.update(dataset="sav"), r"dataset 'sav', this writer writes 'kitti'"),
    (lambda s, c: s.update(split="a/b"), r"is not a plain name"),
    (lambda s, c: {"front.jpg": cv2.imencode(".jpg", cv2.resize(c, (100, 100)))[1].tobytes()},
     r"front.jpg is a 100x100 JPG, crops are 224x224 JPG"),
    (lambda s, c: {"front.jpg": cv2.imencode(".png", c)[1].tobytes()}, r"front.jpg is a 224x224 PNG, crops are 224x224 JPG"),
    (lambda s, c: {"front.jpg": b"not an image"}, r"front.jpg: not a PNG or JPEG file"),
    (lambda s, c: {"front.jpg": cv2.imencode(".jpg", c)[1].tobytes(), "depth.png": b"x"}, r"crops \['depth.png', 'front.jpg'\]"),
])
def test_a_bad_sample_is_refused_with_one_line(tmp_path, samples, edit, message):
    m = _refused(tmp_path, samples, edit, message)
    assert m["samples"] == 1


def test_keys_are_unique_in_a_run_and_across_versions(tmp_path, samples):
    out = tmp_path / "o"
    with monobev_data.writer(out, dataset="kitti") as w:
        w.add(samples[0][0], front=samples[0][1])
        with pytest.raises(ValueError, match="key given twice in this run"):
            w.add(samples[0][0], front=samples[0][1])
    with monobev_data.writer(out, dataset="kitti", append=True) as w:
        with pytest.raises(ValueError, match=rf"^kitti_000001_000: already committed in version 1 of {out}"):
            w.add(samples[0][0], front=samples[0][1])
        w.add(samples[1][0], front=samples[1][1])
    with monobev_data.writer(out, dataset="kitti", append=True, on_duplicate="skip") as w:
        assert [w.add(s, front=c) for s, c in samples] == [False, False, True]
    m = json.loads((out / "manifest.json").read_text())
    assert m["commit"] == 3 and m["samples"] == 3 and [s["commit"] for s in m["shards"]] == [1, 2, 3]


def test_a_failing_block_commits_nothing(tmp_path, samples):
    out = tmp_path / "o"
    with monobev_data.writer(out, dataset="kitti") as w:
        w.add(samples[0][0], front=samples[0][1])
    before = (out / "manifest.json").read_bytes()
    with pytest.raises(RuntimeError, match="boom"):
        with monobev_data.writer(out, dataset="kitti") as w:
            w.add(samples[1][0], front=samples[1][1])
            raise RuntimeError("boom")
    assert (out / "manifest.json").read_bytes() == before and not (out / "_lock.json").exists()
    assert not list(out.rglob("*.tmp-*"))  # the open shard's temporary file went with the block
    assert CliRunner().invoke(app, ["verify", str(out)]).exit_code == 0


def test_the_writer_refuses_what_convert_refuses(tmp_path, samples):
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="not empty and not a monobev-shards dataset"):
        monobev_data.writer(tmp_path / "mine", dataset="kitti").__enter__()
    assert sorted(p.name for p in (tmp_path / "mine").iterdir()) == ["notes.txt"]
    with pytest.raises(ValueError, match="dataset 'nuscenes' not supported"):
        monobev_data.writer(tmp_path / "o", dataset="nuscenes")
    with pytest.raises(ValueError, match="on_duplicate 'maybe' not allowed"):
        monobev_data.writer(tmp_path / "o", dataset="kitti", on_duplicate="maybe")
    with pytest.raises(ValueError, match="split name 'a b' is not a plain name"):
        monobev_data.writer(tmp_path / "o", dataset="kitti", split="a b")
    with pytest.raises(ValueError, match="shard size 0 must be >= 1"):
        monobev_data.writer(tmp_path / "o", dataset="kitti", shard_size=0)


def test_shards_roll_over_at_the_shard_size(tmp_path, kitti_root):
    out = tmp_path / "o"
    with monobev_data.writer(out, dataset="kitti", shard_size=2) as w:
        for f in ("000001", "000004"):
            for s, c in _frame_samples(kitti_root, f):
                w.add(s, front=c)
    m = json.loads((out / "manifest.json").read_text())
    assert [s["samples"] for s in m["shards"]] == [2, 2, 1] and [s["index"] for s in m["shards"]] == [0, 1, 2]


def test_every_public_name_is_importable_from_the_top():
    for name in monobev_data.__all__:
        assert getattr(monobev_data, name) is not None, name
    assert "register_webdataset_fsspec" in dir(monobev_data) and "writer" in dir(monobev_data)
    from monobev_data import hf_features, register_webdataset_fsspec  # noqa: F401
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        monobev_data.nope  # noqa: B018


def test_crop_sample_refuses_an_empty_window():
    with pytest.raises(ValueError, match=r"object 0 of frame '000000': crop window .* is empty after clipping"):
        monobev_data.crop_sample(frame="000000", cls="Car", bbox=(500, 10, 600, 50), image_size=(320, 120),
                                 dimensions_hwl=(1.5, 1.6, 3.9), location=(1.0, 1.6, 20.0), rotation_y=0.0,
                                 P2=list(np.eye(3, 4).ravel()))

