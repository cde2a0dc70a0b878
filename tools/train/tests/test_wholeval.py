"""wholeval.py's geometry and matching (numpy + torch)."""

import os
import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch")
sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import data  # noqa: E402
import wholeval as W  # noqa: E402


def test_viewpoint_homography_is_identity_at_zero_and_fixes_the_centre():
    np.testing.assert_allclose(W.viewpoint_h(0, "y"), np.eye(3), atol=1e-9)
    c = (W.SIZE - 1) / 2
    for axis in "xy":
        h = W.viewpoint_h(40, axis)
        x, y = data.apply_h(h, np.array([c]), np.array([c]))
        assert abs(x[0] - c) < 1e-6 and abs(y[0] - c) < 1e-6
        # Foreshortening: one side of A shrinks in B, the opposite side grows.
        e = 100.0
        if axis == "y":
            xs, ys = np.array([c - e, c - e, c + e, c + e]), np.array([c - 10, c + 10, c - 10, c + 10])
            qx, qy = data.apply_h(h, xs, ys)
            left, right = qy[1] - qy[0], qy[3] - qy[2]
            assert max(left, right) / min(left, right) > 1.5


def test_similarity_homography_zooms_about_the_centre():
    h = W.similarity_h(2.0, 90)
    c = (W.SIZE - 1) / 2
    x, y = data.apply_h(h, np.array([c + 1.0]), np.array([c]))
    np.testing.assert_allclose([x[0], y[0]], [c, c + 2.0], atol=1e-9)


def test_match_pair_finds_identical_descriptors_and_mutual_flags():
    rng = np.random.default_rng(0)
    d = rng.standard_normal((10, 12, 5)).astype(np.float32)
    pts = np.array([[0, 0], [11, 9], [5, 4]])
    m, mutual = W.match_pair(d, d, pts)
    np.testing.assert_array_equal(m, pts)
    assert mutual.all()


def test_grid_points_keep_only_points_seen_in_both_views():
    pair = W.make_pairs()[2]  # coffee ×2 zoom: only A's centre is seen in B
    pts, gt = W.grid_points(pair)
    assert 0 < len(pts) < (W.SIZE // W.STEP) ** 2
    assert (gt >= 0).all() and (gt <= W.SIZE - 1).all()
    assert pair["inside1"][pts[:, 1], pts[:, 0]].all()
