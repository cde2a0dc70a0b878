#!/usr/bin/env python3
"""What a Python call costs over the Rust API: the MCU model at 320×240, one thread.

Three ways to the same descriptors, measured side by side in one run, interleaved (each round
runs all three, in a rotating order), after warm-up rounds; medians of --rounds (≥ 9):

- Rust API: the engine's own calls as a Rust program makes them (``autoscaler._native.
  _RustApi``): the model parsed, prepared (``Prepared::new``) and planned (``Plan::new``, one
  untiled band, as ``extract(threads=1)`` runs) once, scratch allocated once; timed per call:
  ``extract_planned`` into a new output vector (the output array included), called from
  Python through a bare method (about a microsecond).
- Python: ``model.extract(image, threads=1)`` on a Model made once, timed in Python around the
  whole call: argument checks, the input copy, the CLI's extraction path (which prepares and
  plans per call), the numpy output array and its Descriptors view.
- CLI: ``autoscaler -q extract IMAGE.png -o OUT.npy --model MCU --threads 1`` as a process
  (start-up, PNG decode, preparation, the .npy and its sidecar written).

The picture is examples/data/motorcycle-left.png (160×120) doubled to 320×240 (nearest).
Prints a Markdown table; the issue's target: Python within 5 % or 0.5 ms of the Rust API,
whichever is larger.

    python python/bench/overhead.py [--rounds 15] [--cli target/release/autoscaler]
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import autoscaler

ROOT = Path(__file__).resolve().parents[2]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=15, help="timed rounds (at least 9)")
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--model", default=str(ROOT / "model-weights" / "autoscaler-mcu-c32.asq"))
    parser.add_argument("--cli", default=str(ROOT / "target" / "release" / "autoscaler"))
    parser.add_argument(
        "--crop", metavar="WxH", help="time a crop of the picture instead (e.g. 32x24: the "
        "fixed cost of a call, where the engine's work is small)"
    )
    args = parser.parse_args()
    if args.rounds < 9:
        parser.error("--rounds must be at least 9")

    model = autoscaler.Model(args.model)
    small = autoscaler.read_image(ROOT / "examples" / "data" / "motorcycle-left.png")
    image = np.ascontiguousarray(small.repeat(2, axis=0).repeat(2, axis=1))
    if args.crop:
        crop_w, crop_h = map(int, args.crop.lower().split("x"))
        image = np.ascontiguousarray(image[:crop_h, :crop_w])
    height, width = image.shape[:2]

    work = Path(tempfile.mkdtemp(prefix="autoscaler-bench-"))
    png = work / "image.png"
    # The CLI reads a file: write the same pixels as a PNG (zlib only, as the tests do).
    sys.path.insert(0, str(ROOT / "python" / "tests"))
    from conftest import npy_data, write_png  # noqa: E402

    write_png(png, image)
    assert np.array_equal(autoscaler.read_image(png), image)
    cli = Path(args.cli) if Path(args.cli).is_file() else None
    out = work / "out.npy"

    api = autoscaler._native._RustApi(model._native, image)

    # Each way returns (wall seconds, CPU seconds of this thread): with one engine thread the
    # work runs on the calling thread, so its CPU time is what a busy machine disturbs least.
    def timed(call):
        def run():
            wall, cpu = time.perf_counter(), time.thread_time()
            call()
            return time.perf_counter() - wall, time.thread_time() - cpu

        return run

    def cli_call():
        wall = time.perf_counter()
        usage = resource.getrusage(resource.RUSAGE_CHILDREN)
        subprocess.run(
            [str(cli), "-q", "extract", str(png), "-o", str(out), "--model", args.model,
             "--threads", "1"],
            check=True,
        )
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = (after.ru_utime + after.ru_stime) - (usage.ru_utime + usage.ru_stime)
        return time.perf_counter() - wall, cpu

    rust_api = timed(api.run)
    python = timed(lambda: model.extract(image, threads=1))
    command = cli_call

    ways = {"Rust API": rust_api, "Python": python}
    if cli is not None:
        ways["CLI"] = command
    # The same bytes every way.
    reference = model.extract(image, threads=1)
    if cli is not None:
        command()
        assert npy_data(out) == reference.tobytes()

    names = list(ways)
    for _ in range(args.warmup):
        for name in names:
            ways[name]()
    samples = {name: [] for name in names}
    for round_ in range(args.rounds):
        order = names[round_ % len(names):] + names[: round_ % len(names)]
        for name in order:
            samples[name].append(ways[name]())
    print(
        f"MCU model ({model.name}) at {width}×{height}, 1 thread, kernel "
        f"{os.environ.get('AUTOSCALER_KERNEL') or 'detected'}; {args.rounds} interleaved "
        f"rounds after {args.warmup} warm-up; milliseconds\n"
    )
    for index, clock in enumerate(["wall", "CPU (thread; CLI: child process)"]):
        values = {name: [s[index] for s in samples[name]] for name in names}
        med = {name: statistics.median(v) for name, v in values.items()}
        rust = med["Rust API"]
        print(f"{clock} time:\n")
        print("| way | median | min | max | median − Rust API |")
        print("|---|---:|---:|---:|---:|")
        for name in names:
            v = values[name]
            delta = med[name] - rust
            rel = "—" if name == "Rust API" else f"{delta * 1e3:+.3f} ms ({delta / rust * 100:+.1f} %)"
            print(
                f"| {name} | {med[name] * 1e3:.3f} | {min(v) * 1e3:.3f} | {max(v) * 1e3:.3f} | {rel} |"
            )
        paired = statistics.median(p - r for p, r in zip(values["Python"], values["Rust API"]))
        allowed = max(0.05 * rust, 0.5e-3)
        print(
            f"\nPython − Rust API, median of the {args.rounds} paired differences: "
            f"{paired * 1e3:+.3f} ms ({paired / rust * 100:+.1f} %); target: within "
            f"{allowed * 1e3:.3f} ms (max(5 %, 0.5 ms)) -> {'met' if paired <= allowed else 'NOT met'}\n"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
