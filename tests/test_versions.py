"""Versions: append, pinned reads, a commit killed at every step, concurrent writers,
vacuum, and the folders and manifests a run must not trust or touch."""

from __future__ import annotations

import fcntl
import json
import os
import random
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from builders import car, kitti_tree, rejects, rows, tree_bytes
from monobev_data.pipeline import convert as C
from monobev_data.pipeline.cli import app
from monobev_data.pipeline.format import versions as V
from monobev_data.pipeline.format.manifest import digest_of
from monobev_data.pipeline.format.stream import open_dataset
from monobev_data.pipeline.storage.store import Store

runner = CliRunner()


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


def samples(url, version=None) -> list[tuple]:
    return sorted((x["__key__"], x["front"].tobytes(), json.dumps(x["json"], sort_keys=True))
                  for x in open_dataset(str(url), version=version))


def frames(ids, z0=20.0) -> dict:
    return {f: [car(5 + i, 5, 60 + i, 50, z=z0 + i), car(70, 10, 120, 60, cls="Van", z=30.0 + i)] for i, f in enumerate(ids)}


@pytest.fixture
def sources(tmp_path):
    """Three KITTI-format captures with distinct frame ids (and one bad object in b)."""
    a = kitti_tree(tmp_path / "a", frames(["000000", "000001", "000002", "000003"]))
    bf = frames(["000010", "000011"])
    bf["000011"].append("Car 0.00 0 x")  # a bad line: a reject with --on-error skip
    b = kitti_tree(tmp_path / "b", bf)
    c = kitti_tree(tmp_path / "c", frames(["000020", "000021", "000022"], z0=40.0))
    return a, b, c


def convert(src, out, *extra):
    r = run("convert", "kitti", src, out, "--workers", 1, "--shard-size", 4, "--on-error", "skip", *extra)
    assert r.exit_code == 0, r.output
    return r


# --- append ---------------------------------------------------------------------------------

def test_append_twice_and_read_every_version_as_the_runs_that_made_it(sources, tmp_path):
    a, b, c = sources
    out = tmp_path / "out"
    convert(a, out)
    v1_files = {n: (out / n).read_bytes() for n in V.read_record(Store(str(out)), 1)["added"]}
    convert(b, out, "--append")
    (c / "ImageSets").mkdir()
    (c / "ImageSets/val.txt").write_text("000020\n000021\n000022\n")
    r = convert(c, out, "--append", "--split", "val")  # a new split
    assert "version 3 (append)" in r.output
    fresh = {}
    for name, src, extra in (("a", a, ()), ("b", b, ()), ("c", c, ("--split", "val"))):
        convert(src, tmp_path / f"fresh_{name}", *extra)
        fresh[name] = samples(tmp_path / f"fresh_{name}")
    assert samples(out, version=1) == fresh["a"]
    assert samples(out, version=2) == sorted(fresh["a"] + fresh["b"])
    assert samples(out) == samples(out, version=3) == sorted(fresh["a"] + fresh["b"] + fresh["c"])
    assert {n: (out / n).read_bytes() for n in v1_files} == v1_files  # the committed files untouched
    m = json.loads((out / "manifest.json").read_text())
    assert [(s["split"], s["index"], s["commit"]) for s in m["shards"]] == [
        ("train", 0, 1), ("train", 1, 1), ("train", 2, 2), ("val", 0, 3), ("val", 1, 3)]  # after the committed ones
    assert m["splits"] == {"train": {"samples": 12, "shards": 3}, "val": {"samples": 6, "shards": 2}}
    assert m["rejected"] == {"objects": 1, "files": 0} and len(rejects(out)) == 1  # b's bad line, carried along
    assert len(rows(out)) == m["samples"] == 18  # a stock reader of tables/ sees the current version
    log = run("log", out).output.splitlines()
    assert [ln.split()[:2] + ln.split()[3:4] for ln in log] == [["version", "3", "append"], ["version", "2", "append"],
                                                                ["version", "1", "create"]]
    assert log[0].endswith("(current)") and "+2/-0 shards" in log[0]
    assert run("verify", out).exit_code == 0 and run("verify", out, "--version", 1).exit_code == 0


