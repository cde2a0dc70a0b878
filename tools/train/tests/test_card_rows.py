"""MODEL_CARD.md quotes each shipped model's real-pair validation as card_rows.py prints it from
the model's eval.json (standard library only)."""

import glob
import json
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import card_rows  # noqa: E402


def shipped_with_real_pairs():
    names = []
    for path in sorted(glob.glob(os.path.join(card_rows.ROOT, "model-weights", "*.eval.json"))):
        with open(path) as f:
            if "real" in json.load(f):
                names.append(os.path.basename(path).removesuffix(".eval.json"))
    return names


def test_every_shipped_models_rows_are_in_the_model_card():
    with open(os.path.join(card_rows.ROOT, "model-weights", "MODEL_CARD.md")) as f:
        card = f.read().splitlines()
    names = shipped_with_real_pairs()
    assert "autoscaler-mcu-c32" in names and "autoscaler-mid-c64" in names
    for name in names:
        rows = card_rows.real_rows(name, name.removeprefix("autoscaler-"))
        assert len(rows) == 2, name  # float and int8 engine
        for row in rows:
            assert row in card, f"MODEL_CARD.md lacks {name}'s row {row}"


def test_degradation_row_of_the_shipped_mid_model():
    row = card_rows.degradation_row("checkpoints/mid-c64-long/checkpoint.pt@12000", "mid-c64")
    assert row.startswith("| mid-c64 | 60.0 | 32.9 | 58.2 | 50.3 | ")
