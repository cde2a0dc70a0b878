#!/usr/bin/env python3
"""Coarse-to-fine against exhaustive whole-image search (issue 41), scored by the CLI itself:
``autoscaler match A B --whole-image --search S -o m.json`` then
``autoscaler eval --matches m.json --homography h.txt --json``; prints markdown tables.

    /root/venv-train/bin/python tools/scripts/whole_image_eval.py [--small N] [--large N]
        [--large-skip K] [--large-step STEP] [--end-to-end] [--bin target/release/autoscaler]
        [--work DIR]

- small: the first N (default 48) pairs of the held-out real-photo validation set
  (``tools/train/realpairs.py``'s ``validation_pairs(48)``, 320×240, viewpoint, zoom and
  degradation groups from ``val`` photos only, exact homographies), default grid step 8.
- large: the first N (default 2) held-out ``val`` photos of ``tools/train/corpus/manifest.tsv``
  that are at least 12 MP natively (none is upscaled), at their own size, as a planar pair
  whose camera orbits the plane by 40° (``tools/examples/warp_pair.rs``, exact homography).
  Descriptors are extracted once per picture (``extract``) and both searches match the same
  ``.npy`` maps, at ``--large-step`` (default 64: exhaustive search is quadratic); coarse to fine
  also at the default step 8, and end to end from the pictures with ``--end-to-end``.

Wall and CPU time and peak resident memory of each ``match`` come from ``os.wait4``. Needs the
corpus (``python tools/train/corpus.py fetch``) and a release build of the CLI and of the
``warp_pair`` example. Writes only under ``--work`` (default: a temporary directory).
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tools" / "train"))


def run(cmd):
    """Runs `cmd`; returns (wall s, CPU s, peak RSS bytes). Fails loudly on a non-zero exit."""
    started = time.monotonic()
    proc = subprocess.Popen([str(c) for c in cmd], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    stderr = proc.stderr.read()
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(map(str, cmd))}: exit {proc.returncode}: {stderr.decode().strip()}")
    return time.monotonic() - started, usage.ru_utime + usage.ru_stime, usage.ru_maxrss * 1024


def score(binary, matches, h):
    out = subprocess.run([binary, "eval", "--matches", matches, "--homography", h, "--json"],
                         check=True, capture_output=True, text=True).stdout
    report = json.loads(out)
    return report["mma"][2] * 100, report["matches"]


def write_pair(directory, image1, image2, h):
    from PIL import Image

    directory.mkdir(parents=True, exist_ok=True)
    Image.fromarray(image1).save(directory / "a.png")
    Image.fromarray(image2).save(directory / "b.png")
    (directory / "h.txt").write_text("\n".join(" ".join(repr(float(v)) for v in row) for row in h) + "\n")


def small(args, work):
    import realpairs

    pairs = realpairs.validation_pairs(48)[: args.small]
    rows = {s: [] for s in ("coarse-to-fine", "exhaustive")}
    for i, p in enumerate(pairs):
        d = work / f"small{i}"
        write_pair(d, p["image1"], p["image2"], p["h"])
        for search in rows:
            m = d / f"{search}.json"
            wall, cpu, rss = run([args.bin, "-q", "match", d / "a.png", d / "b.png", "--whole-image",
                                  "--search", search, "--threads", "2", "-o", m])
            mma, n = score(args.bin, m, d / "h.txt")
            rows[search].append((mma, n, wall, cpu, rss))
    print(f"\n320×240, {len(pairs)} held-out real-photo pairs (realpairs.validation_pairs), step 8, 2 threads:\n")
    print("| search | mean MMA@3 | pairs within 1 point of exhaustive | matches per pair | wall s per pair | CPU s per pair | peak RSS |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for search, r in rows.items():
        close = sum(1 for a, b in zip(r, rows["exhaustive"]) if a[0] >= b[0] - 1)
        print(f"| {search} | {sum(x[0] for x in r) / len(r):.2f} % | {close} of {len(r)} | "
              f"{sum(x[1] for x in r) / len(r):.0f} | {sum(x[2] for x in r) / len(r):.2f} | "
              f"{sum(x[3] for x in r) / len(r):.2f} | {max(x[4] for x in r) / 2**20:.0f} MiB |")


def large_photos(n, skip):
    """The first `n` held-out photos of at least 12 MP, with their files in the corpus cache,
    after the first `skip` of them."""
    import corpus

    found = []
    for p in corpus.photos("val"):
        if p.width * p.height < 12_000_000:
            continue
        root = corpus.source_root(p)
        if root is not None and (root / p.path).exists():
            found.append(p)
        if len(found) == skip + n:
            break
    return found[skip:]


def large(args, work):
    import corpus

    warp = ROOT / "target" / "release" / "examples" / "warp_pair"
    print(f"\n≥ 12 MP pairs (held-out photos at their own size, 40° orbit), 2 threads:\n")
    print("| photo | size | search | step | points | mutual matches | MMA@3 | wall s | CPU s | peak RSS |")
    print("|---|---|---|---:|---:|---:|---:|---:|---:|---:|")
    for p in large_photos(args.large, args.large_skip):
        d = work / p.name.replace(":", "_")
        d.mkdir(parents=True, exist_ok=True)
        size = f"{p.width}×{p.height}"
        subprocess.run([warp, corpus.source_root(p) / p.path, d, "40", str(p.width), str(p.height)],
                       check=True, capture_output=True)
        for picture in ("a", "b"):
            if not (d / f"{picture}.npy").exists():
                run([args.bin, "-q", "extract", d / f"{picture}.png", "-o", d / f"{picture}.npy"])
        runs = [("exhaustive", args.large_step), ("coarse-to-fine", args.large_step), ("coarse-to-fine", 8)]
        for search, step in runs:
            m = d / f"{search}-{step}.json"
            wall, cpu, rss = run([args.bin, "-q", "match", d / "a.npy", d / "b.npy", "--whole-image",
                                  "--search", search, "--step", str(step), "--threads", "2", "-o", m])
            mma, n = score(args.bin, m, d / "h.txt")
            points = json.loads(m.read_text())["stages"][0]["remaining"]
            print(f"| {p.name.split(':')[-1]} | {size} | {search} | {step} | {points} | {n} | {mma:.2f} % | "
                  f"{wall:.1f} | {cpu:.1f} | {rss / 2**30:.2f} GiB |", flush=True)
        if args.end_to_end:
            m = d / "end-to-end.json"
            wall, cpu, rss = run([args.bin, "-q", "match", d / "a.png", d / "b.png", "--whole-image", "-o", m])
            mma, n = score(args.bin, m, d / "h.txt")
            print(f"| {p.name.split(':')[-1]} | {size} | coarse-to-fine from the pictures | 8 | | {n} | "
                  f"{mma:.2f} % | {wall:.1f} | {cpu:.1f} | {rss / 2**30:.2f} GiB |", flush=True)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--small", type=int, default=48)
    parser.add_argument("--large", type=int, default=2)
    parser.add_argument("--large-skip", type=int, default=0, help="skip the first N large photos")
    parser.add_argument("--large-step", type=int, default=64)
    parser.add_argument("--end-to-end", action="store_true")
    parser.add_argument("--bin", type=Path, default=ROOT / "target" / "release" / "autoscaler")
    parser.add_argument("--work", type=Path)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        work = args.work or Path(tmp)
        print(f"{os.cpu_count()} cores; {os.getloadavg()[0]:.1f} load average at the start")
        if args.small:
            small(args, work)
        if args.large:
            large(args, work)


if __name__ == "__main__":
    main()