def test_duplicate_keys_are_refused_or_skipped(sources, tmp_path):
    a, b, _ = sources
    out = tmp_path / "out"
    convert(a, out)
    convert(b, out, "--append")
    before = tree_bytes(out)
    r = run("convert", "kitti", a, out, "--workers", 1, "--append")
    err = [ln for ln in r.output.splitlines() if ln.startswith("error:")]
    assert r.exit_code == 1 and err == [f"error: kitti_000000_000: already committed in version 1 of {out} "
                                        "(--on-duplicate skip leaves such samples out)"]
    assert tree_bytes(out) == before
    r = run("convert", "kitti", b, out, "--workers", 1, "--append", "--on-duplicate", "skip")
    assert r.exit_code == 0 and "nothing to commit: every frame of SRC is committed already (2 frames skipped)" in r.output
    assert tree_bytes(out) == before
    mixed = kitti_tree(tmp_path / "mixed", {**frames(["000000"]), **frames(["000099"])})
    r = run("convert", "kitti", mixed, out, "--workers", 1, "--append", "--on-duplicate", "skip")
    assert r.exit_code == 0 and "skipped 1 frame already committed" in r.output
    keys = [k for k, *_ in samples(out)]
    assert len(keys) == len(set(keys)) == 8 + 4 + 2 and "kitti_000099_000" in keys
    r = run("convert", "kitti", a, out, "--workers", 1, "--append", "--on-duplicate", "maybe")
    assert r.exit_code == 2 and "'maybe' is not one of" in r.output


@pytest.mark.parametrize("option, message", [
    (("--quality", "80"), "committed with --quality 95, this run has 80: an append must match it"),
    (("--image-format", "png"), "committed with --image-format jpg, this run has png: an append must match it"),
])
def test_an_append_must_match_the_format(sources, tmp_path, option, message):
    a, b, _ = sources
    out = tmp_path / "out"
    convert(a, out)
    r = run("convert", "kitti", b, out, "--workers", 1, "--append", *option)
    assert r.exit_code == 1 and r.output.strip() == f"error: {out}: {message}"


def test_an_append_into_a_new_folder_creates_it(sources, tmp_path):
    r = convert(sources[0], tmp_path / "new", "--append")
    assert "version 1 (create)" in r.output


def test_an_identical_rerun_commits_nothing_and_a_replace_keeps_the_old_version(sources, tmp_path):
    a = sources[0]
    out = tmp_path / "out"
    convert(a, out)
    before = tree_bytes(out)
    r = convert(a, out)
    assert "nothing to commit: the run gave exactly the committed shards; " in r.output and tree_bytes(out) == before
    old = samples(out)
    r = run("convert", "kitti", a, out, "--workers", 1, "--shard-size", 2)
    assert r.exit_code == 0 and "version 2 (replace)" in r.output
    assert samples(out, version=1) == old == samples(out)  # the same samples, packed otherwise
    assert len(list((out / "shards").iterdir())) == 4 and len(list((out / "_history/shards").iterdir())) == 2
    assert run("verify", out, "--version", 1).exit_code == 0


# --- a commit killed at every step ------------------------------------------------------------

_CONVERT = """
import sys
from monobev_data.pipeline.convert import Options, convert_kitti
src, out, size, append = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4] == "1"
convert_kitti(src, out, Options("kitti", shard_size=size, on_error="skip"), workers=1, progress=False, resume=True,
              append=append)
"""


def _convert_process(src, out, size, append, **env):
    return subprocess.run([sys.executable, "-c", _CONVERT, str(src), str(out), str(size), "1" if append else "0"],
                          env={**os.environ, **env}, capture_output=True, text=True, timeout=120)


