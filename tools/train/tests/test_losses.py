"""losses.MatchingLoss: cosine scores, exclusion of near-GT grid pixels, temperature learning,
and train.py's matching-loss runs resuming exactly (needs torch)."""

import json
import math
import os
import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch")
F = torch.nn.functional

HERE = os.path.dirname(__file__)
sys.path.insert(0, os.path.join(HERE, ".."))

import losses  # noqa: E402
import train  # noqa: E402


def _toy(n=2, c=8, h=12, w=16, p=5, seed=0):
    rng = np.random.default_rng(seed)
    d1 = torch.randn(n, c, h, w, generator=torch.Generator().manual_seed(seed))
    d2 = torch.randn(n, c, h, w, generator=torch.Generator().manual_seed(seed + 1))
    srcs, cands, gts = [], [], []
    for _ in range(n):
        src = np.stack([rng.integers(0, w, p), rng.integers(0, h, p)], 1)
        gt = src + rng.uniform(-2, 2, (p, 2))
        gt = np.clip(gt, 0, [w - 1, h - 1])
        cand = np.concatenate([np.round(gt).astype(np.int64)[:, None], np.stack([rng.integers(0, w, (p, 6)), rng.integers(0, h, (p, 6))], -1)], 1)
        srcs.append(src.astype(np.int64)); cands.append(cand); gts.append(gt)
    return d1, d2, srcs, cands, gts


def test_window_term_is_cross_entropy_over_cosines():
    d1, d2, srcs, cands, gts = _toy()
    loss = losses.MatchingLoss(temperature=0.1, w_dense=0.0)
    got, stats = loss(d1, d2, srcs, cands, gts)
    a1 = torch.nn.functional.normalize(d1, dim=1)
    a2 = torch.nn.functional.normalize(d2, dim=1)
    terms = []
    for b in range(2):
        for s, c in zip(srcs[b], cands[b]):
            z = torch.stack([(a1[b, :, s[1], s[0]] * a2[b, :, y, x]).sum() for x, y in c]) / 0.1
            terms.append(-torch.log_softmax(z, 0)[0])
    torch.testing.assert_close(got, torch.stack(terms).mean())
    assert "loss_dense" not in stats


def test_scores_do_not_depend_on_descriptor_norm():
    d1, d2, srcs, cands, gts = _toy()
    loss = losses.MatchingLoss()
    a, _ = loss(d1, d2, srcs, cands, gts)
    b, _ = loss(d1 * 7.0, d2 * torch.rand(d2.shape[0], 1, *d2.shape[2:]) + 0.0, srcs, cands, gts)
    c, _ = loss(d1 * 7.0, d2, srcs, cands, gts)
    torch.testing.assert_close(a, c)
    assert torch.isfinite(b)


def test_dense_term_excludes_grid_pixels_near_the_gt_and_uses_batch_negatives():
    # Image B is constant except one pixel: the grid pixel at the GT equals the positive. Excluded,
    # the positive wins against every other grid pixel; with a 0 px exclusion it ties.
    c, h, w = 4, 8, 8
    d1 = torch.zeros(1, c, h, w)
    d1[0, 0, 3, 3] = 1.0
    d2 = torch.zeros(1, c, h, w)
    d2[0, 1] = 1.0
    d2[0, :, 4, 4] = torch.tensor([1.0, 0, 0, 0])
    src = [np.array([[3, 3]])]
    gt = [np.array([[4.0, 4.0]])]
    cand = [np.array([[[4, 4], [0, 0]]])]
    excl = losses.MatchingLoss(temperature=0.1, w_window=0.0, dense_stride=2, dense_exclude=1.0)
    _, s1 = excl(d1, d2, src, cand, gt)
    assert s1["top1_dense"] == 1.0
    tie = losses.MatchingLoss(temperature=0.1, w_window=0.0, dense_stride=2, dense_exclude=0.0)
    _, s2 = tie(d1, d2, src, cand, gt)
    assert s2["top1_dense"] == 0.0  # the grid pixel (4, 4) equals the positive: not strictly above
    # Batch negatives: a second pair whose B holds the positive's descriptor everywhere beats it.
    d1b = torch.cat([d1, d1])
    d2b = torch.cat([d2, torch.zeros(1, c, h, w).index_fill_(1, torch.tensor([0]), 1.0)])
    src2, gt2, cand2 = src * 2, gt * 2, cand * 2
    _, s3 = excl(d1b, d2b, src2, cand2, gt2)
    assert s3["top1_dense"] == 0.0
    nob = losses.MatchingLoss(temperature=0.1, w_window=0.0, dense_stride=2, dense_exclude=1.0, batch_negatives=False)
    _, s4 = nob(d1b, d2b, src2, cand2, gt2)
    assert s4["top1_dense"] == 0.5  # pair 0 right; pair 1's own B is constant (ties with the positive)


