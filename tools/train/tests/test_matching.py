"""Whole-image matching metric, real-pair geometry and corpus plumbing (numpy/scipy only; no
torch, no network, no corpus download; writes only under pytest's tmp_path)."""

import io
import os
import struct
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import corpus  # noqa: E402
import data  # noqa: E402
import matching  # noqa: E402
import realpairs  # noqa: E402


def _one_hot_maps(h, w):
    """d1 pixel p carries basis vector p; the caller places the codes in d2."""
    return np.eye(h * w, dtype=np.float32).reshape(h, w, h * w)


def test_identity_is_perfect():
    rng = np.random.default_rng(0)
    # Unit-norm: with raw inner products a higher-norm pixel can beat a pixel's own copy.
    d = matching.l2_normalize(rng.normal(size=(24, 32, 16)))
    r = matching.match_whole_image(d, d.copy(), np.eye(3), step=4)
    assert r["points"] == 6 * 8
    for t in matching.THRESHOLDS:
        assert r[f"mma@{t}"] == 1.0
    assert r["mutual"] == 1.0 and r["mutual_mma@3"] == 1.0


def test_translation_and_points_inside_b():
    rng = np.random.default_rng(1)
    big = matching.l2_normalize(rng.normal(size=(40, 50, 8)))
    d1 = big[:30, :40]
    d2 = big[5:35, 7:47]  # d2[y, x] = d1[y + 5, x + 7]: A pixel p is B pixel p − (7, 5)
    h = np.array([[1, 0, -7], [0, 1, -5], [0, 0, 1]], np.float64)
    pts, gt = matching.grid_points((30, 40), (30, 40), h, step=2)
    assert len(pts) and (gt.min(axis=0) >= 0).all() and (gt[:, 0] <= 39).all() and (gt[:, 1] <= 29).all()
    assert ((pts[:, 0] >= 7) & (pts[:, 1] >= 5)).all()
    r = matching.match_whole_image(d1, d2, h, step=2)
    assert r["points"] == len(pts)
    assert r["mma@1"] == 1.0


def test_known_errors_give_exact_shares():
    # An 8×40 image of one-hot codes; B shows A's code for grid point i at x_i + err_i.
    w = 40
    d1 = _one_hot_maps(8, w)
    d2 = np.zeros_like(d1)
    step = 8  # grid points (4, 4), (12, 4), ..., (36, 4)
    errs = {4: 0, 12: 1, 20: 2, 28: -3, 36: -5}
    for x, e in errs.items():
        d2[4, x + e] = d1[4, x]
    r = matching.match_whole_image(d1, d2, np.eye(3), step=step)
    assert r["points"] == 5
    assert r["mma@1"] == pytest.approx(2 / 5)
    assert r["mma@2"] == pytest.approx(3 / 5)
    assert r["mma@3"] == pytest.approx(4 / 5)
    assert r["mma@5"] == pytest.approx(1.0)
    np.testing.assert_allclose(sorted(r["errors"]), [0, 1, 2, 3, 5])
    # B pixel x + e carries only A's code x, so every match is mutual.
    assert r["mutual"] == 1.0
    assert r["mutual_mma@3"] == pytest.approx(4 / 5)


def test_high_norm_pixel_wins_raw_but_not_cosine():
    rng = np.random.default_rng(2)
    d = rng.normal(size=(16, 16, 8)).astype(np.float32)
    d = d + 4.0  # every descriptor shares a common direction (as ReLU features do)
    d2 = d.copy()
    d2[15, 15] = 50.0  # one huge pixel along the common direction
    raw = matching.match_whole_image(d, d2, np.eye(3), step=2)
    cos = matching.match_whole_image(d, d2, np.eye(3), step=2, normalize=True)
    assert raw["mma@3"] < 0.2
    assert cos["mma@3"] > 0.95


