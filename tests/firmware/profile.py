#!/usr/bin/env python3
"""Exact per-function instruction profile of a firmware image under qemu.

Usage: tests/firmware/profile.py ELF [--machine mps2-an500 --cpu cortex-m7] [--top 40] [--plugin SO]

Build the image first with tests/firmware/run.sh (it leaves the ELFs under tests/firmware/target/).
qemu logs every translated block (`-d in_asm`) and every block it executes (`-d exec,nochain`, so
chained blocks are logged too) into a FIFO; this script counts executions per block, expands each
block to its instructions, and attributes every instruction to source through llvm-addr2line's
inline chain (the image is built with debug info). The count is exact, not sampled: the total is
the same figure run.sh's timer measures, plus start-up and the timer reads themselves.

With --plugin SO (count_plugin.c, built by `cc -O2 -shared -fPIC`; profile.sh and models.sh do)
qemu counts each block's executions itself and writes them at exit: the same counts, with no
block log to parse (seconds, where the log takes about a minute per 200 M instructions).

Tables printed (markdown), each with the share of all instructions executed: by pipeline stage
(the first of STAGES whose pattern a frame of the instruction's inline chain contains), by the
outermost op or kernel frame, by innermost function, and the hottest source lines.
"""
import argparse
import collections
import os
import re
import subprocess
import sys
import tempfile
import threading

TRACE = re.compile(r"^Trace \d+: 0x[0-9a-f]+ \[[0-9a-f]+/([0-9a-f]+)/")
INSN = re.compile(r"^0x([0-9a-f]+):\s")


# (stage, patterns): the first stage with a pattern in any frame of an instruction's inline chain
# owns it. Order matters: the output stage is inlined into kernels, so it comes first.
STAGES = [
    ("harness (stack paint, calibration, timer)", ["autoscaler_firmware::"]),
    ("conv: dense inner loop (`dot2x2`, `channel_pair`)", ["conv::pairs::dot2x2", "conv::pairs::channel_pair"]),
    ("conv: output stage (requantize, residual, clamp)", ["Strided", "store_strided", "store_block", "Blocks", "Out::stages", "residual_table", "store_to"]),
    ("conv: depthwise taps", ["conv::depthwise"]),
    ("conv: filter widening (`pack_pair`, int8 filters from the blob)", ["conv::pairs::pack_pair"]),
    ("conv: im2col columns, per-block set-up", ["conv::pairs::"]),
    ("conv: patch gather (C_in not a multiple of 4)", ["conv::gather"]),
    ("conv: ReLU of the input, other", ["conv::"]),
    ("up-sampling op", ["ops::upsample_region", "ops::blend"]),
    ("concat op (requantize to the output's scale)", ["ops::concat_region"]),
    ("map row copies (a residual conv's input, kept features)", ["extract::copy_region", "copy_bytes"]),
    ("pyramid levels", ["pyramid::pyramid_region"]),
    ("attention softmax", ["attention::"]),
    ("fusion (up-sample each scale, weigh, sum)", ["fuse::"]),
    ("vertical blend of source rows (up-sampling op and fusion)", ["numerics::blend_rows", "numerics::resample::blend_rows"]),
    # NUMERICS §12's norm correction ("norm-exact" blobs): under "run loop, other" until the
    # shipped MCU model turned it on, 16 M instructions at 160×120 hid there. Before the
    # normalisation, whose pattern the inlined chain of both contains.
    ("descriptor norm correction (§12 `norm-exact`)", ["norm_rounding::", "correct_descriptor_norm"]),
    ("descriptor normalisation", ["normalize_descriptor"]),
    ("sink (the example's digest)", ["digest::"]),
    ("parse, prepare (once per model)", ["Model::parse", "format::", "prepare"]),
    ("plan and strip geometry", ["plan::"]),
    ("run loop, other", ["autoscaler::"]),
]


# The stages of the ops that run no multiply-accumulates (per-pixel work): their sum is the
# "non-MAC ops" column of tests/firmware/MODELS.md (models.sh reads the line main prints).
NON_MAC_STAGES = [
    "up-sampling op",
    "concat op (requantize to the output's scale)",
    "map row copies (a residual conv's input, kept features)",
    "pyramid levels",
    "attention softmax",
    "fusion (up-sample each scale, weigh, sum)",
    "vertical blend of source rows (up-sampling op and fusion)",
    "descriptor normalisation",
    "descriptor norm correction (§12 `norm-exact`)",
]


