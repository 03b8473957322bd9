"""`convert kitti` end to end: real sample frames, stock readers, determinism, bad input."""

import json
import tarfile

import cv2
import numpy as np
import pytest
import webdataset as wds
from typer.testing import CliRunner

from builders import car, kitti_tree, n_rejected, rejects, rows, tars, tree_bytes
from monobev_data import schemas
from monobev_data.pipeline import convert as C
from monobev_data.pipeline.cli import app

runner = CliRunner()


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


def table(out):
    return rows(out)


@pytest.fixture(scope="module")
def real_out(tmp_path_factory):
    from conftest import KITTI_SAMPLE
    if not KITTI_SAMPLE.exists():
        pytest.skip(f"real sample data not present at {KITTI_SAMPLE}")
    out = tmp_path_factory.mktemp("kitti_out")
    r = run("convert", "kitti", KITTI_SAMPLE, out, "--workers", 1, "--image-format", "png")
    assert r.exit_code == 0, r.output
    return out


def test_real_manifest(real_out):
    m = json.loads((real_out / "manifest.json").read_text())
    schemas.validate(m, schemas.MANIFEST_SCHEMA)
    assert m["format"] == "monobev-shards" and m["version"] == 3 and m["commit"] == 1 and m["dataset"] == "kitti"
    # 000000: 1 Pedestrian; 000001: Truck Car Cyclist; 000002: Misc Car; 000003: Car; 000004: 2 Car; 000005: Pedestrian
    assert m["samples"] == 10 and m["splits"] == {"train": {"samples": 10, "shards": 1}}
    assert m["rejected"] == {"objects": 0, "files": 0} and m["rejects"] == [] and m["dontcare"] == 4 + 2 + 5 + 4
    # 000001's Truck is 12.34 m long: L = (12.34 - 3.5) / 3.5 > 1, counted, not clipped
    assert m["out_of_range"]["L"] == 1 and m["out_of_range"]["samples"] == 1


def test_real_fields_hand_computed(real_out):
    rows = {r["key"]: r for r in table(real_out)}
    assert "DontCare" not in {r["class"] for r in rows.values()}
    p = rows["kitti_000000_000"]
    # Pedestrian 0.00 0 -0.20 712.40 143.00 810.73 307.92 1.89 0.48 1.20 1.84 1.47 8.41 0.01
    assert p["image_size"] == [1224, 370] and p["class"] == "Pedestrian" and p["object_index"] == 0
    np.testing.assert_allclose(p["front_box"], [2 * 712.40 / 1224 - 1, 2 * 143.00 / 370 - 1, 2 * 810.73 / 1224 - 1, 2 * 307.92 / 370 - 1])
    assert p["crop_window"] == [712, 143, 811, 308]
    np.testing.assert_allclose(p["target"], [1.84 / 40, (1.47 - 2) / 2, (8.41 - 50) / 50, (0.48 - 1.5) / 1.5, (1.20 - 3.5) / 3.5, (1.89 - 1.5) / 1.5, np.sin(0.01), np.cos(0.01)])
    assert p["target_mask"] == [True] * 8 and p["difficulty"] == 0
    assert p["location"] == [1.84, 1.47, 8.41] and p["dimensions_hwl"] == [1.89, 0.48, 1.20]
    assert p["P2"][0] == pytest.approx(707.0493) and p["top_box_frame"] == "kitti_bev_80x100m"
    assert p["source"] == "training/label_2/000000.txt" and p["shard"] == m_shard(real_out, 0)
    assert {rows[k]["image_size"][0] for k in rows if not k.startswith("kitti_000000")} == {1242}
    # difficulty: Truck 32.85 px tall, unoccluded -> moderate; Car 21.58 px -> ignored; Cyclist occluded 3 -> ignored
    assert [rows[f"kitti_000001_{i:03d}"]["difficulty"] for i in range(3)] == [1, -1, -1]
    assert rows["kitti_000001_000"]["out_of_range"] == ["L"]
    for r in rows.values():
        schemas.validate(schemas.sample_of_row(r), schemas.SAMPLE_SCHEMA)
    assert "distance" not in schemas.sample_of_row(p) and p["distance"] is None  # absent in JSON, null in the table


