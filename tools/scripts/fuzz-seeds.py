#!/usr/bin/env python3
"""Writes the committed seed corpora of the fuzz targets (fuzz/corpus/TARGET/): small valid
inputs of every kind each target reads, so that fuzzing starts inside the formats. Standard
library only; the blobs come from `convert-weights` (the committed random-init float models of
tests/data/random), the descriptor .npy and matches files from the `autoscaler` CLI.

    python3 tools/scripts/fuzz-seeds.py [BIN_DIR]   # BIN_DIR default target/release
"""
import json
import os
import shutil
import struct
import subprocess
import sys
import tempfile
import zlib

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))
BIN = os.path.abspath(sys.argv[1] if len(sys.argv) > 1 else os.path.join(ROOT, "target", "release"))
CORPUS = os.path.join(ROOT, "fuzz", "corpus")
RANDOM = os.path.join(ROOT, "tests", "data", "random")


def seal(blob):
    """The blob with its CRC-32 trailer recomputed (FORMAT.md §2)."""
    return blob[:-4] + struct.pack("<I", zlib.crc32(blob[:-4]) & 0xFFFFFFFF)


def png(width, height, color_type, rows):
    """A 16-bit PNG (color type 0 gray or 2 RGB) of big-endian sample rows."""
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)
    raw = b"".join(b"\0" + b"".join(struct.pack(">H", v) for v in row) for row in rows)
    ihdr = struct.pack(">IIBBBBB", width, height, 16, color_type, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b"")


def write(target, name, data):
    os.makedirs(os.path.join(CORPUS, target), exist_ok=True)
    with open(os.path.join(CORPUS, target, name), "wb") as f:
        f.write(data)


def tiny_png(path, width, height, shift):
    """An 8-bit RGB PNG of a deterministic pattern, shifted by `shift` columns."""
    rows = []
    for y in range(height):
        row = bytearray(b"\0")
        for x in range(width):
            v = ((x + shift) * 37 + y * 91) % 251
            row += bytes([v, (v * 3) % 256, (255 - v)])
        rows.append(bytes(row))
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    with open(path, "wb") as f:
        f.write(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"".join(rows))) + chunk(b"IEND", b""))


