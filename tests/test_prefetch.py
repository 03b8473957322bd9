"""Prefetch and the local cache change where the bytes come from, never what is read."""

import json
import multiprocessing
import os
import threading
import time

import pytest

from builders import sav_shards
from monobev_data.pipeline.format import fetch
from monobev_data.pipeline.format.stream import open_dataset
from monobev_data.pipeline.storage.cache import FileCache


def keep(x):
    return {"key": x["__key__"], "json": x["json"]["key"]}


def _keys(items):
    return [it["key"] for it in items]


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    return sav_shards(tmp_path_factory.mktemp("prefetch"), frames=12, shard_size=6)


def _epoch(ds, workers=0, stop=None):
    loader = ds.loader(batch_size=4, num_workers=workers, collate_fn=_keys)
    out = []
    for i, b in enumerate(loader):
        out += b
        if stop is not None and i == stop:
            break
    return out, loader


@pytest.mark.parametrize("opts", [dict(prefetch_bytes=1), dict(prefetch_bytes=1 << 30), dict(cache_dir="CACHE"),
                                  dict(prefetch_bytes=0, cache_dir="CACHE", cache_limit=0)])
def test_same_samples_order_and_resume_state(shards, tmp_path, opts):
    opts = {k: str(tmp_path / v) if v == "CACHE" else v for k, v in opts.items()}

    def make(**kw):
        return open_dataset(shards, shuffle=True, seed=3, buffer_size=5, transform=keep, **kw)

    plain, _ = _epoch(make(), workers=2)
    assert len(plain) == 36
    assert _epoch(make(**opts), workers=2)[0] == plain
    head_a, la = _epoch(make(), workers=2, stop=3)
    head_b, lb = _epoch(make(**opts), workers=2, stop=3)
    assert head_a == head_b and la.state_dict() == lb.state_dict()
    b = make(**opts)
    b.load_state_dict(json.loads(json.dumps(lb.state_dict())))
    assert head_b + _epoch(b, workers=2)[0] == plain


def test_epoch_two_reads_the_cache(shards, tmp_path):
    import shutil

    src = tmp_path / "src"
    shutil.copytree(shards, src)
    ds = open_dataset(str(src), shuffle=True, seed=1, transform=keep, cache_dir=tmp_path / "cache")
    e0 = [x["key"] for x in ds]
    m = json.loads((src / "manifest.json").read_text())
    cached = {e.name for e in os.scandir(tmp_path / "cache") if e.is_file()}
    assert cached == {s["sha256"] for s in m["shards"]} | {s["table"]["sha256"] for s in m["shards"]}
    for s in m["shards"]:  # the source is gone: what epoch 2 reads comes from the cache
        (src / s["name"]).unlink()
        (src / s["table"]["name"]).unlink()
    ds.set_epoch(1)
    e1 = [x["key"] for x in ds]
    assert sorted(e1) == sorted(e0) and e1 != e0 and ds.cache.misses == 2 * len(m["shards"])


def test_cache_evicts_least_recently_used_at_its_limit(shards, tmp_path):
    m = json.loads(open(os.path.join(shards, "manifest.json")).read())
    sizes = sorted(s["bytes"] for s in m["shards"])
    limit = sizes[-1] + sizes[-2] + sum(s["table"]["bytes"] for s in m["shards"])  # two shards, every table
    ds = open_dataset(shards, cache_dir=tmp_path / "cache", cache_limit=limit)
    assert len(list(ds)) == 36
    entries = ds.cache.entries()
    assert sum(n for _, n, _ in entries) <= limit
    names = {p.name for _, _, p in entries}
    last = m["shards"][-1]  # read last (manifest order): kept
    assert last["sha256"] in names and m["shards"][0]["sha256"] not in names
    with pytest.raises(ValueError, match="cache_limit must be a number of bytes"):
        open_dataset(shards, cache_dir=tmp_path / "c2", cache_limit="1GB")


