import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from monobev_data.pipeline.geometry import targets as T

ang = st.floats(-10, 10, allow_nan=False)
loc = st.tuples(st.floats(-60, 60), st.floats(-3, 5), st.floats(0.5, 150))
dims = st.tuples(st.floats(0.5, 5), st.floats(0.3, 4), st.floats(0.3, 15))
unit_box = st.tuples(st.floats(-1, 0), st.floats(-1, 0), st.floats(0, 1), st.floats(0, 1))


@given(ang)
def test_wrap_angle_range_and_equivalence(a):
    w = T.wrap_angle(a)
    assert -math.pi <= w < math.pi
    assert math.isclose(math.sin(w), math.sin(a), abs_tol=1e-9) and math.isclose(math.cos(w), math.cos(a), abs_tol=1e-9)


def test_wrap_angle_arrays_and_edges():
    np.testing.assert_allclose(T.wrap_angle(np.array([math.pi, -math.pi, 3 * math.pi / 2])), [-math.pi, -math.pi, -math.pi / 2])


def test_encode_target_hand_computed():
    # KITTI 000000: Pedestrian h w l = 1.89 0.48 1.20, x y z = 1.84 1.47 8.41, ry = 0.01
    t = T.encode_target((1.84, 1.47, 8.41), (1.89, 0.48, 1.20), 0.01)
    np.testing.assert_allclose(t, [1.84 / 40, (1.47 - 2) / 2, (8.41 - 50) / 50, (0.48 - 1.5) / 1.5,
                                   (1.20 - 3.5) / 3.5, (1.89 - 1.5) / 1.5, math.sin(0.01), math.cos(0.01)])


@given(loc, dims, ang)
def test_target_round_trip(location, dimensions, ry):
    l2, d2, r2 = T.decode_target(T.encode_target(location, dimensions, ry))
    np.testing.assert_allclose(l2, location, atol=1e-9)
    np.testing.assert_allclose(d2, dimensions, atol=1e-9)
    assert math.isclose(r2, T.wrap_angle(ry), abs_tol=1e-9) or math.isclose(abs(r2), math.pi, abs_tol=1e-9)


@given(st.tuples(*[st.floats(0, 2000)] * 4), st.integers(1, 4000), st.integers(1, 4000))
def test_front_box_round_trip(box, w, h):
    np.testing.assert_allclose(T.denormalize_box(T.normalize_box(box, w, h), w, h), box, atol=1e-6)


def test_front_box_hand_computed():
    assert T.normalize_box((0, 0, 1224, 370), 1224, 370) == [-1, -1, 1, 1]
    assert T.normalize_box((612, 185, 612, 185), 1224, 370) == [0, 0, 0, 0]


@given(st.tuples(*[st.floats(0, 1)] * 4))
def test_relative_round_trip(box):
    np.testing.assert_allclose(T.unit_to_relative(T.relative_to_unit(box)), box, atol=1e-12)


def test_kitti_top_box_axis_aligned():
    # ry = 0: length along x. Car at x=4, z=30, l=4, w=2 -> x in [2, 6], z in [29, 31].
    box = T.kitti_top_box((4.0, 1.6, 30.0), (1.5, 2.0, 4.0), 0.0)
    np.testing.assert_allclose(box, [2 / 40, 1 - 31 / 50, 6 / 40, 1 - 29 / 50])
    np.testing.assert_allclose(T.top_box_to_metres(box), (2, 29, 6, 31))
    # ry = pi/2: length along z.
    box = T.kitti_top_box((0.0, 1.6, 30.0), (1.5, 2.0, 4.0), math.pi / 2)
    np.testing.assert_allclose(T.top_box_to_metres(box), (-1, 28, 1, 32), atol=1e-9)


@given(loc, dims, ang)
def test_top_box_corners_ordered(location, dimensions, ry):
    u1, v1, u2, v2 = T.kitti_top_box(location, dimensions, ry)
    assert u1 <= u2 and v1 <= v2  # top-left then bottom-right
    xmin, zmin, xmax, zmax = T.top_box_to_metres([u1, v1, u2, v2])
    assert xmin <= location[0] <= xmax and zmin <= location[2] <= zmax


# --- flip rules ------------------------------------------------------------------------

@given(unit_box)
def test_flip_box_involution_and_order(box):
    f = T.flip_box(box)
    assert f[0] <= f[2]
    np.testing.assert_allclose(T.flip_box(f), box)


@given(st.tuples(st.floats(0, 600), st.floats(0, 300), st.floats(600, 1200), st.floats(300, 370)))
def test_flip_box_px_matches_normalised(box):
    w, h = 1224, 370
    np.testing.assert_allclose(T.normalize_box(T.flip_box_px(box, w), w, h), T.flip_box(T.normalize_box(box, w, h)), atol=1e-9)


@given(loc, dims, ang)
@settings(max_examples=200)
def test_flip_target_equals_target_of_mirrored_geometry(location, dimensions, ry):
    """Mirroring the scene (x -> -x) and re-encoding gives the flipped target, and the
    mirrored top box is the flipped top box: the flip rules are the geometry's."""
    mirrored = (-location[0], location[1], location[2])
    ry_f = T.flip_angle(ry)
    np.testing.assert_allclose(T.encode_target(mirrored, dimensions, ry_f), T.flip_target(T.encode_target(location, dimensions, ry)), atol=1e-9)
    np.testing.assert_allclose(T.kitti_top_box(mirrored, dimensions, ry_f), T.flip_box(T.kitti_top_box(location, dimensions, ry)), atol=1e-9)


@given(loc, ang)
def test_flip_alpha_consistent(location, ry):
    x, _, z = location
    alpha = T.alpha_from_rotation(ry, x, z)
    flipped = T.alpha_from_rotation(T.flip_angle(ry), -x, z)
    assert math.isclose(math.cos(flipped), math.cos(T.flip_angle(alpha)), abs_tol=1e-9)
    assert math.isclose(math.sin(flipped), math.sin(T.flip_angle(alpha)), abs_tol=1e-9)


@given(ang)
def test_flip_angle_involution(a):
    assert math.isclose(math.cos(T.flip_angle(T.flip_angle(a))), math.cos(a), abs_tol=1e-9)
    assert math.isclose(math.sin(T.flip_angle(a)), math.sin(a), abs_tol=1e-9)
    assert math.isclose(math.cos(T.flip_angle(a)), -math.cos(a), abs_tol=1e-9)


def test_out_of_range_counts_nan_and_limits():
    values = [-1.0, 1.0, 1.0001, float("nan"), -2]
    np.testing.assert_array_equal(T.out_of_range(values), [False, False, True, True, True])
    assert [T.out_of_range(v) for v in values] == [False, False, True, True, True]  # the scalar path agrees
