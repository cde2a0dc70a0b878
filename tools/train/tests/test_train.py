"""Training resumes exactly where it stopped (tiny model; skipped without torch)."""

import json
import os
import sys

import pytest

torch = pytest.importorskip("torch")

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import train  # noqa: E402

CONFIG = os.path.join(os.path.dirname(__file__), "..", "configs", "x2-c8.json")


def _run(run_dir, iterations, resume=False, stop_at=0):
    argv = [
        "--config", CONFIG, "--run-dir", str(run_dir), "--iterations", str(iterations),
        "--crop", "32", "--points", "50", "--negatives", "20", "--radius", "8",
        "--checkpoint-every", "2", "--val-every", "1000", "--val-pairs", "2", "--log-every", "1",
    ]
    if resume:
        argv.append("--resume")
    if stop_at:
        argv += ["--stop-at", str(stop_at)]
    assert train.main(argv) == 0
    return torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=False)


def test_resume_matches_uninterrupted_run(tmp_path):
    full = _run(tmp_path / "full", 4)
    stopped = _run(tmp_path / "part", 4, stop_at=2)
    assert stopped["iteration"] == 2
    resumed = _run(tmp_path / "part", 4, resume=True)
    assert full["iteration"] == resumed["iteration"] == 4
    for k, v in full["model"].items():
        assert torch.equal(v, resumed["model"][k]), k
    with open(tmp_path / "part" / "log.jsonl") as f:
        iters = [json.loads(line)["iter"] for line in f if "loss" in line]
    assert iters == [1, 2, 3, 4]


def test_lr_schedule_divides_by_five_at_thirds():
    assert train.lr_at(0, 0.002, 6000) == 0.002
    assert train.lr_at(1999, 0.002, 6000) == 0.002
    assert abs(train.lr_at(2000, 0.002, 6000) - 0.0004) < 1e-12
    assert abs(train.lr_at(5999, 0.002, 6000) - 0.00008) < 1e-12


def test_lr_step_fixes_the_drop_whatever_the_budget():
    for iterations in (2400, 3000, 9000):
        assert train.lr_at(1199, 0.001, iterations, drops=1, step=1200) == 0.001
        assert abs(train.lr_at(1200, 0.001, iterations, drops=1, step=1200) - 0.0002) < 1e-15
        assert abs(train.lr_at(8999, 0.001, iterations, drops=1, step=1200) - 0.0002) < 1e-15


def test_lr_schedule_is_piecewise_constant_and_reproduces_the_step_schedule():
    steps = train.parse_lr_schedule("0:0.001,1200:0.0002,2700:0.001")
    assert steps == [(0, 0.001), (1200, 0.0002), (2700, 0.001)]
    for it in (0, 1199, 1200, 2699):
        assert train.scheduled_lr(it, steps) == train.lr_at(it, 0.001, 2700, drops=1, step=1200)
    assert train.scheduled_lr(2700, steps) == 0.001
    assert train.scheduled_lr(10**6, steps) == 0.001


@pytest.mark.parametrize("bad", ["", "100:0.001", "0:0.001,0:0.002", "0:0.001,50", "0:x", "0:0"])
def test_lr_schedule_rejects_malformed_text(bad):
    import argparse

    with pytest.raises(argparse.ArgumentTypeError):
        train.parse_lr_schedule(bad)


@pytest.mark.parametrize("config", ["cnn31-c32.json", "daisy-attention-c32.json"])
def test_table1_baselines_train_and_describe(tmp_path, config):
    import baselines
    import numpy as np

    cfg = os.path.join(os.path.dirname(__file__), "..", "configs", config)
    argv = ["--config", cfg, "--run-dir", str(tmp_path / "run"), "--iterations", "2", "--crop", "32",
            "--points", "30", "--negatives", "20", "--radius", "8", "--val-every", "2", "--val-pairs", "1",
            "--optimizer", "adam", "--lr", "0.001", "--textured", "--data-cache", str(tmp_path / "cache")]
    assert train.main(argv) == 0
    model, it = baselines.load_checkpoint(str(tmp_path / "run" / "checkpoint.pt"))
    assert it == 2
    d = baselines.describe(model, np.zeros((24, 20, 3), np.uint8))
    assert d.shape[:2] == (24, 20)


def test_pair_cache_changes_nothing(tmp_path):
    import numpy as np

    direct = train.load_train_pair(0, 5, 32, "")
    first = train.load_train_pair(0, 5, 32, str(tmp_path))
    cached = train.load_train_pair(0, 5, 32, str(tmp_path))
    for k in train.CACHED_KEYS:
        assert np.array_equal(direct[k], first[k]) and np.array_equal(direct[k], cached[k])
