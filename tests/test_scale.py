"""Scale-out: Ray executor, SIGKILL + resume, and resume's verification of kept shards."""

import json
import os
import platform
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from builders import sav_folder, sav_line, tars, tree_bytes
from monobev_data.pipeline import convert as C
from monobev_data.pipeline.cli import app
from monobev_data.pipeline.format.manifest import digest_of

pytestmark = pytest.mark.slow

runner = CliRunner()
CLI = [sys.executable, "-m", "monobev_data"]


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


def files(out: Path) -> dict[str, bytes]:
    return tree_bytes(out, records=False)


@pytest.fixture(scope="module")
def src(tmp_path_factory):
    d = tmp_path_factory.mktemp("scale")
    lines = [sav_line(f"{i:06d}.jpg", f"{i:06d}_b.jpg", vid=v) for i in range(40) for v in range(3)]
    return sav_folder(d / "src", lines, size=(320, 180))


@pytest.fixture(scope="module")
def reference(src, tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "out"
    r = run("convert", "sav", src, out, "--shard-size", 9, "--workers", 1)
    assert r.exit_code == 0, r.output
    return files(out)


def test_ray_executor_same_bytes(src, reference, tmp_path):
    pytest.importorskip("ray")
    out = tmp_path / "ray"
    r = run("convert", "sav", src, out, "--shard-size", 9, "--workers", 2, "--executor", "ray")
    assert r.exit_code == 0, r.output
    assert files(out) == reference
    assert run("verify", out).exit_code == 0
    # bad data inside a Ray task surfaces as the same one-line error, and no manifest
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "annotations.txt").write_text((src / "annotations.txt").read_text() + "000000.jpg, 1, 2\n")
    for f in src.glob("*.jpg"):
        (bad / f.name).write_bytes(f.read_bytes())  # copies: a symlink out of SRC is refused
    r = run("convert", "sav", bad, tmp_path / "ray_bad", "--shard-size", 9, "--executor", "ray")
    assert r.exit_code == 1 and r.output.strip().splitlines()[-1].endswith("annotations.txt:121: expected 14 comma-separated fields, got 3")
    assert not (tmp_path / "ray_bad/manifest.json").exists()


def test_ray_progress_counts_every_object_once(src, tmp_path):
    """Ray tasks report progress to a counter actor without waiting on it (a task that waits
    is "blocked" to Ray, which then starts more workers than CPUs); every object is counted."""
    pytest.importorskip("ray")
    from monobev_data.pipeline.convert import executors as E, plan as PL
    from monobev_data.pipeline.sources.discover import sav_source
    from monobev_data.pipeline.storage.store import Store

    root, names = sav_source(str(src))
    opts = C.Options("sav", shard_size=9)
    tasks = PL.plan_sav(root, names, "train", opts)
    seen, done = [], {}
    E.run_ray(root, Store(str(tmp_path / "o")), tasks, opts, 2, lambda t, r: done.__setitem__(t.index, r), seen.append, None)
    assert sum(seen) == sum(t.planned for t in tasks) == 120
    assert sorted(done) == [t.index for t in tasks] and all(r["record"]["samples"] for r in done.values())


