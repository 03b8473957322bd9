"""Feature cache: shard round trip, no pickle, atomic writes, the cached batches the trainer uses."""

from __future__ import annotations

import os
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from monobev_data.pipeline.format.tensors import sample_to_tensors
from monobev_data.train.features import (CachedBatches, feature_paths, model_features, read_feature_meta,
                                         read_feature_shard, write_feature_shard)
from monobev_data.train.model import ModelConfig, MonoBEVNet


def _anns(n: int) -> list[dict]:
    out = []
    for i in range(n):
        kitti = i % 2 == 0
        out.append({
            "key": f"{'kitti' if kitti else 'sav'}_{i:06d}", "dataset": "kitti" if kitti else "sav",
            "class": "Car" if kitti else "Vehicle",
            "front_box": [-0.5 + 0.01 * i, -0.4, 0.3, 0.2],
            "top_box": [0.1, 0.2, 0.3, 0.4 + 0.01 * i] if kitti or i % 3 else None,
            "target": [0.01 * i] * 8 if kitti else [0.0] * 8,
            "target_mask": [True] * 8 if kitti else [False] * 8,
            **({"P2": [700.0 + i, 0, 600, 0, 0, 700.0 + i, 180, 0, 0, 0, 1, 0], "image_size": [1242, 375]} if kitti else {}),
        })
    return out


@pytest.mark.parametrize("dtype", ["float16", "float32"])
def test_round_trip(tmp_path, dtype):
    n, d = 7, 16
    feats = np.random.default_rng(0).random((n, d), dtype=np.float32)
    anns = _anns(n)
    keys = [a["key"] for a in anns]
    prefix = tmp_path / "train-000000"
    npy, idx = write_feature_shard(prefix, keys, feats, anns, views=[0, 1, 2, 0, 1, 2, 0], dtype=dtype,
                                   meta={"backbone": "resnet18"})
    assert (npy, idx) == feature_paths(prefix) and os.path.isfile(npy) and os.path.isfile(idx)
    assert sorted(os.listdir(tmp_path)) == ["train-000000.features.npy", "train-000000.index.parquet"]  # no tmp left

    # plain numpy with pickle refused reads the features: the file holds no objects
    raw = np.load(npy, allow_pickle=False)
    assert raw.dtype == np.dtype(dtype) and raw.shape == (n, d)

    got, table = read_feature_shard(prefix)
    np.testing.assert_allclose(got, feats, rtol=1e-3 if dtype == "float16" else 0)
    assert list(table["key"]) == keys
    assert table["view"].tolist() == [0, 1, 2, 0, 1, 2, 0]
    assert list(table["dataset"]) == [a["dataset"] for a in anns]
    for i, a in enumerate(anns):
        ref = sample_to_tensors(np.zeros((4, 4, 3), np.uint8), a)
        for k in ("front_box", "top_box", "top_mask", "target", "target_mask", "focal"):
            np.testing.assert_array_equal(table[k][i], ref[k].numpy())
    assert table["focal"][0] == np.float32(2 * 700.0 / 375) and table["focal"][1] == 0  # KITTI's f_y; SAV has none
    assert table["front_box"].shape == (n, 4) and table["target_mask"].dtype == bool
    meta = read_feature_meta(prefix)
    assert meta["rows"] == n and meta["dim"] == d and meta["meta"] == {"backbone": "resnet18"}


def test_parquet_index_is_plain(tmp_path):
    import pyarrow.parquet as pq

    anns = _anns(3)
    _, idx = write_feature_shard(tmp_path / "s", [a["key"] for a in anns], np.zeros((3, 4)), anns)
    t = pq.read_table(idx)
    assert {"key", "view", "front_box", "top_box", "top_mask", "target", "target_mask"} <= set(t.column_names)


def test_reader_rejects_mismatched_features(tmp_path):
    anns = _anns(3)
    prefix = tmp_path / "s"
    npy, _ = write_feature_shard(prefix, [a["key"] for a in anns], np.zeros((3, 4)), anns)
    np.save(npy, np.ones((3, 4), np.float16), allow_pickle=False)  # a features file from another run
    with pytest.raises(ValueError, match="sha256"):
        read_feature_shard(prefix)


def test_writer_validates(tmp_path):
    anns = _anns(3)
    with pytest.raises(ValueError, match="3 feature rows"):
        write_feature_shard(tmp_path / "s", ["a", "b"], np.zeros((3, 4)), anns)
    with pytest.raises(ValueError, match="overflow float16"):
        write_feature_shard(tmp_path / "s", ["a", "b", "c"], np.full((3, 4), 1e6), anns)  # float16 overflow
    assert not os.listdir(tmp_path)


def _cfg(views: int = 1, batch_size: int = 4):
    return SimpleNamespace(views=views, seed=0, batch_size=batch_size)  # the TrainConfig fields CachedBatches reads


def test_cached_batches_over_shards_views_and_ranks(tmp_path):
    anns = _anns(10)
    feats = np.arange(10 * 8, dtype=np.float32).reshape(10, 8)
    views = [0, 1, 0, 1, 0]
    for s in range(2):
        rows = slice(5 * s, 5 * s + 5)
        write_feature_shard(tmp_path / f"s{s}", [a["key"] for a in anns[rows]], feats[rows], anns[rows],
                            views=views, dtype="float32")
    prefixes = [str(tmp_path / "s0"), str(tmp_path / "s1")]
    data = CachedBatches(prefixes, _cfg(views=2), 0, 1, True, None)
    view_of = {a["key"]: views[i % 5] for i, a in enumerate(anns)}
    for epoch in (0, 1):  # epoch e trains on view e % K, every row of it once
        keys = [data.keys[i] for i in data.rows(epoch)]
        assert sorted(keys) == sorted(k for k, v in view_of.items() if v == epoch % 2)
    batch = next(data.batches(0, 0))
    assert batch["features"].shape == (4, 8) and batch["top_mask"].dtype == torch.bool
    row = int(data.rows(0)[0])
    torch.testing.assert_close(batch["features"][0], torch.from_numpy(feats[[a["key"] for a in anns].index(data.keys[row])]))
    # two ranks take disjoint halves of the same permutation
    r0, r1 = (CachedBatches(prefixes, _cfg(views=2), r, 2, True, None).rows(0) for r in (0, 1))
    assert not set(r0) & set(r1) and len(r0) + len(r1) == len(data.rows(0))


def test_model_features_and_heads_from_cache(tmp_path):
    torch.manual_seed(0)
    cfg = ModelConfig(backbone="resnet18", top_hidden=64, target_hidden=64)
    net = MonoBEVNet(cfg).freeze(1).eval()
    images = torch.randn(2, 3, 64, 64)
    f = model_features(net, images)
    assert f.shape == (2, 512) and f.dtype == torch.float32 and not f.requires_grad
    anns = _anns(2)
    write_feature_shard(tmp_path / "c", [a["key"] for a in anns], f, anns, dtype="float32")
    batch = next(CachedBatches([str(tmp_path / "c")], _cfg(batch_size=2), 0, 1, False, None).batches(0, 0))
    order = [anns.index(next(a for a in anns if a["key"] == k)) for k in ["kitti_000000", "sav_000001"]]
    with torch.no_grad():
        a = net(images[order], torch.stack([torch.tensor(anns[i]["front_box"]) for i in order]))
        b = net(front_box=batch["front_box"], features=batch["features"])
    torch.testing.assert_close(a["target"], b["target"])
