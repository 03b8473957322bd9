"""The streaming reader: every sample once per epoch across ranks and workers, exact resume."""

import gc
import json
import os

import pytest
import torch
from torch.utils.data import DataLoader

from builders import sav_shards
from monobev_data.pipeline.format.stream import merge_states, open_dataset

FIELDS = ("__stream__", "__streams__", "__workers__")


def keep(x):
    return {"key": x["__key__"], **{k: x[k] for k in FIELDS}}


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    return sav_shards(tmp_path_factory.mktemp("stream"), frames=30, shard_size=8)


def consume(ds, loader, n=None):
    out = []
    for i, b in enumerate(loader):
        if n is not None and i == n:
            break
        ds.advance(b)
        out += b["key"] if isinstance(b["key"], list) else [b["key"]]
    return out


def test_decoded_items(shards):
    x = next(iter(open_dataset(shards)))
    assert x["front"].shape == (224, 224, 3) and x["top"].shape == (224, 224, 3) and x["front"].dtype.name == "uint8"
    assert x["json"]["key"] == x["__key__"] and x["__pos__"] == 0


def test_every_sample_once_per_epoch_and_epochs_differ(shards):
    ds = open_dataset(shards, shuffle=True, seed=1, buffer_size=7, transform=keep)
    e0 = [x["key"] for x in ds]
    assert len(e0) == len(set(e0)) == 90 == len(ds)
    ds.set_epoch(1)
    e1 = [x["key"] for x in ds]
    assert sorted(e1) == sorted(e0) and e1 != e0
    plain = [x["key"] for x in open_dataset(shards, transform=keep)]
    assert plain == sorted(plain) and plain != e0


@pytest.mark.parametrize("world, workers", [(2, 1), (3, 2), (1, 2), (24, 1)])
def test_ranks_and_workers_partition_the_epoch(shards, world, workers, monkeypatch):
    """Each (rank, worker) stream is disjoint; together they are the dataset (also with
    more streams than shards, where streams stride through shared shards)."""
    ds = open_dataset(shards, shuffle=True, seed=5, buffer_size=4, transform=keep)
    seen = []
    for rank in range(world):
        monkeypatch.setattr("monobev_data.pipeline.format.stream._dist", lambda r=rank: (r, world))
        for w in range(workers):
            monkeypatch.setattr("monobev_data.pipeline.format.stream.get_worker_info",
                                lambda w=w: type("I", (), {"id": w, "num_workers": workers})())
            keys = [x["key"] for x in ds]
            assert len(keys) == ds.stream_length(rank * workers + w, world * workers)
            seen += keys
        assert ds.rank_length(rank, world, workers) == sum(ds.stream_length(rank * workers + w, world * workers) for w in range(workers))
    assert sorted(seen) == sorted(set(seen)) and len(seen) == 90
    lengths = [ds.stream_length(s, world * workers) for s in range(world * workers)]
    assert max(lengths) - min(lengths) <= 1  # shards of 9: a partial round is shared, not left to some


@pytest.mark.parametrize("workers, stop", [(0, 5), (2, 3), (2, 4), (2, 9)])
def test_resume_mid_epoch_continues_the_same_order(shards, workers, stop):
    def make():
        return open_dataset(shards, shuffle=True, seed=3, buffer_size=5, transform=keep)

    ds = make()
    full = consume(ds, DataLoader(ds, batch_size=4, num_workers=workers))
    assert len(full) == 90
    a = make()
    head = consume(a, DataLoader(a, batch_size=4, num_workers=workers), stop)
    state = a.state_dict()
    assert sum(state["consumed"].values()) == len(head) == stop * 4
    b = make()
    b.load_state_dict(state)
    tail = consume(b, DataLoader(b, batch_size=4, num_workers=workers))
    assert head + tail == full


def test_state_checks_and_merge(shards):
    ds = open_dataset(shards, shuffle=True, seed=3, transform=keep)
    st = ds.state_dict()
    other = open_dataset(shards, shuffle=True, seed=4)
    with pytest.raises(ValueError, match="seed=3"):
        other.load_state_dict(st)
    with pytest.raises(ValueError, match="version"):
        ds.load_state_dict({**st, "version": 99})
    merged = merge_states([{**st, "consumed": {"0": 4}, "next_worker": {"0": 1}}, {**st, "consumed": {"1": 8}, "next_worker": {"1": 0}}])
    assert merged["consumed"] == {"0": 4, "1": 8} and merged["next_worker"] == {"0": 1, "1": 0}


