"""Markdown tables of a real-pair evaluation (``eval.py --protocol real --json OUT``), for
VALIDATION.md.

    python tools/train/real_report.py OUT.json

Besides the per-group means eval.py prints, it splits each group by difficulty — tilt ≤ 35° or
more, scale change ≤ ×2 or more, rotation ≤ 15° or more — because the groups span ranges
(zoom ×1.5–×3, rotation ±45°) that the shipped models were never trained for (training: ±14°,
mostly ≤ ×3 scale), and a group mean alone hides where a model stops working.
"""

from __future__ import annotations

import argparse
import json
import math
from typing import Callable, Dict, List, Tuple

import numpy as np

GROUPS = ("viewpoint", "zoom", "zoom_rot")
MODES = ("raw", "normalized")


def _mean(recs: List[Dict], mode: str, key: str) -> float:
    v = [r[mode][key] for r in recs if r[mode]["points"]]
    return float(np.mean(v)) if v else float("nan")


def _pct(x: float) -> str:
    return "–" if math.isnan(x) else f"{100 * x:.1f}"


SPLITS: List[Tuple[str, str, Callable[[Dict], bool]]] = [
    ("viewpoint", "tilt ≤ 35°", lambda p: p["tilt_deg"] <= 35),
    ("viewpoint", "tilt > 35°", lambda p: p["tilt_deg"] > 35),
    ("zoom", "scale ≤ ×2", lambda p: abs(math.log(p["zoom"])) <= math.log(2) + 1e-9),
    ("zoom", "scale > ×2", lambda p: abs(math.log(p["zoom"])) > math.log(2) + 1e-9),
    ("zoom_rot", "rotation ≤ 15°", lambda p: abs(p["rot_deg"]) <= 15),
    ("zoom_rot", "rotation > 15°", lambda p: abs(p["rot_deg"]) > 15),
]


def report(j: Dict) -> str:
    real = j["real"]
    methods = list(real)
    meta = j["meta"]["real"]
    out = []
    out.append(f"{meta['pairs']} pairs, {meta['size'][0]}×{meta['size'][1]}, grid step {meta['step']}, seed "
               f"{meta['seed']}, realpairs v{meta['version']}, {len(meta['photos'])} validation photos.\n")
    out.append("MMA@3 (%), whole-image nearest neighbour, mean over the pairs of each group:\n")
    out.append("| method | descriptors | viewpoint | zoom | zoom + rotation | all | mutual | mutual & ≤ 3 px | top-1 of 201 |")
    out.append("|---|---|---|---|---|---|---|---|---|")
    for m in methods:
        for mode in MODES:
            r = real[m][mode]
            cells = [_pct(r[g]["mma@3"]) for g in GROUPS] + [_pct(r["all"]["mma@3"]), _pct(r["all"]["mutual"]),
                                                              _pct(r["all"]["mutual_mma@3"])]
            t1 = _pct(real[m]["top1_201"]["all"]) if mode == "raw" else ""
            out.append(f"| {m} | {mode} | " + " | ".join(cells) + f" | {t1} |")
    out.append("\nAll 48 pairs, MMA at each threshold (%):\n")
    out.append("| method | descriptors | @1 | @2 | @3 | @5 |")
    out.append("|---|---|---|---|---|---|")
    for m in methods:
        for mode in MODES:
            a = real[m][mode]["all"]
            out.append(f"| {m} | {mode} | " + " | ".join(_pct(a[f"mma@{t}"]) for t in (1, 2, 3, 5)) + " |")
    out.append("\nMMA@3 (%) by difficulty within each group (normalised descriptors; pairs in each cell):\n")
    heads = [f"{g}: {label}" for g, label, _ in SPLITS]
    out.append("| method | " + " | ".join(heads) + " |")
    out.append("|---|" + "---|" * len(SPLITS))
    recs0 = real[methods[0]]["pairs"]
    counts = [sum(1 for r in recs0 if r["group"] == g and f(r["params"])) for g, _, f in SPLITS]
    for m in methods:
        recs = real[m]["pairs"]
        cells = []
        for g, _, f in SPLITS:
            sel = [r for r in recs if r["group"] == g and f(r["params"])]
            cells.append(_pct(_mean(sel, "normalized", "mma@3")))
        out.append(f"| {m} | " + " | ".join(cells) + " |")
    out.append("| pairs | " + " | ".join(str(c) for c in counts) + " |")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("json")
    args = ap.parse_args(argv)
    with open(args.json) as f:
        print(report(json.load(f)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
