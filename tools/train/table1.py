"""The paper's Table 1 (architecture study) on our validation pairs.

    python tools/train/table1.py --iteration 1000 --json model-weights/table1.json \
        --markdown model-weights/RESULTS.md

Every learned row is a train.py run on the same data stream (seed 0, 2 pairs of 96×96 per
iteration, 1000 textured source pixels per pair) for the same number of iterations, read from
``RUNS/<run>/checkpoint-<ITERATION>.pt``:

| row | run directory | config |
|---|---|---|
| Daisy concat | (no training) | baselines.daisy_concat |
| Daisy attention | table1-daisy-attention-c32 | configs/daisy-attention-c32.json |
| CNN-31x31 | table1-cnn31-c32 | configs/cnn31-c32.json |
| Single | table1-single-c32 | configs/single-c32.json |
| Concat x2 | table1-concat2-c32 | configs/concat2-c32.json |
| AutoScaler x2 | table1-x2-c32 | configs/x2-c32.json |
| AutoScaler x4 | x4-c32 (wave 1's x4 run, `train_x4_wave1.sh`) | configs/x4-c32.json |

The x4 run's schedule keeps the learning rate constant up to its first drop (half of its longer
budget), so its checkpoint at ITERATION saw exactly what a run stopped there would have: the rows
differ only in architecture. For the rows the engine runs (Single, Concat x2, AutoScaler x2 and
x4: every variant FORMAT.md describes) the checkpoint is also exported, converted with
``convert-weights`` (the shipped calibration crops) and evaluated on the int8 engine.
Both protocols of eval.py / protocol.py, same pairs, pixels and candidates for every row.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import baselines  # noqa: E402
import data  # noqa: E402
import eval as ev  # noqa: E402
from engine_eval import DEFAULT_CLI, ROOT, engine_describer  # noqa: E402

ROWS = [
    ("Daisy concat", None),
    ("Daisy attention", "table1-daisy-attention-c32"),
    ("CNN-31x31", "table1-cnn31-c32"),
    ("Single", "table1-single-c32"),
    ("Concat x2", "table1-concat2-c32"),
    ("AutoScaler x2", "table1-x2-c32"),
    ("AutoScaler x4", "x4-c32"),
]
INT8_ROWS = ("Single", "Concat x2", "AutoScaler x2", "AutoScaler x4")
PAPER_SINTEL = {
    "Daisy concat": 56.79, "Daisy attention": 78.30, "CNN-31x31": 86.02, "Single": 86.95,
    "Concat x2": 87.65, "AutoScaler x2": 89.12, "AutoScaler x4": 91.84,
}
DEFAULT_CONVERT = os.path.join(ROOT, "target", "release", "convert-weights")


def quantize(model, workdir: str, convert: str) -> str:
    """Export ``model`` and convert it as tools/scripts/ship-model.sh does; returns the blob path."""
    from export import write_model

    prefix = os.path.join(workdir, "m")
    write_model(model, prefix)
    r = subprocess.run(
        [convert, "--weights", prefix + ".safetensors", "--config", prefix + ".json",
         "--calibration", os.path.join(ROOT, "tests", "data", "calibration"), "--output", prefix + ".asq"],
        capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"convert-weights failed: {r.stderr.strip()}")
    return prefix + ".asq"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", default=os.path.join(ROOT, "tools", "train", "runs"))
    ap.add_argument("--iteration", type=int, default=1000)
    ap.add_argument("--pairs", type=int, default=48)
    ap.add_argument("--points", type=int, default=500)
    ap.add_argument("--radius", type=int, default=32)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--no-int8", action="store_true")
    ap.add_argument("--only", help="comma-separated row names (a partial table: no --markdown)")
    ap.add_argument("--reuse", help="results JSON of an earlier run with the same settings: its rows are kept, not recomputed")
    ap.add_argument("--cli", default=DEFAULT_CLI)
    ap.add_argument("--convert", default=DEFAULT_CONVERT)
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--markdown", help="rewrite the table between the table1 markers of this file")
    args = ap.parse_args(argv)

    import torch

    torch.set_num_threads(1)
    methods, meta_rows = {}, {}
    work = tempfile.TemporaryDirectory()
    only = set(args.only.split(",")) if args.only else None
    if only and args.markdown:
        ap.error("--markdown needs every row")
    settings = {"iteration": args.iteration, "pairs": args.pairs, "points_per_pair": args.points,
                "radius": args.radius, "seed": args.seed}
    reused, reused_rows = {}, {}
    if args.reuse and os.path.exists(args.reuse):
        with open(args.reuse) as f:
            old = json.load(f)
        if {k: old["meta"].get(k) for k in settings} != settings:
            raise SystemExit(f"{args.reuse}: other settings than this run's ({old['meta']})")
        reused, reused_rows = old["results"], old["meta"]["rows"]
    for row, run in ROWS:
        if only and row not in only:
            continue
        if row in reused and (row not in INT8_ROWS or args.no_int8 or row + " int8" in reused):
            meta_rows[row] = reused_rows[row]
            continue
        if run is None:
            methods[row] = baselines.daisy_concat
            meta_rows[row] = {"checkpoint": None}
            continue
        ck = os.path.join(args.runs, run, f"checkpoint-{args.iteration}.pt")
        if not os.path.isfile(ck):
            raise SystemExit(f"{ck}: missing (train the row first: see this script's docstring)")
        model, it = baselines.load_checkpoint(ck)
        methods[row] = (lambda m: (lambda im: baselines.describe(m, im)))(model)
        meta_rows[row] = {"checkpoint": os.path.relpath(ck, ROOT), "iteration": it}
        if row in INT8_ROWS and not args.no_int8:
            d = os.path.join(work.name, run)
            os.makedirs(d)
            methods[row + " int8"] = engine_describer(quantize(model, d, args.convert), args.cli)
    for name, fn in (("NCC 9x9", ev.ncc_descriptors), ("DAISY r15", ev.daisy_descriptors)):
        if name not in reused:
            methods[name] = fn

    pairs = data.validation_pairs(args.pairs, data.PairOptions())
    res = {k: v for k, v in reused.items() if not only or k in only or k.removesuffix(" int8") in only
           or k in ("NCC 9x9", "DAISY r15")}
    res.update(ev.evaluate(methods, pairs, args.points, 200, args.radius, args.seed) if methods else {})
    meta = dict(settings, rows=meta_rows)
    print(f"{'row':<22} {'top1_201':>9} {'top1_window':>12}")
    for name, r in res.items():
        print(f"{name:<22} {100 * r['top1_201']:>8.2f}% {100 * r['top1_window']:>11.2f}%")
    if args.json:
        tmp = args.json + ".tmp"
        with open(tmp, "w") as f:
            json.dump({"meta": meta, "results": res}, f, indent=2)
            f.write("\n")
        os.replace(tmp, args.json)
    if args.markdown:
        write_markdown(args.markdown, res, meta)
    return 0


def pct(r, key):
    return f"{100 * r[key]:.1f}"


def write_markdown(path: str, res: dict, meta: dict) -> None:
    lines = [
        f"Validation: {meta['pairs']} pairs, {meta['points_per_pair']} source pixels each, "
        f"radius {meta['radius']}; every learned row after {meta['iteration']} iterations.",
        "",
        "| row | top-1 %, 201 candidates (float) | top-1 %, ±32 window (float) | int8 engine %: 201 / window | paper, Sintel top-1 % |",
        "|---|---:|---:|---:|---:|",
    ]
    for row, _ in ROWS:
        r = res[row]
        q = res.get(row + " int8")
        q_s = f"{pct(q, 'top1_201')} / {pct(q, 'top1_window')}" if q else "—"
        lines.append(f"| {row} | {pct(r, 'top1_201')} | {pct(r, 'top1_window')} | {q_s} | {PAPER_SINTEL[row]:.2f} |")
    for row in ("NCC 9x9", "DAISY r15"):
        r = res[row]
        lines.append(f"| *{row} (reference)* | {pct(r, 'top1_201')} | {pct(r, 'top1_window')} | — | — |")
    block = "\n".join(lines)
    begin, end = "<!-- table1:begin -->", "<!-- table1:end -->"
    text = open(path).read() if os.path.exists(path) else f"{begin}\n{end}\n"
    if begin not in text or end not in text:
        raise SystemExit(f"{path}: no {begin} … {end} markers")
    head, rest = text.split(begin, 1)
    _, tail = rest.split(end, 1)
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        f.write(f"{head}{begin}\n{block}\n{end}{tail}")
    os.replace(tmp, path)


if __name__ == "__main__":
    sys.exit(main())