@pytest.mark.parametrize("shard_size", [3, 9])  # 9: the last 2 of 14 shards run as parts, written by the driver
def test_sigkill_at_any_moment_then_resume_gives_the_same_shards(src, reference, tmp_path, shard_size):
    """Kill the whole process group (the parent and its pool) at growing delays, resuming
    each time; the final shards equal an uninterrupted run's, none lost or duplicated."""
    out = tmp_path / "killed"
    cmd = CLI + ["convert", "sav", str(src), str(out), "--shard-size", str(shard_size), "--workers", "2", "--resume"]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    ref = tmp_path / "ref"
    assert run("convert", "sav", src, ref, "--shard-size", shard_size, "--workers", 1).exit_code == 0
    want = files(ref)
    kills, delay = 0, 0.5
    while kills < 30:
        p = subprocess.Popen(cmd, env=env, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        try:
            p.wait(timeout=delay)
            assert p.returncode == 0, p.stderr.read().decode()
            break  # finished on its own
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
            kills += 1
            delay += 0.5
        if (out / "manifest.json").exists():
            break  # killed after its commit point: the run had completed
    assert kills >= 1
    # a last resume after the kills converges on the uninterrupted run's bytes
    assert subprocess.run(cmd, env=env, capture_output=True).returncode == 0
    assert files(out) == want
    m = json.loads((out / "manifest.json").read_text())
    assert m["samples"] == 120 and len(m["shards"]) == -(-120 // shard_size)
    assert run("verify", out).exit_code == 0
    assert not [p.name for p in out.rglob("*") if ".tmp-" in p.name] and not (out / "_staging").exists()


def test_resume_keeps_what_verifies_and_redoes_the_rest(src, tmp_path):
    out = tmp_path / "out"
    opts = C.Options("sav", shard_size=9)
    C.convert_sav(src, out, opts, workers=1, progress=False)
    good = files(out)
    m = json.loads((out / "manifest.json").read_text())
    shard = lambda i: out / m["shards"][i]["name"]  # noqa: E731
    shard(2).write_bytes(b"garbage")  # corrupt: its hash no longer matches the manifest
    (out / m["shards"][3]["table"]["name"]).unlink()  # half gone
    stamp = shard(4).stat().st_mtime_ns
    time.sleep(0.01)
    C.convert_sav(src, out, opts, workers=1, progress=False, resume=True)
    assert files(out) == good
    assert shard(4).stat().st_mtime_ns == stamp  # kept, not rewritten
    assert shard(2).stat().st_mtime_ns > stamp  # redone
    # different options: nothing is reused (fingerprints differ), output still right
    C.convert_sav(src, out, C.Options("sav", shard_size=9, quality=80), workers=1, progress=False, resume=True)
    m2 = json.loads((out / "manifest.json").read_text())
    assert m2["shards"][4]["sha256"] != m["shards"][4]["sha256"] and not shard(4).exists()  # replaced, then removed
    assert run("verify", out).exit_code == 0


def test_verify_reports_extra_and_count_mismatch(src, tmp_path):
    out = tmp_path / "out"
    C.convert_sav(src, out, C.Options("sav", shard_size=50), workers=1, progress=False)
    assert run("verify", out).exit_code == 0
    (out / "shards/train-000099-000000000000.tar").write_bytes(b"")
    m = json.loads((out / "manifest.json").read_text())
    m["shards"][0]["samples"] += 1
    (out / "manifest.json").write_text(json.dumps(m))
    r = run("verify", out)  # an edited count: the manifest's own digest refuses it
    assert r.exit_code == 1 and r.output.strip().endswith("content does not match its digest (the manifest was changed or is corrupt)")
    # a forger who keeps the totals and the digest consistent still meets the table's row count
    m["shards"][0]["table"]["rows"] += 1
    m["samples"] += 1
    m["splits"]["train"]["samples"] += 1
    m["digest"] = digest_of(m)
    (out / "manifest.json").write_text(json.dumps(m))
    r = run("verify", out)
    assert r.exit_code == 1
    # frames of 3 lines, shard size 50: the first shard closes at 51 samples
    t0 = m["shards"][0]["table"]["name"]
    assert "extra: shards/train-000099-000000000000.tar" in r.output and f"corrupt: {t0}: 51 rows, manifest says 52" in r.output
    r = run("verify", tmp_path / "nothing")
    assert r.exit_code == 1 and "no manifest" in r.output


_FRAMES = """
import resource, sys, numpy as np
from monobev_data.pipeline.sources.images import worker_setup
if sys.argv[1] == "setup":
    worker_setup()
def faults():
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
def frame():  # a SAV frame's life in a worker: its file's bytes, its two decoded views
    data = bytes(1 << 20)
    front, top = np.ones((1080, 1920, 3), np.uint8), np.ones((1080, 1920, 3), np.uint8)
    del data, front, top
frame()
before = faults()
for _ in range(10):
    frame()
print(faults() - before)
"""


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc's mallopt and its default thresholds")
def test_worker_setup_keeps_freed_frames_for_the_next():
    # each 1920x1080 view is 1,519 pages; glibc's defaults give some of them back to the
    # kernel at every frame, so the next frame faults (and the kernel zeroes) them again
    def faults(mode: str) -> int:
        return int(subprocess.run([sys.executable, "-c", _FRAMES, mode], capture_output=True, text=True, check=True).stdout)

    default, kept = faults("default"), faults("setup")
    assert default > 10 * 1519 / 2, default
    assert kept < 1519 and kept * 10 < default, (kept, default)


_AFTER_OPENCV_POOL = """
import sys, numpy as np, cv2
from monobev_data.pipeline.convert import Options, convert_kitti
from monobev_data.pipeline.convert.executors import pool_context
from monobev_data.pipeline.synth import writers
src, out = sys.argv[1], sys.argv[2]
writers.write_kitti(src, 6, 0, workers=1)
def start_opencv_pool():  # any parallel cv2 call starts its threads, which a fork loses
    cv2.setNumThreads(2)
    cv2.resize(np.zeros((4000, 4000, 3), np.uint8), (3000, 3000))
start_opencv_pool()
assert pool_context().get_start_method() == "fork"
one = convert_kitti(src, out + "/one", Options("kitti"), workers=2, progress=False)  # one shard: its parts in the pool
start_opencv_pool()
many = convert_kitti(src, out + "/many", Options("kitti", shard_size=2), workers=2, progress=False)  # a shard per task
assert cv2.getNumThreads() == 2  # the caller's count, back
from torch.utils.data import DataLoader
from monobev_data.pipeline.format.stream import open_dataset
start_opencv_pool()
streamed = sum(1 for _ in DataLoader(open_dataset(out + "/one"), batch_size=None, num_workers=2, multiprocessing_context="fork"))
print(one.manifest["samples"], len(many.manifest["shards"]), streamed)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="fork start method")
def test_forked_workers_finish_after_the_caller_used_opencv_threads(tmp_path):
    # before opencv_fork_safe, both conversion pools hung in every worker's cv2.setNumThreads
    r = subprocess.run([sys.executable, "-c", _AFTER_OPENCV_POOL, str(tmp_path / "src"), str(tmp_path)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    samples, shards, streamed = map(int, r.stdout.split())
    assert samples > 0 and shards > 1 and streamed == samples