def stage(chain):
    names = [short(f) for f, _ in chain]
    for title, patterns in STAGES:
        if any(p in n for n in names for p in patterns):
            return title
    return "other (compiler builtins: memset, memcpy)"


def run_qemu(elf, machine, cpu):
    tmp = tempfile.mkdtemp(prefix="fw-profile-")
    fifo = os.path.join(tmp, "log")
    os.mkfifo(fifo)
    cmd = ["qemu-system-arm", "-machine", machine, "-cpu", cpu, "-nographic", "-monitor", "none",
           "-serial", "none", "-semihosting-config", "enable=on,target=native", "-icount", "shift=0",
           "-kernel", elf, "-d", "in_asm,exec,nochain", "-D", fifo]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    out = []
    reader = threading.Thread(target=lambda: out.append(proc.stdout.read()))
    reader.start()
    blocks = {}           # block start -> instruction addresses (latest translation)
    runs = collections.Counter()
    with open(fifo, "r", errors="replace") as log:
        current = None
        for line in log:
            if line.startswith("Trace"):
                m = TRACE.match(line)
                if m:
                    runs[int(m.group(1), 16)] += 1
                current = None
            elif line.startswith("IN:"):
                current = []
            elif current is not None:
                m = INSN.match(line)
                if m:
                    current.append(int(m.group(1), 16))
                    if len(current) == 1:
                        blocks[current[0]] = current
                elif not line.strip():
                    current = None
    proc.wait()
    reader.join()
    os.unlink(fifo)
    os.rmdir(tmp)
    return blocks, runs, out[0].decode(errors="replace")


def run_qemu_plugin(elf, machine, cpu, plugin):
    """run_qemu's counts through count_plugin.c (a block counter inside qemu) instead of the
    block log: per-instruction counts directly, at about the speed of a plain run."""
    tmp = tempfile.mkdtemp(prefix="fw-profile-")
    counts = os.path.join(tmp, "counts")
    cmd = ["qemu-system-arm", "-machine", machine, "-cpu", cpu, "-nographic", "-monitor", "none",
           "-serial", "none", "-semihosting-config", "enable=on,target=native", "-icount", "shift=0",
           "-kernel", elf, "-plugin", f"{os.path.abspath(plugin)},out={counts}"]
    proc = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    per_insn = collections.Counter()
    with open(counts) as f:
        for line in f:
            a, n = line.split()
            per_insn[int(a, 16)] += int(n)
    os.unlink(counts)
    os.rmdir(tmp)
    if proc.returncode != 0:
        sys.exit(f"profile: qemu exited with {proc.returncode}:\n{proc.stdout.decode(errors='replace')}")
    return per_insn, proc.stdout.decode(errors="replace")


def symbolise(elf, addrs):
    """address -> inline chain [(function, file:line)], innermost first."""
    tool = "llvm-addr2line-22"
    text = "\n".join(f"0x{a:x}" for a in addrs) + "\n"
    res = subprocess.run([tool, "-e", elf, "-f", "-i", "-C", "--output-style=GNU", "--addresses"],
                         input=text, capture_output=True, text=True, check=True)
    chains, cur = {}, None
    lines = res.stdout.splitlines()
    i = 0
    while i < len(lines):
        ln = lines[i]
        if ln.startswith("0x") and ":" not in ln:
            cur = int(ln, 16)
            chains[cur] = []
            i += 1
            continue
        func = ln
        loc = lines[i + 1] if i + 1 < len(lines) else "??"
        chains[cur].append((func, loc))
        i += 2
    return chains


