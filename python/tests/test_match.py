"""match / flow / evaluate: identical to the CLI's, and every error."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

import autoscaler
from conftest import EXAMPLES, IMAGES, MCU, MID, cli_matches, read_flo

LEFT = EXAMPLES / "motorcycle-left.png"
RIGHT = EXAMPLES / "motorcycle-right.png"
DISPARITY = EXAMPLES / "motorcycle-disp.pfm"


@pytest.fixture(scope="module")
def mcu():
    return autoscaler.Model(MCU)


@pytest.fixture(scope="module")
def pair(mcu):
    a, b = autoscaler.read_image(LEFT), autoscaler.read_image(RIGHT)
    return a, b, mcu.extract(a), mcu.extract(b)


def assert_same_as_cli(m: autoscaler.Matches, document: dict) -> None:
    expected = document["matches"]
    assert len(m) == len(expected) > 0
    got_a = np.array([[e["x"], e["y"]] for e in expected], dtype=np.float32)
    got_b = np.array([[e["x2"], e["y2"]] for e in expected], dtype=np.float32)
    assert np.array_equal(m.a, got_a)
    assert np.array_equal(m.b, got_b)
    assert np.array_equal(m.scores, np.array([e["score"] for e in expected]))
    assert m.stages == [(s["stage"], s["remaining"]) for s in document["stages"]]
    assert m.size == (document["width"], document["height"])
    if "geometry" in document:
        g = document["geometry"]
        assert m.geometry is not None and m.geometry.kind == g["kind"]
        assert np.array_equal(m.geometry.matrix, np.array(g["matrix"]))
        assert m.geometry.inliers == g["inliers"]
    else:
        assert m.geometry is None


@pytest.mark.parametrize(
    "flags, kwargs",
    [
        ([], {}),
        (["--radius", "20", "--radius-y", "0", "--step", "4", "--support", "3"],
         {"radius": 20, "radius_y": 0, "step": 4, "support": 3}),
        (["--whole-image", "--ratio", "0.95"], {"whole_image": True, "ratio": 0.95}),
        (["--whole-image", "--search", "exhaustive"], {"whole_image": True, "search": "exhaustive"}),
        (["--no-fb", "--mutual", "--min-score", "100", "--no-subpixel"],
         {"no_fb": True, "mutual": True, "min_score": 100, "subpixel": False}),
        (["--geometry", "fundamental", "--inlier-threshold", "2", "--seed", "3"],
         {"geometry": "fundamental", "inlier_threshold": 2, "seed": 3}),
        (["--similarity", "cosine", "--fb-threshold", "1.5"],
         {"similarity": "cosine", "fb_threshold": 1.5}),
    ],
)
def test_matches_identical_to_the_cli(pair, cli, tmp_path, flags, kwargs):
    _, _, da, db = pair
    out = tmp_path / "m.json"
    cli("-q", "match", LEFT, RIGHT, "-o", out, "--model", MCU, *flags)
    assert_same_as_cli(autoscaler.match(da, db, **kwargs), cli_matches(out))


def test_points_as_the_cli(pair, cli, tmp_path):
    _, _, da, db = pair
    points = tmp_path / "points.txt"
    points.write_text("10 12\n80,60\n# a comment\n150 110\n")
    out = tmp_path / "m.json"
    cli("-q", "match", LEFT, RIGHT, "-o", out, "--model", MCU, "--points", points)
    m = autoscaler.match(da, db, points=[(10, 12), (80, 60), (150, 110)])
    assert_same_as_cli(m, cli_matches(out))


def test_flow_and_evaluate_as_the_cli(pair, cli, tmp_path):
    a, _, da, db = pair
    out = tmp_path / "f.flo"
    cli("-q", "flow", LEFT, RIGHT, "-o", out, "--model", MCU)
    m = autoscaler.match(da, db, step=4)  # flow's default grid step
    f, report = autoscaler.flow(a, m, return_report=True)
    expected = read_flo(out)
    assert f.shape == (a.shape[0], a.shape[1], 2) and f.dtype == np.float32
    assert np.array_equal(np.isnan(f), np.isnan(expected))
    assert np.array_equal(f[~np.isnan(f)], expected[~np.isnan(expected)])
    assert report["seeds"] == len(m)
    assert np.array_equal(autoscaler.flow(a, (m.a, m.b)), f)

    cli_flow = json.loads(cli("eval", "--flo", out, "--gt", DISPARITY, "--json").stdout)
    assert autoscaler.evaluate(f, gt=DISPARITY) == cli_flow
    matches_json = tmp_path / "m.json"
    cli("-q", "match", LEFT, RIGHT, "-o", matches_json, "--model", MCU)
    cli_eval = json.loads(
        cli("eval", "--matches", matches_json, "--gt", DISPARITY, "--json").stdout
    )
    m8 = autoscaler.match(da, db)
    assert autoscaler.evaluate(m8, gt=DISPARITY) == cli_eval
    # Ground truth as an array: the disparity as the CLI reads it gives the same report.
    disparity_flow = autoscaler.evaluate(m8, gt=_disparity())
    assert disparity_flow == cli_eval


def _disparity() -> np.ndarray:
    """The motorcycle disparity (PFM, bottom-up rows) as (H, W) float32, inf invalid."""
    raw = DISPARITY.read_bytes()
    parts = raw.split(b"\n", 3)
    assert parts[0].strip() == b"Pf"
    width, height = map(int, parts[1].split())
    scale = float(parts[2])
    data = np.frombuffer(parts[3], dtype="<f4" if scale < 0 else ">f4")[: width * height]
    return data.reshape(height, width)[::-1].astype(np.float32)


def test_homography_evaluation_matches_the_cli(pair, cli, tmp_path):
    _, _, da, db = pair
    h = np.array([[1.0, 0.0, -5.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    h_txt = tmp_path / "h.txt"
    h_txt.write_text("\n".join(" ".join(repr(float(v)) for v in row) for row in h) + "\n")
    out = tmp_path / "m.json"
    cli("-q", "match", LEFT, RIGHT, "-o", out, "--model", MCU, "--geometry", "homography")
    expected = json.loads(
        cli("eval", "--matches", out, "--homography", h_txt, "--json").stdout
    )
    m = autoscaler.match(da, db, geometry="homography")
    got = autoscaler.evaluate(m, homography=h)
    # The CLI reads the fitted matrix back from its JSON, which serde_json parses to within an
    # ulp (no float_roundtrip feature); Python has the matrix itself.
    assert got.pop("model_corner_error") == pytest.approx(expected.pop("model_corner_error"), rel=1e-12)
    assert got == expected


# --- errors ------------------------------------------------------------------------------


def test_match_input_errors(pair):
    _, _, da, db = pair
    cases = [
        ((da, db.astype(np.float32)), "different dtypes"),
        ((da, db[..., :16]), "32 descriptor channels but B has 16"),
        ((da[..., 0], db), "shape (H, W, C)"),
        ((da, db.astype(np.int16)), "int8 or float32"),
        ((da, [[1]]), "must be a numpy array"),
        ((da[:0], db), "empty"),
        ((da.astype(np.float32) * np.nan, db.astype(np.float32)), "non-finite"),
    ]
    for (a, b), message in cases:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", autoscaler.ModelIdentityWarning)
            with pytest.raises(autoscaler.MatchError, match=message.replace("(", r"\(").replace(")", r"\)")):
                autoscaler.match(a, b)
    with pytest.raises(autoscaler.MatchError, match="outside"):
        autoscaler.match(da, db, points=[(5000, 1)])
    with pytest.raises(autoscaler.MatchError, match="outside"):
        autoscaler.match(da, db, points=[(-1, 1)])
    with pytest.raises(autoscaler.MatchError, match=r"shape \(N, 2\)"):
        autoscaler.match(da, db, points=[1, 2, 3])
    with pytest.raises(autoscaler.MatchError, match="no source points"):
        autoscaler.match(da, db, points=np.zeros((0, 2), int))
    with pytest.raises(autoscaler.MatchError, match=r"ratio 2 must be in \(0, 1\]"):
        autoscaler.match(da, db, ratio=2.0)
    with pytest.raises(autoscaler.MatchError, match="forward-backward threshold"):
        autoscaler.match(da, db, fb_threshold=-1.0)
    # A strided crop is fine (descriptors are copied for matching).
    autoscaler.match(da[::2, ::2], db)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"whole_image": True, "radius": 5}, "radius applies to the window search"),
        ({"whole_image": True, "no_fb": True}, "no_fb applies"),
        ({"threads": 2}, "threads needs whole_image=True"),
        ({"search": "exhaustive"}, "search needs whole_image=True"),
        ({"whole_image": True, "search": "kd-tree"}, "search must be"),
        ({"support_radius": 3}, "support_radius needs support"),
        ({"seed": 3}, "seed needs geometry"),
        ({"similarity": "l2"}, "similarity must be"),
        ({"geometry": "affine"}, "geometry must be"),
        ({"step": 0}, "step must be at least 1"),
        ({"no_fb": True, "fb_threshold": 2.0}, "no_fb skips"),
    ],
)
def test_match_option_errors(pair, kwargs, message):
    _, _, da, db = pair
    with pytest.raises(ValueError, match=message):
        autoscaler.match(da, db, **kwargs)


def test_flow_and_evaluate_errors(pair):
    a, _, da, db = pair
    m = autoscaler.match(da, db)
    with pytest.raises(autoscaler.MatchError, match="no matches"):
        autoscaler.flow(a, (np.zeros((0, 2)), np.zeros((0, 2))))
    with pytest.raises(autoscaler.MatchError, match="outside image A"):
        autoscaler.flow(a[:10, :10].copy(), m)
    with pytest.raises(autoscaler.MatchError, match="two matches start from pixel"):
        autoscaler.flow(a, (np.vstack([m.a[:1], m.a[:1]]), np.vstack([m.b[:1], m.b[:1]])))
    with pytest.raises(ValueError, match="interpolation must be"):
        autoscaler.flow(a, m, interpolation="cubic")
    with pytest.raises(ValueError, match="tau"):
        autoscaler.flow(a, m, tau=-1.0)
    with pytest.raises(autoscaler.ImageError, match="uint8"):
        autoscaler.flow(a.astype(np.float32), m)
    with pytest.raises(autoscaler.MatchError, match="autoscaler.Matches or a pair"):
        autoscaler.flow(a, 42)
    with pytest.raises(ValueError, match=r"give gt \(flow or disparity\) or homography"):
        autoscaler.evaluate(m)
    with pytest.raises(ValueError, match="not both"):
        autoscaler.evaluate(m, gt=DISPARITY, homography=np.eye(3))
    with pytest.raises(autoscaler.MatchError, match="3×3"):
        autoscaler.evaluate(m, homography=np.eye(2))
    with pytest.raises(autoscaler.MatchError, match="missing.pfm"):
        autoscaler.evaluate(m, gt=IMAGES / "missing.pfm")
    with pytest.raises(autoscaler.MatchError, match=r"shape \(H, W, 2\)"):
        autoscaler.evaluate(np.zeros((4, 4, 3), np.float32), gt=np.zeros((4, 4, 2), np.float32))
    with pytest.raises(autoscaler.MatchError, match="float32 or float64"):
        autoscaler.evaluate(np.zeros((4, 4, 2), np.int32), gt=np.zeros((4, 4, 2), np.float32))
