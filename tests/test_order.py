"""The stream's order as pure functions (no shards, no torch): partition, determinism,
exact resume from an encoded state, and elastic resume under another layout."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from monobev_data.pipeline.format.order import STATE_VERSION, Cursor, Order, merge_states

SIZES = (9, 9, 9, 9, 9, 9, 9, 9, 9, 9)  # ten equal shards
UNEVEN = (7, 3, 12, 1, 8, 8, 5, 11, 2, 6, 9)
IDS = [f"d|{i:03d}.tar" for i in range(len(UNEVEN))]
DATASETS = [{"url": "d", "version": 1, "digest": "ab" * 32}]


def everything(samples) -> list[tuple[int, int]]:
    return sorted((i, j) for i, n in enumerate(samples) for j in range(n))


def delivered(order: Order, epoch: int, n_streams: int, excluded=None) -> list[list[tuple[int, int]]]:
    """(shard, sample) each stream delivers, per stream."""
    out = []
    for s in range(n_streams):
        shard, j = order.ids(epoch, s, n_streams, excluded or {})
        out.append(list(zip(shard.tolist(), j.tolist())))
    return out


def test_the_module_is_torch_free_and_does_no_io():
    code = ("import json, sys; import monobev_data.pipeline.format.order; "
            "print(json.dumps([sorted(m for m in sys.modules if m.startswith('monobev_data')), "
            "[m for m in ('torch', 'fsspec', 'cv2', 'pyarrow') if m in sys.modules]]))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    ours, heavy = json.loads(r.stdout)
    assert "torch" not in heavy and heavy == []  # neither torch nor an I/O library is loaded
    # nor any module of ours but the packages above it (storage, reader: I/O)
    assert ours == ["monobev_data", "monobev_data.pipeline", "monobev_data.pipeline.format", "monobev_data.pipeline.format.order"]


@pytest.mark.parametrize("samples", [SIZES, SIZES + (4,), UNEVEN])
@pytest.mark.parametrize("shuffle, buffer_size", [(False, 1000), (True, 1), (True, 4), (True, 1000)])
@pytest.mark.parametrize("n_streams", [1, 2, 3, 4, 7, 11, 24])
def test_every_sample_once_per_epoch_across_streams(samples, shuffle, buffer_size, n_streams):
    order = Order(samples, shuffle, seed=5, buffer_size=buffer_size)
    for epoch in (0, 1):
        per = delivered(order, epoch, n_streams)
        flat = [x for p in per for x in p]
        assert sorted(flat) == everything(samples) and len(flat) == sum(samples)
        lengths = [len(p) for p in per]
        assert lengths == [order.length(epoch, s, n_streams) for s in range(n_streams)]
        # within one sample (the shared last round), plus what shards dealt whole differ by
        rounds = len(samples) // n_streams
        assert max(lengths) - min(lengths) <= 1 + rounds * (max(samples) - min(samples))


@pytest.mark.parametrize("world, workers", [(1, 1), (2, 3), (3, 2), (5, 1)])
def test_ranks_times_workers_are_the_streams(world, workers):
    order = Order(UNEVEN, True, seed=2, buffer_size=3)
    c = Cursor(order)
    assert sum(c.rank_length(r, world, workers) for r in range(world)) == sum(UNEVEN)
    streams = [c.stream_of(r, w, workers) for r in range(world) for w in range(workers)]
    assert streams == list(range(world * workers))  # no rotation: worker w of rank r is stream r * workers + w


def test_the_order_is_a_function_of_seed_and_epoch_only():
    a, b = Order(UNEVEN, True, seed=3, buffer_size=4), Order(UNEVEN, True, seed=3, buffer_size=4)
    e1 = delivered(a, 1, 3)
    assert delivered(a, 0, 3) != e1  # epochs differ
    assert delivered(b, 1, 3) == e1 == delivered(a, 1, 3)  # no state: evaluated again, or elsewhere, the same
    assert delivered(Order(UNEVEN, True, seed=4, buffer_size=4), 1, 3) != e1  # the seed matters
    plain = Order(UNEVEN)
    assert delivered(plain, 0, 1) == delivered(plain, 7, 1) == [everything(UNEVEN)]  # unshuffled: manifest order
    assert a.shard_order(1) == b.shard_order(1) and sorted(a.shard_order(1)) == list(range(len(UNEVEN)))
    assert a.shard_order(0) != a.shard_order(1)  # each epoch deals the shards anew, not only the blocks


@pytest.mark.parametrize("shuffle, buffer_size", [(False, 1000), (True, 1), (True, 5), (True, 1000)])
def test_reading_from_any_position_delivers_what_ids_name(shuffle, buffer_size):
    """What a stream reads (reads + arrange, the shell's path) is what ids() says each
    position holds (what an elastic resume excludes by)."""
    order = Order(UNEVEN, shuffle, seed=8, buffer_size=buffer_size)
    excluded = {2: np.arange(12) % 3 == 0, 7: np.ones(11, bool)}
    for stream, n_streams in [(0, 1), (1, 3), (2, 3), (4, 7)]:
        shard, j = order.ids(1, stream, n_streams, excluded)
        want = list(zip(shard.tolist(), j.tolist()))
        plan = order.plan(1, stream, n_streams)
        for start in range(len(want) + 1):
            todo = order.reads(plan, excluded, order.first_read(start))
            items = [(i, int(k)) for i, keep in todo for k in np.flatnonzero(keep)]
            got = list(order.arrange(1, stream, iter(items), start))
            assert got == list(enumerate(want))[start:], (stream, start)


def loader_run(cursor: Cursor, rank: int, workers: int, world: int, batch: int, stop: int | None = None):
    """The batches a DataLoader over one rank's streams yields (workers served round-robin
    from worker 0, an exhausted one skipped), each counted as the StreamLoader counts it."""
    cursor.adopt((world, workers))
    n = world * workers
    queues = []
    for w in range(workers):
        s = cursor.stream_of(rank, w, workers)
        shard, j = cursor.order.ids(cursor.epoch, s, n, cursor.excluded)
        ids = list(zip(shard.tolist(), j.tolist()))[cursor.start.get(s, 0):]
        queues.append((s, [ids[k:k + batch] for k in range(0, len(ids), batch)]))
    out, turn = [], 0
    while any(q for _, q in queues) and (stop is None or len(out) < stop):
        s, q = queues[turn % workers]
        turn += 1
        if q:
            b = q.pop(0)
            cursor.record(s, len(b), n, workers)
            out.append(b)
    return out


@pytest.mark.parametrize("workers, stop", [(1, 3), (2, 3), (2, 4), (3, 7), (3, 13)])
def test_an_encoded_state_continues_exactly(workers, stop):
    order = Order(UNEVEN, True, seed=3, buffer_size=5)
    full = loader_run(Cursor(order), 0, workers, 1, 4)
    a = Cursor(order)
    head = loader_run(a, 0, workers, 1, 4, stop)
    state = json.loads(json.dumps(a.encode(IDS, DATASETS)))  # a state survives JSON (checkpoints)
    assert state["version"] == STATE_VERSION and sum(state["consumed"].values()) == sum(map(len, head))
    b = Cursor(order)
    b.load(state, IDS, DATASETS)
    assert b.positions() == a.positions() and b.epoch == a.epoch
    assert head + loader_run(b, 0, workers, 1, 4) == full  # the same batches, in the same order


def consume(cursor: Cursor, layout: tuple[int, int], counts: list[int]) -> list[tuple[int, int]]:
    """Let each stream of ``layout`` deliver ``counts[s]`` more samples; what they were."""
    cursor.adopt(layout)
    n, out = layout[0] * layout[1], []
    for s in range(n):
        shard, j = cursor.order.ids(cursor.epoch, s, n, cursor.excluded)
        first = cursor.positions().get(s, 0)
        got = list(zip(shard.tolist(), j.tolist()))[first:first + counts[s]]
        cursor.record(s, len(got), n, layout[1])
        out += got
    return out


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(0, 12), min_size=1, max_size=9), st.booleans(), st.integers(1, 6),
       st.lists(st.tuples(st.integers(1, 3), st.integers(1, 3)), min_size=2, max_size=4),
       st.integers(0, 2 ** 16), st.integers(0, 3), st.data())
def test_elastic_resume_neither_repeats_nor_drops(samples, shuffle, buffer_size, layouts, seed, epoch, data):
    """Through any sequence of layouts, each consuming part of what is left and the state
    encoded and loaded between them, the epoch delivers every sample exactly once."""
    order = Order(tuple(samples), shuffle, seed, buffer_size)
    ids = [f"s{i}" for i in range(len(samples))]
    cursor = Cursor(order)
    cursor.set_epoch(epoch)
    seen = []
    for layout in layouts:
        n = layout[0] * layout[1]
        cursor.adopt(layout)
        left = [cursor.length(s, n) - cursor.positions().get(s, 0) for s in range(n)]
        assert sum(left) == sum(samples) - len(seen)  # what is left is exactly what was not seen
        seen += consume(cursor, layout, [data.draw(st.integers(0, k)) for k in left])
        state = json.loads(json.dumps(cursor.encode(ids, DATASETS)))
        cursor = Cursor(order)
        cursor.load(state, ids, DATASETS)
    n = 2 * 2  # and the rest under one more layout
    seen += consume(cursor, (2, 2), [10 ** 6] * n)
    assert sorted(seen) == everything(samples)


def test_merged_rank_states_resume_on_another_world_size():
    order = Order(UNEVEN, True, seed=6, buffer_size=4)
    seen, states = [], []
    for rank in range(2):
        c = Cursor(order)
        seen += [x for b in loader_run(c, rank, 1, 2, 5, stop=3 + rank) for x in b]
        states.append(c.encode(IDS, DATASETS))
    merged = merge_states(states)
    assert merged["consumed"] == {"0": 15, "1": 20}
    for world in (1, 3):
        rest = []
        for rank in range(world):
            c = Cursor(order)
            c.load(merged, IDS, DATASETS)
            rest += [x for b in loader_run(c, rank, 1, world, 5) for x in b]
        assert sorted(seen + rest) == everything(UNEVEN), world


def test_a_state_of_other_settings_or_content_is_refused():
    order = Order(UNEVEN, True, seed=3, buffer_size=5)
    state = Cursor(order).encode(IDS, DATASETS)
    with pytest.raises(ValueError, match="seed=3, this dataset 4"):
        Cursor(Order(UNEVEN, True, seed=4, buffer_size=5)).load(state, IDS, DATASETS)
    with pytest.raises(ValueError, match="content differs"):
        Cursor(order).load(state, IDS, [{**DATASETS[0], "digest": "cd" * 32}])
    with pytest.raises(ValueError, match=re.escape("names shard 'd|001.tar', which this dataset does not list")):
        Cursor(order).load({**state, "excluded": {IDS[1]: "AA=="}}, IDS[:1] + ["x"] * 10, DATASETS)
    with pytest.raises(ValueError, match="buffer_size must be >= 1, got 0"):
        Order(UNEVEN, buffer_size=0)
