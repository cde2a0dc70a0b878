"""valsets.py (validation v3, issue 35): numpy, scipy, scikit-image, PIL only — no torch, no
corpus: the photos are generated arrays passed in."""

import json
import os
import sys

import numpy as np
import pytest
from scipy import ndimage

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import data  # noqa: E402
import realpairs  # noqa: E402
import valsets  # noqa: E402


def _textured_photo(seed=0, w=1100, h=850):
    """A photo-like float RGB array: smooth colour fields plus band-limited detail."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    img = np.zeros((h, w, 3))
    for c in range(3):
        for _ in range(6):
            t, lam, ph = rng.uniform(0, np.pi), rng.uniform(20, 200), rng.uniform(0, 2 * np.pi)
            img[..., c] += np.sin(2 * np.pi * (np.cos(t) * xx + np.sin(t) * yy) / lam + ph)
    detail = ndimage.gaussian_filter(rng.normal(0, 1, (h, w)), 2.0)
    img = 0.5 + 0.12 * img / 6 ** 0.5 + 2.0 * detail[..., None]
    return np.clip(img, 0, 1).astype(np.float32)


def _smooth_photo(seed=0, w=1100, h=850):
    """Low-frequency content only: anti-aliasing and resampling barely change it."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    img = np.zeros((h, w, 3))
    for c in range(3):
        for _ in range(5):
            t, lam, ph = rng.uniform(0, np.pi), rng.uniform(60, 250), rng.uniform(0, 2 * np.pi)
            img[..., c] += np.sin(2 * np.pi * (np.cos(t) * xx + np.sin(t) * yy) / lam + ph)
    return np.clip(0.5 + 0.18 * img / 5 ** 0.5, 0, 1).astype(np.float32)


ONE_EACH = {g: 1 for g in valsets.GROUPS}


@pytest.fixture(scope="module")
def small_set():
    srcs = [("a", "sha-a", _textured_photo(0)), ("b", "sha-b", _textured_photo(1))]
    counts = dict(ONE_EACH, texture=2)
    return srcs, counts, valsets.make_pairs(srcs, counts=counts, seed=3)


def test_pairs_are_deterministic_for_a_seed(small_set):
    srcs, counts, pairs = small_set
    assert [p["group"] for p in pairs] == [g for g in valsets.GROUPS for _ in range(counts[g])]
    assert [p["id"] for p in pairs][:2] == ["viewpoint/0", "texture/0"]
    again = valsets.make_pairs(srcs, groups=["zoom_2-3_rot", "stereo", "exposure"], counts=counts, seed=3)
    by_id = {p["id"]: p for p in pairs}
    for p in again:  # a subset of groups gives the same pairs
        q = by_id[p["id"]]
        np.testing.assert_array_equal(p["image1"], q["image1"])
        np.testing.assert_array_equal(p["image2"], q["image2"])
    other = valsets.make_pairs(srcs, groups=["zoom_2-3_rot"], counts=counts, seed=4)[0]
    assert not np.array_equal(other["image2"], by_id["zoom_2-3_rot/0"]["image2"])
    for p in pairs:
        assert p["image1"].shape == p["image2"].shape == (240, 320, 3) and p["image1"].dtype == np.uint8
        json.dumps(p["params"])  # the metadata is cacheable


def test_group_parameters_are_in_range(small_set):
    _, _, pairs = small_set
    g = {p["id"]: p for p in pairs}
    for name, ((lo, hi), rot) in valsets.ZOOM_GROUPS.items():
        z, r = g[f"{name}/0"]["params"]["zoom"], abs(g[f"{name}/0"]["params"]["rot_deg"])
        assert lo - 1e-9 <= max(z, 1 / z) <= hi + 1e-9
        assert (15 <= r <= 45) if rot else r <= 5
    for i in range(2):
        t = g[f"texture/{i}"]["params"]
        assert 20 <= t["tilt_deg"] <= 45 and 1.0 <= t["scale"] <= 1.4
    e = g["exposure/0"]["params"]
    assert 1 <= abs(e["ev_step"]) <= 3
    assert 25 <= g["stereo/0"]["params"]["max_disp"] <= 64  # the front band ends at 40–64


