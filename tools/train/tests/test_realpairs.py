"""realpairs.py's degradation pairs (numpy, scipy, scikit-image, PIL: no torch, no corpus)."""

import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import data  # noqa: E402


def test_degradation_pairs_are_deterministic_and_degrade_view_b():
    import realpairs
    from skimage import data as skdata

    src = skdata.astronaut().astype(np.float64) / 255.0
    src = np.kron(src, np.ones((2, 2, 1)))  # 1024²: room for 320×240 views and their zoom
    for group in realpairs.DEGRADATION_GROUPS:
        a = realpairs.make_degradation_pair(np.random.default_rng([3, group == "jpeg"]), group, "astronaut", src)
        b = realpairs.make_degradation_pair(np.random.default_rng([3, group == "jpeg"]), group, "astronaut", src)
        assert a["group"] == group and a["image1"].shape == a["image2"].shape == (240, 320, 3)
        assert a["image2"].dtype == np.uint8
        np.testing.assert_array_equal(a["image2"], b["image2"])
        # A's centre lands inside B: the views overlap.
        x, y = data.apply_h(a["h"], np.array([159.5]), np.array([119.5]))
        assert 0 <= x[0] <= 319 and 0 <= y[0] <= 239
    blur = realpairs.make_degradation_pair(np.random.default_rng(5), "blur", "astronaut", src)
    sharp = lambda im: np.abs(np.diff(im.astype(np.float64).mean(2), axis=1)).mean()
    assert sharp(blur["image2"]) < 0.7 * sharp(blur["image1"])
    jpeg = realpairs.make_degradation_pair(np.random.default_rng(5), "jpeg", "astronaut", src)
    assert 5 <= jpeg["params"]["jpeg_quality"] <= 20
