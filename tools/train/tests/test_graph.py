"""Version-2 graph models (NUMERICS.md §11/§12, FORMAT.md §1.1) and MAC counts (needs torch)."""

import json
import os
import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch")

HERE = os.path.dirname(__file__)
sys.path.insert(0, os.path.join(HERE, ".."))

import model as M  # noqa: E402

CONFIGS = os.path.join(HERE, "..", "configs")
WEIGHTS = os.path.join(HERE, "..", "..", "..", "model-weights")
GOLDEN_RANDOM = os.path.join(HERE, "..", "..", "..", "tests", "data", "random")

# FORMAT.md §1.1's example, verbatim.
EXAMPLE = {
    "format": "autoscaler-float", "version": 2, "input_channels": 3,
    "scales": [1.0, 2.0], "bn_eps": 1e-5, "normalize": True,
    "feature": [
        {"name": "s1", "op": "conv", "in": "input", "k": 3, "stride": 2, "out": 16, "relu": True},
        {"name": "b1", "op": "conv", "in": "s1", "k": 3, "out": 16, "relu": True},
        {"name": "b2", "op": "conv", "in": "b1", "k": 3, "out": 16, "residual": "s1", "relu": True},
        {"name": "up", "op": "upsample", "in": "b2", "to": "full"},
        {"name": "full", "op": "conv", "in": "input", "k": 3, "out": 8, "relu": True},
        {"name": "cat", "op": "concat", "in": ["up", "full"]},
        {"name": "f", "op": "conv", "in": "cat", "k": 1, "out": 24}],
    "attention": [
        {"name": "r", "op": "relu", "in": "input"},
        {"name": "a1", "op": "conv", "in": "r", "k": 3, "stride": 2, "out": 16, "relu": True},
        {"name": "head", "op": "conv", "in": "a1", "k": 1, "out": 2, "bias": True}],
}


def _randomise_bn(m, seed=0):
    g = torch.Generator().manual_seed(seed)
    for mod in m.modules():
        if isinstance(mod, torch.nn.BatchNorm2d):
            n = mod.num_features
            mod.weight.data = 0.5 + torch.rand(n, generator=g)
            mod.bias.data = torch.randn(n, generator=g) * 0.3
            mod.running_mean.data = torch.randn(n, generator=g) * 0.2
            mod.running_var.data = 0.5 + torch.rand(n, generator=g)
    return m.eval()


