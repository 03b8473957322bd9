import re

import pytest

from monobev_data.pipeline.errors import InputError
from monobev_data.pipeline.sources import discover, sav
from monobev_data.pipeline.storage.store import Store

LINE = "004190.jpg, 004190_b.jpg, 000694048, 004067225593, 20.367, 229.760, 0.535, 0.503, 0.618, 0.544, 0.549, 0.021, 0.679, 0.190"


def test_parse_real_line():
    o = sav.parse_sav_line(LINE, "a.txt", 7)
    assert (o.frame, o.birdseye, o.vehicle_id, o.model_hash) == ("004190.jpg", "004190_b.jpg", "000694048", "004067225593")
    assert o.distance == 20.367 and o.yaw_deg == 229.76 and o.line == 7
    assert o.front_rel == (0.535, 0.503, 0.618, 0.544) and o.top_rel == (0.549, 0.021, 0.679, 0.190)


def _with(i, value):
    f = [x.strip() for x in LINE.split(",")]
    f[i] = value
    return ", ".join(f)


@pytest.mark.parametrize("line, reason", [
    (LINE.rsplit(",", 1)[0], r"a\.txt:3: expected 14 comma-separated fields, got 13"),
    (_with(4, "far"), r"a\.txt:3: field 'distance' is not a number: 'far'"),
    (_with(5, "nan"), r"field 'yaw' is not finite"),
    (_with(6, "inf"), r"field 'front_x_min' is not finite"),
    (_with(4, "-1"), r"distance must be >= 0"),
    (_with(8, "0.4"), r"frontal box .* is inverted"),
    (_with(13, "0.021"), r"bird's-eye box .* has zero area"),
    (_with(12, "1.2"), r"bird's-eye box .* leaves the relative range"),
    (_with(0, "../../etc/x.jpg"), r"frontal frame path '\.\./\.\./etc/x\.jpg' escapes the source folder"),
    (_with(1, "/abs/b.jpg"), r"bird's-eye frame path '/abs/b\.jpg' escapes"),
    (_with(0, ""), r"escapes"),
])
def test_parse_errors(line, reason):
    with pytest.raises(InputError, match=reason):
        sav.parse_sav_line(line, "a.txt", 2)


def test_iter_lines_skips_blank_keeps_numbers():
    assert list(sav.iter_lines([b"a\n", b"\n", b"b\r\n"], 10)) == [(10, "a"), (12, "b")]


def test_real_sample_line(sav_root):
    (line,) = [ln for ln in (sav_root / "sample_data.txt").read_text().splitlines() if ln.strip()]
    assert sav.parse_sav_line(line).frame == "004190.jpg"


def test_iter_lines_drops_a_bom_at_the_first_line_only():
    assert list(sav.iter_lines([b"\xef\xbb\xbfa\n", b"\xef\xbb\xbfb\n"])) == [(0, "a"), (1, "\ufeffb")]
    # a range that starts inside the file: its first line is not the file's first line
    assert list(sav.iter_lines([b"\xef\xbb\xbfb\n"], 5)) == [(5, "\ufeffb")]


def test_bom_does_not_reach_the_frame_path():
    ((_, o),) = list(sav.parse_lines([b"\xef\xbb\xbf" + LINE.encode() + b"\r\n"], "a.txt"))
    assert o.frame == "004190.jpg"


def test_parse_lines_yields_each_bad_line_and_goes_on():
    raw = [LINE.encode() + b"\n", b"\n", _with(0, "x.j\x00pg").encode() + b"\n", b"caf\xe9" + LINE.encode()[6:] + b"\n",
           _with(4, "2_0.367").encode() + b"\n", LINE.encode()]
    got = list(sav.parse_lines(raw, "a.txt", 10))
    assert [i for i, _ in got] == [10, 12, 13, 14, 15]
    assert [str(x) if isinstance(x, InputError) else x.frame for _, x in got] == [
        "004190.jpg", "a.txt:13: NUL byte at column 4 (a binary file?)", "a.txt:14: not UTF-8 text: byte 0xe9 at column 4",
        "a.txt:15: field 'distance' is not a number: '2_0.367'", "004190.jpg"]
    with pytest.raises(InputError, match=r"^a\.txt:3: NUL byte"):
        list(sav.iter_lines(raw, 0, "a.txt"))


def test_underscore_number_is_refused():
    with pytest.raises(InputError, match=r"a\.txt:3: field 'yaw' is not a number: '22_9\.760'"):
        sav.parse_sav_line(_with(5, "22_9.760"), "a.txt", 2)


# --------------------------------------------------------- inputs stay inside SRC (discover)
def test_check_inside_follows_symlinks(tmp_path):
    (tmp_path / "src" / "sub").mkdir(parents=True)
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "x.jpg").write_bytes(b"x")
    (tmp_path / "src" / "sub" / "a.jpg").write_bytes(b"a")
    (tmp_path / "src" / "in.jpg").symlink_to(tmp_path / "src" / "sub" / "a.jpg")
    (tmp_path / "src" / "out.jpg").symlink_to(tmp_path / "out" / "x.jpg")
    (tmp_path / "src" / "dir").symlink_to(tmp_path / "out", target_is_directory=True)
    (tmp_path / "src" / "dangling.jpg").symlink_to(tmp_path / "out" / "missing.jpg")
    src = Store(str(tmp_path / "src"))
    for name in ("sub/a.jpg", "in.jpg", "missing.jpg"):
        discover.check_inside(src, name)
    for name in ("out.jpg", "dir/x.jpg", "dangling.jpg"):
        with pytest.raises(InputError, match=rf"^{re.escape(src.display(name))}: resolves to .*/out/.*, outside the source folder "):
            discover.check_inside(src, name)
    assert discover.read_source(src, "out.jpg") == b"x"  # unconfined (KITTI): the tree's own links are followed
    with pytest.raises(InputError, match="outside the source folder"):
        discover.read_source(src, "out.jpg", confined=True)
    with pytest.raises(InputError, match=r"missing\.jpg: file not found$"):
        discover.read_source(src, "missing.jpg", confined=True)
    # a SRC that is itself a symlink is resolved first
    (tmp_path / "alias").symlink_to(tmp_path / "src", target_is_directory=True)
    discover.check_inside(Store(str(tmp_path / "alias")), "in.jpg")


def test_sav_source_refuses_an_annotation_file_outside_src(tmp_path):
    (tmp_path / "src").mkdir()
    (tmp_path / "src" / "a.txt").write_text(LINE + "\n")
    (tmp_path / "other.txt").write_text(LINE + "\n")
    root, files = discover.sav_source(str(tmp_path / "src"))
    assert files == ["a.txt"]
    (tmp_path / "src" / "b.txt").symlink_to(tmp_path / "other.txt")
    with pytest.raises(InputError, match=r"src/b\.txt: resolves to .*/other\.txt, outside the source folder"):
        discover.sav_source(str(tmp_path / "src"))
    # naming the file itself is a choice of the user's: allowed
    assert discover.sav_source(str(tmp_path / "src" / "b.txt"))[1] == ["b.txt"]