def m_shard(out, i: int) -> str:
    return json.loads((out / "manifest.json").read_text())["shards"][i]["name"]


def test_real_crops_are_the_window(real_out, kitti_root):
    img = cv2.imread(str(kitti_root / "training/image_2/000000.png"))
    with tarfile.open(real_out / m_shard(real_out, 0)) as tf:
        names = tf.getnames()
        crop = cv2.imdecode(np.frombuffer(tf.extractfile("kitti_000000_000.front.png").read(), np.uint8), cv2.IMREAD_COLOR)
        info = tf.getmember("kitti_000000_000.json")
    assert names == sorted(names) and info.mtime == 0 and info.uid == 0 and info.uname == ""
    want = cv2.resize(img[143:308, 712:811], (224, 224), interpolation=cv2.INTER_LINEAR)
    assert crop.shape == (224, 224, 3)
    np.testing.assert_array_equal(crop, want)


def test_stock_webdataset_reads_shards(real_out):
    ds = wds.WebDataset([str(p) for p in tars(real_out)], shardshuffle=False).decode("rgb")
    samples = list(ds)
    assert len(samples) == 10
    s = samples[0]
    assert s["__key__"] == "kitti_000000_000" and s["front.png"].shape == (224, 224, 3)
    assert s["json"]["key"] == s["__key__"]


def test_deterministic_bytes_any_worker_count(kitti_root, tmp_path):
    outs = []
    for i, workers in enumerate((1, 1, 2)):
        out = tmp_path / f"o{i}"
        r = run("convert", "kitti", kitti_root, out, "--workers", workers, "--shard-size", 3)
        assert r.exit_code == 0, r.output
        outs.append(out)
    first = tree_bytes(outs[0], records=False)
    assert len(tars(outs[0])) >= 3  # several shards, frames never split
    for o in outs[1:]:
        assert tree_bytes(o, records=False) == first  # the manifest too; a version record differs in its time only
    m = json.loads((outs[0] / "manifest.json").read_text())
    assert sum(s["samples"] for s in m["shards"]) == 10
    assert all(s["samples"] >= 3 for s in m["shards"][:-1])


def test_splits_and_classes(kitti_root, tmp_path):
    src = tmp_path / "kitti"
    (src / "ImageSets").mkdir(parents=True)
    (src / "training").symlink_to(kitti_root / "training")
    (src / "ImageSets/train.txt").write_text("000000\n000002\n")
    (src / "ImageSets/val.txt").write_text("000004\n")
    other = tmp_path / "mine.txt"
    other.write_text("000001\n")
    out = tmp_path / "out"
    r = run("convert", "kitti", src, out, "--split", "train,val", "--split-file", other, "--classes", "Car,Pedestrian", "--workers", 1)
    assert r.exit_code == 0, r.output
    m = json.loads((out / "manifest.json").read_text())
    assert {k: v["samples"] for k, v in m["splits"].items()} == {"train": 2, "val": 2, "mine": 1}
    assert [p.name.rsplit("-", 1)[0] for p in tars(out)] == ["mine-000000", "train-000000", "val-000000"]
    rows = table(out)
    assert {r["class"] for r in rows} == {"Car", "Pedestrian"}  # 000002's Misc is filtered, not rejected
    assert n_rejected(m) == 0
    r = run("convert", "kitti", src, tmp_path / "o2", "--split", "nope")
    assert r.exit_code == 1 and "ImageSets/nope.txt: no such split list" in r.output
    r = run("convert", "kitti", src, tmp_path / "o3", "--classes", "Car,Bus")
    assert r.exit_code == 2 and "unknown class 'Bus'" in r.output


def test_empty_label_file_is_a_frame_without_samples(tmp_path):
    src = kitti_tree(tmp_path / "k", {"000000": [], "000001": [car(10, 10, 60, 50)]})
    r = run("convert", "kitti", src, tmp_path / "out", "--workers", 1)
    assert r.exit_code == 0, r.output
    assert [row["key"] for row in table(tmp_path / "out")] == ["kitti_000001_000"]


