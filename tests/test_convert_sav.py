"""`convert sav` end to end: the SDPN crop window on the real pair, folders, streaming plan, bad input."""

import json
import tarfile

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from builders import rejects, rows as table_rows
from builders import sav_folder, sav_line, tars, tree_bytes
from monobev_data import schemas
from monobev_data.pipeline import convert as C
from monobev_data.pipeline.convert.plan import plan_sav
from monobev_data.pipeline.sources.discover import sav_source
from monobev_data.pipeline.cli import app

runner = CliRunner()


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


def test_real_pair_sdpn_window(sav_root, tmp_path):
    out = tmp_path / "out"
    r = run("convert", "sav", sav_root / "sample_data.txt", out, "--image-format", "png", "--workers", 1)
    assert r.exit_code == 0, r.output
    (row,) = table_rows(out)
    # 0.535, 0.503, 0.618, 0.544 of 1920x1080 -> int(): the SDPN reference window
    assert row["crop_window"] == [int(0.535 * 1920), int(0.503 * 1080), int(0.618 * 1920), int(0.544 * 1080)] == [1027, 543, 1186, 587]
    assert row["image_size"] == [1920, 1080] and row["distance"] == 20.367 and row["yaw_deg"] == 229.76
    np.testing.assert_allclose(row["top_box"], [2 * 0.549 - 1, 2 * 0.021 - 1, 2 * 0.679 - 1, 2 * 0.190 - 1])
    np.testing.assert_allclose(row["front_box"], [2 * 0.535 - 1, 2 * 0.503 - 1, 2 * 0.618 - 1, 2 * 0.544 - 1])
    assert row["target_mask"] == [False] * 8 and row["vehicle_id"] == "000694048" and row["top_box_frame"] == "sav_birdseye"
    front = cv2.imread(str(sav_root / "004190.jpg"))
    top = cv2.imread(str(sav_root / "004190_b.jpg"))
    (shard,) = tars(out)
    with tarfile.open(shard) as tf:
        assert tf.getnames() == ["sav_sample_data_0000000.front.png", "sav_sample_data_0000000.json", "sav_sample_data_0000000.top.png"]
        got_f = cv2.imdecode(np.frombuffer(tf.extractfile("sav_sample_data_0000000.front.png").read(), np.uint8), cv2.IMREAD_COLOR)
        got_t = cv2.imdecode(np.frombuffer(tf.extractfile("sav_sample_data_0000000.top.png").read(), np.uint8), cv2.IMREAD_COLOR)
    np.testing.assert_array_equal(got_f, cv2.resize(front[543:587, 1027:1186], (224, 224), interpolation=cv2.INTER_LINEAR))
    tw = [int(0.549 * 1920), int(0.021 * 1080), int(0.679 * 1920), int(0.190 * 1080)]
    np.testing.assert_array_equal(got_t, cv2.resize(top[tw[1]:tw[3], tw[0]:tw[2]], (224, 224), interpolation=cv2.INTER_LINEAR))
    # the folder form finds the same annotation file
    r = run("convert", "sav", sav_root, tmp_path / "out2", "--image-format", "png", "--workers", 1)
    assert r.exit_code == 0 and tars(tmp_path / "out2")[0].read_bytes() == shard.read_bytes()


def _tree(tmp_path):
    a = [sav_line(f"{i:06d}.jpg", f"{i:06d}_b.jpg", vid=v) for i in range(4) for v in range(3)]
    b = [sav_line(f"img/{i:06d}.jpg", f"img/{i:06d}_b.jpg", vid=v, front=(0.5, 0.1, 0.9, 0.3)) for i in range(3) for v in range(2)]
    sav_folder(tmp_path / "src" / "run_a", a)
    sav_folder(tmp_path / "src" / "run_b", b)
    return tmp_path / "src"


def test_recursive_folder_plan_and_determinism(tmp_path):
    src = _tree(tmp_path)
    root, files = sav_source(str(src))
    tasks = plan_sav(root, files, "train", C.Options("sav", shard_size=5))
    # frames never split: run_a's 3-line frames give shards of 6; run_b's 2-line frames follow
    assert [t.planned for t in tasks] == [6, 6, 6]
    assert [[u.rel for u in t.units] for t in tasks] == [["run_a/annotations.txt"]] * 2 + [["run_b/annotations.txt"]]
    outs = []
    for i, w in enumerate((1, 2)):
        out = tmp_path / f"o{i}"
        r = run("convert", "sav", src, out, "--shard-size", 5, "--workers", w)
        assert r.exit_code == 0, r.output
        outs.append(out)
    assert tree_bytes(outs[0], records=False) == tree_bytes(outs[1], records=False)
    rows = table_rows(outs[0])
    assert len(rows) == 18 and len({r["key"] for r in rows}) == 18
    assert {r["frame"] for r in rows if r["source"] == "run_b/annotations.txt"} == {f"run_b/img/{i:06d}.jpg" for i in range(3)}
    assert [r["object_index"] for r in rows[:4]] == [0, 1, 2, 3]
    for r in rows:
        schemas.validate(schemas.sample_of_row(r), schemas.SAMPLE_SCHEMA)