def test_nearest_matches_brute_force_and_takes_first_on_ties():
    rng = np.random.default_rng(3)
    q = rng.normal(size=(50, 5)).astype(np.float32)
    t = rng.normal(size=(300, 5)).astype(np.float32)
    np.testing.assert_array_equal(matching.nearest(q, t, chunk=7), np.argmax(q @ t.T, axis=1))
    t2 = np.ones((10, 3), np.float32)
    assert (matching.nearest(np.ones((4, 3), np.float32), t2) == 0).all()


def test_mutual_detects_one_way_matches():
    # Two A points carry the same code and B has it once: both match that B pixel, which
    # matches back only the first of them (ties go to the first pixel in row-major order).
    d1 = np.zeros((8, 16, 2), np.float32)
    d1[4, 4] = [1, 0]
    d1[4, 12] = [1, 0]
    d2 = np.zeros((8, 16, 2), np.float32)
    d2[4, 4] = [1, 0]
    r = matching.match_whole_image(d1, d2, np.eye(3), step=8)
    assert r["points"] == 2
    assert r["mutual"] == pytest.approx(0.5)
    assert r["mma@1"] == pytest.approx(0.5)


def test_no_points_gives_nan_and_pool_skips_it():
    d = np.zeros((8, 8, 2), np.float32)
    far = np.array([[1, 0, 100], [0, 1, 0], [0, 0, 1]], np.float64)
    r = matching.match_whole_image(d, d, far, step=4)
    assert r["points"] == 0 and np.isnan(r["mma@3"])
    good = {"points": 10, "mma@1": 1.0, "mma@2": 1.0, "mma@3": 0.5, "mma@5": 1.0, "mutual": 1.0, "mutual_mma@3": 0.5}
    other = dict(good, points=1000, **{"mma@3": 0.0})
    p = matching.pool([r, good, other])
    assert p["pairs"] == 2 and p["points"] == 1010
    assert p["mma@3"] == pytest.approx(0.25)  # mean over pairs, not over points


# ---------------------------------------------------------------------------------------------
# Real-pair geometry (on a procedural texture: no corpus needed)


def test_tilted_view_without_tilt_is_the_similarity():
    a = realpairs.similarity_view((500.0, 400.0), 1.3, 0.2, 320, 240)
    b = realpairs.tilted_view((500.0, 400.0), 1.3, 0.0, 0.7, -0.2, 320, 240, 320.0)
    b = b / b[2, 2]
    xs = np.array([0.0, 319, 0, 319, 160])
    ys = np.array([0.0, 0, 239, 239, 120])
    np.testing.assert_allclose(np.stack(data.apply_h(a, xs, ys)), np.stack(data.apply_h(b, xs, ys)), atol=1e-6)


def test_tilt_stretches_the_far_side():
    b = realpairs.tilted_view((1000.0, 1000.0), 1.0, np.deg2rad(45), 0.0, 0.0, 320, 240, 320.0)
    s = realpairs.local_scales(b, np.array([160.0, 160.0]), np.array([0.0, 239.0]))
    assert s.max() / s.min() > 1.5  # one edge of the view is much farther than the other


@pytest.mark.parametrize("group", realpairs.GROUPS)
def test_pair_homography_maps_image1_onto_image2(group):
    from scipy import ndimage

    src = data.dead_leaves(5, size=1024)
    src = ndimage.gaussian_filter(src, (1.5, 1.5, 0))  # smooth: resampling differences stay small
    o = realpairs.RealPairOptions(photometric=False)
    p = realpairs.make_pair(np.random.default_rng([9, realpairs.GROUPS.index(group)]), group, "t", src, options=o)
    assert p["image1"].shape == (240, 320, 3) and p["image2"].shape == (240, 320, 3)
    pts, gt = matching.grid_points((240, 320), (240, 320), p["h"], step=4)
    assert len(pts) > 100

    def sample(img, xy):
        im = img.astype(np.float32)
        return np.stack([ndimage.map_coordinates(im[..., c], [xy[:, 1], xy[:, 0]], order=1) for c in range(3)], -1)

    a = p["image1"][pts[:, 1], pts[:, 0]].astype(np.float32)
    b = sample(p["image2"], gt)
    off = sample(p["image2"], np.clip(gt + 3.0, 0, [319, 239]))
    err, err_off = np.abs(a - b).mean(), np.abs(a - off).mean()
    assert err < 6.0, err
    assert err_off > 2 * err, (err, err_off)