def _warp_back(p):
    h, w = p["image1"].shape[:2]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    qx, qy = data.apply_h(p["h"], xx, yy)
    im2 = p["image2"].astype(np.float64)
    warped = np.stack([ndimage.map_coordinates(im2[..., c], [qy, qx], order=1) for c in range(3)], -1)
    inside = (qx >= 3) & (qx <= w - 4) & (qy >= 3) & (qy <= h - 4)
    inside[:3] = inside[-3:] = False
    inside[:, :3] = inside[:, -3:] = False
    return warped, inside


def test_homography_is_exact_without_photometrics():
    src = _smooth_photo(2)
    o = realpairs.RealPairOptions(photometric=False)
    for group in ("texture", "zoom_1.25-2", "zoom_1.25-2_rot", "zoom_2-3", "zoom_2-3_rot", "viewpoint"):
        extra = {"windows": [{"center": (549.5, 424.5), "band_rms": 0.0, "side_peak": 0.0}]} if group == "texture" else {}
        p = valsets._make(group, 0, 5, "smooth", src, realpairs.BlurStack(src), extra, o)
        warped, inside = _warp_back(p)
        assert inside.mean() > 0.1, group
        err = np.abs(warped - p["image1"].astype(np.float64))[inside]
        assert err.mean() < 1.5, (group, err.mean())
        # A wrong homography is far off: the test can fail.
        q = dict(p, h=p["h"] @ np.array([[1, 0, 4.0], [0, 1, 0], [0, 0, 1]]))
        w2, in2 = _warp_back(q)
        assert np.abs(w2 - p["image1"].astype(np.float64))[in2].mean() > 2 * err.mean() + 0.5, group


def test_stereo_ground_truth_is_exact():
    src = _smooth_photo(3)
    for seed in range(3):
        p = valsets.make_stereo_pair(np.random.default_rng([9, seed]), "smooth", src, photometric=False)
        d, valid, occ = p["disparity"].astype(np.float64), p["valid"], p["occluded"]
        h, w = d.shape
        assert 25 <= d[valid].max() <= 64 and d[valid].min() >= 2
        assert 0 < occ.mean() < 0.3 and not (occ & ~valid).any()
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
        right = p["image2"].astype(np.float64)
        sampled = np.stack([ndimage.map_coordinates(right[..., c], [yy, xx - d], order=1) for c in range(3)], -1)
        # Away from the layers' edges (where bilinear sampling mixes two surfaces).
        edge = ndimage.maximum_filter(p["disparity"], 5) - ndimage.minimum_filter(p["disparity"], 5) > 1.5
        edge = ndimage.binary_dilation(edge | occ, iterations=2)
        keep = valid & ~occ & ~edge & (xx - d >= 1)
        err = np.abs(sampled - p["image1"].astype(np.float64))[keep]
        assert keep.mean() > 0.4 and err.mean() < 1.0, err.mean()
        # Occluded pixels really show something else in the right image.
        if occ.sum() > 200:
            occ_err = np.abs(sampled - p["image1"].astype(np.float64))[occ & ~ndimage.binary_dilation(edge & ~occ)]
            assert occ_err.mean() > 3 * err.mean()


def test_stereo_wta_on_a_toy_case():
    rng = np.random.default_rng(0)
    h, w, c, d0 = 12, 60, 8, 7
    left = rng.normal(0, 1, (h, w, c)).astype(np.float32)
    right = np.zeros_like(left)
    right[:, : w - d0] = left[:, d0:]  # left (x, y) = right (x − d0, y)
    right[:, w - d0 :] = rng.normal(0, 1, (h, d0, c))
    gt = np.full((h, w), d0 + 0.4)
    valid = np.zeros((h, w), bool)
    valid[:, d0:] = True
    r = valsets.score_stereo(left, right, gt, valid, max_disp=20)
    assert r["bad1"] == 0 and r["bad2"] == 0 and r["pixels"] == h * (w - d0)
    assert (r["wta"][:, d0:] == d0).all()
    # Off by 2 everywhere: bad1 counts them, bad2 does not.
    r = valsets.score_stereo(left, right, gt + 1.1, valid, max_disp=20)
    assert r["bad1"] == 100 and r["bad2"] == 0
    # Constant descriptors: every candidate ties, the smallest disparity wins.
    flat = np.ones((h, w, c), np.float32)
    r = valsets.score_stereo(flat, flat, gt, valid, max_disp=20)
    assert (r["wta"] == 0).all() and r["bad2"] == 100
    # Candidates beyond the left border are not considered.
    assert (valsets.score_stereo(left, right, gt, valid, 20)["wta"][:, :d0] <= np.arange(d0)).all()


