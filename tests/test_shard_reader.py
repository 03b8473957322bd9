"""read_shard's two readers: the table's plan (windows, headers compared at once) and the
member-by-member parser return the same samples; anything the plan does not describe goes
to the parser, which names the fault; nothing is returned twice or unchecked."""

from __future__ import annotations

import random

import numpy as np
import pytest

from builders import kitti_tree, sav_folder, sav_line, tars
from monobev_data.pipeline import convert as C
from monobev_data.pipeline.errors import InputError
from monobev_data.pipeline.format import reader as R
from monobev_data.pipeline.format.tar import tar_header
from monobev_data.pipeline.format.stream import open_dataset


@pytest.fixture
def sav(tmp_path):
    """An SAV dataset of 12 samples (json, front.jpg, top.jpg each) in shards of up to 5."""
    lines = [sav_line(f"{i:06d}.jpg", f"{i:06d}_b.jpg", vid=v, dist=10.0 + v) for i in range(4) for v in range(3)]
    out = tmp_path / "out"
    C.convert_sav(sav_folder(tmp_path / "s", lines), out, C.Options("sav", shard_size=5), workers=1, progress=False)
    return out


def _shards(out):
    return open_dataset(str(out)).shards


def _member_reader(monkeypatch):
    monkeypatch.setattr(R, "_plan", lambda exp, total: None)


def _count_fallbacks(monkeypatch) -> list:
    """Each call of the member-by-member reader: the first sample it is asked for."""
    calls = []
    inner = R._read_members

    def spy(shard, keep, images, exp, fetched=None):
        calls.append(int(np.flatnonzero(keep)[0]) if keep.any() else None)
        return inner(shard, keep, images, exp, fetched)

    monkeypatch.setattr(R, "_read_members", spy)
    return calls


# a window per sample, its headers built 2 members or 1024 at a time; a shard per window, 4 at a time
@pytest.mark.parametrize("window, headers", [(1 << 10, 2), (1 << 10, 1024), (1 << 18, 4)])
@pytest.mark.parametrize("images", [None, ("front",), ("top",)])
@pytest.mark.parametrize("mask", ["all", "odd", "last"])
def test_the_plan_and_the_parser_return_the_same_samples(sav, monkeypatch, window, headers, images, mask):
    monkeypatch.setattr(R, "WINDOW", window)
    monkeypatch.setattr(R, "HEADERS", headers)
    fallbacks = _count_fallbacks(monkeypatch)

    shards = _shards(sav)
    masks = [{"all": np.ones(s.samples, bool), "odd": np.arange(s.samples) % 2 == 1,
              "last": np.arange(s.samples) == s.samples - 1}[mask] for s in shards]

    def read_all():
        return [list(R.read_shard(s, keep, images)) for s, keep in zip(shards, masks)]

    planned = read_all()
    assert fallbacks == []  # every shard the writer made is read by its plan
    with monkeypatch.context() as m:
        _member_reader(m)
        parsed = read_all()
    assert planned == parsed and [len(x) for x in planned] == [int(k.sum()) for k in masks]
    assert sum(s.samples for s in shards) == 12 and len(shards) > 1
    names = {n.split(".", 1)[1] for shard in planned for _, members in shard for n in members}
    assert names == ({"json", "front.jpg", "top.jpg"} if images is None else {"json", f"{images[0]}.jpg"})


def test_the_plans_headers_are_the_writers(sav):
    rng = random.Random(0)
    exp = {"key": [f"k{i}_{'x' * rng.randrange(60)}" for i in range(40)], "members": [], "member_bytes": [], "member_crc32": []}
    for _ in exp["key"]:
        exts = rng.sample(["json", "front.jpg", "top.png", "cls"], rng.randrange(1, 4))
        exp["members"].append(exts)
        exp["member_bytes"].append([rng.choice([0, 1, 511, 512, 513, rng.randrange(1 << 20)]) for _ in exts])
        exp["member_crc32"].append([0] * len(exts))
    exp["key"][0], exp["members"][0], exp["member_bytes"][0], exp["member_crc32"][0] = "k" * 95, ["json"], [9], [0]
    sizes = [n for row in exp["member_bytes"] for n in row]
    end = sum(512 + n + (-n % 512) for n in sizes)
    total = end + 1024 + (-(end + 1024) % 10240)
    plan = R._plan(exp, total)
    assert plan is not None and plan.end == end and plan.first[-1] == len(sizes)
    want = b"".join(tar_header(name, n) for name, n in zip(plan.names, sizes))
    assert len(plan.names[0]) == 100 and len(want) == 512 * len(sizes)
    assert plan.headers(0, len(sizes)) == want
    assert plan.headers(3, 9) == want[3 * 512:9 * 512]
    assert plan.at == [int(x) for x in np.cumsum([0] + [512 + n + (-n % 512) for n in sizes])[:-1]]