def test_split_filter_and_errors(shards, tmp_path):
    assert len(open_dataset(shards, split="train")) == 90
    with pytest.raises(ValueError, match="split 'val' not in .* \\(splits: train\\)"):
        open_dataset(shards, split="val")
    with pytest.raises(FileNotFoundError, match="no manifest"):
        open_dataset(str(tmp_path))
    assert len(open_dataset([shards, shards])) == 180


def test_images_selects_members(shards):
    x = next(iter(open_dataset(shards, images=("front",))))
    assert "front" in x and "top" not in x and x["json"]["key"] == x["__key__"]
    raw = next(iter(open_dataset(shards, decode=False, images=())))
    assert sorted(raw) == sorted([f"{raw['__key__']}.json", "__key__", "__stream__", "__streams__", "__workers__", "__pos__"])


def _threads(item):
    import cv2

    return {"key": item["__key__"], "cv2_threads": cv2.getNumThreads()}


def test_dataloader_workers_keep_freed_memory_and_leave_opencv_alone(shards, tmp_path, monkeypatch):
    import os

    import cv2

    from monobev_data.pipeline.format import stream

    monkeypatch.setattr(stream, "keep_freed_memory", lambda: (tmp_path / str(os.getpid())).touch())
    loader = DataLoader(open_dataset(shards, transform=_threads), batch_size=None, num_workers=2,
                        multiprocessing_context="fork")  # the patch travels with the fork
    threads = {x["cv2_threads"] for x in loader}
    workers = {p.name for p in tmp_path.iterdir()}
    assert len(workers) == 2 and str(os.getpid()) not in workers
    # a forked child that sets OpenCV's thread count can hang (sources.images.opencv_fork_safe)
    assert threads == {cv2.getNumThreads()}
    assert len(list(open_dataset(shards))) == 90 and str(os.getpid()) not in {p.name for p in tmp_path.iterdir()}


# --- the loader: any collate, exact len, next epoch after a full pass, new layouts --------

def _keys_collate(items):
    """A user's collate that keeps nothing of the stream's bookkeeping."""
    return [it["key"] for it in items]


