"""Counts of a qemu-aarch64 log (bench/aarch64-counts.sh) and their report.

`count`: reads a `-singlestep -d in_asm,exec,nochain` log on stdin (one guest instruction per
block: an `IN:` block gives an address's disassembly once, a `Trace` line is one execution of it)
and prints JSON: executed instructions per symbol and per class.

`report LABEL CPU N BASE FULL`: the per-glimpse difference of two counts (FULL ran N glimpses,
BASE none), its symbols above 1 %, its classes, and a throughput bound for an Arm Cortex-A72 at
1.8 GHz from the core's published issue widths (Arm, "Cortex-A72 Software Optimization Guide",
section 3: decode 3 instructions a cycle; two FP/ASIMD pipes F0 and F1; one load pipe L and one
store pipe S; one branch pipe B). The bound is the largest of instructions / 3 and each class
over its pipes: no stall, no dependency, no cache miss is modelled, so a real core takes longer.
It is a PREDICTION, not a measurement: there is no board here.
"""

import collections
import json
import re
import subprocess
import sys

# Instruction classes by mnemonic (and, for moves and loads, by whether a SIMD register is used).
SIMD_REG = re.compile(r"\b(v\d+\.|q\d+\b|d\d+\b|s\d+\b|h\d+\b|b\d+\b)")


def classify(mnemonic, operands):
    m = mnemonic.lower()
    if m.startswith(("ld", "prfm")):
        return "load"
    if m.startswith("st"):
        return "store"
    if m in ("b", "bl", "blr", "br", "ret", "cbz", "cbnz", "tbz", "tbnz") or m.startswith("b."):
        return "branch"
    if m.startswith("f") or SIMD_REG.search(operands) or m in ("sdot", "udot", "dup", "ins", "umov", "smov"):
        return "fp/simd"
    return "integer"


# Cortex-A72 pipes per class (instructions a cycle each class can issue).
PIPES = {"fp/simd": 2, "load": 1, "store": 1, "branch": 1, "integer": 2}
DECODE = 3
GHZ = 1.8


def count():
    disasm = {}
    executed = collections.Counter()
    symbol_of = {}
    current = "?"
    line_re = re.compile(r"^0x([0-9a-f]+):\s+[0-9a-f]+\s+(\S+)\s*(.*)$")
    for line in sys.stdin:
        if line.startswith("IN: "):
            current = line[4:].strip() or "?"
        elif line.startswith("0x"):
            m = line_re.match(line)
            if m:
                pc = int(m.group(1), 16)
                disasm[pc] = classify(m.group(2), m.group(3))
                symbol_of[pc] = current
        elif line.startswith("Trace "):
            inside = line.split("[", 1)[1].split("]", 1)[0]
            executed[int(inside.split("/")[1], 16)] += 1
    symbols = collections.Counter()
    classes = collections.Counter()
    for pc, n in executed.items():
        symbols[symbol_of.get(pc, "?")] += n
        classes[disasm.get(pc, "integer")] += n
    json.dump({"symbols": symbols, "classes": classes}, sys.stdout)


def report(label, cpu, n, base, full):
    n = int(n)
    base, full = json.loads(base), json.loads(full)

    def per(key):
        a, b = full[key], base[key]
        return {k: (a.get(k, 0) - b.get(k, 0)) / n for k in set(a) | set(b)}

    symbols, classes = per("symbols"), per("classes")
    total = sum(symbols.values())
    names = sorted((s for s in symbols if symbols[s] > 0.01 * total), key=lambda s: -symbols[s])
    demangled = subprocess.run(["c++filt"], input="\n".join(names), capture_output=True, text=True).stdout.split("\n")
    print(f"{label} (-cpu {cpu}): {total / 1e6:.3f} M instructions per glimpse")
    for s, d in zip(names, demangled):
        print(f"  {symbols[s] / 1e6:8.3f} M  {100 * symbols[s] / total:5.1f} %  {d[:110]}")
    shown = ", ".join(f"{c} {classes.get(c, 0) / 1e6:.3f} M" for c in PIPES)
    print(f"  classes: {shown}")
    bounds = {"decode": total / DECODE} | {c: classes.get(c, 0) / p for c, p in PIPES.items()}
    limit = max(bounds, key=bounds.get)
    cycles = bounds[limit]
    print(f"  PREDICTION, Cortex-A72 at {GHZ} GHz, throughput bound (no stalls): {cycles / 1e6:.3f} M cycles, "
          f"{cycles / (GHZ * 1e3):.0f} us a glimpse at the least, bound by {limit}")


if __name__ == "__main__":
    if sys.argv[1] == "count":
        count()
    else:
        report(*sys.argv[2:])
