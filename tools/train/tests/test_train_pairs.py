"""train_pairs.py: deterministic, exact ground truth, train split only (skipped without the
fetched corpus)."""

import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import data  # noqa: E402
import train_pairs as T  # noqa: E402


def _corpus_ready():
    try:
        import corpus

        return len(corpus.available("train")) == len(corpus.photos("train")) > 0
    except Exception:
        return False


pytestmark = pytest.mark.skipif(not _corpus_ready(), reason="corpus not fetched (python tools/train/corpus.py fetch)")


def test_only_train_photos():
    import corpus

    val = {p.name for p in corpus.photos("val")}
    names = {p.name for p in T.train_photos()}
    assert names and not names & val


def test_pairs_are_deterministic():
    a = T.train_pair(3, 5, 64)
    b = T.train_pair(3, 5, 64)
    for k in ("image1", "image2", "flow", "valid"):
        assert np.array_equal(a[k], b[k]), k


def test_ground_truth_is_exact_without_degradations(monkeypatch):
    monkeypatch.setattr(T, "degrade", lambda rng, img: img)
    monkeypatch.setattr(T, "to_u8", lambda rng, img: data._to_u8(img))
    errs = []
    for i in range(4):
        p = T.make_pair(np.random.default_rng([1, i]), 96)
        w = data.warp_image2_to_image1(p["image2"], p["flow"])
        d = np.abs(w - p["image1"].astype(np.float32)).mean(-1)
        errs.append(float(d[p["valid"]].mean()))
        assert p["valid"].any()
    assert max(errs) < 4.0, errs  # grey levels; unrelated views differ by ~30


def test_geometry_spans_the_issue_ranges():
    rng = np.random.default_rng(0)
    zooms, rots = [], []
    for _ in range(400):
        h = T._relative_h(rng, 192)
        zooms.append(data.local_scale(h, 192))
        a = h[:2, :2] / np.sqrt(abs(np.linalg.det(h[:2, :2])))
        rots.append(np.degrees(np.arctan2(a[1, 0] - a[0, 1], a[0, 0] + a[1, 1])))
    assert min(zooms) < 0.4 and max(zooms) > 2.5
    assert min(rots) < -35 and max(rots) > 35


def test_scale_heavy_pairs_replace_only_their_share_of_the_stream():
    chosen = [i for i in range(200) if T.is_scale_pair(0, i, 0.3)]
    assert 40 < len(chosen) < 80 and not T.is_scale_pair(0, chosen[0], 0.0)
    other = next(i for i in range(200) if i not in chosen)
    assert np.array_equal(T.train_pair(0, other, 64, 0.3)["image1"], T.train_pair(0, other, 64)["image1"])
    assert not np.array_equal(T.train_pair(0, chosen[0], 64, 0.3)["image1"], T.train_pair(0, chosen[0], 64)["image1"])


def test_scale_heavy_geometry_is_wave_one_s():
    rng = np.random.default_rng(0)
    zooms, rots = [], []
    for _ in range(400):
        h = T._relative_h(rng, 192, "scale")
        zooms.append(data.local_scale(h, 192))
        a = h[:2, :2] / np.sqrt(abs(np.linalg.det(h[:2, :2])))
        rots.append(abs(np.degrees(np.arctan2(a[1, 0] - a[0, 1], a[0, 0] + a[1, 1]))))
    big = np.mean([max(z, 1 / z) > 1.9 for z in zooms])
    assert 0.3 < big < 0.5 and min(zooms) < 0.4 and max(zooms) > 2.6
    assert max(rots) < 18


def test_camera_pairs_change_only_the_exposure_of_their_share():
    chosen = [i for i in range(100) if T.is_camera_pair(0, i, 0.5)]
    assert 30 < len(chosen) < 70 and T.pair_tag(0, chosen[0], 0.0, 0.5).endswith("camera")
    i = chosen[0]
    a, b = T.train_pair(0, i, 64, camera_share=0.5), T.train_pair(0, i, 64)
    for k in ("flow", "valid"):
        assert np.array_equal(a[k], b[k]), k  # same geometry, same truth
    assert not np.array_equal(a["image2"], b["image2"])
    other = next(j for j in range(100) if j not in chosen)
    assert np.array_equal(T.train_pair(0, other, 64, camera_share=0.5)["image2"], T.train_pair(0, other, 64)["image2"])