BAD = [
    # (what to break, expected fragment of the one-line error)
    ("wrong field count", "label_2/000001.txt:2: expected 15 or 16 fields, got 5"),
    ("non-numeric", "label_2/000001.txt:2: field 'x1' is not a number"),
    ("unknown class", "label_2/000001.txt:2: unknown class 'Spaceship'"),
    ("degenerate after clipping", "label_2/000001.txt:2: crop window (160, 10, 160, 40) is empty after clipping"),
    ("missing calib", "calib/000001.txt: file not found"),
    ("missing image", "image_2/000001.png: file not found"),
    ("truncated image", "image_2/000001.png: truncated PNG"),
    ("not an image", "image_2/000001.png: not a PNG or JPEG file"),
]


def _broken_tree(tmp_path, what):
    line2 = {"wrong field count": "Car 0 0 1 2", "non-numeric": car(10, 10, 60, 50).replace("10.00", "ten", 1),
             "unknown class": car(10, 10, 60, 50, cls="Spaceship"), "degenerate after clipping": car(170, 10, 200, 40)}.get(what, car(70, 10, 120, 60))
    src = kitti_tree(tmp_path / "k", {"000000": [car(5, 5, 50, 50)], "000001": [car(10, 10, 60, 50), line2], "000002": [car(20, 20, 80, 70)]})
    t = src / "training"
    if what == "missing calib":
        (t / "calib/000001.txt").unlink()
    elif what == "missing image":
        (t / "image_2/000001.png").unlink()
    elif what == "truncated image":
        data = (t / "image_2/000001.png").read_bytes()
        (t / "image_2/000001.png").write_bytes(data[: len(data) // 2])
    elif what == "not an image":
        (t / "image_2/000001.png").write_bytes(b"hello")
    return src


@pytest.mark.parametrize("what, message", BAD)
def test_bad_input_fail_is_one_line_and_commits_nothing(tmp_path, what, message):
    src = _broken_tree(tmp_path, what)
    out = tmp_path / "out"
    r = run("convert", "kitti", src, out, "--workers", 1)
    assert r.exit_code == 1
    lines = [ln for ln in r.output.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and message in lines[0], r.output
    assert "Traceback" not in r.output
    assert not (out / "manifest.json").exists() and not list(out.glob("tables/*"))


@pytest.mark.parametrize("what, message", BAD)
def test_bad_input_skip_converts_the_rest(tmp_path, what, message):
    src = _broken_tree(tmp_path, what)
    out = tmp_path / "out"
    r = run("convert", "kitti", src, out, "--workers", 1, "--on-error", "skip")
    assert r.exit_code == 0, r.output
    m = json.loads((out / "manifest.json").read_text())
    got = rejects(out)
    assert n_rejected(m) == len(got) >= 1
    assert m["rejected"]["files"] == sum(1 for x in got if x["line"] is None)
    rejects_ = got
    r0 = rejects_[0]
    where = f"{r0['file']}:{r0['line']}" if r0["line"] else r0["file"]
    assert message in f"{where}: {r0['reason']}"  # the same one line --on-error fail prints
    keys = [row["key"] for row in table(out)]
    assert "kitti_000000_000" in keys and "kitti_000002_000" in keys
    frame_level = what.startswith(("missing", "truncated", "not an"))
    assert ("kitti_000001_000" in keys) != frame_level  # a bad object spares its frame's other objects


def test_convert_library_api_errors(tmp_path):
    with pytest.raises(ValueError, match="on_error 'ignore' not allowed"):
        C.Options("kitti", on_error="ignore")
    with pytest.raises(FileNotFoundError, match="training/label_2: no such folder"):
        C.convert_kitti(tmp_path, tmp_path / "o", C.Options("kitti"))


def test_bad_input_in_a_worker_process_is_the_same_one_line_error(tmp_path):
    src = _broken_tree(tmp_path, "non-numeric")
    r = run("convert", "kitti", src, tmp_path / "out", "--workers", 2, "--shard-size", 1)
    assert r.exit_code == 1 and "label_2/000001.txt:2: field 'x1' is not a number" in r.output
    assert "Traceback" not in r.output and not (tmp_path / "out/manifest.json").exists()


def test_output_that_is_a_file_or_unwritable_is_one_line(tmp_path, kitti_root, monkeypatch):
    f = tmp_path / "afile"
    f.write_text("")
    r = run("convert", "kitti", kitti_root, f, "--workers", 1)
    assert r.exit_code == 1 and r.output.strip().endswith("afile: exists and is not a folder") and "Traceback" not in r.output

    def full(self, name, data):
        raise OSError(28, "No space left on device", self.path(name))

    monkeypatch.setattr("monobev_data.pipeline.storage.store.Store.write_bytes", full)
    r = run("convert", "kitti", kitti_root, tmp_path / "out", "--workers", 1)
    assert r.exit_code == 1 and "No space left on device" in r.output and "Traceback" not in r.output
    assert not (tmp_path / "out/manifest.json").exists()


class InProcess:
    """A pool that runs each job here as it is submitted and records (job, pool size)."""

    submitted: list = []

    def __init__(self, n, **kw):
        self.n = n

    def __enter__(self):
        return self

    def __exit__(self, *a):
        return False

    def submit(self, fn, *args, **kw):
        from concurrent.futures import Future

        self.submitted.append((fn.__name__, self.n))
        f = Future()
        f.set_result(fn(*args, **kw))
        return f

    def shutdown(self, wait=True):
        self.submitted.append(("shutdown", wait))


@pytest.fixture
def in_process_pool(monkeypatch):
    from monobev_data.pipeline.convert import executors

    monkeypatch.setattr(InProcess, "submitted", [])
    monkeypatch.setattr(executors, "ProcessPoolExecutor", InProcess)
    return InProcess.submitted


def test_one_shard_keeps_every_worker_busy_with_the_same_bytes(kitti_root, tmp_path, in_process_pool):
    """Fewer shards than workers: the shard's parts run in the pool and the driver writes
    the shard from them in order, byte for byte what one process writes."""
    one, two = tmp_path / "one", tmp_path / "two"
    assert run("convert", "kitti", kitti_root, one, "--workers", 1).exit_code == 0  # no pool
    r = run("convert", "kitti", kitti_root, two, "--workers", 2)
    assert r.exit_code == 0, r.output
    assert tree_bytes(one, records=False) == tree_bytes(two, records=False)
    # once the last part's result is in, the pool is told to wind down while the shard is written
    assert in_process_pool[-1] == ("shutdown", False)
    jobs = in_process_pool[:-1]
    assert {name for name, _ in jobs} == {"part_job"} and len(jobs) >= 4 and {n for _, n in jobs} == {2}


def test_the_driver_lets_go_of_each_part_once_appended(kitti_root, tmp_path, in_process_pool, monkeypatch):
    """A shard's parts pass through the driver one at a time: holding every appended part
    until the shard is done kept the whole shard's bytes in the driver's memory."""
    import weakref

    from monobev_data.pipeline.convert import executors
    from monobev_data.pipeline.format.shards import ShardWriter

    made, alive_before = [], []
    job, add = executors.part_job, ShardWriter.add_part

    def part_job(*a):
        r = job(*a)
        made.append(weakref.ref(r))
        return r

    def add_part(self, members, rows):
        k = len(alive_before)
        alive_before.append(sum(ref() is not None for ref in made[:k]))
        add(self, members, rows)

    monkeypatch.setattr(executors, "part_job", part_job)
    monkeypatch.setattr(ShardWriter, "add_part", add_part)
    assert run("convert", "kitti", kitti_root, tmp_path / "o", "--workers", 2).exit_code == 0
    assert len(made) >= 4 and len(alive_before) == len(made)  # the in-process pool made every part first
    assert alive_before == [0] * len(made)  # each appended part was freed before the next was appended


def _eight_frames(tmp_path):
    return kitti_tree(tmp_path / "k", {f"{i:06d}": [car(5, 5, 50, 50), car(60, 20, 120, 80)] for i in range(8)})


def test_the_last_shards_run_as_parts_after_the_whole_ones(tmp_path, in_process_pool):
    """More shards than workers: all but the last ``workers`` run whole, those last ones as
    parts queued behind them (so no worker idles while the last shards finish); the bytes
    are one process's."""
    src = _eight_frames(tmp_path)
    one, two = tmp_path / "one", tmp_path / "two"
    assert run("convert", "kitti", src, one, "--workers", 1, "--shard-size", 4).exit_code == 0
    assert not in_process_pool  # one worker: no pool
    r = run("convert", "kitti", src, two, "--workers", 2, "--shard-size", 4)
    assert r.exit_code == 0, r.output
    assert tree_bytes(one, records=False) == tree_bytes(two, records=False) and len(tars(two)) == 4
    names = [name for name, _ in in_process_pool]
    # 4 shards of 2 frames: 2 whole, then the last 2 as their 2 parts each, then the wind-down
    assert names == ["task_and_sidecar"] * 2 + ["part_job"] * 4 + ["shutdown"]


def test_planned_without_parts_every_shard_runs_whole_with_the_same_bytes(tmp_path, in_process_pool):
    """``tail_parts=False`` (what tools/bench/parts_speed.py times the parts against): no
    task is cut, every one runs whole in the pool, and the bytes are the same."""
    src = _eight_frames(tmp_path)
    for name, tail_parts in (("parts", True), ("whole", False)):
        C.convert_kitti(str(src), str(tmp_path / name), C.Options("kitti", shard_size=4), workers=2, progress=False,
                        tail_parts=tail_parts)
    names = [name for name, _ in in_process_pool]
    assert names == ["task_and_sidecar"] * 2 + ["part_job"] * 4 + ["shutdown"] + ["task_and_sidecar"] * 4
    assert tree_bytes(tmp_path / "parts", records=False) == tree_bytes(tmp_path / "whole", records=False)


@pytest.mark.parametrize("frame", ["000000", "000007"])
def test_bad_input_in_a_whole_or_a_parted_shard_fails_the_run(tmp_path, frame):
    """Real worker processes: a bad label in a shard that runs whole (the first) or in parts
    (the last) is the same one-line error, and nothing is committed."""
    src = _eight_frames(tmp_path)
    (src / f"training/label_2/{frame}.txt").write_text(car(5, 5, 50, 50) + "\nCar 0 0 1 2\n")
    out = tmp_path / "out"
    r = run("convert", "kitti", src, out, "--workers", 2, "--shard-size", 4)
    assert r.exit_code == 1 and f"label_2/{frame}.txt:2:" in r.output, r.output
    assert "Traceback" not in r.output and not (out / "manifest.json").exists()


def test_parts_partition_a_task_in_the_weights_proportions():
    from monobev_data.pipeline.convert.parts import PART_WEIGHTS, cut
    from monobev_data.pipeline.convert.plan import Planned, _cut

    units = [Planned(unit=f"{i:06d}", objects=1 + i % 3, digest=b"", read=None) for i in range(400)]
    (task,) = _cut(units, "train", 10_000, parts=cut)
    flat = [u for part in task.parts for u in part]
    assert tuple(flat) == task.units and len(task.parts) == len(PART_WEIGHTS)
    sizes = [sum(1 + int(u) % 3 for u in part) for part in task.parts]
    total = sum(sizes)
    # each cut lands on the first unit that reaches its share, so a part is off by less than one unit (<= 3 objects)
    for size, w in zip(sizes, PART_WEIGHTS):
        assert abs(size - total * w / sum(PART_WEIGHTS)) < 3
    assert sizes[-1] * 6 < sizes[0]  # the last parts are the small ones: workers finish together


def test_a_task_of_few_units_has_a_part_per_unit():
    from monobev_data.pipeline.convert.parts import PART_WEIGHTS, cut
    from monobev_data.pipeline.convert.plan import Planned, _cut

    units = [Planned(unit=f"{i:06d}", objects=2, digest=b"", read=None) for i in range(len(PART_WEIGHTS) - 1)]
    (task,) = _cut(units, "train", 10_000, parts=cut)
    assert task.parts == tuple((u.unit,) for u in units)
    (plain,) = _cut(units, "train", 10_000)  # planned without a cut: the task runs whole
    assert plain.parts == () and plain.units == task.units