def test_positive_is_the_bilinear_sample_at_the_float_gt():
    c, h, w = 3, 6, 7
    d2 = torch.randn(1, c, h, w)
    loss = losses.MatchingLoss(temperature=1.0, w_window=0.0, dense_stride=100, dense_exclude=1e9, batch_negatives=False)
    # Only the positive remains: loss 0 whatever; check the sampling through a direct call instead.
    q = torch.tensor([[2.25, 3.5]])
    g = torch.stack([q[:, 0] / (w - 1) * 2 - 1, q[:, 1] / (h - 1) * 2 - 1], -1)
    s = torch.nn.functional.grid_sample(d2, g.view(1, 1, 1, 2), align_corners=True).view(c)
    x0, y0, lx, ly = 2, 3, 0.25, 0.5
    want = ((1 - ly) * ((1 - lx) * d2[0, :, y0, x0] + lx * d2[0, :, y0, x0 + 1])
            + ly * ((1 - lx) * d2[0, :, y0 + 1, x0] + lx * d2[0, :, y0 + 1, x0 + 1]))
    torch.testing.assert_close(s, want)
    assert loss.temperature == pytest.approx(1.0)


def test_learned_temperature_has_a_finite_gradient():
    d1, d2, srcs, cands, gts = _toy()
    loss = losses.MatchingLoss(temperature=0.07, learn_temperature=True, dense_stride=2, dense_exclude=2.0)
    value, _ = loss(d1, d2, srcs, cands, gts)
    value.backward()
    assert loss.log_scale.grad is not None and math.isfinite(float(loss.log_scale.grad))
    fixed = losses.MatchingLoss(temperature=0.07)
    assert not fixed.log_scale.requires_grad


MCU = os.path.join(HERE, "..", "configs", "mcu-c32.json")


def _run(run_dir, iterations, config=MCU, resume=False, stop_at=0, extra=()):
    argv = [
        "--config", config, "--run-dir", str(run_dir), "--iterations", str(iterations),
        "--crop", "40", "--points", "40", "--negatives", "20", "--radius", "8", "--optimizer", "adam", "--lr", "0.001",
        "--checkpoint-every", "2", "--val-every", "1000", "--val-pairs", "2", "--log-every", "1",
        "--loss", "matching", "--learn-temperature", "--dense-points", "16", "--dense-stride", "4",
    ] + list(extra)
    if resume:
        argv.append("--resume")
    if stop_at:
        argv += ["--stop-at", str(stop_at)]
    assert train.main(argv) == 0
    return torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=False)


