"""Hand-computed overlaps for image, bird's-eye and 3D boxes (KITTI conventions)."""

import math

import numpy as np
import pytest

from monobev_data.pipeline.geometry import iou


def test_box2d_identical_disjoint_contained_half():
    a = np.array([[0.0, 0.0, 10.0, 10.0]])
    q = np.array([[0, 0, 10, 10], [20, 20, 30, 30], [2, 2, 7, 7], [5, 0, 15, 10], [10, 0, 20, 10.0]])
    got = iou.box2d_overlap(a, q)[0]
    # half overlap: 50 / (100 + 100 - 50); touching edges: 0
    np.testing.assert_allclose(got, [1.0, 0.0, 25 / 100, 50 / 150, 0.0])


def test_box2d_criteria():
    a = np.array([[0.0, 0.0, 10.0, 10.0]])
    b = np.array([[5.0, 0.0, 25.0, 10.0]])  # inter 50, areas 100 and 200
    assert iou.box2d_overlap(a, b, 0)[0, 0] == pytest.approx(0.5)
    assert iou.box2d_overlap(a, b, 1)[0, 0] == pytest.approx(0.25)
    assert iou.box2d_overlap(a, b, 2)[0, 0] == pytest.approx(50.0)
    with pytest.raises(ValueError, match="criterion"):
        iou.box2d_overlap(a, b, 3)
    with pytest.raises(ValueError, match=r"\(N, 4\)"):
        iou.box2d_overlap(np.zeros((2, 3)), b)


def test_empty_inputs_give_empty_matrices():
    assert iou.box2d_overlap(np.zeros((0, 4)), np.zeros((3, 4))).shape == (0, 3)
    assert iou.bev_overlap(np.zeros((2, 5)), np.zeros((0, 5))).shape == (2, 0)
    assert iou.iou3d_overlap(np.zeros((0, 7)), np.zeros((0, 7))).shape == (0, 0)


def test_bev_axis_aligned_cases():
    a = np.array([[0.0, 0.0, 4.0, 2.0, 0.0]])  # x z l w ry: 4 m along x, 2 m along z
    q = np.array([
        [0.0, 0.0, 4.0, 2.0, 0.0],  # identical
        [10.0, 0.0, 4.0, 2.0, 0.0],  # disjoint
        [0.0, 0.0, 2.0, 1.0, 0.0],  # contained: 2 / 8
        [2.0, 0.0, 4.0, 2.0, 0.0],  # half along x: 4 / 12
        [0.0, 0.0, 4.0, 2.0, math.pi],  # a half turn is the same footprint
    ])
    np.testing.assert_allclose(iou.bev_overlap(a, q)[0], [1.0, 0.0, 0.25, 4 / 12, 1.0], atol=1e-12)


def test_bev_rotation_convention_matches_kitti():
    # ry = pi/2 turns the length from x onto z (rotation about the camera's y axis)
    along_z = np.array([[0.0, 0.0, 2.0, 4.0, 0.0]])
    turned = np.array([[0.0, 0.0, 4.0, 2.0, math.pi / 2]])
    assert iou.bev_overlap(along_z, turned)[0, 0] == pytest.approx(1.0)
    # the corners of a box with ry follow x' = cos*dx + sin*dz, z' = -sin*dx + cos*dz
    c = iou.bev_corners(np.array([[0.0, 0.0, 2.0, 0.0, 0.3]]))[0]
    assert c[2] == pytest.approx([math.cos(0.3), -math.sin(0.3)])


def test_bev_rotated_45_degree_squares():
    # a 2x2 square and the same square turned 45 degrees: the intersection is a regular
    # octagon; cutting the 4 corner triangles (legs 2 - sqrt(2)) off the square gives
    # 4 - 2 * (2 - sqrt(2))^2 = 8 (sqrt(2) - 1)
    sq = np.array([[1.0, 5.0, 2.0, 2.0, 0.0]])
    rot = np.array([[1.0, 5.0, 2.0, 2.0, math.pi / 4]])
    inter = 8 * (math.sqrt(2) - 1)
    assert iou.bev_overlap(sq, rot, 2)[0, 0] == pytest.approx(inter, rel=1e-12)
    assert iou.bev_overlap(sq, rot)[0, 0] == pytest.approx(inter / (8 - inter), rel=1e-12)
    # the diamond moved 1 m along x (centre x = 2): the square keeps its left half
    # (x <= 2, area 2) minus the two tips beyond z = 5 +- 1 (right triangles, legs sqrt2 - 1)
    shifted = np.array([[2.0, 5.0, 2.0, 2.0, math.pi / 4]])
    want = 2 - (math.sqrt(2) - 1) ** 2
    assert iou.bev_overlap(sq, shifted, 2)[0, 0] == pytest.approx(want, rel=1e-12)


