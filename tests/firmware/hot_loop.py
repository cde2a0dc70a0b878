#!/usr/bin/env python3
"""Finds the innermost multiply-accumulate loop of the engine's conv kernel in a firmware ELF.

    tests/firmware/hot_loop.py DISASSEMBLY.txt

Input: `llvm-objdump -d --no-show-raw-insn` output. Looks at the functions of the module
`autoscaler::conv` (the kernels are inlined into whichever of them the compiler keeps), takes
their innermost loops (backward branches whose body holds
no other loop) and prints each distinct one that multiply-accumulates, most MACs first, one line each:
instructions in its body, MACs (SMLAD/SMLADX/SMUAD count 2, SMLAxy 1; MLA counts 1 in a loop
with dual MACs, the depthwise loops' third tap row, and is index arithmetic elsewhere, as is
MUL), instructions per MAC, and its multiply/load/store opcodes (LDM/STM included). Used by run.sh for RESULTS.md.
"""
import re
import sys

INSN = re.compile(r"^\s*([0-9a-f]+):\s+(\S+)\s*(.*)$")
TARGET = re.compile(r"0x([0-9a-f]+) <")
DUAL_OPS = ("smlad", "smladx", "smuad", "smuadx")
MAC_OPS = DUAL_OPS + ("smlabb", "smlabt", "smlatb", "smlatt")
BRANCH = re.compile(r"^b(eq|ne|lo|hs|lt|ge|gt|le|hi|ls|mi|pl|cc|cs)?(\.w)?$")


def main(path):
    body, inside = [], False
    with open(path) as f:
        for line in f:
            if re.match(r"^[0-9a-f]+ <", line):
                inside = "10autoscaler4conv" in line
                continue
            m = INSN.match(line)
            if inside and m:
                body.append((int(m.group(1), 16), m.group(2).removesuffix(".w"), m.group(3)))
    index = {a: i for i, (a, _, _) in enumerate(body)}
    loops = []
    for i, (a, op, args) in enumerate(body):
        t = TARGET.search(args)
        if BRANCH.match(op) and t and int(t.group(1), 16) < a:
            start = index.get(int(t.group(1), 16))
            if start is not None:
                loops.append((start, i))
    innermost = [
        (s, e) for s, e in loops if not any(s <= s2 and e2 <= e and (s2, e2) != (s, e) for s2, e2 in loops)
    ]
    found = []
    for start, end in innermost:
        ops = [o for _, o, _ in body[start : end + 1]]
        macs = sum(2 if o in DUAL_OPS else 1 for o in ops if o in MAC_OPS)
        if any(o in DUAL_OPS for o in ops):
            macs += sum(1 for o in ops if o == "mla")
        if macs:
            found.append((ops, macs))
    if not found:
        print("no multiply-accumulate loop found in autoscaler::conv")
        return
    # One line per distinct loop shape, most MACs first.
    shapes = {}
    for ops, macs in found:
        line = describe(ops, macs)
        shapes[line] = (shapes.get(line, (0, macs))[0] + 1, macs)
    for line, (copies, _) in sorted(shapes.items(), key=lambda kv: -kv[1][1]):
        print(line + (f" (×{copies} copies)" if copies > 1 else ""))


def describe(ops, macs):
    counts = {}
    for o in ops:
        if re.match(r"^(sml|smu|mla|mul|ldr|ldm|str|stm)", o):
            counts[o] = counts.get(o, 0) + 1
    summary = ", ".join(f"{o} ×{n}" for o, n in sorted(counts.items()))
    return f"{len(ops)} instructions for {macs} MACs ({len(ops) / macs:.2f} per MAC): {summary}"


if __name__ == "__main__":
    main(sys.argv[1])