def short(func):
    func = re.sub(r"::h[0-9a-f]{16}$", "", func)
    for a, b in (("$LT$", "<"), ("$GT$", ">"), ("$u20$", " "), ("$u7b$", "{"), ("$u7d$", "}"),
                 ("$C$", ","), ("$RF$", "&"), ("..", "::")):
        func = func.replace(a, b)
    func = re.sub(r"^_<", "<", func)
    # v0 mangling (Debian's rustc) writes an inherent method as `<path::Type>::method`, where
    # legacy mangling writes `path::Type::method`: the same name for the stage patterns. (A trait
    # impl, `<T as Trait>::method`, stays qualified.)
    m = re.match(r"^<([^<>]*(?:<[^<>]*>[^<>]*)*)>::(.*)$", func)
    if m and " as " not in m.group(1):
        func = m.group(1) + "::" + m.group(2)
    func = re.sub(r"<[^<>]*(<[^<>]*>[^<>]*)*>", "<>", func)
    return func


def loc_short(loc):
    loc = re.sub(r" \(discriminator \d+\)", "", loc)
    m = re.search(r"(src/.*)$", loc)
    return m.group(1) if m else os.path.basename(loc)


def owner(chain):
    """The op or kernel an instruction is paid for by: the outermost autoscaler frame below Run."""
    names = [short(f) for f, _ in chain]
    for want in ("autoscaler::conv::", "autoscaler::ops::", "autoscaler::attention::",
                 "autoscaler::fuse::", "autoscaler::pyramid::", "autoscaler::image::",
                 "autoscaler::numerics::"):
        hits = [n for n in names if n.startswith(want)]
        if hits:
            return hits[-1]
    auto = [n for n in names if n.startswith("autoscaler::")]
    return auto[0] if auto else (names[0] if names else "??")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("elf")
    ap.add_argument("--machine", default="mps2-an500")
    ap.add_argument("--cpu", default="cortex-m7")
    ap.add_argument("--top", type=int, default=40)
    ap.add_argument("--lines", type=int, default=25, help="hottest source lines to print")
    ap.add_argument("--firmware-output", action="store_true", help="print the firmware's own lines")
    ap.add_argument("--dump", help="write every executed address, its count and inline chain (JSON)")
    ap.add_argument("--plugin", help="count with this build of count_plugin.c, not the block log")
    args = ap.parse_args()
    if args.plugin:
        per_insn, out = run_qemu_plugin(args.elf, args.machine, args.cpu, args.plugin)
    else:
        blocks, runs, out = run_qemu(args.elf, args.machine, args.cpu)
        per_insn = collections.Counter()
        for start, n in runs.items():
            for a in blocks.get(start, (start,)):
                per_insn[a] += n
    total = sum(per_insn.values())
    chains = symbolise(args.elf, sorted(per_insn))
    if args.dump:
        import json
        with open(args.dump, "w") as f:
            json.dump([[a, n, chains.get(a)] for a, n in per_insn.items()], f)
    inner, by_owner, by_line = collections.Counter(), collections.Counter(), collections.Counter()
    by_stage = collections.Counter()
    for a, n in per_insn.items():
        chain = chains.get(a) or [("??", "??")]
        by_stage[stage(chain)] += n
        inner[short(chain[0][0])] += n
        by_owner[owner(chain)] += n
        by_line[(loc_short(chain[0][1]), short(chain[0][0]))] += n
    if args.firmware_output:
        print(out.strip())
    print(f"{total} instructions executed in all (exact; start-up and timer reads included)\n")
    print("| pipeline stage | instructions | share |\n|---|---:|---:|")
    for name, n in by_stage.most_common():
        print(f"| {name} | {n} | {100 * n / total:.1f} % |")
    print()
    non_mac = sum(by_stage[title] for title in NON_MAC_STAGES)
    print(f"Ops without MACs ({', '.join(t.split(' (')[0] for t in NON_MAC_STAGES)}): "
          f"{non_mac} instructions\n")
    for title, table in (("by op or kernel (outermost autoscaler frame that names one)", by_owner),
                         ("by innermost function", inner)):
        if not args.top:
            continue
        print(f"| {title} | instructions | share |\n|---|---:|---:|")
        for name, n in table.most_common(args.top):
            print(f"| `{name}` | {n} | {100 * n / total:.1f} % |")
        print()
    if args.lines:
        print(f"| hottest source lines | function | instructions | share |\n|---|---|---:|---:|")
    for (loc, func), n in by_line.most_common(args.lines):
        print(f"| {loc} | `{func}` | {n} | {100 * n / total:.1f} % |")


if __name__ == "__main__":
    sys.exit(main())
