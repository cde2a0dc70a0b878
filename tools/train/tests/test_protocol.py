"""The 201-candidate and full-window protocols (numpy only)."""

import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import protocol  # noqa: E402


def test_candidates_in_clipped_window_and_gt_first():
    rng = np.random.default_rng(0)
    gt = np.array([[0, 0], [50, 40], [95, 95], [10, 90]])
    cand = protocol.sample_candidates(rng, gt, 200, 32, 96, 96)
    assert cand.shape == (4, 201, 2)
    assert (cand[:, 0] == gt).all()
    neg = cand[:, 1:]
    assert not ((neg == gt[:, None]).all(-1)).any()
    assert (np.abs(neg - gt[:, None]) <= 32).all()
    assert (neg >= 0).all() and (neg <= 95).all()
    # Negatives spread over the window, not a few positions.
    assert len({tuple(c) for c in neg[1]}) > 150


def test_top1_protocols_on_known_descriptors():
    # One-hot position codes: the descriptor of pixel (x, y) matches only itself.
    h = w = 20
    d = np.zeros((h, w, h * w), np.float32)
    d.reshape(h * w, h * w)[np.arange(h * w), np.arange(h * w)] = 1
    flow = np.zeros((h, w, 2), np.float32)
    valid = np.ones((h, w), bool)
    pair = {"flow": flow, "valid": valid}
    src, gt, cand = protocol.pair_protocol(np.random.default_rng(1), pair, 50, 30, 5)
    assert protocol.top1_candidates(d, d, src, cand).all()
    assert protocol.top1_window(d, d, src, gt, 5).all()
    # All-equal scores: ties never count for the GT among candidates; the window picks the
    # first pixel in row-major order (NUMERICS.md §10).
    z = np.ones((h, w, 4), np.float32)
    assert not protocol.top1_candidates(z, z, src, cand).any()
    hits = protocol.top1_window(z, z, src, gt, 5)
    first = (np.maximum(gt[:, 0] - 5, 0) == gt[:, 0]) & (np.maximum(gt[:, 1] - 5, 0) == gt[:, 1])
    assert (hits == first).all()


def test_rounding_half_up():
    assert protocol.round_half_up(np.array([0.5, 1.49, -0.5, 2.5])).tolist() == [1, 1, 0, 3]


def test_weighted_sources_avoid_zero_weight_pixels():
    rng = np.random.default_rng(0)
    valid = np.ones((20, 30), bool)
    weight = np.zeros((20, 30))
    weight[5:10, 7:12] = 1.0  # 25 pixels
    src = protocol.sample_sources(rng, valid, 100, weight)
    assert len(src) == 25 and len({tuple(p) for p in src}) == 25
    assert ((src[:, 0] >= 7) & (src[:, 0] < 12) & (src[:, 1] >= 5) & (src[:, 1] < 10)).all()
    assert len(protocol.sample_sources(rng, valid, 10, np.zeros((20, 30)))) == 0


def test_texture_weight_is_floor_on_flat_and_one_on_edges():
    flat = np.full((32, 32, 3), 120, np.uint8)
    assert np.allclose(protocol.texture_weight(flat), 0.1)
    step = np.zeros((32, 32), np.uint8)
    step[:, 16:] = 200
    w = protocol.texture_weight(step)
    assert w[:, 14:18].min() == 1.0
    assert w.min() >= 0.1 and w.max() <= 1.0