def main():
    # Regenerated seeds replace the old; the inputs of past findings (regression-*) stay.
    for target in ("model_parse", "blob_roundtrip", "model_extract", "capi", "flow_files", "npy", "text_files", "float_model"):
        folder = os.path.join(CORPUS, target)
        for name in os.listdir(folder) if os.path.isdir(folder) else []:
            if not name.startswith("regression-"):
                os.remove(os.path.join(folder, name))
    tmp = tempfile.mkdtemp()
    blobs = {}
    for name in sorted(f[:-5] for f in os.listdir(RANDOM) if f.endswith(".json")):
        for as_trained in (False, True):
            if as_trained and name != "random-graph-c8":
                continue
            out = os.path.join(tmp, name + ("-as-trained" if as_trained else "") + ".asq")
            subprocess.run([os.path.join(BIN, "convert-weights"), "--weights", os.path.join(RANDOM, name + ".safetensors"),
                            "--config", os.path.join(RANDOM, name + ".json"), "--calibration",
                            os.path.join(ROOT, "tests", "data", "calibration"), "--output", out]
                           + (["--as-trained"] if as_trained else []), check=True, stdout=subprocess.DEVNULL)
            with open(out, "rb") as f:
                blobs[os.path.basename(out)[:-4]] = f.read()
    # The header flags of the v3 models (NUMERICS.md §12 norm correction, §13 input
    # normalisation), which no random test model sets: byte 21, resealed.
    flagged = bytearray(blobs["random-graph-c8"])
    flagged[21] |= 0b111
    blobs["random-graph-c8-flags"] = seal(bytes(flagged))

    graph_models = ("random-graph-c8", "random-graph-c8-as-trained", "random-graph-c8-flags")
    schedules = [bytes([0, 7, 5, 0]), bytes([1, 16, 2, 1]), bytes([2, 0, 3, 2])]
    for name, blob in blobs.items():
        write("model_parse", name, blob)
        write("blob_roundtrip", name, blob)
        for i, s in enumerate(schedules if name in graph_models else schedules[:1]):
            write("model_extract", f"{name}-{i}", s + bytes([9 + i, 6 + 2 * i, i, 3 + i]) + blob)
        write("capi", name, bytes([1, 2, 16, 4, 0, 0, 3, 3, 11, 7, 1, 4]) + blob)

    # Flow and disparity files: .flo, KITTI flow PNG, KITTI disparity PNG, PFM (1 and 3 channels).
    w, h = 3, 2
    flo = struct.pack("<fii", 202021.25, w, h) + b"".join(struct.pack("<ff", 0.5 * x - y, 1e10 if x == 2 else 0.25 * y) for y in range(h) for x in range(w))
    write("flow_files", "flo", b"\0" + flo)
    kitti = png(w, h, 2, [[v for x in range(w) for v in (32768 + 64 * x, 32768 - 64 * y, int(x != 1))] for y in range(h)])
    write("flow_files", "kitti-flow.png", b"\1" + kitti)
    disparity = png(w, h, 0, [[256 * (x + y) for x in range(w)] for y in range(h)])
    write("flow_files", "kitti-disparity.png", b"\2" + disparity)
    pfm1 = b"Pf\n3 2\n-1.0\n" + b"".join(struct.pack("<f", v) for v in (1.5, float("inf"), 3.0, 0.0, 2.25, 7.0))
    pfm3 = b"PF\n1 2\n1.0\n" + b"".join(struct.pack(">f", v) for v in (1.0, 2.0, 3.0, 4.0, 5.0, 6.0))
    write("flow_files", "disparity.pfm", b"\3" + pfm1)
    write("flow_files", "flow.pfm", b"\3" + pfm3)

    # Descriptor .npy (int8 and float32) and matches files, written by the CLI on tiny images.
    a, b = os.path.join(tmp, "a.png"), os.path.join(tmp, "b.png")
    tiny_png(a, 24, 16, 0)
    tiny_png(b, 24, 16, 2)
    model = os.path.join(tmp, "random-graph-c8.asq")
    cli = os.path.join(BIN, "autoscaler")
    for kind in ("npy", "csv", "json"):
        out = os.path.join(tmp, "out." + kind)
        if kind == "npy":
            subprocess.run([cli, "-q", "extract", a, "--model", model, "-o", out], check=True)
            small = os.path.join(tmp, "small.png")
            tiny_png(small, 5, 3, 1)
            subprocess.run([cli, "-q", "extract", small, "--model", model, "-o", out], check=True)
            with open(out, "rb") as f:
                write("npy", "int8.npy", f.read())
        else:
            subprocess.run([cli, "-q", "match", a, b, "--model", model, "-o", out], check=True)
            with open(out, "rb") as f:
                write("text_files", "matches." + kind, (b"\1" if kind == "csv" else b"\2") + f.read())
    write("npy", "float32.npy", b"\x93NUMPY\x01\x00v\x00" + b"{'descr': '<f4', 'fortran_order': False, 'shape': (1, 2, 2), }".ljust(117) + b"\n"
          + struct.pack("<4f", 0.5, -0.25, 1.0, 0.0))
    write("text_files", "points.txt", b"\0# x y\n0 1\n2,3\n\n4 0\n")
    write("text_files", "homography.txt", b"\3" + b"1.02 0.01 -3.5\n-0.02 0.98 2.25\n1e-5 -2e-5 1\n")

    # Float models: a config against the committed weights, weights against the committed config.
    with open(os.path.join(RANDOM, "random-graph-c8.json"), "rb") as f:
        config = f.read()
    write("float_model", "config.json", b"\0" + json.dumps(json.loads(config), separators=(",", ":")).encode())
    with open(os.path.join(RANDOM, "random-graph-c8.safetensors"), "rb") as f:
        write("float_model", "weights.safetensors", b"\1" + f.read())
    shutil.rmtree(tmp)
    for target in sorted(os.listdir(CORPUS)):
        files = os.listdir(os.path.join(CORPUS, target))
        size = sum(os.path.getsize(os.path.join(CORPUS, target, f)) for f in files)
        print(f"{target}: {len(files)} seeds, {size} bytes")


if __name__ == "__main__":
    main()
