import re

import pytest

from monobev_data.pipeline.errors import InputError
from monobev_data.pipeline.sources import discover, fields, kitti
from monobev_data.pipeline.storage.store import Store

LINE = "Car 0.00 0 1.85 387.63 181.54 423.81 203.12 1.67 1.87 3.69 -16.53 2.39 58.49 1.57"
DONTCARE = "DontCare -1 -1 -10 503.89 169.71 590.61 190.13 -1 -1 -1 -1000 -1000 -1000 -10"


def test_parse_label_line_fields():
    o = kitti.parse_label_line(LINE, "l.txt", 3)
    assert o.cls == "Car" and o.occluded == 0 and o.truncated == 0.0 and o.line == 3
    assert o.bbox == (387.63, 181.54, 423.81, 203.12)
    assert o.dimensions_hwl == (1.67, 1.87, 3.69)
    assert o.location == (-16.53, 2.39, 58.49)
    assert o.rotation_y == 1.57 and o.alpha == 1.85 and o.score is None
    assert o.height_px == pytest.approx(21.58)


def test_dontcare_and_result_lines():
    assert kitti.parse_label_line(DONTCARE).cls == "DontCare"
    r = kitti.parse_label_line(LINE + " 0.93", result=True)
    assert r.score == 0.93
    with pytest.raises(InputError, match="expected 16 fields, got 15"):
        kitti.parse_label_line(LINE, "r.txt", 0, result=True)


@pytest.mark.parametrize("line, reason", [
    (LINE.rsplit(" ", 1)[0], r"l\.txt:5: expected 15 or 16 fields, got 14"),
    (LINE.replace("58.49", "abc"), r"l\.txt:5: field 'z' is not a number: 'abc'"),
    (LINE.replace("58.49", "nan"), r"field 'z' is not finite"),
    (LINE.replace("1.67", "inf"), r"field 'h' is not finite"),
    (LINE.replace("Car", "Bus"), r"unknown class 'Bus'"),
    (LINE.replace("387.63", "500.00"), r"inverted box"),
    (LINE.replace("203.12", "181.54"), r"zero area"),
    (LINE.replace(" 1.87 ", " -1.87 "), r"dimensions h w l must be positive"),
    (LINE.replace("Car 0.00 0", "Car 0.00 4"), r"occluded must be 0, 1, 2 or 3"),
    (LINE.replace("Car 0.00", "Car 1.50"), r"truncated must lie in \[0, 1\]"),
])
def test_parse_label_line_errors(line, reason):
    with pytest.raises(InputError, match=reason):
        kitti.parse_label_line(line, "l.txt", 4)


def test_error_message_is_one_line_with_file_and_line():
    with pytest.raises(InputError) as e:
        kitti.parse_label_line("Car 1 2", "a/b/000001.txt", 0)
    assert str(e.value) == "a/b/000001.txt:1: expected 15 or 16 fields, got 3" and "\n" not in str(e.value)


def test_parse_label_file_empty_and_blank_lines():
    assert kitti.parse_label_file("") == []
    objs = kitti.parse_label_file(LINE + "\n\n" + DONTCARE + "\n")
    assert [o.line for o in objs] == [0, 2]


@pytest.mark.parametrize("h, occ, trunc, want", [
    (41, 0, 0.0, 0), (40.0, 0, 0.0, 1),  # exactly 40 px is not easy
    (40.01, 0, 0.15, 0), (50, 0, 0.16, 1), (50, 1, 0.0, 1), (26, 0, 0.0, 1),
    (25.0, 0, 0.0, -1), (30, 2, 0.3, 2), (30, 2, 0.5, 2), (30, 2, 0.51, -1), (30, 3, 0.0, -1),
])
def test_difficulty(h, occ, trunc, want):
    assert kitti.difficulty(h, occ, trunc) == want


CALIB = "P0: " + " ".join(["0"] * 12) + "\nP2: 7.07e+02 0 6.04e+02 4.57e+01 0 7.07e+02 1.80e+02 -3.4e-01 0 0 1 4.9e-03\nR0_rect: 1 0 0 0 1 0 0 0 1\n"


def test_parse_calib():
    c = kitti.parse_calib(CALIB)
    assert c["P2"][0] == 707.0 and len(c["P2"]) == 12 and len(c["R0_rect"]) == 9


@pytest.mark.parametrize("text, reason", [
    ("P0: 1 2 3\n", "no P2 line"),
    ("P2: 1 2 3\n", "P2 has 3 values, expected 12"),
    ("P2: 1 2 x 4 5 6 7 8 9 10 11 12\n", r"c\.txt:1: field 'P2\[2\]' is not a number"),
    ("garbage\n", r"c\.txt:1: expected 'KEY: values'"),
])
def test_parse_calib_errors(text, reason):
    with pytest.raises(InputError, match=reason):
        kitti.parse_calib(text, "c.txt")