def test_pairs_are_deterministic():
    src = data.dead_leaves(6, size=1024)
    a = realpairs.make_pair(np.random.default_rng(4), "zoom_rot", "t", src)
    b = realpairs.make_pair(np.random.default_rng(4), "zoom_rot", "t", src)
    np.testing.assert_array_equal(a["image1"], b["image1"])
    np.testing.assert_array_equal(a["h"], b["h"])


# ---------------------------------------------------------------------------------------------
# Corpus plumbing


def _eet(entries):
    """A minimal Eet 2 archive holding ``entries`` (name → bytes), uncompressed."""
    n = len(entries)
    head = 12 + 24 * n
    names = b"".join(k.encode() + b"\0" for k in entries)
    data_off = head + len(names)
    out, dirs, noff, doff = b"", b"", head, data_off
    for k, v in entries.items():
        dirs += struct.pack(">6I", doff, len(v), len(v), noff, len(k) + 1, 0)
        noff += len(k) + 1
        doff += len(v)
        out += v
    return struct.pack(">III", 0x1EE70F42, n, 0) + dirs + names + out


def _jpeg(w, h, colour):
    from PIL import Image

    b = io.BytesIO()
    Image.new("RGB", (w, h), colour).save(b, format="JPEG")
    return b.getvalue()


def test_edj_members_and_read_bytes(tmp_path):
    j1, j2 = _jpeg(40, 30, (200, 10, 10)), _jpeg(20, 15, (10, 200, 10))
    (tmp_path / "bg.edj").write_bytes(_eet({"edje/images/0": j1, "edje/file": b"not a jpeg", "edje/images/1": j2}))
    members = dict(corpus._edj_members(tmp_path / "bg.edj"))
    assert set(members) == {"edje/images/0", "edje/images/1"}
    assert corpus.read_bytes(tmp_path, "bg.edj#edje/images/1") == j2
    assert corpus.read_bytes(tmp_path, "bg.edj#edje/images/7") is None
    assert corpus.image_size(j1) == (40, 30)
    assert corpus.decode_rgb(j1).shape == (30, 40, 3)


def test_manifest_round_trip(tmp_path):
    p = corpus.CorpusPhoto("pkg:a", "pkg", "1:2.0-1", "usr/share/a.jpg", "ab" * 32, 4000, 3000,
                           'CC-BY-4.0 (Trevor "Freespace")', "val")
    f = tmp_path / "m.tsv"
    corpus.write_manifest([p], f, header="two\nlines")
    assert f.read_text().startswith("# two\n# lines\n")
    assert corpus.read_manifest(f) == [p]


def test_committed_manifest_is_consistent():
    rows = corpus.read_manifest()
    assert len({r.name for r in rows}) == len(rows)
    assert len({r.sha256 for r in rows}) == len(rows)
    val = [r for r in rows if r.split == "val"]
    assert len(val) >= 40 and len({r.package for r in val}) >= 5
    assert sum(r.width * r.height >= 2_000_000 for r in rows) >= 60
    assert all(r.licence for r in rows)
    assert {r.split for r in rows} == {"train", "val"}
    # data.py's synthetic split and the corpus agree on the sample photos
    names = {r.path.rsplit("/", 1)[-1].rsplit(".", 1)[0]: r.split for r in rows if r.is_python}
    assert names["coffee"] == names["china"] == names["clock_motion"] == "val"
    assert names["astronaut"] == "train"


def test_downscale_keeps_aspect_and_long_side():
    im = np.zeros((900, 1600, 3), np.uint8)
    out = corpus.downscale(im, 800)
    assert out.shape == (450, 800, 3)
    assert corpus.downscale(im, 2000) is im
