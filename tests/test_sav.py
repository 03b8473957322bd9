import pytest

from monobev_data.pipeline.sources import sav
from monobev_data.pipeline.errors import InputError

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