@pytest.mark.parametrize("change", [
    lambda e: e["key"].__setitem__(0, "k" * 120),  # a PAX record would hold its name
    lambda e: e["key"].__setitem__(0, "caf\u00e9"),
    lambda e: e["key"].__setitem__(0, "a.b"),
    lambda e: e["members"][0].__setitem__(0, "x/y"),
    lambda e: e["member_bytes"][0].__setitem__(0, 8 ** 11),
])
def test_a_table_the_writer_would_not_write_plainly_has_no_plan(change):
    exp = {"key": ["a", "b"], "members": [["json"], ["json"]], "member_bytes": [[3], [3]], "member_crc32": [[0], [0]]}
    assert R._plan(exp, 10240) is not None
    change(exp)
    n = exp["member_bytes"][0][0]
    end = 512 + n + (-n % 512) + 1024
    assert R._plan(exp, end + 1024 + (-(end + 1024) % 10240)) is None


def test_a_shard_without_samples_reads_as_empty(tmp_path):
    """A KITTI run whose only frame has no objects commits one empty shard (an empty tar and
    table): the verified read returns nothing and raises nothing."""
    out = tmp_path / "out"
    C.convert_kitti(kitti_tree(tmp_path / "k", {"000000": []}), out, C.Options("kitti"), workers=1, progress=False)
    (shard,) = _shards(out)
    assert shard.samples == 0
    exp = R.expected_members(shard)
    assert exp["key"] == [] and R._plan(exp, shard.bytes) is None
    assert list(R.read_shard(shard)) == [] and list(R.read_shard(shard, verify=False)) == []


def test_a_plan_needs_the_manifests_file_size():
    exp = {"key": ["a"], "members": [["json"]], "member_bytes": [[3]], "member_crc32": [[0]]}
    assert R._plan(exp, 10240) is not None and R._plan(exp, 10240 + 512) is None


def _member_offset(shard_path, sample: int, member: int) -> int:
    """Byte offset of the header of the ``member``-th member of the ``sample``-th sample."""
    data, at, i, seen = shard_path.read_bytes(), 0, -1, None
    while True:
        name = data[at:at + 100].split(b"\0", 1)[0].decode()
        key = name.split(".", 1)[0]
        if key != seen:
            i, seen, j = i + 1, key, 0
        else:
            j += 1
        if (i, j) == (sample, member):
            return at
        n = int(data[at + 124:at + 135], 8)
        at += 512 + n + (-n % 512)


def test_a_damaged_header_in_a_later_window_is_named_and_nothing_comes_twice(sav, monkeypatch):
    monkeypatch.setattr(R, "WINDOW", 1 << 10)  # a window per sample
    fallbacks = _count_fallbacks(monkeypatch)
    shard = _shards(sav)[0]
    path = tars(sav)[0]
    keys = [k for k, _ in R.read_shard(shard)]
    at = _member_offset(path, 3, 1)
    data = bytearray(path.read_bytes())
    data[at + 5] ^= 0x01  # in the name field; the checksum no longer holds
    path.write_bytes(bytes(data))
    got = []
    with pytest.raises(InputError, match=rf"^{path}: truncated or malformed tar \(header checksum mismatch at byte {at}\)$"):
        for key, _ in R.read_shard(shard):
            got.append(key)
    assert fallbacks == [3]  # samples 0-2 came from the plan, the parser took over at 3
    assert got == keys[:3]


@pytest.mark.parametrize("edit", ["mtime", "padding"])
def test_a_valid_tar_the_plan_does_not_describe_is_read_by_the_parser(sav, monkeypatch, edit):
    """A header with other (valid) metadata, or non-zero bytes after the end blocks: not the
    writer's bytes, still a tar the format reads. The parser reads the rest, once."""
    monkeypatch.setattr(R, "WINDOW", 1 << 10)
    shard, path = _shards(sav)[1], tars(sav)[1]
    before = list(R.read_shard(shard))
    fallbacks = _count_fallbacks(monkeypatch)
    data = bytearray(path.read_bytes())
    if edit == "mtime":
        at = _member_offset(path, 2, 0)
        hdr = bytearray(data[at:at + 512])
        hdr[136:148] = b"%011o\0" % 1234567
        hdr[148:156] = b"        "
        hdr[148:156] = b"%06o\0 " % sum(hdr)
        data[at:at + 512] = hdr
    else:
        data[-1] = 7
    path.write_bytes(bytes(data))
    after = list(R.read_shard(shard))
    assert after == before and len(after) == shard.samples
    assert fallbacks == ([2] if edit == "mtime" else [shard.samples - 1])
