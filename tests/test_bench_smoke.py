"""Smoke run of every benchmark at minimal sizes: structure only, never timings."""

from __future__ import annotations

import importlib
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.bench

BENCH = Path(__file__).resolve().parent.parent / "tools" / "bench"


def _load(name: str):
    if str(BENCH) not in sys.path:
        sys.path.insert(0, str(BENCH))
    return importlib.import_module(name)


def _positive(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and x > 0


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench_out")
    return _load("run_all").main(["--quick", "--out", str(out)]), out


def test_bench_json_written(bench):
    result, out = bench
    data = json.loads((out / "bench.json").read_text())
    assert set(data["results"]) == {"convert", "parts", "stream", "train", "memory", "append", "remote", "eval_memory"}
    for k in ("platform", "cpu_count", "python", "torch"):
        assert k in data["machine"]
    assert data["table"] and all({"benchmark", "measured", "goal", "met"} <= set(r) for r in data["table"])


def test_machine_info_leaves_torch_unloaded():
    # a loaded torch makes every later pool spawn (executors.pool_context): the conversion
    # bench after it would time its workers' imports, which no CLI conversion pays
    code = f"import sys; sys.path.insert(0, {str(BENCH)!r}); import run_all; print(run_all.machine()['torch'], 'torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out[-1] == "False" and out[0] not in ("", "None"), out



def test_stream_transform_loads_the_augmentation_before_workers_fork():
    # the trainer's workers fork with albumentations loaded; imported in each worker's first
    # sample instead, it cost every loader run of the stream bench 0.6 s of start-up a worker
    code = (f"import sys; sys.path.insert(0, {str(BENCH)!r}); import stream_speed; a = 'albumentations' in sys.modules; "
            "stream_speed.Tensors(); print(a, 'albumentations' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out[-2:] == ["False", "True"], out

def test_convert_rows(bench):
    rows = bench[0]["results"]["convert"]["rows"]
    assert [r["dataset"] for r in rows] == ["kitti", "sav"]
    for r in rows:
        assert r["objects"] > 0 and r["decoded_frames"] > 0
        assert r["pool"] in ("fork", "spawn")
        assert _positive(r["ours_vs_floor"]) and _positive(r["naive_vs_ours"])
        # one paired ratio per round, and the table's ratio of bests lies within their range
        rounds = r["ours_vs_floor_rounds"]
        assert len(rounds) == r["repeats"] and all(map(_positive, rounds))
        assert min(rounds) - 0.002 <= r["ours_vs_floor"] <= max(rounds) + 0.002  # min(o)/min(f) always is
        # the second floor (the fastest same-pixel decoder) and a run's fixed cost, apart
        assert _positive(r["fast_floor_s"]) and _positive(r["ours_vs_fast_floor"]) and len(r["ours_vs_fast_floor_rounds"]) == r["repeats"]
        assert _positive(r["ours_fixed_s"]) and _positive(r["floor_fixed_s"]) and _positive(r["startup_s"])
        assert isinstance(r["less_fixed"], float) and r["goal_less_fixed"] == {"kitti": 1.2, "sav": 1.1}[r["dataset"]]
        for peer in ("litdata", "mds"):  # optional packages (.[bench]): a ratio or the reason
            v = r[f"{peer}_vs_ours"]
            assert _positive(v) or (isinstance(v, str) and v.startswith("unavailable: ")), (peer, v)


def test_parts_rows(tmp_path):
    """The parts benchmark at its quick size (alone, so `-k parts` runs only it): one paired
    ratio per round in each layout, the same bytes both ways, and its rows in the table."""
    import shlex

    run_all = _load("run_all")
    r = _load("parts_speed").main(shlex.split(run_all.QUICK["parts"]) + ["--json", str(tmp_path / "p.json")])
    rows = r["rows"]
    assert [x["shards"] for x in rows] == [1, 3] and all(x["same_bytes"] and x["workers"] == 2 for x in rows)
    for x in rows:
        assert len(x["ratio_rounds"]) == len(x["others_cpu_s"]) == x["rounds"] == 1 and _positive(x["ratio"])
        assert all(map(_positive, x["parts_s"] + x["whole_s"] + [x["parts_cpu_median_s"], x["whole_cpu_median_s"]]))
    table = [t for t in run_all.summarize({"parts": r}) if t["benchmark"] == "convert parts"]
    assert [t["goal"] for t in table] == ["> 1.0", "(info)"] and table[0]["met"] == (rows[0]["ratio"] > 1.0)


def test_stream_rows(bench):
    rows = {r["loader"]: r for r in bench[0]["results"]["stream"]["rows"]}
    for name in ("ours", "ours_all_images", "floor", "naive"):
        assert _positive(rows[name]["samples_per_s"]), name
    for name in ("floor", "naive"):
        assert _positive(rows[name]["ratio"])
        rounds = rows[name]["rounds"]
        assert rounds and all(map(_positive, rounds)), name
        assert min(rounds) - 0.002 <= rows[name]["ratio"] <= max(rounds) + 0.002, name  # of the best rates
    for peer in ("mds", "litdata", "mds (own decode)", "litdata (own decode)"):  # optional packages (.[bench]): a row either way
        r = rows[peer]
        if r.get("unavailable"):
            assert isinstance(r["unavailable"], str)
        else:
            assert _positive(r["samples_per_s"]) and _positive(r["ratio"])


def test_stream_own_decode_rows(tmp_path):
    """The peers decoding their own way (issue 32), alone at the quick size: each row's goal,
    its bytes stored as they were, its crops against ours, and the rows in the table."""
    import shlex

    run_all, stream = _load("run_all"), _load("stream_speed")
    r = stream.main(shlex.split(run_all.QUICK["stream"]) + ["--skip", "naive,mds,litdata", "--json", str(tmp_path / "s.json")])
    rows = {x["loader"]: x for x in r["rows"]}
    assert "mds" not in rows and "litdata" not in rows and "naive" not in rows
    for name, goal in (("mds (own decode)", ">= 1.5"), ("litdata (own decode)", ">= 1.15")):
        x = rows[name]
        assert x["goal"] == goal, x
        if x.get("unavailable"):  # optional packages (.[bench])
            assert isinstance(x["unavailable"], str) and name not in r["pixels"]
            continue
        assert _positive(x["samples_per_s"]) and _positive(x["ratio"]) and len(x["rounds"]) == 1
        assert x["ratio_is"] == f"ours/{name}" and x["met"] == (x["ratio"] >= float(goal[3:]))
        assert x["note"].startswith("stored as is: True; decoded by ")
        # the same bytes, another decoder: closer to our crops than any re-encode
        assert r["pixels"][name]["mean_abs"] < r["pixels"]["ours re-encoded, quality 95"]["mean_abs"]
    if r["pixels"]:  # compared only where a peer decoded (optional packages: .[bench])
        assert 0 < r["pixels"]["ours re-encoded, quality 95"]["mean_abs"] < r["pixels"]["ours re-encoded, quality 75"]["mean_abs"]
    else:
        assert all(rows[n].get("unavailable") for n in ("mds (own decode)", "litdata (own decode)"))
    table = run_all.summarize({"stream": r})
    said = {t["ratio_is"] for t in table}
    assert {f"ours/{n} samples/s" for n, x in rows.items() if n.endswith("(own decode)") and "ratio" in x} <= said
    assert len([t for t in table if t["benchmark"] == "stream pixels"]) == len(r["pixels"])


def test_stream_raw_rows(bench):
    raw = bench[0]["results"]["stream"]["raw"]
    assert raw["samples"] > 0 and _positive(raw["ours_vs_floor"]) and raw["ours_s"] > 0 and raw["floor_s"] > 0
    assert {r["ratio_is"] for r in bench[0]["results"]["stream"]["raw_rows"]} == {
        "ours time / decode the same bytes", "ours time / fastest same-pixel decode of the same bytes",
        "member checks: verified / unverified - 1"}
    assert _positive(raw["ours_vs_fast_floor"]) and raw["fast_floor_s"] > 0


def test_convert_scale_smoke(tmp_path):
    pytest.importorskip("moto.server")
    r = _load("convert_scale").main(["--lines", "300", "--baseline-lines", "100", "--frames", "20", "--shard-size", "64",
                                     "--executors", "local", "--workers", "1", "--json", str(tmp_path / "s.json")])
    rows = {(x["executor"], x["lines"]): x for x in r["rows"]}
    assert rows[("local", 300)]["samples"] == 300 and rows[("local", 300)]["shards"] == 5
    assert all(_positive(x["lines_per_s"]) and _positive(x["driver_rss_mb"]) and _positive(x["requests_per_shard"])
               for x in rows.values())
    assert r["summary"][0]["ratio_is"].startswith("driver peak RSS")


def test_train_cache_row(bench):
    t = bench[0]["results"]["train"]
    assert _positive(t["ratio"])
    assert t["rows"][0]["cache_has_features"] is True  # BR-1's features cached: what the ratio is about


def test_memory_rows(bench):
    m = bench[0]["results"]["memory"]
    assert len(m["convert"]) == 2 and all(_positive(r["peak_rss_mb"]) for r in m["convert"])
    assert len(m["stream"]) >= 2 and all(_positive(r["rss_mb"]) for r in m["stream"])
    assert all(_positive(r["ratio"]) for r in m["rows"])


def test_synth_speed_smoke(capsys):
    import runpy
    import sys
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "tools" / "bench" / "synth_speed.py"
    mod = runpy.run_path(str(path), run_name="bench")
    argv = sys.argv
    try:
        assert mod["main"](["--frames", "2", "--kitti-size", "160x60", "--sav-size", "160x90", "--workers", "1"]) in (0, None)
    finally:
        sys.argv = argv
    rows = [ln.split() for ln in capsys.readouterr().out.splitlines()[1:]]
    assert [r[0] for r in rows] == ["kitti", "sav"] and all(float(r[5]) > 0 for r in rows)  # frames/s column


def test_learn_smoke(tmp_path):
    """`make bench-learn` at its tiny size: every stage runs, held-out metrics and goals are written."""
    learn = _load("learn")
    assert learn.main(["--smoke", "--ablations", "random,br3,br3_size,transfer,position_br4,depth_box_height",
                       "--seeds", "0,1",
                       "--out", str(tmp_path / "l"), "--json", str(tmp_path / "learn.json")]) == 0
    data = json.loads((tmp_path / "learn.json").read_text())
    assert [r["run"] for r in data["rows"]] == ["main", "sav_pretrain", "random_BR1", "br3_feat+enc", "br3_1024x8", "position_br4",
                                                "main_seed1", "sav_pretrain_seed1", "position_br4_seed1",
                                                "depth_box_height"]
    assert all(len(data["seeds"][b]["depth_median_m"]) == 2 for b in ("main", "sav_pretrain", "position_br4"))
    assert len(data["seeds"]["sav_pretrain"]["kitti_top_hit_0.75"]) == 2
    for r in data["rows"]:
        assert set(learn.METRICS + learn.EXTRA + learn.BAND_METRICS) <= set(r)
        assert sum(r[f"cars_{b}"] for b in learn.BANDS) == r["cars"]  # every held-out Car in one band
        assert r["yaw_median_deg"] is not None and 0 <= r["yaw_median_deg"] <= 180
        assert 0 <= r["kitti_top_hit_0.5"] <= 1
        assert r["run"] not in ("main", "br3_feat+enc") or 0 <= r["sav_top_hit_0.5"] <= 1  # the rows with a SAV stage 1
    runs = tmp_path / "l" / "runs"
    assert not (runs / "position_br4-kitti-s2").exists()  # an eval of the main row's stage 2
    assert json.loads((runs / "main-kitti-s2" / "config.json").read_text())["model"]["position"] == "br3"  # learn's
    for name, want in (("main", "enc"), ("br3_feat+enc", "feat+enc")):  # learn's BR-3 input, then the paper's
        for part in ("sav-s1", "kitti-s1", "kitti-s2"):  # stage 2 keeps its --init's
            assert json.loads((runs / f"{name}-{part}" / "config.json").read_text())["model"]["br3_input"] == want
    for name, want in (("main", (256, 4)), ("br3_1024x8", (1024, 8))):  # learn's BR-3 size, then the paper's
        for part in ("sav-s1", "kitti-s1", "kitti-s2"):
            m = json.loads((runs / f"{name}-{part}" / "config.json").read_text())["model"]
            assert (m["top_hidden"], m["top_layers"]) == want, (name, part)
    assert json.loads((runs / "main_seed1-kitti-s2" / "config.json").read_text())["seed"] == 1
    seeded = json.loads((runs / "sav_pretrain_seed1-kitti-s1" / "config.json").read_text())
    assert seeded["seed"] == 1 and seeded["init"].endswith("main-sav-s1/best.pt")  # the seed-0 SAV stage 1, shared
    assert json.loads((runs / "depth_box_height-kitti-s2" / "config.json").read_text())["model"]["depth_form"] == "box_height"
    tuned = json.loads((tmp_path / "l" / "runs" / "sav_pretrain-kitti-s1" / "config.json").read_text())
    assert tuned["init"].endswith("main-sav-s1/best.pt") and tuned["top_frame"] == "kitti_bev_80x100m"
    assert [g["metric"] for g in data["goals"]][:len(learn.METRICS)] == learn.METRICS
    assert "sav_top_hit_0.75" in learn.METRICS and "sav_top_hit_0.75" not in data["seeds"]["main"]  # no SAV per seed
    main = data["rows"][0]
    assert 0 <= main["sav_top_hit_0.9"] <= main["sav_top_hit_0.75"] <= main["sav_top_hit_0.5"] <= 1
    # learn's BR-3 (enc) never reads BR-1: no SAV stage 1 on the random one, the KITTI metrics compared
    assert data["goals"][-1]["metric"] == ("pretrained beats random on every metric BR-1 reaches (yaw_median_deg, "
                                           "aos_r40_moderate, bev_ap_0.5_r40_moderate)")  # depth: BR-3's (position br3)
    assert data["rows"][2]["run"] == "random_BR1" and data["rows"][2]["sav_top_hit_0.5"] is None
    assert not (runs / "random_BR1-sav-s1").exists()
    assert (tmp_path / "l" / "runs" / "backbone" / "backbone.pt").is_file()
    assert data["seconds"]["total_s"] > 0


def test_learn_keeps_a_finished_run_only_while_its_init_is_older(tmp_path):
    """A rerun of bench-learn keeps a finished run of the same config, but not one whose --init
    was trained again since (a stage 2 on a retrained stage 1 reads the same config)."""
    import os
    from dataclasses import asdict

    from monobev_data.train.trainer import TrainConfig

    learn = _load("learn")
    init, rd = tmp_path / "s1.pt", tmp_path / "s2"
    init.write_bytes(b"stage 1")
    cfg = TrainConfig(stage=2, data=["d"], out=str(rd), init=str(init), epochs=2)
    rd.mkdir()
    (rd / "config.json").write_text(json.dumps(asdict(cfg)))
    (rd / "metrics.jsonl").write_text(json.dumps({"epoch": 1}) + "\n")
    (rd / "best.pt").write_bytes(b"stage 2")
    os.utime(init, (1000, 1000))
    assert learn.finished(rd, cfg)
    assert not learn.finished(rd, TrainConfig(stage=2, data=["d"], out=str(rd), init=str(init), epochs=3))
    os.utime(init, None)  # the stage 1 trained again, after this stage 2
    os.utime(rd / "best.pt", (2000, 2000))
    assert not learn.finished(rd, cfg)


def test_spread_gives_range_and_median():
    spread = _load("common").spread
    assert spread([]) == ""
    assert spread([1.234]) == "1.23"
    assert spread([1.3, 1.1, 1.2]) == "1.1-1.3, median 1.2"
    assert spread([1.0, 1.4, 1.1, 1.2]) == "1-1.4, median 1.15"


def test_table_rows_carry_the_per_round_spread(bench):
    table = bench[0]["table"]
    conv = [r for r in table if r["ratio_is"] == "ours time / decode floor"]
    # --quick runs one round: its single paired ratio, which is then the measured one
    assert len(conv) == 2 and all(r["per_round"] == f"{r['measured']:.3g}" for r in conv)
    assert len([r for r in table if r["ratio_is"] == "ours time / fastest same-pixel decode floor"]) == 2
    assert len([r for r in table if r["ratio_is"].startswith("the same, fixed costs apart")]) == 2
    floor = next(r for r in table if r["ratio_is"].startswith("floor/ours"))
    assert floor["per_round"] == f"{floor['measured']:.3g}"


def test_append_rows(bench):
    rows = bench[0]["results"]["append"]["rows"]
    append, *opens = rows
    assert _positive(append["ratio"]) and _positive(append["fresh_s"]) and len(append["rounds"]) == 1
    # an append writes its shards and tables, one version record, and replaces the manifest: nothing else
    assert append["written"]["records"] == 1 and append["written"]["data_files"] >= 2 and append["written"]["other"] == []
    assert [r["met"] for r in opens] == [True, True]  # O(1) metadata reads, whatever the history


def test_remote_rows(bench):
    result, _ = bench
    r = result["results"]["remote"]
    assert {x["loader"] for x in r["rows"]} == {"s3 plain", "s3 prefetch", "s3 cached"} and {x["epoch"] for x in r["rows"]} == {1, 2}
    cached2 = [x for x in r["runs"] if x["loader"] == "s3 cached" and x["epoch"] == 2]
    assert cached2 and cached2[0]["requests_per_shard"] == 0  # epoch 2 from the cache: nothing downloaded
    assert all(_positive(x["samples_per_s"]) for x in r["runs"]) and all(x["samples"] == r["runs"][0]["samples"] for x in r["runs"])
    assert all(_positive(x["workers_cpu_ms_per_sample"]) for x in r["runs"])
    assert all(_positive(x["workers CPU/sample s3/local"]) for x in r["rows"])
    # the peers (optional packages, .[bench]): rows for those installed, a note for each missing one
    assert set(r["peers"]) | {k for k in r["notes"] if "not installed" in r["notes"][k]} == {"litdata", "mds"}
    assert {(x["peer"], x["epoch"]) for x in r["peer_rows"]} == {(p, e) for p in r["peers"] for e in (1, 2)}
    assert all(_positive(x["ours/peer samples/s"]) and _positive(x["first batch ours/peer"]) for x in r["peer_rows"])
    for p in r["peers"]:  # their caches too: epoch 2 downloads nothing
        assert [x["requests_per_shard"] for x in r["runs"] if x["loader"] == p and x["epoch"] == 2] == [0]


def test_remote_without_the_peers(monkeypatch):
    # the CI venv has no .[bench]: the peers are left out with a note each, ours still measured
    pytest.importorskip("moto.server")
    peers = _load("peer_formats")
    monkeypatch.setattr(peers, "available", lambda: [])
    r = _load("remote_speed").main(["--frames", "4", "--shard-size", "8", "--workers", "1", "--latency-ms", "0", "--rounds", "1"])
    assert r["peers"] == [] and r["peer_rows"] == [] and all("not installed" in r["notes"][p] for p in ("litdata", "mds"))
    assert {x["loader"] for x in r["runs"]} == {"local", "s3 plain", "s3 prefetch", "s3 cached"}
    # CPU seconds: the worker's, reaped at each epoch's end, and this process's (moto and the proxy run here)
    assert all(x["workers_cpu_s"] > 0 and x["main_cpu_s"] > 0 for x in r["runs"])
    assert all(x["workers CPU/sample s3/local"] > 0 and isinstance(x["server cores"], float) for x in r["rows"])


def test_remote_cpu_terms():
    """The CPU ratios: medians over rounds; None where a loader ran without workers."""
    terms = _load("remote_speed")._cpu_terms

    def run(workers_cpu, main_cpu, wall=1.0, samples=100):
        return {"workers_cpu_s": workers_cpu, "main_cpu_s": main_cpu, "wall_s": wall, "samples": samples}

    at = {("s3", 1, 0): run(2.0, 0.5), ("local", 1, 0): run(1.0, 0.1), ("s3", 1, 1): run(3.0, 0.3), ("local", 1, 1): run(1.0, 0.1)}
    assert terms(at, 2, "s3", "local", 1) == (2.5, 0.3)
    at[("local", 1, 1)] = run(0.0, 1.1)  # --workers 0: the loading ran in the bench process
    assert terms(at, 2, "s3", "local", 1) == (None, None)


def test_top_ceiling_fits_each_input_and_refuses_bad_epochs(tmp_path, capsys):
    """tools/bench/top_ceiling.py: one row per input, hit rates that are fractions; --epochs 0 refused."""
    from builders import synth_shards

    shards = synth_shards(tmp_path, 4, 1, sav_seed=5, kitti_seed=6)
    ceiling = _load("top_ceiling")
    assert ceiling.main([shards["sav"], shards["sav"], "--epochs", "2"]) == 0
    rows = [ln for ln in capsys.readouterr().out.splitlines() if "@0.75" in ln]
    assert [r.split("  @")[0].strip() for r in rows] == list(ceiling.INPUTS)
    for r in rows:
        assert all(0 <= float(v.split()[1].rstrip("%")) <= 100 for v in r.split("@")[1:])
    with pytest.raises(SystemExit):
        ceiling.main([shards["sav"], shards["sav"], "--epochs", "0"])
    assert "--epochs must be >= 1, got 0" in capsys.readouterr().err
    with pytest.raises(ValueError, match="no SAV vehicle with a top box"):
        ceiling.load(shards["kitti"])