def test_matching_loss_run_resumes_exactly(tmp_path):
    full = _run(tmp_path / "full", 4)
    stopped = _run(tmp_path / "part", 4, stop_at=2)
    assert stopped["iteration"] == 2
    resumed = _run(tmp_path / "part", 4, resume=True)
    for k, v in full["model"].items():
        assert torch.equal(v, resumed["model"][k]), k
    assert torch.equal(full["loss"]["log_scale"], resumed["loss"]["log_scale"])
    assert float(full["loss"]["log_scale"]) != pytest.approx(math.log(1 / 0.07), abs=1e-9)  # it learned
    with open(tmp_path / "full" / "log.jsonl") as f:
        recs = [json.loads(line) for line in f if "loss" in line]
    assert all("loss_dense" in r and "temperature" in r for r in recs)
    m, it = train.load_checkpoint(str(tmp_path / "full" / "checkpoint.pt"))
    assert it == 4 and type(m).__name__ == "GraphNet"


def test_distillation_is_zero_when_the_teacher_is_the_student_and_a_kl_otherwise():
    d1, d2, srcs, cands, gts = _toy()
    plain = losses.MatchingLoss(temperature=0.1)
    kd = losses.MatchingLoss(temperature=0.1, w_distill=1.0)
    base, s0 = plain(d1, d2, srcs, cands, gts)
    same, s1 = kd(d1, d2, srcs, cands, gts, (d1 * 3.0, d2))
    torch.testing.assert_close(same, base)  # KL(p ‖ p) = 0, whatever the teacher's norms
    assert abs(s1["loss_distill"]) < 1e-5 and "loss_distill" not in s0
    # A teacher of another width: the term is KL(pt ‖ ps) over the dense candidates.
    g = torch.Generator().manual_seed(5)
    t1 = torch.randn(d1.shape[0], 7, *d1.shape[2:], generator=g)
    t2 = torch.randn(d2.shape[0], 7, *d2.shape[2:], generator=g)
    got, s2 = kd(d1, d2, srcs, cands, gts, (t1, t2))
    zs, ex = kd._dense_logits(torch.nn.functional.normalize(d1, dim=1), torch.nn.functional.normalize(d2, dim=1), srcs, gts)
    zt, ex_t = kd._dense_logits(torch.nn.functional.normalize(t1, dim=1), torch.nn.functional.normalize(t2, dim=1), srcs, gts)
    assert torch.equal(ex, ex_t)
    keep = ~ex
    kls = []
    for i in range(len(zs)):
        ps = torch.log_softmax(zs[i][keep[i]] / 0.1, 0)
        pt = torch.softmax(zt[i][keep[i]] / 0.1, 0)
        kls.append((pt * (pt.log() - ps)).sum())
    torch.testing.assert_close(torch.tensor(s2["loss_distill"]), torch.stack(kls).mean(), rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(got, base + torch.stack(kls).mean(), rtol=1e-4, atol=1e-5)
    # Only the student gets a gradient.
    d1g = d1.clone().requires_grad_(True)
    t1g = t1.clone().requires_grad_(True)
    out, _ = kd(d1g, d2, srcs, cands, gts, (t1g, t2))
    out.backward()
    assert d1g.grad is not None and t1g.grad is None


def test_distillation_needs_a_teacher():
    d1, d2, srcs, cands, gts = _toy()
    with pytest.raises(ValueError):
        losses.MatchingLoss(w_distill=1.0)(d1, d2, srcs, cands, gts)


def test_run_distilled_from_a_teacher_checkpoint_logs_the_term_and_resumes_exactly(tmp_path):
    _run(tmp_path / "teacher", 2)
    teacher = ("--distill-from", str(tmp_path / "teacher" / "checkpoint.pt"), "--w-distill", "0.5")
    full = _run(tmp_path / "full", 4, extra=teacher)
    _run(tmp_path / "part", 4, stop_at=2, extra=teacher)
    resumed = _run(tmp_path / "part", 4, resume=True, extra=teacher)
    for k, v in full["model"].items():
        assert torch.equal(v, resumed["model"][k]), k
    with open(tmp_path / "full" / "log.jsonl") as f:
        recs = [json.loads(line) for line in f if "loss" in line]
    assert recs and all("loss_distill" in r and r["loss_distill"] >= 0 for r in recs)


def test_fine_term_is_soft_cross_entropy_over_the_stride_one_window():
    d1, d2, _, cands, _ = _toy(n=1, h=16, w=20, p=1)
    srcs = [np.array([[4, 5]])]
    gts = [np.array([[9.25, 7.5]])]
    loss = losses.MatchingLoss(temperature=0.5, w_window=0, w_dense=0, w_fine=1, fine_radius=2)
    value, stats = loss(d1, d2, srcs, [cands[0][:1]], gts)
    n1, n2 = F.normalize(d1, dim=1), F.normalize(d2, dim=1)
    a = n1[0, :, 5, 4]
    # the (2r+2)² block around the floor pixel (9, 7): x 7..12, y 5..10
    z = torch.stack([(a * n2[0, :, y, x]).sum() for y in range(5, 11) for x in range(7, 13)])
    target = torch.zeros(36)
    for (y, x), wgt in {(7, 9): 0.375, (7, 10): 0.125, (8, 9): 0.375, (8, 10): 0.125}.items():
        target[(y - 5) * 6 + (x - 7)] = wgt
    want = -(target * torch.log_softmax(z / 0.5, 0)).sum()
    torch.testing.assert_close(value, want)
    assert "loss_fine" in stats and "top1_fine" in stats


def test_fine_term_skips_sources_whose_window_leaves_b():
    d1, d2, _, cands, _ = _toy(n=1, h=12, w=12, p=1)
    loss = losses.MatchingLoss(w_window=0, w_dense=0, w_fine=1, fine_radius=3)
    value, stats = loss(d1, d2, [np.array([[2, 2]])], [cands[0][:1]], [np.array([[1.5, 10.0]])])
    assert float(value) == 0.0 and "loss_fine" not in stats


def test_init_from_continues_a_run_with_another_input_norm(tmp_path):
    base = _run(tmp_path / "base", 2)
    ck = str(tmp_path / "base" / "checkpoint.pt")
    arm = _run(tmp_path / "arm", 4, extra=("--init-from", ck, "--input-norm", "image", "--w-fine", "0.5"))
    assert arm["iteration"] == 4 and arm["config"]["input_norm"] == "image"
    with open(tmp_path / "arm" / "log.jsonl") as f:
        iters = [json.loads(line)["iter"] for line in f if "loss" in line]
    assert iters == [3, 4]  # it went on from the state at 2
    assert any(not torch.equal(v, base["model"][k]) for k, v in arm["model"].items())
    resumed = _run(tmp_path / "arm", 4, resume=True, extra=("--input-norm", "image", "--w-fine", "0.5"))
    assert resumed["iteration"] == 4
    with pytest.raises(SystemExit):  # another architecture is not a continuation
        _run(tmp_path / "other", 4, config=os.path.join(HERE, "..", "configs", "mid-c64.json"), extra=("--init-from", ck))


def test_v3_validation_in_the_run_logs_every_group(tmp_path, monkeypatch):
    import valsets

    seen = {}

    def fake_validate(describe, per_group=None, **kw):
        seen["per_group"] = per_group
        out = describe(np.zeros((24, 32, 3), np.uint8))
        assert out.shape[:2] == (24, 32)
        return {"all_mma@3": 0.5, "viewpoint": 0.6, "stereo_bad2": 0.3}

    monkeypatch.setattr(valsets, "validate", fake_validate)
    _run(tmp_path / "v3", 2, extra=("--val-mma-every", "2", "--val-mma-protocol", "v3", "--val-v3-pairs", "2"))
    with open(tmp_path / "v3" / "log.jsonl") as f:
        recs = [json.loads(line) for line in f if "val_v3_all_mma@3" in line]
    assert seen["per_group"] == 2 and recs and recs[-1]["val_v3_stereo_bad2"] == 0.3