@pytest.mark.slow
@pytest.mark.parametrize("append", [False, True], ids=["replace", "append"])
def test_a_commit_killed_at_every_step_leaves_a_whole_dataset(sources, tmp_path, append):
    a, b, _ = sources
    base = tmp_path / "base"
    convert(a, base)
    src, size = (b, 4) if append else (b, 3)  # replace: b's frames instead of a's
    staged = tmp_path / "staged"
    shutil.copytree(base, staged)
    r = _convert_process(src, staged, size, append, MONOBEV_FAULT_STEP="1")  # every task done, killed at its commit point
    assert r.returncode == -9, r.stderr
    trace = tmp_path / "trace"
    done = tmp_path / "done"
    shutil.copytree(staged, done)
    assert _convert_process(src, done, size, append, MONOBEV_FAULT_TRACE=str(trace)).returncode == 0
    steps = trace.read_text().splitlines()
    labels = [s.split(" ", 1)[1] for s in steps]
    assert labels[0].startswith("record version 2") and "manifest" in labels
    assert any(x.startswith("retire") for x in labels) != append  # a replace retires the old files
    old, new = samples(base), samples(done)
    new_rows = len(rows(done))
    for k in range(1, len(steps) + 1):
        out = tmp_path / f"k{k}"
        shutil.copytree(staged, out)
        r = _convert_process(src, out, size, append, MONOBEV_FAULT_STEP=str(k))
        assert r.returncode == -9, (k, r.stderr)
        got = samples(out)
        assert got == (old if k <= labels.index("manifest") + 1 else new), (k, labels[k - 1])  # whole: old or new
        committed = k > 1
        v = run("verify", out)
        if not committed:
            assert v.exit_code == 0, (k, v.output)  # the staging area is noted, nothing else
            assert len(rows(out)) == len(old)
        r = run("verify", out, "--repair")
        assert r.exit_code == 0, (k, labels[k - 1], r.output)
        assert samples(out) == (new if committed else old)
        assert len(rows(out)) == (new_rows if committed else len(old))  # stock readers: exactly the manifest's rows
        if committed:
            assert json.loads((out / "manifest.json").read_text())["commit"] == 2
            assert len(rejects(out)) == len(rejects(done))  # the rejects belong to the commit
        assert run("verify", out).exit_code == 0


# --- one writer at a time; the commit point is conditional ---------------------------------------

def test_a_second_appender_fails_or_waits_for_the_first(sources, tmp_path):
    a, b, _ = sources
    out = tmp_path / "out"
    convert(a, out)
    fd = os.open(out / "_lock.json", os.O_RDWR | os.O_CREAT)
    fcntl.flock(fd, fcntl.LOCK_EX)
    os.pwrite(fd, json.dumps({"host": "elsewhere", "pid": 4242, "since": "2026-12-21T00:00:00+00:00"}).encode(), 0)
    r = run("convert", "kitti", b, out, "--workers", 1, "--append")
    assert r.exit_code == 1 and "another conversion is writing this folder (host elsewhere, pid 4242" in r.output
    assert "--retry-on-conflict waits" in r.output

    def release():
        time.sleep(1.0)
        os.unlink(out / "_lock.json")  # as a holder does when it lets go
        os.close(fd)

    t = threading.Thread(target=release)
    t.start()
    r = run("convert", "kitti", b, out, "--workers", 1, "--append", "--retry-on-conflict", "--on-error", "skip")
    t.join()
    assert r.exit_code == 0 and "version 2 (append)" in r.output, r.output


def test_the_commit_point_has_one_winner(tmp_path, s3_bucket):
    for url in (str(tmp_path / "local"), f"{s3_bucket}/commit-point"):
        out = Store(url)
        out.makedirs()
        m = {"format": "monobev-shards", "version": 3, "commit": 1, "samples": 0, "shards": [], "rejects": [], "tool_version": "x"}
        rec = V.build_record(1, {**m}, None, operation="create", command={"name": "test"})
        V.create_record(out, rec)
        with pytest.raises(V.CommitConflict, match="version 1 was committed by another writer"):
            V.create_record(out, {**rec, "time": "later"})
        assert json.loads(out.read_bytes("_versions/00000001.json"))["time"] == rec["time"]


