"""Quality against cost: whole-image MMA@3 on the held-out real pairs (VALIDATION.md) against
MACs per output pixel, one point per model, NCC 9×9 and DAISY as lines.

    python tools/train/quality_plot.py --out model-weights/quality-vs-macs.png \
        tools/train/validation-real.json model-weights/autoscaler-mcu-c32.eval.json

Each JSON is an ``eval.py --json`` output with real-pair results (``"real"``: method →
descriptors → group → metrics). The normalised (cosine) float numbers are plotted, and the
int8 engine's where the file has them (``<name>-int8``, eval.py ``--blob``). MACs per pixel come
from ``autoscaler info --json --model model-weights/NAME.asq`` (untiled, 320×240), so the
figure and MODEL_CARD.md count the same way. Needs matplotlib.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

BASELINES = ("ncc9x9", "daisy")


def macs_per_pixel(cli: str, name: str) -> float | None:
    blob = os.path.join("model-weights", f"{name}.asq")
    if not os.path.exists(blob):
        return None
    out = subprocess.run([cli, "info", "--json", "--model", blob], check=True, capture_output=True, text=True)
    return float(json.loads(out.stdout)["macs_per_pixel"])


def mma3(entry: dict) -> float:
    d = entry.get("normalized", entry.get("raw"))
    return 100.0 * d["all"]["mma@3"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("results", nargs="+", help="eval.py --json outputs with real-pair results")
    ap.add_argument("--out", required=True, help="PNG to write")
    ap.add_argument("--cli", default="target/release/autoscaler")
    args = ap.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    models: dict[str, tuple[float, float]] = {}
    int8: dict[str, tuple[float, float]] = {}
    baselines: dict[str, float] = {}
    for path in args.results:
        with open(path) as f:
            real = json.load(f).get("real", {})
        for method, entry in real.items():
            if method in BASELINES:
                baselines[method] = mma3(entry)
                continue
            name = method.removesuffix("-int8")
            if name in ("model", "int8"):
                name = os.path.basename(path).removesuffix(".eval.json")
            macs = macs_per_pixel(args.cli, name)
            if macs is None:
                print(f"quality_plot: no model-weights/{name}.asq, skipped", file=sys.stderr)
                continue
            (int8 if method.endswith("-int8") or method == "int8" else models)[name] = (macs, mma3(entry))
    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=120)
    for name, (macs, q) in sorted(models.items(), key=lambda kv: kv[1][0]):
        ax.scatter([macs], [q], color="tab:blue", zorder=3)
        ax.annotate(name.removeprefix("autoscaler-"), (macs, q), textcoords="offset points", xytext=(6, 4))
    for name, (macs, q) in int8.items():
        ax.scatter([macs], [q], color="tab:orange", marker="x", zorder=4)
    for (name, q), style in zip(sorted(baselines.items()), ("--", ":")):
        ax.axhline(q, color="gray", linestyle=style, label=f"{name} ({q:.1f} %)")
    ax.scatter([], [], color="tab:blue", label="float, cosine")
    ax.scatter([], [], color="tab:orange", marker="x", label="int8 engine")
    ax.set_xscale("log")
    ax.set_xlabel("MACs per output pixel (untiled, 320×240)")
    ax.set_ylabel("MMA@3, whole image, 48 held-out real pairs (%)")
    ax.set_title("Quality against cost (tools/train/quality_plot.py)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    ax.set_xlim(left=min([m for m, _ in models.values()] or [1e3]) / 2)
    fig.tight_layout()
    tmp = args.out + ".tmp.png"
    fig.savefig(tmp)
    os.replace(tmp, args.out)
    print(f"wrote {args.out}: " + ", ".join(f"{n} {m:.0f} MACs {q:.1f} %" for n, (m, q) in sorted(models.items())))
    return 0


if __name__ == "__main__":
    sys.exit(main())
