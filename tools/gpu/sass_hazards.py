"""Check a Hopper cubin's SASS for registers touched under an in-flight warp-group product.

    python3 tools/gpu/sass_hazards.py kernel.cubin | kernel.sass [...]

A ``.cubin`` is disassembled with ``nvdisasm -c`` (``$NVDISASM``, else the one beside Triton's
ptxas, else the one on ``PATH``); anything else is read as that listing. E.g. the fused kernel,
offline: ``tools/gpu/fused_aot.py dpm_k50 50 --out D`` writes ``D/kernel.cubin``.

An ``HGMMA`` runs asynchronously until a ``WARPGROUP.DEPBAR.LE gsb0, 0x0``: until then no other
instruction may write its A operand registers (when A comes from registers) nor read or write its
accumulator registers, and no later HGMMA may take that accumulator as its A operand. ptxas is meant to guarantee this (it injects waits, "C7517"); known ptxas
defects broke it (triton-lang/triton#9433, fixed in ptxas 13.3). This scans the listing in
program order (a window spanning a branch or label is flagged, since the scan cannot follow
control flow) and prints every violation with its address. Exit status 1 if any.

Register counts per thread: HGMMA.64xNx16.F32 accumulates N/2 registers, its register A operand
is 4; ``.64`` / ``.WIDE`` / ``CS2R`` destinations are 2 registers, ``.128`` 4, ``LDSM...4`` 4,
``HMMA...F32`` 4.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys

INSTR = re.compile(r"/\*([0-9a-f]{4,})\*/\s+(.*?)\s*;")
REG = re.compile(r"(?<![A-Z])R(\d+)\b")
NO_DEST = ("ST", "STS", "STG", "STL", "STSM", "RED", "BAR", "BRA", "BSSY", "BSYNC", "EXIT", "NOP", "WARPSYNC",
           "MEMBAR", "FENCE", "WARPGROUP", "ISETP", "FSETP", "DSETP", "HSETP2", "PLOP3", "BREAK", "CALL", "RET",
           "DEPBAR", "ERRBAR", "CCTL", "UMOV", "UIADD3", "ULDC", "USHF", "ULEA", "USGXT", "ULOP3", "UISETP", "R2UR",
           "VOTEU", "YIELD", "SYNCS", "UTMALDG", "UBLKCP")


def width(op: str) -> int:
    """How many consecutive registers the destination of ``op`` (mnemonic with modifiers) spans."""
    mods = op.split(".")
    if mods[0] == "HMMA":
        return 4 if op.endswith("F32") else 2
    if mods[0] == "LDSM":
        return {"4": 4, "2": 2}.get(mods[-1], 1)   # LDSM.16.MT88.4: four 8x8 matrices
    if "128" in mods:
        return 4
    if "64" in mods or "WIDE" in mods or mods[0] == "CS2R":
        return 2
    return 1


def parse(text: str):
    """[(address, mnemonic, operand strings, is a label or branch)] in listing order."""
    out = []
    for line in text.splitlines():
        if re.match(r"^\.L_|^\s*\.L_", line):
            out.append((None, "LABEL", [], True))
            continue
        m = INSTR.search(line)
        if not m:
            continue
        body = re.sub(r"^@!?U?P[T0-9]+\s+", "", m.group(2).strip())
        op, _, rest = body.partition(" ")
        ops = [o.strip() for o in rest.split(",")] if rest.strip() else []
        out.append((m.group(1), op, ops, op.startswith("BRA") or op.startswith("BSSY")))
    return out


def regs_of(operand: str, n: int = 1) -> set[int]:
    m = REG.search(operand.replace(".reuse", ""))
    if not m or operand.startswith("RZ"):
        return set()
    return set(range(int(m.group(1)), int(m.group(1)) + n))


def check(text: str) -> list[str]:
    problems, flight, warned = [], [], False   # flight: [(address, A registers, accumulator registers)]
    for addr, op, ops, cflow in parse(text):
        base = op.split(".")[0]
        if op.startswith("WARPGROUP.DEPBAR"):
            flight, warned = [], False
            continue
        if cflow and flight and not warned:
            problems.append(f"{addr or 'label'}: control flow inside the window of the HGMMA at {flight[0][0]}"
                            " (not followed)")
            warned = True
        if base == "HGMMA":
            n = int(re.match(r"HGMMA\.64x(\d+)x", op).group(1)) // 2
            acc = regs_of(ops[0], n)
            a = regs_of(ops[1], 4) if ops[1].startswith("R") else set()
            for f_addr, f_a, f_acc in flight:   # a chained HGMMA may share the accumulator, not write an A
                if acc & f_a:
                    problems.append(f"{addr}: HGMMA accumulates into A registers of the HGMMA at {f_addr}")
                if a & f_acc:
                    problems.append(f"{addr}: HGMMA reads as A the accumulator of the HGMMA at {f_addr}")
            flight.append((addr, a, acc))
            continue
        if not flight or base in ("LABEL",):
            continue
        dest = set()
        srcs = ops
        if base not in NO_DEST and ops:
            i = 0
            while i < len(ops) and re.fullmatch(r"!?U?P[T0-9]+", ops[i]):   # predicate destinations first
                i += 1
            if i < len(ops):
                dest = regs_of(ops[i], width(op))
                srcs = ops[:i] + ops[i + 1:]
        reads = set().union(*(regs_of(s, 4 if "128" in op else 2 if "64" in op else 1) for s in srcs)) if srcs else set()
        for f_addr, f_a, f_acc in flight:
            if dest & f_a:
                problems.append(f"{addr}: {op} writes R{min(dest & f_a)}, an A register of the HGMMA at {f_addr}")
            if dest & f_acc:
                problems.append(f"{addr}: {op} writes R{min(dest & f_acc)}, an accumulator of the HGMMA at {f_addr}")
            if reads & f_acc:
                problems.append(f"{addr}: {op} reads R{min(reads & f_acc)}, an accumulator of the HGMMA at {f_addr}")
    return problems


def listing_of(path: str) -> str:
    """The SASS listing of ``path``: a cubin disassembled, or the file's text."""
    if not path.endswith(".cubin"):
        return open(path).read()
    tool = os.environ.get("NVDISASM")
    if not tool:
        try:
            import triton
            cand = os.path.join(os.path.dirname(triton.__file__), "backends", "nvidia", "bin", "nvdisasm")
            tool = cand if os.access(cand, os.X_OK) else None
        except ImportError:
            tool = None
    tool = tool or shutil.which("nvdisasm")
    if not tool:
        sys.exit(f"{path}: no nvdisasm to disassemble it (set NVDISASM, or pass nvdisasm -c output)")
    return subprocess.run([tool, "-c", path], capture_output=True, text=True, check=True).stdout


def main(paths: list[str]) -> int:
    bad = 0
    for p in paths:
        text = listing_of(p)
        problems = check(text)
        n = sum(1 for _, op, _, _ in parse(text) if op.startswith("HGMMA"))
        print(f"{p}: {n} HGMMA, {len(problems)} findings")
        for line in problems:
            print("  " + line)
        bad += any("control flow" not in x for x in problems)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