def test_a_corrupted_cache_entry_is_fetched_again(shards, tmp_path):
    ds = open_dataset(shards, transform=keep, cache_dir=tmp_path / "cache")
    first = [x["key"] for x in ds]
    m = json.loads(open(os.path.join(shards, "manifest.json")).read())
    entry = tmp_path / "cache" / m["shards"][1]["sha256"]
    data = bytearray(entry.read_bytes())
    data[700] ^= 0xFF
    entry.write_bytes(bytes(data))
    (tmp_path / "cache" / m["shards"][2]["sha256"]).write_bytes(b"torn")
    again = open_dataset(shards, transform=keep, cache_dir=tmp_path / "cache")
    assert [x["key"] for x in again] == first
    assert again.cache.dropped == 2 and again.cache.misses == 2
    assert entry.read_bytes() == open(os.path.join(shards, m["shards"][1]["name"]), "rb").read()


def _fetch_one(root, sha, size, src, marks):
    def download():
        with open(os.path.join(marks, str(os.getpid())), "w"):
            pass
        threading.Event().wait(0.2)  # long enough for the others to find the download under way
        return open(src, "rb").read()

    FileCache(root).fetch(sha, size, download)


def test_concurrent_workers_download_a_shard_once(shards, tmp_path):
    m = json.loads(open(os.path.join(shards, "manifest.json")).read())
    s = m["shards"][0]
    marks = tmp_path / "marks"
    marks.mkdir()
    ctx = multiprocessing.get_context("fork")
    procs = [ctx.Process(target=_fetch_one, args=(tmp_path / "cache", s["sha256"], s["bytes"],
                                                  os.path.join(shards, s["name"]), marks)) for _ in range(3)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(30)
    assert [p.exitcode for p in procs] == [0, 0, 0] and len(os.listdir(marks)) == 1
    assert [p.name for _, _, p in FileCache(tmp_path / "cache").entries()] == [s["sha256"]]
    # two DataLoader workers sharing one cache folder: the same samples, every shard cached once
    ds = open_dataset(shards, shuffle=True, seed=2, transform=keep, cache_dir=tmp_path / "cache")
    plain = _epoch(open_dataset(shards, shuffle=True, seed=2, transform=keep), workers=2)[0]
    assert _epoch(ds, workers=2)[0] == plain
    assert len(FileCache(tmp_path / "cache").entries()) == 2 * len(m["shards"])


def test_a_stalled_fetch_fails_within_the_io_timeout(shards, monkeypatch):
    release = threading.Event()
    real = fetch.fetch_shard
    name = json.loads(open(os.path.join(shards, "manifest.json")).read())["shards"][1]["name"]

    def stalled(shard, cache=None, progress=lambda: None):
        if shard.name == name:
            release.wait(30)  # a server that never answers
        return real(shard, cache, progress)

    monkeypatch.setattr(fetch, "fetch_shard", stalled)
    ds = open_dataset(shards, transform=keep, prefetch_bytes=1 << 20, io_timeout=0.3)
    got = []
    with pytest.raises(OSError, match=rf"{name}: no data for 0.3 s \(a stalled fetch; --io-timeout sets it\)"):
        for x in ds:
            got.append(x["key"])
    release.set()
    assert len(got) == 6  # the first shard, then the stall


@pytest.mark.parametrize("budget, ahead", [(0, 0), (99, 0), (250, 2), (10_000, 10)])
def test_prefetch_holds_at_most_its_budget_plus_the_next_shard(budget, ahead, monkeypatch):
    from monobev_data.pipeline.format.reader import Fetched, Shard

    shards = [Shard("mem", f"s{k}", 1, 100, None) for k in range(10)]
    fetched = []
    monkeypatch.setattr(fetch, "fetch_shard", lambda s, cache=None, progress=None: fetched.append(s.name) or Fetched(b"x" * 100, None))
    p = fetch.Prefetcher(shards, budget)
    peak = 0
    for k in range(len(shards)):
        # the consumer decodes shard k - 1; the thread fetches ahead meanwhile, as far as the
        # budget allows (the first: at once) and no further
        want = min(max(k + ahead, 1), len(shards))
        deadline = time.monotonic() + 10
        while len(fetched) < want and time.monotonic() < deadline:
            threading.Event().wait(0.005)
        threading.Event().wait(0.02)  # time to fetch one too many, were it to
        with p._cv:
            peak = max(peak, p._held)
            assert len(fetched) == want, (k, fetched)
        assert p.get(k).data == b"x" * 100
    p.close()
    # held (fetched, not yet taken) within the budget, except the one the consumer waits for
    # every shard fetched once (several at a time: in any order)
    assert peak <= max(budget, 100) and sorted(fetched) == sorted(s.name for s in shards)


class _Gauge:
    """Counts the calls under way at once (what a concurrent fetcher overlaps)."""

    def __init__(self):
        self.lock, self.now, self.peak = threading.Lock(), 0, 0

    def __enter__(self):
        with self.lock:
            self.now += 1
            self.peak = max(self.peak, self.now)

    def __exit__(self, *exc):
        with self.lock:
            self.now -= 1


@pytest.mark.parametrize("fetches", [1, 3])
def test_shards_are_fetched_several_at_a_time_up_to_fetches(fetches, monkeypatch):
    from monobev_data.pipeline.format.reader import Fetched, Shard

    shards = [Shard("mem", f"s{k}", 1, 100, None) for k in range(8)]
    gauge, first = _Gauge(), threading.Barrier(fetches, timeout=5)

    def slow(s, cache=None, progress=None):
        with gauge:
            if int(s.name[1:]) < fetches:
                first.wait()  # the first `fetches` return only once all of them are under way
            return Fetched(s.name.encode(), None)

    monkeypatch.setattr(fetch, "fetch_shard", slow)
    p = fetch.Prefetcher(shards, 10_000, fetches=fetches)
    assert [p.get(k).data for k in range(8)] == [s.name.encode() for s in shards]  # handed out in order
    p.close()
    assert gauge.peak == fetches  # as many at once as allowed, never more


def test_fetches_must_be_positive():
    with pytest.raises(ValueError, match="fetches must be >= 1, got 0"):
        fetch.Prefetcher([], 0, fetches=0)


def test_a_shards_table_and_tar_are_fetched_at_once(monkeypatch):
    from monobev_data.pipeline.format.reader import Shard

    table = {"name": "s0.parquet", "bytes": 10, "sha256": None}
    shard = Shard("mem", "s0.tar", 1, 20, table)
    gauge, both = _Gauge(), threading.Barrier(2, timeout=5)

    def download(store, name, size, progress=lambda: None):
        with gauge:
            both.wait()  # only returns when the other file's read is under way too
            return name.encode()

    monkeypatch.setattr(fetch, "download", download)
    got = fetch.fetch_shard(shard)
    assert (got.data, got.table) == (b"s0.tar", b"s0.parquet") and gauge.peak == 2


def test_unverified_reads_fetch_no_table(shards, tmp_path, monkeypatch):
    """verify=False checks no member: the prefetch and the cache take the tars alone."""
    names, real = [], fetch.download
    monkeypatch.setattr(fetch, "download", lambda store, name, *a: names.append(name) or real(store, name, *a))
    m = json.loads(open(os.path.join(shards, "manifest.json")).read())
    ds = open_dataset(shards, transform=keep, verify=False, prefetch_bytes=1 << 20, cache_dir=tmp_path / "cache")
    assert len(list(ds)) == 36
    assert sorted(names) == sorted(s["name"] for s in m["shards"])
    assert {p.name for _, _, p in ds.cache.entries()} == {s["sha256"] for s in m["shards"]}


def test_a_download_looks_up_where_the_file_is_once_per_wave(tmp_path, monkeypatch):
    """A shard moved to the history since it was listed: its ranges after the first wave
    read it there, not once more at its name first."""
    from monobev_data.pipeline.format.layout import attic
    from monobev_data.pipeline.storage.store import Store

    monkeypatch.setattr(fetch, "PART", 1000)
    data = os.urandom(20_500)  # 21 ranges
    (tmp_path / attic("s.tar")).parent.mkdir(parents=True)
    (tmp_path / attic("s.tar")).write_bytes(data)
    store, tried = Store(str(tmp_path)), []
    real = store.read_range
    monkeypatch.setattr(store, "read_range", lambda name, a, b: tried.append(name) or real(name, a, b))
    assert fetch.download(store, "s.tar", len(data)) == data
    assert tried.count(attic("s.tar")) == 21 and tried.count("s.tar") <= fetch.PARTS
