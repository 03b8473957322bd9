"""The streaming reader: every sample once per epoch across ranks and workers, exact resume."""

import pytest
import torch
from torch.utils.data import DataLoader

from builders import sav_folder, sav_line
from monobev_data.pipeline import convert as C
from monobev_data.pipeline.format.stream import merge_states, open_dataset

FIELDS = ("__stream__", "__streams__", "__workers__")


def keep(x):
    return {"key": x["__key__"], **{k: x[k] for k in FIELDS}}


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    d = tmp_path_factory.mktemp("stream")
    lines = [sav_line(f"{i:06d}.jpg", f"{i:06d}_b.jpg", vid=v) for i in range(30) for v in range(3)]
    sav_folder(d / "src", lines, size=(96, 54))
    C.convert_sav(d / "src", d / "out", C.Options("sav", shard_size=8), workers=1, progress=False)
    return str(d / "out")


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
