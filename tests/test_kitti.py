import pytest

from monobev_data.pipeline.sources import kitti
from monobev_data.pipeline.errors import InputError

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