def test_loader_len_is_exact_and_epochs_advance(shards):
    ds = open_dataset(shards, shuffle=True, seed=2, buffer_size=5, transform=keep)
    loader = ds.loader(batch_size=16, num_workers=2, collate_fn=_keys_collate)
    batches = list(loader)
    # 90 samples in 12 shards: 2 streams of 6 shards, each batched on its own (partial last batches)
    assert len(batches) == len(loader) == sum(-(-ds.stream_length(i, 2) // 16) for i in range(2))
    e0 = [k for b in batches for k in b]
    assert sorted(e0) == sorted(set(e0)) and len(e0) == 90 and ds.epoch == 1  # a full pass moves on
    e1 = [k for b in loader for k in b]
    assert sorted(e1) == sorted(e0) and e1 != e0 and ds.epoch == 2
    assert len(ds.loader(batch_size=16, num_workers=2, drop_last=True)) == sum(ds.stream_length(i, 2) // 16 for i in range(2))


def test_loader_is_a_dataloader(shards):
    from monobev_data.pipeline.format.stream import StreamLoader

    ds = open_dataset(shards, shuffle=True, seed=2, buffer_size=5, transform=keep)
    loader = ds.loader(batch_size=16, num_workers=2, collate_fn=_keys_collate)
    assert isinstance(loader, DataLoader) and loader.dataset is ds and loader.num_workers == 2 and loader.batch_size == 16
    first = [k for b in loader for k in b]
    loader.set_epoch(0)  # back to the first epoch's order
    assert ds.epoch == 0 and [k for b in loader for k in b] == first
    # built again from its attributes, as Lightning or Accelerate do: the same loader
    again = StreamLoader(loader.dataset, batch_size=loader.batch_size, num_workers=loader.num_workers,
                         collate_fn=loader.collate_fn, drop_last=loader.drop_last)
    again.set_epoch(0)
    assert [k for b in again for k in b] == first and len(again) == len(loader)
    with pytest.raises(ValueError, match="shuffle= does not apply to a stream"):
        ds.loader(batch_size=4, shuffle=True)
    with pytest.raises(ValueError, match="persistent_workers option needs num_workers > 0"):  # torch's own check
        ds.loader(batch_size=4, num_workers=0, persistent_workers=True)


def _keys_pids(items):
    return [(x["key"], os.getpid()) for x in items]  # runs in the worker


def test_persistent_workers_keep_their_processes_and_follow_the_epochs(shards):
    def make():
        return open_dataset(shards, shuffle=True, seed=3, buffer_size=5, transform=keep)

    plain = make().loader(batch_size=8, num_workers=2, collate_fn=_keys_collate)
    expected = [[k for b in plain for k in b] for _ in range(3)]
    ds = make()
    loader = ds.loader(batch_size=8, num_workers=2, collate_fn=_keys_pids, persistent_workers=True)
    got, pids = [], set()
    for _ in range(3):
        pairs = [p for b in loader for p in b]
        got.append([k for k, _ in pairs])
        pids |= {pid for _, pid in pairs}
    assert got == expected and len({tuple(e) for e in got}) == 3 and ds.epoch == 3
    assert len(pids) == 2  # the same two processes served all three epochs
    loader.set_epoch(1)  # and a chosen epoch reaches them
    assert [k for b in loader for k, _ in b] == expected[1]
    assert ds._state_file is None  # between passes: not for a plain DataLoader's workers of the same stream
    folder = os.path.dirname(loader._state_file)
    assert os.listdir(folder) == ["state.json"]
    del loader
    gc.collect()
    assert not os.path.exists(folder)  # the loader's temporary folder goes with it


@pytest.mark.parametrize("workers, persistent", [(0, False), (2, False), (2, True)])
def test_a_pass_that_stops_early_continues_where_the_consumer_stopped(shards, workers, persistent):
    def make():
        return open_dataset(shards, shuffle=True, seed=8, buffer_size=6, transform=keep)

    full = [k for b in make().loader(batch_size=4, num_workers=workers, collate_fn=_keys_collate) for k in b]
    ds = make()
    loader = ds.loader(batch_size=4, num_workers=workers, collate_fn=_keys_collate, persistent_workers=persistent)
    head = _take(loader, 5)
    mid = _take(loader, 3)  # iterating again continues: no sample twice
    assert len(head) == 20 and len(mid) == 12 and not set(head) & set(mid)
    resumed = make()
    resumed.load_state_dict(json.loads(json.dumps(loader.state_dict())))  # the state counts both passes, exactly
    rest_fresh = [k for b in resumed.loader(batch_size=4, num_workers=workers, collate_fn=_keys_collate) for k in b]
    rest = [k for b in loader for k in b]
    assert rest == rest_fresh and sorted(head + mid + rest) == sorted(full) and ds.epoch == 1
    # a state loaded into the same loader between passes is where its next pass starts
    ds.load_state_dict(_state_after(make, workers, 7))
    assert [k for b in loader for k in b] == _rest_after(make, workers, 7)


def _take(loader, n):
    """The keys of ``loader``'s next ``n`` batches (a pass that stops early)."""
    out = []
    for i, b in enumerate(loader):
        out += b
        if i == n - 1:
            break
    return out


def _state_after(make, workers, n):
    loader = make().loader(batch_size=4, num_workers=workers, collate_fn=_keys_collate)
    _take(loader, n)
    return loader.state_dict()


def _rest_after(make, workers, n):
    ds = make()
    ds.load_state_dict(_state_after(make, workers, n))
    return [k for b in ds.loader(batch_size=4, num_workers=workers, collate_fn=_keys_collate) for k in b]


def test_loader_state_is_exact_with_any_collate(shards):
    def make():
        return open_dataset(shards, shuffle=True, seed=9, buffer_size=6, transform=keep)

    full = [k for b in make().loader(batch_size=4, num_workers=2, collate_fn=_keys_collate) for k in b]
    a = make()
    la = a.loader(batch_size=4, num_workers=2, collate_fn=_keys_collate)
    head = []
    for i, b in enumerate(la):
        head += b  # a yielded batch counts as consumed: use it, then stop
        if i == 6:
            break
    state = la.state_dict()
    b = make()
    lb = b.loader(batch_size=4, num_workers=2, collate_fn=_keys_collate)
    lb.load_state_dict(json.loads(json.dumps(state)))  # a state survives JSON (checkpoints)
    assert head + [k for x in lb for k in x] == full


@pytest.mark.parametrize("before, after", [(2, 0), (0, 3), (3, 2)])
def test_resume_with_another_number_of_workers_never_repeats_or_skips(shards, before, after):
    def make():
        return open_dataset(shards, shuffle=True, seed=4, buffer_size=5, transform=keep)

    a = make()
    la = a.loader(batch_size=4, num_workers=before, collate_fn=_keys_collate)
    head = []
    for i, b in enumerate(la):
        head += b
        if i == 8:
            break
    b = make()
    b.load_state_dict(la.state_dict())
    lb = b.loader(batch_size=4, num_workers=after, collate_fn=_keys_collate)
    tail = [k for x in lb for k in x]
    assert len(head) == 36 and sorted(head + tail) == sorted(set(head + tail)) and len(head + tail) == 90
    assert b.epoch == 1  # the resumed epoch completed
    # a second resume, mid-way through the new layout, back to the first one
    c = make()
    c.load_state_dict(la.state_dict())
    lc = c.loader(batch_size=4, num_workers=after, collate_fn=_keys_collate)
    mid = []
    for i, x in enumerate(lc):
        mid += x
        if i == 2:
            break
    d = make()
    d.load_state_dict(json.loads(json.dumps(lc.state_dict())))
    rest = [k for x in d.loader(batch_size=4, num_workers=before, collate_fn=_keys_collate) for k in x]
    assert sorted(head + mid + rest) == sorted(set(head + mid + rest)) and len(head + mid + rest) == 90


def test_advance_explains_a_collate_that_dropped_the_stream_fields(shards):
    ds = open_dataset(shards, transform=keep)
    batch = next(iter(DataLoader(ds, batch_size=4, collate_fn=_keys_collate)))
    with pytest.raises(ValueError, match=r"__stream__.*iterate ds.loader\(\.\.\.\) instead"):
        ds.advance({"key": batch})


def test_to_tensors_and_collate_make_model_batches(shards):
    from monobev_data.pipeline.format.tensors import to_tensors

    ds = open_dataset(shards, transform=to_tensors, images=("front",))
    batch = next(iter(ds.loader(batch_size=8)))
    assert batch["image"].shape == (8, 3, 224, 224) and batch["image"].dtype == torch.float32
    assert batch["front_box"].shape == (8, 4) and batch["top_mask"].all() and not batch["target_mask"].any()
    assert len(batch["key"]) == 8 and batch["key"][0].startswith("sav_")


def test_resume_with_another_world_size_never_repeats_or_skips(shards, monkeypatch):
    """Two ranks stop mid-epoch; their merged state resumes on one rank (and back on three)."""
    def make():
        return open_dataset(shards, shuffle=True, seed=6, buffer_size=4, transform=keep)

    seen, states = [], []
    for rank in range(2):
        monkeypatch.setattr("monobev_data.pipeline.format.stream._dist", lambda r=rank: (r, 2))
        ds = make()
        loader = ds.loader(batch_size=5, collate_fn=_keys_collate)
        for i, b in enumerate(loader):
            seen += b
            if i == 3 + rank:
                break
        states.append(loader.state_dict())
    state = merge_states(states)
    for world in (1, 3):
        rest = []
        for rank in range(world):
            monkeypatch.setattr("monobev_data.pipeline.format.stream._dist", lambda r=rank, w=world: (r, w))
            ds = make()
            ds.load_state_dict(state)
            rest += [k for b in ds.loader(batch_size=5, collate_fn=_keys_collate) for k in b]
        assert len(seen) == 5 * (4 + 5) and sorted(seen + rest) == sorted(set(seen + rest)) and len(seen + rest) == 90, world


# --- random access: ds[i] reads one sample by its table row's offsets, verified ----------

def test_random_access_matches_the_stream(shards):
    import numpy as np

    ds = open_dataset(shards)
    stream = list(open_dataset(shards))
    assert ds.samples() == len(stream) == 90
    for i in (0, 7, 8, 45, 89, -1):
        x, y = ds[i], stream[i]
        assert x["__key__"] == y["__key__"] and x["json"] == y["json"] and x["__index__"] == i % 90
        assert np.array_equal(x["front"], y["front"]) and np.array_equal(x["top"], y["top"])
    assert sorted(open_dataset(shards, images=("front",)).at(3)) == ["__index__", "__key__", "front", "json"]
    raw = open_dataset(shards, decode=False, verify=False)[10]  # no table: read up to the sample
    assert raw["__key__"] == stream[10]["__key__"] and sorted(raw) == ["__index__", "__key__", *sorted(
        f"{raw['__key__']}.{e}" for e in ("front.jpg", "json", "top.jpg"))]
    with pytest.raises(IndexError, match="sample 90 of a dataset of 90 samples"):
        ds[90]


def test_random_access_refuses_a_changed_member(shards, tmp_path):
    import shutil

    from monobev_data.pipeline.errors import InputError

    out = tmp_path / "copy"
    shutil.copytree(shards, out)
    m = json.loads((out / "manifest.json").read_text())
    tar = out / m["shards"][1]["name"]
    data = bytearray(tar.read_bytes())
    data[512 + 100] ^= 0xFF  # inside the first member of the shard's first sample
    tar.write_bytes(bytes(data))
    ds = open_dataset(str(out))
    assert ds[0]["__key__"] and ds[m["shards"][0]["samples"] + 1]["__key__"]  # other samples read fine
    with pytest.raises(InputError, match=r"does not match its table row"):
        ds[m["shards"][0]["samples"]]
    tar.write_bytes(bytes(data[:-512]))
    with pytest.raises(InputError, match=r"bytes, the manifest lists"):
        open_dataset(str(out))[m["shards"][0]["samples"]]
