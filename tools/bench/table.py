"""Turns the JSON lines of tools/bench/ort_bench.py and tools/examples/bench_table.rs into the
Markdown table of BENCHMARKS.md (stdin → stdout).

Times: median of N runs, wall clock and CPU time of the process (all its threads). The
machine is shared and oversubscribed, so the one-thread rows compare CPU times; the two-thread
row (two pictures at once, as `autoscaler match` extracts them) can only use wall time.
Effective GMAC/s counts the model's MACs (`Plan::macs().untiled`), whatever a run executes.
"""

import json
import sys

LABELS = {
    "ort-f32": "ONNX Runtime f32 (MLAS)",
    "ort-int8": "ONNX Runtime int8 (QDQ, quantize_static)",
    "engine-int8-untiled": "int8 engine, untiled",
    "engine-int8-tiles32": "int8 engine, 32×32 tiles (default)",
    "engine-int8-untiled-2pictures": "int8 engine, untiled, 2 pictures on 2 threads",
    "engine-int8-tiles32-2threads": "int8 engine, 32×32 tiles, 1 picture on 2 threads",
    "reference-f32": "f32 reference (tools/src/reference.rs)",
}


def main() -> int:
    rows = [json.loads(l) for l in sys.stdin if l.startswith("{")]
    macs = {(r["width"], r["height"]): r["macs_model"] for r in rows if "macs_model" in r}
    ort = {(r["width"], r["height"]): r for r in rows if r["runtime"] == "ort-f32"}
    print("| size | runtime | build | threads | wall median (s) | CPU median (s) | effective GMAC/s | speed vs ORT f32 |")
    print("|---|---|---|---:|---:|---:|---:|---:|")
    for r in rows:
        size = (r["width"], r["height"])
        m = macs.get(size)
        base = ort.get(size)
        label = LABELS.get(r["runtime"], r["runtime"])
        build = r.get("build", "python")
        cpu = r.get("cpu_median_s")
        if r["threads"] == 1 and cpu:
            gmacs = m / cpu / 1e9 if m else float("nan")
            ratio = base["cpu_median_s"] / cpu if base else float("nan")
            how = "CPU"
        else:
            # Throughput of the multi-thread row: pictures per wall second vs ORT's one-thread wall.
            pictures = 2 if r["runtime"].endswith("2pictures") else 1
            gmacs = pictures * m / r["median_s"] / 1e9 if m else float("nan")
            ratio = pictures * base["median_s"] / r["median_s"] if base else float("nan")
            how = "wall"
        cpu_s = f"{cpu:.3f}" if cpu else "–"
        print(f"| {size[0]}×{size[1]} | {label} | {build} | {r['threads']} | {r['median_s']:.3f} | "
              f"{cpu_s} | {gmacs:.1f} | {ratio:.2f} ({how}) |")
    for size, m in sorted(macs.items()):
        print(f"\nModel MACs at {size[0]}×{size[1]}: {m} ({m / 1e9:.3f} G).", end="")
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