def _clip_area(p, q):
    """Independent check: Sutherland-Hodgman clipping of convex polygon p by q (CCW)."""
    def side(a, b, c):
        return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])

    def ccw(poly):
        s = sum(poly[i][0] * poly[(i + 1) % 4][1] - poly[(i + 1) % 4][0] * poly[i][1] for i in range(4))
        return poly if s > 0 else poly[::-1]

    out = list(ccw(list(map(tuple, p))))
    q = ccw(list(map(tuple, q)))
    for i in range(4):
        a, b = q[i], q[(i + 1) % 4]
        inp, out = out, []
        for j in range(len(inp)):
            cur, prev = inp[j], inp[j - 1]
            ci, pi = side(a, b, cur) >= 0, side(a, b, prev) >= 0
            if ci != pi:
                d1, d2 = side(a, b, prev), side(a, b, cur)
                t = d1 / (d1 - d2)
                out.append((prev[0] + t * (cur[0] - prev[0]), prev[1] + t * (cur[1] - prev[1])))
            if ci:
                out.append(cur)
        if not out:
            return 0.0
    return abs(sum(out[i][0] * out[(i + 1) % len(out)][1] - out[(i + 1) % len(out)][0] * out[i][1]
                   for i in range(len(out)))) / 2


def test_bev_random_pairs_match_polygon_clipping():
    rng = np.random.default_rng(7)
    n = 300
    a = np.c_[rng.uniform(-2, 2, (n, 2)), rng.uniform(0.3, 5, (n, 2)), rng.uniform(-4, 4, n)]
    b = np.c_[rng.uniform(-2, 2, (n, 2)), rng.uniform(0.3, 5, (n, 2)), rng.uniform(-4, 4, n)]
    got = iou.bev_intersection_pairs(a, b)
    ca, cb = iou.bev_corners(a), iou.bev_corners(b)
    want = np.array([_clip_area(ca[i], cb[i]) for i in range(n)])
    np.testing.assert_allclose(got, want, atol=1e-9)
    assert (want > 0).sum() > n // 3  # the sample really exercises overlaps


def test_bev_matrix_is_symmetric_and_bounded():
    rng = np.random.default_rng(3)
    a = np.c_[rng.uniform(-3, 3, (20, 2)), rng.uniform(0.5, 4, (20, 2)), rng.uniform(-3, 3, 20)]
    m = iou.bev_overlap(a, a)
    np.testing.assert_allclose(m, m.T, atol=1e-12)
    np.testing.assert_allclose(np.diag(m), 1.0, atol=1e-12)
    assert (m >= 0).all() and (m <= 1 + 1e-12).all()


def test_iou3d_partial_height_overlap_y_down():
    # h w l x y z ry; y is the bottom (y down): box A spans y 0..2, box B spans 1..3
    a = np.array([[2.0, 2.0, 4.0, 0.0, 2.0, 10.0, 0.0]])
    b = np.array([[2.0, 2.0, 4.0, 0.0, 3.0, 10.0, 0.0]])
    # same footprint (8 m^2), vertical overlap 1 m: 8 / (16 + 16 - 8)
    assert iou.iou3d_overlap(a, b)[0, 0] == pytest.approx(8 / 24)
    assert iou.iou3d_overlap(a, a)[0, 0] == pytest.approx(1.0)
    # stacked exactly on top of each other (spans 0..2 and 2..4): no overlap
    c = np.array([[2.0, 2.0, 4.0, 0.0, 4.0, 10.0, 0.0]])
    assert iou.iou3d_overlap(a, c)[0, 0] == 0.0
    # half the footprint (shift 2 m along x) and half the height: 4 * 1 / (16 + 16 - 4)
    d = np.array([[2.0, 2.0, 4.0, 2.0, 3.0, 10.0, 0.0]])
    assert iou.iou3d_overlap(a, d)[0, 0] == pytest.approx(4 / 28)
    # criterion 2: the raw intersection volume
    assert iou.iou3d_overlap(a, d, 2)[0, 0] == pytest.approx(4.0)


def test_iou3d_rotated_uses_bev_intersection():
    a = np.array([[1.0, 2.0, 2.0, 1.0, 1.5, 5.0, 0.0]])
    b = np.array([[1.0, 2.0, 2.0, 1.0, 1.5, 5.0, math.pi / 4]])
    inter = 8 * (math.sqrt(2) - 1)
    assert iou.iou3d_overlap(a, b)[0, 0] == pytest.approx(inter / (8 - inter))
    np.testing.assert_allclose(iou.boxes3d_to_bev(a), [[1.0, 5.0, 2.0, 2.0, 0.0]])


def test_box2d_iou_pairs_matches_the_matrix_diagonal():
    import numpy as np

    from monobev_data.pipeline.geometry.iou import box2d_overlap, box2d_iou_pairs

    a = np.array([[0, 0, 2, 2], [0, 0, 1, 1], [0, 0, 1, 1], [-1, -1, 0.5, 0.5]], float)
    b = np.array([[1, 0, 3, 2], [0, 0, 1, 1], [2, 2, 3, 3], [-1, -1, 0.5, 0.5]], float)
    np.testing.assert_allclose(box2d_iou_pairs(a, b), [2 / 6, 1.0, 0.0, 1.0])
    np.testing.assert_allclose(box2d_iou_pairs(a, b), np.diag(box2d_overlap(a, b)))