def test_parse_split_list():
    assert kitti.parse_split_list("000003\n000001\n\n000001") == ["000001", "000003"]
    with pytest.raises(InputError, match=r"s\.txt:2: frame id must be digits"):
        kitti.parse_split_list("000001\nabc\n", "s.txt")


def test_real_3dop_split_lists(kitti_splits_dir):
    train = kitti.parse_split_list((kitti_splits_dir / "train.txt").read_text())
    val = kitti.parse_split_list((kitti_splits_dir / "val.txt").read_text())
    assert len(train) == 3712 and len(val) == 3769 and not set(train) & set(val)


def test_real_labels_parse(kitti_root):
    for p in sorted((kitti_root / "training" / "label_2").glob("*.txt")):
        objs = kitti.parse_label_file(p.read_text(), str(p))
        assert objs, p


# ------------------------------------------------------------ numbers and text (fields)
@pytest.mark.parametrize("text, value", [
    ("34.38", 34.38), ("-0", 0.0), ("+1", 1.0), (".5", 0.5), ("5.", 5.0), ("1.5e+02", 150.0), ("7.07E-1", 0.707), ("1e3", 1000.0),
])
def test_number_grammar_accepts_decimal_and_exponent(text, value):
    assert fields.finite_floats([text], ["v"], "f.txt", 1) == [value]


@pytest.mark.parametrize("text, reason", [
    ("3_4.38", "is not a number"),  # float() reads 34.38
    ("0x1A", "is not a number"), ("1e", "is not a number"), ("--1", "is not a number"), ("", "is not a number"),
    ("\u0663.5", "is not a number"),  # float() reads the Arabic-Indic digit as 3
    ("1,5", "is not a number"), ("e5", "is not a number"),
    ("nan", "is not finite"), ("-Infinity", "is not finite"), ("inf", "is not finite"), ("1e999", "is not finite"),
])
def test_number_grammar_refuses(text, reason):
    with pytest.raises(InputError, match=f"^f.txt:3: field 'v' {reason}: {re.escape(repr(text))}$"):
        fields.finite_floats([text], ["v"], "f.txt", 3)


def test_underscore_in_a_label_field_is_refused():
    with pytest.raises(InputError, match=r"l\.txt:1: field 'z' is not a number: '5_8\.49'"):
        kitti.parse_label_line(LINE.replace("58.49", "5_8.49"), "l.txt", 0)


def test_text_lines_bom_line_breaks_and_str_bytes_agree():
    assert fields.text_lines(b"\xef\xbb\xbfa\r\nb\rc\n\nd", "f") == ["a", "b", "c", "", "d"]
    assert fields.text_lines("\ufeffa\r\nb\rc\n\nd", "f") == ["a", "b", "c", "", "d"]
    assert fields.text_lines(b"", "f") == fields.text_lines("", "f") == []
    assert fields.text_lines(b"a\n", "f") == fields.text_lines("a\n", "f") == ["a"]
    # a BOM counts only at the very start
    assert fields.text_lines(b"a\n\xef\xbb\xbfb", "f") == ["a", "\ufeffb"]
    # characters str.splitlines would also break on are text here, as for bytes
    assert fields.text_lines("a\x0cb\u2028c", "f") == ["a\x0cb\u2028c"]


@pytest.mark.parametrize("data, reason", [
    (b"ok\nCar\x00 1\n", r"^f\.txt:2: NUL byte at column 4 \(a binary file\?\)$"),
    (b"ok\nok\nCar \xe9t\xe9\n", r"^f\.txt:3: not UTF-8 text: byte 0xe9 at column 5$"),
    (b"\xff\xfeC\x00a\x00r\x00", r"^f\.txt:1: not UTF-8 text: byte 0xff at column 1$"),  # UTF-16 with its BOM
    ("ok\x00", r"^f\.txt:1: NUL byte at column 3"),
])
def test_text_lines_refuse_binary_and_non_utf8(data, reason):
    with pytest.raises(InputError, match=reason):
        fields.text_lines(data, "f.txt")


def test_parsers_take_bytes_with_a_bom():
    bom = b"\xef\xbb\xbf"
    assert kitti.parse_label_file(bom + LINE.encode() + b"\r\n", "l.txt")[0].cls == "Car"
    assert kitti.parse_calib(bom + CALIB.encode())["P0"] == [0.0] * 12
    assert kitti.parse_split_list(bom + b"000002\r\n000001\r\n") == ["000001", "000002"]
    with pytest.raises(InputError, match=r"s\.txt:1: frame id must be digits, got '\\ufeff000001'"):
        kitti.parse_split_list(b"\xef\xbb\xbf\xef\xbb\xbf000001", "s.txt")  # a second BOM is not a BOM
    with pytest.raises(InputError, match=r"s\.txt:1: frame id must be digits"):
        kitti.parse_split_list("\u0661\u0662", "s.txt")  # non-ASCII digits