def test_camera_response_is_monotone_and_clips():
    x = np.linspace(0, 4, 4001)
    for kind in valsets.RESPONSES:
        for param in (1.8, 2.6, 2.0, 6.0):
            y = valsets.camera_response(x, kind, param, sat=2.0)
            assert (np.diff(y) >= -1e-12).all(), kind
            assert y[0] == pytest.approx(0, abs=1e-9) and y.max() <= 1 + 1e-12
            assert y[x >= 2.0].min() == pytest.approx(y[x == 2.0][0])  # saturated beyond sat
    assert valsets.camera_response(np.array([2.0]), "filmic", 3.0, 2.0)[0] == pytest.approx(1.0)
    t = np.linspace(0, 1, 1001)
    for s in (-0.3, 0.0, 0.6):
        y = valsets.tone_curve(t, s)
        assert (np.diff(y) >= 0).all() and y[0] == 0 and y[-1] == 1 and y[500] == pytest.approx(0.5)


def test_camera_pipeline_clips_and_adds_noise_only_when_asked():
    rng = np.random.default_rng(1)
    ramp = np.repeat(np.linspace(0, 1, 256)[None, :, None], 8, 0).repeat(3, 2)
    cam = valsets.draw_camera(rng, ev=0.0)
    assert not cam["noise"] and cam["iso_gain"] == 1.0
    a = valsets.camera_pipeline(ramp, cam)  # no rng needed without noise
    b = valsets.camera_pipeline(ramp, cam, np.random.default_rng(5))
    np.testing.assert_array_equal(a, b)
    assert (np.diff(a, axis=1) >= -1e-12).all()  # brighter in, brighter out
    bright = dict(cam, ev=3.0)
    y = valsets.camera_pipeline(ramp, bright)
    assert (y[:, -64:] >= y.max() - 1e-9).all()  # +3 EV: the highlights clip
    dark = valsets.draw_camera(np.random.default_rng(2), ev=-2.5)
    assert dark["noise"] and dark["iso_gain"] >= 1.0
    with pytest.raises(ValueError):
        valsets.camera_pipeline(ramp, dark)
    n1 = valsets.camera_pipeline(ramp, dark, np.random.default_rng(1))
    n2 = valsets.camera_pipeline(ramp, dark, np.random.default_rng(2))
    assert np.abs(n1 - n2).mean() > 1e-3
    quiet = valsets.camera_pipeline(ramp, dict(dark, noise=False))
    assert np.abs(n1 - quiet).mean() > 1e-3
    for ev in (-0.9, -0.5, 0.0, 1.0, 3.0):
        assert not valsets.draw_camera(np.random.default_rng(3), ev)["noise"]


def test_exposure_pair_changes_exposure_through_two_cameras(small_set):
    _, _, pairs = small_set
    p = next(q for q in pairs if q["group"] == "exposure")
    c1, c2 = p["params"]["camera1"], p["params"]["camera2"]
    assert c2["ev"] - c1["ev"] == pytest.approx(p["params"]["ev_step"])
    assert c1["response"] in valsets.RESPONSES and c2["response"] in valsets.RESPONSES


def test_texture_measure_finds_repeats_not_edges_or_noise():
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:240, 0:320].astype(np.float64)
    grating = 0.5 + 0.2 * np.sin(2 * np.pi * xx / 5) * np.sin(2 * np.pi * yy / 7)
    noise = 0.5 + 0.1 * rng.normal(0, 1, (240, 320))
    b, s = valsets.texture_measure(grating)
    assert b > 0.05 and s > 0.5
    assert valsets.texture_measure(noise)[1] < 0.25
    assert valsets.texture_measure(np.full((240, 320), 0.5)) == (0.0, 0.0)
    # Windows: a repeat filling the window qualifies; a line or an edge across it does not.
    line = 0.2 + 0.6 * np.exp(-(((xx + 0.3 * yy - 160) / 1.044) ** 2) / (2 * 0.8 ** 2))
    edge = 0.2 + 0.6 / (1 + np.exp(-(xx + 0.3 * yy - 160) / 0.3))
    for img, ok in ((grating, True), (line, False), (edge, False), (noise, False)):
        w = valsets.texture_windows(np.repeat(img[..., None], 3, 2).astype(np.float32))
        assert len(w) == 1 and w[0]["qualifies"] == ok