def test_bad_lines_skip_and_fail(tmp_path):
    lines = [
        sav_line("000000.jpg", "000000_b.jpg"),
        sav_line("../outside.jpg", "000000_b.jpg"),
        sav_line("000001.jpg", "000001_b.jpg", front=(0.5, 0.2, 0.4, 0.6)),
        sav_line("missing.jpg", "000000_b.jpg"),
        "garbage line",
        sav_line("000002.jpg", "000002_b.jpg", front=(0.100, 0.2, 0.104, 0.6)),  # int() window has zero width
    ]
    src = sav_folder(tmp_path / "src", lines)
    (src / "missing.jpg").unlink(missing_ok=True)
    out = tmp_path / "out"
    r = run("convert", "sav", src, out, "--workers", 1)
    assert r.exit_code == 1 and not (out / "manifest.json").exists()
    assert r.output.strip().splitlines()[-1].endswith("annotations.txt:2: frontal frame path '../outside.jpg' escapes the source folder")
    r = run("convert", "sav", src, out, "--workers", 1, "--on-error", "skip")
    assert r.exit_code == 0, r.output
    got = rejects(out)
    assert [x["line"] for x in got] == [2, 3, 5, 4, 6]
    reasons = " | ".join(x["reason"] for x in got)
    for frag in ("escapes the source folder", "inverted", "expected 14 comma-separated fields", "frontal frame missing.jpg: file not found", "is empty after clipping"):
        assert frag in reasons
    m = json.loads((out / "manifest.json").read_text())
    assert m["samples"] == 1 and m["rejected"] == {"objects": 5, "files": 0}


def test_plan_streams_large_annotation_file_in_bounded_units(tmp_path):
    """Planning keeps byte ranges only: 50k lines -> a handful of tasks, each one range."""
    ann = tmp_path / "big.txt"
    with open(ann, "w") as f:
        for i in range(50_000):
            f.write(sav_line(f"{i // 5:06d}.jpg", f"{i // 5:06d}_b.jpg", vid=i) + "\n")
    root, files = sav_source(str(ann))
    assert files == ["big.txt"] and root.root == str(tmp_path)
    tasks = plan_sav(root, files, "train", C.Options("sav", shard_size=4096))
    assert sum(t.planned for t in tasks) == 50_000 and len(tasks) == 13
    assert all(len(t.units) == 1 for t in tasks)
    # ranges tile the file exactly, cut at frame boundaries (multiples of 5 lines)
    assert tasks[0].units[0].start == 0 and tasks[-1].units[0].end == ann.stat().st_size
    assert all(a.units[0].end == b.units[0].start for a, b in zip(tasks, tasks[1:]))
    assert all(t.units[0].first_line % 5 == 0 for t in tasks)


def test_every_source_file_is_read_once(tmp_path, monkeypatch):
    """Planning reads the annotation (and KITTI label) files; the tasks get those bytes
    from the staging area, so no source file is read twice."""
    from collections import Counter

    from builders import car, kitti_tree
    from monobev_data.pipeline.storage.store import Store

    reads: Counter = Counter()
    for method in ("read_bytes", "read_range", "open", "read_many"):
        orig = getattr(Store, method)

        def counted(self, name, *a, _orig=orig, **kw):
            for n in (name if isinstance(name, list) else [name]):
                if str(tmp_path / "src") in self.path(n) or str(tmp_path / "k") in self.path(n):
                    reads[n] += 1
            return _orig(self, name, *a, **kw)

        monkeypatch.setattr(Store, method, counted)
    lines = [sav_line(f"{i:06d}.jpg", f"{i:06d}_b.jpg", vid=v) for i in range(4) for v in range(3)]
    sav_folder(tmp_path / "src", lines)
    C.convert_sav(tmp_path / "src", tmp_path / "out", C.Options("sav", shard_size=5), workers=1, progress=False)
    assert reads["annotations.txt"] == 1 and max(reads.values()) == 1, reads
    reads.clear()
    kitti_tree(tmp_path / "k", {f"{i:06d}": [car(5, 5, 50, 50)] for i in range(3)})
    C.convert_kitti(tmp_path / "k", tmp_path / "kout", C.Options("kitti", shard_size=2), workers=1, progress=False)
    labels = {n: c for n, c in reads.items() if "label_2" in n}
    assert len(labels) == 3 and set(labels.values()) == {1} and max(reads.values()) == 1, reads
