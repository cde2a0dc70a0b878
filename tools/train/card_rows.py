"""The markdown rows MODEL_CARD.md and VALIDATION.md quote for a shipped model, printed from its
validation files so that a re-ship copies numbers instead of retyping them:

    python tools/train/card_rows.py autoscaler-x4-c32 [--label x4-c32] \
        [--degradation checkpoints/x4-c32-v2/checkpoint.pt@4000]

- the real-pair row, float (cosine) and int8 engine, from ``model-weights/NAME.eval.json``
  (``eval.py --json`` with ``--blob``): viewpoint, zoom, zoom + rotation, all (MMA@3), MMA@1 / @2
  / @5, mutual share, top-1 of 201 (real / synthetic) — the columns of the card's tables;
- with ``--degradation KEY``, the degradation-set row (blur, JPEG, illumination, all, MMA@1 / @2
  / @5, mutual, top-1 of 201) from ``tools/train/validation-degradation.json``, whose keys are
  ``wholeval.py``'s checkpoint labels (``CHECKPOINT@ITERATION``, the path as given from
  ``tools/train``).

Numbers are percentages to one decimal, as the tables print them. numpy-free, standard library
only.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

ROOT = os.path.normpath(os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))


def pct(x: float) -> str:
    return f"{100.0 * x:.1f}"


def real_rows(name: str, label: str) -> list[str]:
    path = os.path.join(ROOT, "model-weights", f"{name}.eval.json")
    with open(path) as f:
        d = json.load(f)
    if "real" not in d:
        raise SystemExit(f"card_rows: {path} has no real-pair results (eval.py predates them)")
    rows = []
    for method, title, descriptors in (("model", "float", "normalized"), ("int8", "int8 engine", "raw")):
        entry = d["real"].get(method)
        if entry is None:
            continue
        # The int8 engine's descriptors are already normalised by the graph: its raw products
        # are the cosines (eval.py reports the float model's both ways).
        groups = entry.get(descriptors) or entry["raw"]
        a = groups["all"]
        top1_real = entry["top1_201"]["all"]
        top1_synth = d["results"][method]["top1_201"]
        rows.append(
            f"| {label} {title} | {pct(groups['viewpoint']['mma@3'])} | {pct(groups['zoom']['mma@3'])} | "
            f"{pct(groups['zoom_rot']['mma@3'])} | {pct(a['mma@3'])} | "
            f"{pct(a['mma@1'])} / {pct(a['mma@2'])} / {pct(a['mma@5'])} | {pct(a['mutual'])} | "
            f"{pct(top1_real)} / {pct(top1_synth)} |"
        )
    return rows


def degradation_row(key: str, label: str) -> str:
    path = os.path.join(ROOT, "tools", "train", "validation-degradation.json")
    with open(path) as f:
        d = json.load(f)
    if key not in d:
        raise SystemExit(f"card_rows: {path} has no '{key}' (keys: {', '.join(d)})")
    r = d[key]
    a = r["all"]
    cells = " | ".join(pct(r[g]["mma@3"]) for g in ("blur", "jpeg", "illumination", "all"))
    return (
        f"| {label} | {cells} | {pct(a['mma@1'])} / {pct(a['mma@2'])} / {pct(a['mma@5'])} | "
        f"{pct(a['mutual'])} | {pct(r['top1_201'])} |"
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("name", help="model-weights stem, e.g. autoscaler-x4-c32")
    ap.add_argument("--label", default="", help="row label (default: NAME without 'autoscaler-')")
    ap.add_argument("--degradation", default="", help="validation-degradation.json key of the model")
    args = ap.parse_args()
    label = args.label or args.name.removeprefix("autoscaler-")
    rows = real_rows(args.name, label)
    degradation = degradation_row(args.degradation, label) if args.degradation else ""
    print("real pairs (MODEL_CARD.md): | | viewpoint | zoom | zoom + rotation | all | MMA@1 / @2 / @5 | mutual | top-1 of 201 (real / synthetic) |")
    print("\n".join(rows))
    if degradation:
        print("degradation set (VALIDATION.md): | method | blur | JPEG | illumination | all | MMA@1 / @2 / @5 | mutual | top-1 of 201 |")
        print(degradation)
    return 0


if __name__ == "__main__":
    sys.exit(main())