def test_procedural_textures_are_deterministic_and_fine():
    for kind in valsets.TEXTURE_KINDS:
        a = valsets.procedural_texture(kind, np.random.default_rng(4), size=(256, 192))
        b = valsets.procedural_texture(kind, np.random.default_rng(4), size=(256, 192))
        assert a.shape == (192, 256, 3) and a.dtype == np.float32
        np.testing.assert_array_equal(a, b)
        assert 0 <= a.min() and a.max() <= 1
        band, _ = valsets.texture_measure(a.mean(2))
        assert band > 0.02, kind


def test_bootstrap_halfwidth():
    assert valsets.bootstrap_halfwidth([3.0] * 10) == 0.0
    assert valsets.bootstrap_halfwidth([1.0]) == 0.0
    v = np.random.default_rng(0).normal(0, 10, 16)
    a, b = valsets.bootstrap_halfwidth(v, seed=1), valsets.bootstrap_halfwidth(v, seed=1)
    assert a == b
    expected = 1.645 * v.std() / np.sqrt(len(v))  # the normal approximation
    assert 0.8 * expected < a < 1.2 * expected


def _result(scores, stereo_bad2=None):
    """A hand-made evaluate() result: ``scores``: group → per-pair MMA@3."""
    recs = []
    for g, vals in scores.items():
        for i, v in enumerate(vals):
            recs.append({"id": f"{g}/{i}", "group": g, "source": "x", "mma@3": v, "mma@1": v / 2, "score": v})
    for i, b in enumerate(stereo_bad2 or []):
        recs.append({"id": f"stereo/{i}", "group": "stereo", "source": "x", "bad1": b + 5, "bad2": b, "score": 100 - b})
    r = valsets.summarize(recs)
    r["pairs"] = recs
    return r


def test_ship_rule_decisions():
    base = {"viewpoint": [50.0] * 8, "zoom_2-3": [20.0] * 8}
    shipped = _result(base, [20.0] * 4)
    # Better overall, one group 0.5 lower: within 1 point → pass.
    cand = _result({"viewpoint": [55.0] * 8, "zoom_2-3": [19.5] * 8}, [20.0] * 4)
    r = valsets.ship_rule(cand, shipped)
    assert r["pass"], r["reasons"]
    assert r["groups"]["zoom_2-3"]["tolerance"] == 1.0
    # 3 points lower with no spread → fail on that group.
    cand = _result({"viewpoint": [60.0] * 8, "zoom_2-3": [17.0] * 8}, [20.0] * 4)
    r = valsets.ship_rule(cand, shipped)
    assert not r["pass"] and any(s.startswith("zoom_2-3") for s in r["reasons"])
    # 3 points lower on average but the paired differences are noisy: the spread forgives it.
    noisy = [20.0 + d for d in (-25, 22, -20, 18, -15, 12, 0, -16)]
    assert np.mean(noisy) - 20 == pytest.approx(-3.0)
    cand = _result({"viewpoint": [60.0] * 8, "zoom_2-3": noisy}, [20.0] * 4)
    r = valsets.ship_rule(cand, shipped)
    assert r["groups"]["zoom_2-3"]["spread"] > 3 and r["pass"], r
    # Equal overall → fail (must be higher).
    r = valsets.ship_rule(_result(base, [20.0] * 4), shipped)
    assert not r["pass"] and "all-pairs" in r["reasons"][0]
    # Stereo counts as a group (100 − bad2): 5 points more bad2 fails.
    cand = _result({"viewpoint": [60.0] * 8, "zoom_2-3": [20.0] * 8}, [25.0] * 4)
    r = valsets.ship_rule(cand, shipped)
    assert not r["pass"] and any(s.startswith("stereo") for s in r["reasons"])
    # The CLI-default condition: stereo bad2 below NCC's.
    cand = _result({"viewpoint": [60.0] * 8, "zoom_2-3": [20.0] * 8}, [20.0] * 4)
    assert valsets.ship_rule(cand, shipped, ncc=_result({}, [25.0] * 4))["pass"]
    r = valsets.ship_rule(cand, shipped, ncc=_result({}, [19.0] * 4))
    assert not r["pass"] and "NCC" in r["reasons"][-1]
    # Different pairs → fail.
    r = valsets.ship_rule(_result({"viewpoint": [60.0] * 7}), _result({"viewpoint": [50.0] * 8}))
    assert not r["pass"] and "different pairs" in r["reasons"][0]