def test_two_appenders_to_s3(sources, tmp_path, s3_bucket):
    a, b, c = sources
    url = f"{s3_bucket}/two-appenders"
    C.convert_kitti(a, url, C.Options("kitti", shard_size=4, on_error="skip"), workers=1, progress=False)
    results: dict = {}

    def append(name, src, retry):
        try:
            results[name] = C.convert_kitti(src, url, C.Options("kitti", shard_size=4, on_error="skip"), workers=1,
                                            progress=False, append=True, retry_on_conflict=retry).manifest["commit"]
        except ValueError as e:
            results[name] = str(e)

    threads = [threading.Thread(target=append, args=("b", b, True)), threading.Thread(target=append, args=("c", c, True))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(results.values()) == [2, 3]  # both committed, one after the other
    assert len(samples(url)) == 8 + 4 + 6
    results.clear()
    threads = [threading.Thread(target=append, args=(n, kitti_tree(tmp_path / n, frames([f"0009{i}"])), False))
               for i, n in enumerate(("d", "e"))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    won = sorted(v for v in results.values() if isinstance(v, int))
    lost = [v for v in results.values() if isinstance(v, str)]
    assert won in ([4], [4, 5])  # the first commits; the second either came after it or was refused
    assert all(v.startswith(f"{url}/_lock.json: another conversion is writing this folder") and "\n" not in v for v in lost)
    assert len(samples(url)) == 8 + 4 + 6 + 2 * len(won)


# --- vacuum, pinned readers ----------------------------------------------------------------------

def test_vacuum_keeps_exactly_the_retained_versions_files(sources, tmp_path):
    a = sources[0]
    out = tmp_path / "out"
    convert(a, out)
    for size in (2, 6):  # three versions, no shard in common
        assert run("convert", "kitti", a, out, "--workers", 1, "--shard-size", size).exit_code == 0
    v1, v2 = samples(out, version=1), samples(out, version=2)
    listed = {n: {f["name"] for f in V.read_record(Store(str(out)), n)["manifest"]["shards"]} for n in (1, 2, 3)}
    r = run("vacuum", out, "--keep", 2)
    assert r.exit_code == 0 and r.output.count("would delete _history/") == 4 and "rerun with --yes" in r.output
    assert samples(out, version=1) == v1  # a dry run deletes nothing
    r = run("vacuum", out, "--keep", 2, "--yes")
    assert r.exit_code == 0 and "deleted 4 files" in r.output and "of versions 1;" in r.output  # its tars and tables
    history = {str(p.relative_to(out / "_history")) for p in (out / "_history").rglob("*") if p.is_file()}
    assert {n for n in history if n.endswith(".tar")} == listed[2] - listed[3]
    assert samples(out, version=2) == v2 and run("verify", out, "--version", 2).exit_code == 0
    r = run("head", out, "--version", 1)
    assert r.exit_code == 1 and r.output.strip().endswith("version 1 was vacuumed (its files are deleted; "
                                                          "`monobev-data log` lists the versions kept)")
    assert "(vacuumed)" in run("log", out).output.splitlines()[-1]
    for bad in (("--keep", 0), ("--older-than", "soon"), ()):
        r = run("vacuum", out, *bad)
        assert r.exit_code == 2, (bad, r.output)


def test_a_reader_keeps_its_version_across_newer_commits(sources, tmp_path):
    a = sources[0]
    out = tmp_path / "out"
    convert(a, out)
    old = samples(out)
    it = iter(open_dataset(str(out)))  # the current version, 1
    first = [next(it)["__key__"] for _ in range(3)]
    for size in (2, 6):  # two newer versions move version 1's files to the history
        assert run("convert", "kitti", a, out, "--workers", 1, "--shard-size", size).exit_code == 0
    rest = [x["__key__"] for x in it]
    assert sorted(first + rest) == [k for k, *_ in old]


def test_a_reader_pinned_to_an_older_version_survives_a_vacuum_of_others(sources, tmp_path):
    a = sources[0]
    out = tmp_path / "out"
    convert(a, out)
    for size in (2, 6):
        assert run("convert", "kitti", a, out, "--workers", 1, "--shard-size", size).exit_code == 0
    it = iter(open_dataset(str(out), version=2))
    first = [next(it)["__key__"]]
    r = run("vacuum", out, "--keep", 1, "--yes")  # drops versions 1 and 2
    assert r.exit_code == 0
    with pytest.raises(FileNotFoundError, match="was its version vacuumed"):
        list(it)  # its files are gone: one line, not a half-read
    assert first


# --- folders and manifests that are not to be trusted or touched -----------------------------------

def test_a_folder_of_someone_elses_files_is_refused_untouched(sources, tmp_path):
    out = tmp_path / "photos"
    out.mkdir()
    (out / "photos-202401.tar").write_bytes(b"mine")
    r = run("convert", "kitti", sources[0], out, "--workers", 1)
    assert r.exit_code == 1 and r.output.strip() == (f"error: {out}: not empty and not a monobev-shards dataset "
                                                      "(it holds 'photos-202401.tar'): convert into a new or empty folder")
    assert sorted(p.name for p in out.iterdir()) == ["photos-202401.tar"]  # no lock, no staging area


def test_user_files_in_a_dataset_folder_survive_every_run(sources, tmp_path):
    a, b, _ = sources
    out = tmp_path / "out"
    convert(a, out)
    mine = {"shards/my-backup.tar": b"backup", "tables/results.parquet": b"results", "photos-202401.tar": b"photos",
            ".report.tmp-1": b"report", "_staging/notes.txt": b"notes"}
    for name, data in mine.items():
        (out / name).parent.mkdir(parents=True, exist_ok=True)
        (out / name).write_bytes(data)
    (b / "training/label_2/000010.txt").write_text("Car 0.00 0 x\n")
    r = run("convert", "kitti", b, out, "--workers", 1)  # fails on a bad frame
    assert r.exit_code == 1
    assert run("convert", "kitti", b, out, "--workers", 1, "--shard-size", 2, "--on-error", "skip").exit_code == 0
    assert run("convert", "kitti", a, out, "--workers", 1, "--append").exit_code == 0
    assert {n: (out / n).read_bytes() for n in mine} == mine
    v = run("verify", out)
    assert v.exit_code == 1 and "extra: shards/my-backup.tar" in v.output and "extra: tables/results.parquet" in v.output


def test_random_byte_flips_in_the_manifest_never_pass(sources, tmp_path):
    out = tmp_path / "out"
    convert(sources[1], out)
    data = (out / "manifest.json").read_bytes()
    good = json.loads(data)
    rng = random.Random(0)
    accepted = 0
    for _ in range(80):
        flipped = bytearray(data)
        i = rng.randrange(len(flipped))
        flipped[i] ^= 1 << rng.randrange(8)
        (out / "manifest.json").write_bytes(bytes(flipped))
        try:
            got = V.read_version(Store(str(out)))
        except ValueError:
            continue
        assert got == good  # only a flip that leaves the content as it was (none here) may pass
        accepted += 1
    assert accepted == 0


@pytest.mark.parametrize("edit, message", [
    (lambda m: m["rejected"].update(objects=5), "'rejected' is .*, its shard records add up to"),
    (lambda m: m["splits"]["train"].update(samples=99), "'splits' is .*, its shard records add up to"),
    (lambda m: m.update(dontcare=m["dontcare"] + 1), "'dontcare' is"),
    (lambda m: m["out_of_range"].update(samples=7), "'out_of_range' is"),
    (lambda m: m["shards"][0].update(split="other"), "'splits' is"),
])
def test_edited_totals_are_refused_even_with_a_new_digest(sources, tmp_path, edit, message):
    out = tmp_path / "out"
    convert(sources[1], out)
    m = json.loads((out / "manifest.json").read_text())
    edit(m)
    m["digest"] = digest_of(m)
    (out / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(ValueError, match=message):
        V.read_version(Store(str(out)))
    assert run("verify", out).exit_code == 1


def _as_version_2(m: dict, rejects_bytes: bytes) -> dict:
    import hashlib
    v2 = {k: v for k, v in m.items() if k not in ("commit", "digest")}
    v2["version"] = 2
    v2["shards"] = [{k: (sum(v.values()) if k == "rejected" else v) for k, v in s.items() if k != "commit"} for s in m["shards"]]
    v2["rejected"] = sum(m["rejected"].values())
    v2["rejects"] = {"name": "rejects.jsonl", "lines": rejects_bytes.count(b"\n"), "bytes": len(rejects_bytes),
                     "sha256": hashlib.sha256(rejects_bytes).hexdigest()}
    v2["integrity"] = {"members": "crc32"}
    return v2


def test_a_version_2_manifest_cannot_stand_in_for_a_version_3_one(sources, tmp_path):
    out = tmp_path / "out"
    convert(sources[1], out)
    m = json.loads((out / "manifest.json").read_text())
    (out / "manifest.json").write_text(json.dumps(_as_version_2(m, b"")))
    with pytest.raises(ValueError, match="a version 2 manifest in a folder with version records .* that is not its version 0"):
        V.read_version(Store(str(out)))


def test_a_version_2_folder_is_version_0_of_its_history(sources, tmp_path):
    a, b, _ = sources
    out = tmp_path / "out"
    convert(b, out)
    m = json.loads((out / "manifest.json").read_text())
    lines = b"".join(ln.encode() + b"\n" for ln in (json.dumps(x, sort_keys=True) for x in rejects(out)))
    shutil.rmtree(out / "_versions")
    shutil.rmtree(out / "rejects")
    (out / "rejects.jsonl").write_bytes(lines)
    (out / "manifest.json").write_text(json.dumps(_as_version_2(m, lines)))
    v0 = samples(out)
    assert run("verify", out).exit_code == 0 and "version 0" in run("log", out).output
    convert(a, out, "--append")
    assert samples(out, version=0) == v0 and len(samples(out)) == len(v0) + 8
    log = run("log", out).output.splitlines()
    assert [ln.split()[1] for ln in log] == ["1", "0"] and "import" in log[1]
    assert run("verify", out).exit_code == 0 and len(rejects(out)) == 1  # rejects.jsonl stays listed


def test_resume_on_s3_compares_the_content(sources, tmp_path, s3_bucket):
    import fsspec

    url = f"{s3_bucket}/resume-content"
    a = sources[0]
    C.convert_kitti(a, url, C.Options("kitti", shard_size=4), workers=1, progress=False)
    fs = fsspec.filesystem("s3")
    name = json.loads(fs.cat_file(f"{url[5:]}/manifest.json"))["shards"][0]["name"]
    data = bytearray(fs.cat_file(f"{url[5:]}/{name}"))
    data[700] ^= 0x01  # same size, one bit
    fs.pipe_file(f"{url[5:]}/{name}", bytes(data))
    assert run("verify", url).exit_code == 1
    rep = C.convert_kitti(a, url, C.Options("kitti", shard_size=4), workers=1, progress=False, resume=True)
    assert rep.kept == 1 and rep.written == 1  # the changed shard is redone, the other kept
    assert run("verify", url).exit_code == 0


def test_a_staging_area_without_its_journal_is_still_ours(sources, tmp_path):
    """A run killed after it staged a file but before its journal: the folder is still ours."""
    out = tmp_path / "out"
    (out / "_staging/plan").mkdir(parents=True)
    (out / "_staging/plan/train-000000.src").write_bytes(b"staged label bytes")
    convert(sources[0], out)
    assert not (out / "_staging").exists() and run("verify", out).exit_code == 0
    (tmp_path / "theirs/_staging").mkdir(parents=True)
    (tmp_path / "theirs/_staging/notes.txt").write_text("not ours")
    r = run("convert", "kitti", sources[0], tmp_path / "theirs", "--workers", 1)
    assert r.exit_code == 1 and "it holds '_staging/'" in r.output
