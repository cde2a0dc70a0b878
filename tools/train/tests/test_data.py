"""Ground truth of the synthetic pairs (numpy only; runs without torch)."""

import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import data  # noqa: E402
from data import PairOptions, make_pair, train_pair, validation_pairs, warp_image2_to_image1  # noqa: E402

CLEAN = PairOptions(size=64, photometric=False, occluders=True, large_scale_share=0.0)


def _interior(valid, margin=2):
    m = valid.copy()
    m[:margin] = m[-margin:] = False
    m[:, :margin] = m[:, -margin:] = False
    return m


def _blur(x, sigma=1.0):
    from scipy import ndimage

    return ndimage.gaussian_filter(x.astype(np.float32), (sigma, sigma, 0))


@pytest.mark.parametrize("index", range(6))
def test_flow_maps_pixels(index):
    from scipy import ndimage

    p = train_pair(11, index, CLEAN)
    # Pixels near a layer edge mix two surfaces after resampling; keep pixels whose 7x7
    # neighbourhood is one layer, away from the image border.
    lab = p["labels1"]
    v = _interior(p["valid"], 3) & (ndimage.minimum_filter(lab, 7) == ndimage.maximum_filter(lab, 7))
    assert v.sum() > 500
    # A light blur of both sides removes the resampling differences of hard texture edges
    # (dead leaves) without hiding a one-pixel error.
    target = _blur(p["image1"])
    err = np.abs(_blur(warp_image2_to_image1(p["image2"], p["flow"])) - target)[v].mean()
    err_1px = np.abs(_blur(warp_image2_to_image1(p["image2"], p["flow"] + np.float32(1.0))) - target)[v].mean()
    assert err < 3.0, err
    assert err_1px > 3 * err, (err, err_1px)


def test_flow_maps_pixels_under_large_scale_change():
    opts = PairOptions(size=64, photometric=False, occluders=False, large_scale_share=1.0)
    rng = np.random.default_rng(5)
    checked = 0
    for _ in range(6):
        p = make_pair(rng, "train", opts)
        assert max(p["scale_ratio"], 1 / p["scale_ratio"]) > 1.8
        v = _interior(p["valid"])
        if v.sum() < 200:
            continue
        warped = warp_image2_to_image1(p["image2"], p["flow"])
        # The zoomed-out view is blurrier; compare after blurring both the same amount.
        from scipy import ndimage

        a = ndimage.gaussian_filter(warped, (1.5, 1.5, 0))
        b = ndimage.gaussian_filter(p["image1"].astype(np.float32), (1.5, 1.5, 0))
        v = _interior(v, 5)
        err = np.abs(a - b)[v].mean()
        assert err < 6.0, err
        checked += 1
    assert checked >= 2


def test_occlusion_mask_marks_other_layers():
    rng = np.random.default_rng(3)
    opts = PairOptions(size=64, photometric=False, occluders=True, max_occluders=3)
    found = 0
    for _ in range(10):
        p = make_pair(rng, "train", opts)
        q = np.stack(np.mgrid[0:64, 0:64][::-1], -1) + p["flow"]
        qi = np.round(q).astype(int)
        iv = p["in_view"]
        assert not (p["valid"] & p["occluded"]).any()
        assert ((p["valid"] | p["occluded"]) <= iv).all()
        # Valid pixels land on their own layer in image 2; occluded ones on another layer.
        l2 = p["labels2"][qi[..., 1].clip(0, 63), qi[..., 0].clip(0, 63)]
        assert (l2[p["valid"]] == p["labels1"][p["valid"]]).all()
        occ = p["occluded"]
        # Where the nearest image-2 pixel shows another layer, the pixel is occluded.
        other = iv & (l2 != p["labels1"])
        assert (other <= occ).all()
        # And every occluded pixel has another layer among the four bilinear neighbours of q.
        x0 = np.floor(q[..., 0]).clip(0, 63).astype(int)
        y0 = np.floor(q[..., 1]).clip(0, 63).astype(int)
        x1, y1 = (x0 + 1).clip(0, 63), (y0 + 1).clip(0, 63)
        l1 = p["labels1"]
        l2n = p["labels2"]
        mixed = (l2n[y0, x0] != l1) | (l2n[y0, x1] != l1) | (l2n[y1, x0] != l1) | (l2n[y1, x1] != l1)
        assert (occ <= mixed).all()
        if other.sum() > 20:
            found += 1
        # in_view is exactly "q inside image 2".
        inside = (q[..., 0] >= 0) & (q[..., 0] <= 63) & (q[..., 1] >= 0) & (q[..., 1] <= 63)
        assert (inside == iv).all()
    assert found >= 2


def test_deterministic_by_seed():
    a = train_pair(4, 7, PairOptions(size=48))
    b = train_pair(4, 7, PairOptions(size=48))
    c = train_pair(4, 8, PairOptions(size=48))
    for k in ("image1", "image2", "flow", "valid", "occluded"):
        assert np.array_equal(a[k], b[k])
    assert not np.array_equal(a["image1"], c["image1"])


def test_validation_uses_only_validation_photos():
    train_names = {p.name for p in data.TRAIN_PHOTOS}
    val_names = {p.name for p in data.VALIDATION_PHOTOS}
    assert not train_names & val_names
    assert "stereo_motorcycle" not in train_names | val_names
    pairs = validation_pairs(3, PairOptions(size=32))
    val_textures = {f"dead_leaves:{k}" for k in data.VALIDATION_DEAD_LEAVES_SEEDS}
    assert all(p["source"] in val_names | val_textures for p in pairs)
    again = validation_pairs(3, PairOptions(size=32))
    assert all(np.array_equal(x["image1"], y["image1"]) for x, y in zip(pairs, again))


def test_output_types():
    p = train_pair(0, 0, PairOptions(size=40))
    assert p["image1"].dtype == np.uint8 and p["image1"].shape == (40, 40, 3)
    assert p["image2"].dtype == np.uint8
    assert p["flow"].dtype == np.float32 and p["flow"].shape == (40, 40, 2)
    assert p["valid"].dtype == np.bool_


def test_validation_textures_are_never_training_textures():
    assert min(data.VALIDATION_DEAD_LEAVES_SEEDS) >= data.DEAD_LEAVES_POOL
    rng = np.random.default_rng(3)
    train_sources = {data.pick_source(rng, "train")[0] for _ in range(400)}
    val_sources = {data.pick_source(rng, "val")[0] for _ in range(400)}
    assert any(s.startswith("dead_leaves:") for s in val_sources)
    assert not train_sources & val_sources


def test_view_scale_sets_how_much_of_the_source_a_view_shows():
    # Same draws, views twice as zoomed out: the background maps twice as many source pixels.
    near = data.make_pair(np.random.default_rng(11), "train", PairOptions(size=48, view_scale=(1.0, 1.0),
                                                                       photometric=False, occluders=False))
    far = data.make_pair(np.random.default_rng(11), "train", PairOptions(size=48, view_scale=(2.0, 2.0),
                                                                      photometric=False, occluders=False))
    assert near["source"] == far["source"]
    assert not np.array_equal(near["image1"], far["image1"])
