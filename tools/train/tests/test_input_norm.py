"""NUMERICS.md §13 input normalisation (numpy only): the integer rules against a brute-force
evaluation in Python integers, and the invariances they exist for."""

import math
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import input_norm  # noqa: E402


def _reference(pixels, p):
    """§13's rule for pixel value ``p`` over the window ``pixels``, in Python integers."""
    vals = [int(v) for v in np.asarray(pixels).ravel()]
    n, s1, s2 = len(vals), sum(vals), sum(v * v for v in vals)
    r = max(math.isqrt(n * s2 - s1 * s1), input_norm.INPUT_NORM_MIN_STD * n)
    num = input_norm.INPUT_NORM_TARGET * (int(p) * n - s1)
    q = (2 * abs(num) + r) // (2 * r)
    return min(max(128 + (-q if num < 0 else q), 0), 255)


def test_image_lut_matches_integer_reference():
    img = np.random.default_rng(0).integers(0, 256, (23, 31, 3), dtype=np.uint8)
    lut = input_norm.input_norm_lut(img)
    for c in range(3):
        assert [int(v) for v in lut[c]] == [_reference(img[..., c], p) for p in range(256)]


def test_image_norm_reaches_target_spread_and_cancels_gain_and_offset():
    rng = np.random.default_rng(1)
    img = np.clip(rng.normal(120, 30, (60, 80, 3)), 0, 255).astype(np.uint8)
    out = input_norm.apply_input_norm(img, "image")
    assert abs(out.astype(float).mean() - 128) < 1.5
    assert abs(out.astype(float).std() - 48) < 1.5
    darker = (img.astype(np.int32) * 3 // 5 + 17).astype(np.uint8)  # exposure and black level
    diff = input_norm.apply_input_norm(darker, "image").astype(int) - out.astype(int)
    assert np.abs(diff).max() <= 2 and np.abs(diff).mean() < 1.0  # the darker copy lost 2 of every 5 levels


def test_flat_image_is_not_amplified_past_the_floor():
    img = np.full((16, 16), 90, np.uint8)
    img[::3, ::5] = 93  # noise of a grey level or so
    out = input_norm.apply_input_norm(img, "image")
    assert out.ndim == 2 and out.shape == img.shape
    # a 3-level step is scaled by 48 / 8 at the most
    assert int(out.max()) - int(out.min()) <= 3 * 48 // 8 + 1


def test_none_is_the_identity_and_unknown_is_an_error():
    img = np.arange(48, dtype=np.uint8).reshape(4, 4, 3)
    assert input_norm.apply_input_norm(img, "none") is img
    with pytest.raises(ValueError):
        input_norm.apply_input_norm(img, "global")
    with pytest.raises(TypeError):
        input_norm.input_norm_lut(img.astype(np.float32))


def test_local_matches_integer_reference_at_borders_and_inside():
    img = np.random.default_rng(2).integers(0, 256, (19, 26, 3), dtype=np.uint8)
    radius = 4
    out = input_norm.local_input_norm(img, radius)
    for y in (0, 3, 9, 18):
        for x in (0, 5, 13, 25):
            for c in range(3):
                win = img[max(0, y - radius) : y + radius + 1, max(0, x - radius) : x + radius + 1, c]
                assert out[y, x, c] == _reference(win, img[y, x, c]), (y, x, c)


def test_local_cancels_a_shading_ramp():
    rng = np.random.default_rng(3)
    tex = rng.normal(0, 25, (96, 128))
    ramp = np.linspace(60, 190, 128)[None, :]
    lit = np.clip(tex + 128, 0, 255).astype(np.uint8)
    shaded = np.clip(tex * ramp / 128 + ramp, 0, 255).astype(np.uint8)
    a = input_norm.apply_input_norm(lit, "local").astype(float)
    b = input_norm.apply_input_norm(shaded, "local").astype(float)
    g = input_norm.apply_input_norm(shaded, "image").astype(float)
    inner = (slice(8, -8), slice(8, -8))
    # local normalisation undoes the ramp far better than one statistic for the whole picture
    assert np.abs(a - b)[inner].mean() < 0.5 * np.abs(a - g)[inner].mean()


# The cross-language check: `tools/tests/input_norm_engine.rs` runs the engine's tables
# (autoscaler::pyramid::InputTables, which the int8 engine and the f32 reference use) on the
# same pictures and compares them with the golden file's tables.
GOLDEN = os.path.join(
    os.path.dirname(__file__), "..", "..", "..", "tests", "data", "input_norm_tables.json"
)


def test_engine_golden_tables_are_this_rule():
    import json

    with open(GOLDEN) as f:
        golden = json.load(f)
    assert [c["name"] for c in golden["cases"]] == [c["name"] for c in input_norm.GOLDEN_CASES]
    for case in golden["cases"]:
        lut = input_norm.input_norm_lut(input_norm.golden_picture(case))
        assert lut.tolist() == case["tables"], case["name"]