def test_ship_rule_cli(tmp_path):
    cand = _result({"viewpoint": [60.0] * 4}, [10.0] * 2)
    ship = _result({"viewpoint": [50.0] * 4}, [10.0] * 2)
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps({"meta": {}, "results": {"new@100": cand}}))
    b.write_text(json.dumps({"meta": {}, "results": {"old float": ship, "ncc9x9": ship}}))
    assert valsets.main(["--ship-rule", str(a), f"{b}:old float"]) == 0
    assert valsets.main(["--ship-rule", f"{b}:old float", str(a)]) == 1
    with pytest.raises(SystemExit):
        valsets.main(["--ship-rule", str(a), str(b)])  # two methods in b: name one


def test_evaluate_end_to_end_with_a_plain_descriptor(small_set):
    _, _, pairs = small_set

    def rgb(im):
        return ndimage.uniform_filter(im.astype(np.float32), (5, 5, 1)) - im.astype(np.float32).mean()

    res = valsets.evaluate({"rgb": rgb}, pairs)["rgb"]
    assert set(res["groups"]) == set(valsets.GROUPS)
    assert len(res["pairs"]) == len(pairs) and res["all"]["pairs"] == len(pairs) - 1
    assert 0 <= res["stereo"]["bad2"] <= res["stereo"]["bad1"] <= 100
    for g, s in res["groups"].items():
        assert s["spread"] >= 0 and s["pairs"] >= 1
    rows = valsets.markdown_rows({"rgb": res})
    assert rows[0].startswith("| method | viewpoint | texture") and "stereo bad2" in rows[0] and len(rows) == 3
    # A perfect descriptor (the true position, encoded) scores 100 on the homography groups.
    p = next(q for q in pairs if q["group"] == "zoom_1.25-2")
    h, w = p["image1"].shape[:2]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)

    def code(x, y):
        f = 2.0 ** np.arange(7)[None, None, :] / 400.0  # unique peak over the whole image
        return np.concatenate([np.cos(f * x[..., None]), np.sin(f * x[..., None]),
                               np.cos(f * y[..., None]), np.sin(f * y[..., None])], -1)

    qx, qy = data.apply_h(p["h"], xx, yy)
    rec = valsets.score_pair(p, code(qx, qy), code(xx, yy))
    assert rec["mma@1"] > 95


def test_merge_results_replaces_the_groups_re_run():
    old = _result({"viewpoint": [50.0] * 4}, [20.0] * 2)
    old["seconds"] = 100.0
    new = _result({}, [10.0] * 2)
    new["seconds"] = 7.0
    m = valsets.merge_results(old, new)
    assert m["stereo"]["bad2"] == 10.0 and m["groups"]["viewpoint"]["mma@3"] == 50.0
    assert m["seconds"] == 100.0 and m["updated"] == {"stereo": 7.0}
    assert [r["id"] for r in m["pairs"]] == [f"viewpoint/{i}" for i in range(4)] + ["stereo/0", "stereo/1"]
    full = _result({"viewpoint": [40.0] * 4}, [30.0] * 2)
    assert valsets.merge_results(old, full) is full
    assert valsets.merge_results(None, new) is new


def test_validate_is_the_fast_flat_summary(small_set):
    _, _, pairs = small_set
    r = valsets.validate(lambda im: im.astype(np.float32) - 128, pairs=pairs, per_group=1)
    assert set(r) == {"all_mma@3", "all_mma@1", "stereo_bad1", "stereo_bad2"} | set(valsets.HOMOGRAPHY_GROUPS)
    r = valsets.validate(lambda im: im.astype(np.float32) - 128, pairs=pairs, groups=["texture"], per_group=1)
    assert set(r) == {"all_mma@3", "all_mma@1", "texture"}