# ------------------------------------------------------------------- result lines (-1 -1)
def test_result_lines_accept_minus_one_truncation_and_occlusion():
    r = kitti.parse_label_line(LINE.replace("Car 0.00 0", "Car -1 -1") + " 0.8", "r.txt", 0, result=True)
    assert (r.truncated, r.occluded, r.score) == (-1.0, -1, 0.8)
    assert kitti.parse_label_line(LINE.replace("Car 0.00 0", "Car 0.1 -1") + " 0.8", result=True).occluded == -1
    # labels still refuse them; result lines still check the fields evaluation uses
    with pytest.raises(InputError, match=r"l\.txt:1: occluded must be 0, 1, 2 or 3, got '-1'"):
        kitti.parse_label_line(LINE.replace("Car 0.00 0", "Car -1 -1"), "l.txt", 0)
    for bad, reason in [("Car -1 4", r"occluded must be 0, 1, 2 or 3 \(or -1 in a result line\), got '4'"),
                        ("Car -2 -1", r"truncated must lie in \[0, 1\] \(or -1 in a result line\), got '-2'"),
                        ("Car -1 -1.5", r"occluded must be")]:
        with pytest.raises(InputError, match=reason):
            kitti.parse_label_line(LINE.replace("Car 0.00 0", bad) + " 0.8", "r.txt", 0, result=True)
    with pytest.raises(InputError, match=r"r\.txt:1: dimensions h w l must be positive"):
        kitti.parse_label_line(LINE.replace("Car 0.00 0", "Car -1 -1").replace(" 1.87 ", " -1.87 ") + " 0.8", "r.txt", 0, result=True)
    with pytest.raises(InputError, match=r"field 'score' is not a number: '0_8'"):
        kitti.parse_label_line(LINE.replace("Car 0.00 0", "Car -1 -1") + " 0_8", "r.txt", 0, result=True)


# ------------------------------------------------------------------------ split lists
def _splits_tree(tmp_path, lists):
    (tmp_path / "ImageSets").mkdir()
    for name, text in lists.items():
        (tmp_path / "ImageSets" / f"{name}.txt").write_text(text)
    return Store(str(tmp_path))


def test_a_frame_in_two_splits_is_refused(tmp_path):
    src = _splits_tree(tmp_path, {"train": "000001\n000002\n000003\n", "val": "000004\n000003\n000002\n"})
    want = (rf"^frame 000002 is listed in two splits, {re.escape(str(tmp_path))}/ImageSets/train\.txt and "
            rf"{re.escape(str(tmp_path))}/ImageSets/val\.txt \(and 1 more\): a frame may belong to one split only$")
    with pytest.raises(ValueError, match=want):
        discover.kitti_splits(src, ["train", "val"], None)
    other = tmp_path / "mine.txt"
    other.write_text("000009\n000001\n")
    with pytest.raises(ValueError, match=rf"frame 000001 is listed in two splits, {re.escape(str(other))} and .*/train\.txt: "):
        discover.kitti_splits(src, ["train"], [other])
    assert discover.kitti_splits(src, ["val"], [other]) == {"val": ["000002", "000003", "000004"], "mine": ["000001", "000009"]}


@pytest.mark.parametrize("name", ["a/b", "../x", "..", ".", "", "a.b", "-x", "a b", "a\\b", "x\x00"])
def test_split_names_are_plain_stems(tmp_path, name):
    src = _splits_tree(tmp_path, {"train": "000001\n"})
    with pytest.raises(ValueError, match=r"^--split .* is not a plain name \(allowed: letters, digits, '_' and '-'"):
        discover.kitti_splits(src, [name], None)


def test_split_file_stem_is_checked_and_names_accepted(tmp_path):
    src = _splits_tree(tmp_path, {"train_3dop-v2": "000001\n"})
    assert discover.kitti_splits(src, ["train_3dop-v2"], None) == {"train_3dop-v2": ["000001"]}
    bad = tmp_path / "my split.txt"
    bad.write_text("000002\n")
    with pytest.raises(ValueError, match=r"--split-file .*my split\.txt: split name 'my split' is not a plain name"):
        discover.kitti_splits(src, None, [bad])
    with pytest.raises(ValueError, match=r"split 'train_3dop-v2' given twice"):
        discover.kitti_splits(src, ["train_3dop-v2", "train_3dop-v2"], None)