def _x(h, w, c=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    return M.normalize(torch.randint(0, 256, (1, c, h, w), dtype=torch.uint8, generator=g))


def test_example_config_builds_with_format_names():
    m = M.build(EXAMPLE)
    assert isinstance(m, M.GraphNet)
    names = {k: tuple(v.shape) for k, v in m.state_dict().items() if not k.endswith("num_batches_tracked")}
    assert names["feature.s1.conv.weight"] == (16, 3, 3, 3)
    assert names["feature.f.conv.weight"] == (24, 24, 1, 1)
    assert names["feature.full.bn.running_var"] == (8,)
    assert names["attention.a1.conv.weight"] == (16, 24, 3, 3)
    assert names["attention.head.conv.weight"] == (2, 16, 1, 1)
    assert names["attention.head.conv.bias"] == (2,)
    assert "attention.head.bn.weight" not in names
    assert M.GraphConfig.from_json_dict(m.config.to_json_dict()).to_json_dict() == m.config.to_json_dict()


@pytest.mark.parametrize("h,w", [(13, 7), (32, 32), (1, 5), (29, 37)])
def test_forward_shapes_unit_norm_and_softmax(h, w):
    m = _randomise_bn(M.build(EXAMPLE))
    d, a = m(_x(h, w))
    assert d.shape == (1, 24, h, w) and a.shape == (1, 2, h, w)
    np.testing.assert_allclose(d.norm(dim=1).detach().numpy(), 1.0, atol=1e-5)  # §12
    np.testing.assert_allclose(a.sum(1).detach().numpy(), 1.0, atol=1e-6)


def test_normalize_false_is_the_fused_descriptor_and_true_divides_by_its_norm():
    cfg = dict(EXAMPLE, normalize=False)
    m0 = _randomise_bn(M.build(cfg))
    m1 = M.build(EXAMPLE).eval()
    m1.load_state_dict(m0.state_dict())
    x = _x(21, 17)
    d0, a0 = m0(x)
    d1, a1 = m1(x)
    assert torch.equal(a0, a1)
    want = d0 / d0.norm(dim=1, keepdim=True).clamp_min(1e-12)
    torch.testing.assert_close(d1, want, rtol=0, atol=1e-6)
    assert (d0.norm(dim=1) - 1).abs().max() > 0.1  # unnormalised output really differs


@pytest.mark.parametrize("n", [1, 2, 7, 8, 13, 29])
def test_strided_sizes_are_ceil_half(n):
    layers = [
        {"name": "a", "op": "conv", "in": "input", "k": 3, "stride": 2, "out": 4},
        {"name": "b", "op": "conv", "in": "a", "k": 1, "stride": 2, "out": 4},
        {"name": "c", "op": "conv", "in": "b", "k": 3, "out": 4, "depthwise": True},
    ]
    sizes = M.graph_sizes(layers, n, n + 2)
    h1, w1 = (n + 1) // 2, (n + 3) // 2
    assert sizes["a"] == (h1, w1)
    assert sizes["b"] == ((h1 + 1) // 2, (w1 + 1) // 2)
    assert sizes["c"] == sizes["b"]
    g = M.LayerGraph(layers, 3, 1e-5).eval()
    assert tuple(g(_x(n, n + 2)).shape[-2:]) == sizes["c"]


def test_strided_conv_reads_the_numerics_taps():
    # §11: output pixel o reads input pixels stride·o − (k−1)/2 + t (zero outside).
    layers = [{"name": "a", "op": "conv", "in": "input", "k": 3, "stride": 2, "out": 1}]
    g = M.LayerGraph(layers, 1, 1e-5).eval()
    conv = g.layer("a").conv
    conv.weight.data = torch.arange(9, dtype=torch.float32).reshape(1, 1, 3, 3)
    x = torch.randn(1, 1, 7, 5)
    y = conv(x)
    xp = torch.nn.functional.pad(x, (1, 1, 1, 1))
    for oy in range(y.shape[2]):
        for ox in range(y.shape[3]):
            win = xp[0, 0, 2 * oy : 2 * oy + 3, 2 * ox : 2 * ox + 3]
            assert abs(float((win * conv.weight[0, 0]).sum().detach()) - float(y[0, 0, oy, ox].detach())) < 1e-5


@pytest.mark.parametrize("n", [7, 8, 13])
def test_upsample_goes_to_the_named_layers_size(n):
    layers = [
        {"name": "full", "op": "conv", "in": "input", "k": 3, "out": 2},
        {"name": "half", "op": "conv", "in": "full", "k": 3, "stride": 2, "out": 2},
        {"name": "quarter", "op": "conv", "in": "half", "k": 3, "stride": 2, "out": 2},
        {"name": "up", "op": "upsample", "in": "quarter", "to": "half"},
        {"name": "sum", "op": "add", "in": ["up", "half"], "relu": True},
        {"name": "up2", "op": "upsample", "in": "sum", "to": "full"},
        {"name": "cat", "op": "concat", "in": ["up2", "full"]},
    ]
    g = _randomise_bn(M.LayerGraph(layers, 3, 1e-5))
    x = _x(n, n + 3)
    sizes = M.graph_sizes(layers, n, n + 3)
    assert sizes["up"] == sizes["half"] and sizes["up2"] == (n, n + 3)
    out = g(x)
    assert out.shape == (1, 4, n, n + 3)
    # The upsample is the §3 resize of its input to that size.
    with torch.no_grad():
        full = g.layer("full")(x)
        half = g.layer("half")(full)
        q = g.layer("quarter")(half)
        want_sum = torch.relu(M.resize_bilinear(q, sizes["half"]) + half)
        want = torch.cat([M.resize_bilinear(want_sum, (n, n + 3)), full], 1)
    torch.testing.assert_close(out, want, rtol=0, atol=0)


def test_strided_feature_and_attention_are_resampled_to_the_image():
    m = _randomise_bn(M.build(EXAMPLE))
    x = _x(15, 11)
    with torch.no_grad():
        d, a = m(x)
        f1 = m.feature(x)
        f2 = m.feature(M.resize_bilinear(x, (M.pyramid_size(15, M.Fraction(2)), M.pyramid_size(11, M.Fraction(2)))))
        assert f1.shape[-2:] == (15, 11)  # the example's F ends at full resolution
        logits = m.attention(f1)
        assert logits.shape[-2:] == (8, 6)  # strided attention: ceil(15/2) × ceil(11/2)
        att = torch.softmax(M.resize_bilinear(logits, (15, 11)), 1)
        fused = att[:, :1] * f1 + att[:, 1:] * M.resize_bilinear(f2, (15, 11))
        want = torch.nn.functional.normalize(fused, dim=1)
    torch.testing.assert_close(a, att, rtol=0, atol=0)
    torch.testing.assert_close(d, want, rtol=0, atol=1e-6)


def test_feature_net_smaller_than_its_level_is_upsampled():
    cfg = {"version": 2, "scales": [1.0], "feature": [
        {"name": "a", "op": "conv", "in": "input", "k": 3, "stride": 2, "out": 4, "relu": True},
        {"name": "b", "op": "conv", "in": "a", "k": 1, "out": 6}]}
    m = _randomise_bn(M.build(cfg))
    x = _x(9, 12)
    d, a = m(x)
    assert a is None and d.shape == (1, 6, 9, 12)
    torch.testing.assert_close(d, M.resize_bilinear(m.feature(x), (9, 12)), rtol=0, atol=0)


def test_depthwise_conv_has_groups_and_counts_k2_c():
    layers = [
        {"name": "a", "op": "conv", "in": "input", "k": 3, "out": 8},
        {"name": "dw", "op": "conv", "in": "a", "k": 3, "out": 8, "depthwise": True, "relu": True},
        {"name": "pw", "op": "conv", "in": "dw", "k": 1, "out": 16},
    ]
    g = M.LayerGraph(layers, 3, 1e-5)
    dw = g.layer("dw").conv
    assert dw.weight.shape == (8, 1, 3, 3) and dw.groups == 8
    assert M.graph_macs(layers, 3, 10, 20) == (27 * 8 + 9 * 8 + 8 * 16) * 200


@pytest.mark.parametrize("bad", [
    {"feature": [{"name": "a", "op": "conv", "in": "nope", "k": 3, "out": 4}]},
    {"feature": [{"name": "a", "op": "conv", "in": "input", "k": 5, "out": 4}]},
    {"feature": [{"name": "a", "op": "conv", "in": "input", "k": 3, "out": 4, "depthwise": True}]},
    {"feature": [{"name": "a", "op": "conv", "in": "input", "k": 3, "out": 4, "residual": "input"}]},
    {"feature": [{"name": "a", "op": "pool", "in": "input"}]},
    {"feature": [{"name": "input", "op": "relu", "in": "input"}]},
    {"scales": [1.0, 2.0], "feature": [{"name": "a", "op": "conv", "in": "input", "k": 3, "out": 4}]},
    {"scales": [1.0, 2.0], "feature": [{"name": "a", "op": "conv", "in": "input", "k": 3, "out": 4}],
     "attention": [{"name": "h", "op": "conv", "in": "input", "k": 1, "out": 3, "bias": True}]},
    {"scales": [2.0, 4.0], "feature": [{"name": "a", "op": "conv", "in": "input", "k": 3, "out": 4}],
     "attention": [{"name": "h", "op": "conv", "in": "input", "k": 1, "out": 2, "bias": True}]},
])
def test_bad_configs_are_rejected(bad):
    with pytest.raises(ValueError):
        M.GraphConfig.from_json_dict(dict({"version": 2}, **bad))


def test_size_mismatch_in_add_is_rejected():
    layers = [
        {"name": "a", "op": "conv", "in": "input", "k": 3, "stride": 2, "out": 3},
        {"name": "s", "op": "add", "in": ["a", "input"]},
    ]
    with pytest.raises(ValueError):
        M.graph_sizes(layers, 8, 8)


# NUMERICS.md §11's counting rule against the figures quoted for the shipped models.
@pytest.mark.parametrize("name,want", [("x4-c32", 604_000), ("x2-c32", 190_000), ("single-c32", 93_000)])
def test_macs_of_the_paper_models(name, want):
    got = M.macs_per_pixel(os.path.join(CONFIGS, f"{name}.json"))
    assert abs(got - want) / want < 0.005, got


def test_macs_v1_formula_in_detail():
    # x2-c32: one level at 320×240 and one at 160×120; stem 3·9·32, 10 convs of 9·32·32;
    # attention: 8 convs of 9·32·32 plus the 1×1 head 32·2 at full resolution.
    per_level = 27 * 32 + 10 * 9 * 32 * 32
    want = per_level * (1 + 0.25) + 8 * 9 * 32 * 32 + 64
    assert M.macs_per_pixel(os.path.join(CONFIGS, "x2-c32.json")) == pytest.approx(want)


def test_macs_of_the_example_graph():
    # Level 1 (320×240): s1 at 160×120, b1, b2 at 160×120; full, f at 320×240.
    # Level 2 (160×120): s1.. at 80×60; full, f at 160×120. Attention on F_1 (320×240): a1 at
    # 160×120, head at 160×120.
    def level(h, w):
        hh, hw = (h + 1) // 2, (w + 1) // 2
        return (27 * 16 + 2 * 9 * 16 * 16) * hh * hw + (27 * 8 + 24 * 24) * h * w
    att = (9 * 24 * 16 + 16 * 2) * 160 * 120
    want = (level(240, 320) + level(120, 160) + att) / (320 * 240)
    assert M.macs_per_pixel(EXAMPLE) == pytest.approx(want)


def test_macs_count_matches_traced_convs():
    # The analytic count equals the MACs of the convs the forward pass actually runs.
    m = M.build(EXAMPLE).eval()
    macs = []

    def hook(mod, inp, out):
        c = mod
        macs.append(c.kernel_size[0] * c.kernel_size[1] * (c.in_channels // c.groups) * c.out_channels * out.shape[-1] * out.shape[-2])

    for mod in m.modules():
        if isinstance(mod, torch.nn.Conv2d):
            mod.register_forward_hook(hook)
    with torch.no_grad():
        m(_x(48, 64))
    assert sum(macs) / (48 * 64) == pytest.approx(M.macs_per_pixel(EXAMPLE, width=64, height=48))


# Version 1 is unchanged: the same class, names and outputs as before version 2 existed.
@pytest.mark.parametrize("name", ["x4-c8", "x2-c8", "single-c8", "concat2-c8", "x2-c8-gray"])
def test_version1_configs_still_build_the_autoscaler_and_match_golden(name):
    from safetensors.torch import load_file

    prefix = os.path.join(GOLDEN_RANDOM, f"random-{name}")
    if not os.path.exists(prefix + ".safetensors"):
        pytest.skip("random golden models not present")
    cfg = M.load_config(prefix + ".json")
    assert isinstance(cfg, M.ModelConfig)
    m = M.load_model(prefix + ".safetensors", prefix + ".json")
    assert type(m) is M.AutoScaler
    golden = load_file(prefix + ".golden.safetensors")
    stems = sorted({k.split(".")[0] for k in golden})
    for s in stems:
        d, a = M.describe_u8(m, golden[f"{s}.image"].numpy())
        torch.testing.assert_close(d, golden[f"{s}.descriptors"], rtol=0, atol=1e-5)
        if a is not None:
            torch.testing.assert_close(a, golden[f"{s}.attention"], rtol=0, atol=1e-6)


def test_every_committed_config_builds():
    for f in sorted(os.listdir(CONFIGS)):
        with open(os.path.join(CONFIGS, f)) as fh:
            d = json.load(fh)
        if d.get("format") != "autoscaler-float":
            continue
        m = M.build(d)
        assert type(m) is (M.GraphNet if d.get("version") == 2 else M.AutoScaler), f
        assert M.macs_per_pixel(d) > 0


def test_input_norm_is_in_the_config_only_when_set_and_feeds_the_model_normalised_pixels():
    plain = M.GraphConfig.from_json_dict(EXAMPLE)
    assert "input_norm" not in plain.to_json_dict()  # configs that predate §13 keep their bytes
    normed = M.GraphConfig.from_json_dict({**EXAMPLE, "input_norm": "image"})
    assert normed.to_json_dict()["input_norm"] == "image"
    with pytest.raises(ValueError):
        M.GraphConfig.from_json_dict({**EXAMPLE, "input_norm": "histogram"})
    torch.manual_seed(0)
    m = M.build(normed).eval()
    img = np.random.default_rng(0).integers(40, 120, (17, 23, 3), dtype=np.uint8)
    x = M.model_input(m, torch.from_numpy(img.transpose(2, 0, 1).copy())[None])
    want = (M.apply_input_norm(img, "image").astype(np.float32) - 128) / 128
    assert np.array_equal(x[0].numpy().transpose(1, 2, 0), want)
    brighter = (img.astype(np.int32) * 2).astype(np.uint8)  # exposure +1 EV, no clipping
    d1, _ = M.describe_u8(m, img)
    d2, _ = M.describe_u8(m, brighter)
    assert float((d1 * d2).sum(-1).mean()) > 0.97  # nearly the same descriptors


def test_normalize_rounding_is_in_the_config_only_when_set_and_needs_normalize():
    plain = M.GraphConfig.from_json_dict(EXAMPLE)
    assert plain.normalize_rounding == "nearest"
    assert "normalize_rounding" not in plain.to_json_dict()  # the shipped configs keep their bytes
    exact = M.GraphConfig.from_json_dict({**EXAMPLE, "normalize_rounding": "norm-exact"})
    assert exact.to_json_dict()["normalize_rounding"] == "norm-exact"
    with pytest.raises(ValueError):
        M.GraphConfig.from_json_dict({**EXAMPLE, "normalize_rounding": "exact"})
    with pytest.raises(ValueError):
        M.GraphConfig.from_json_dict({**EXAMPLE, "normalize": False, "normalize_rounding": "norm-exact"})
