"""Compile the tensor-core kernel (dpm_core.nn.fused_mma) for a GPU architecture without a GPU and
report its registers, spills, shared memory and SASS instructions a point.

    python3 tools/gpu/mma_aot.py dpm_k50 50 [--keep 2] [--sum] [--no-store-w] [--arch 90] [--out DIR]

Warp's NVRTC writes the PTX (``wp.compile_aot_module``; offline compilation needs no driver), the
PTX ``.version`` is lowered to what the local ptxas knows (``--ptx-version``, 9.0 for CUDA 13.0),
and ptxas (``$PTXAS``, else the one on PATH) compiles it for sm_<arch>. The listing comes from
nvdisasm (``tools/gpu/sass_hazards.listing_of``: ``$NVDISASM`` or Triton's wheel). Instructions
a point: every basic block once, those inside an innermost loop (the span of a backward branch
that holds no other: the chunk loops, not Warp's grid-stride loop) once per chunk, the compiler's slow paths for unconverged shuffles (``WARPSYNC`` ...
``ENDCOLLECTIVE`` blocks, never taken: the warp is converged) left out. Figures in
docs/benchmarks.md ("Tensor-core kernel").
"""

import argparse
import collections
import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from sass_hazards import listing_of  # noqa: E402

import warp as wp  # noqa: E402

from dpm_core.nn import fused_mma  # noqa: E402
from dpm_core.nn.checkpoint import load_model  # noqa: E402

INSTR = re.compile(r"/\*([0-9a-f]{4,})\*/\s+(.*?)\s*;")
LABEL = re.compile(r"^\s*(\.L_x_\d+):")


def blocks(listing: str):
    """[(label, address of its first instruction, [mnemonics])] in listing order."""
    out, cur = [], None
    for line in listing.splitlines():
        m = LABEL.match(line)
        if m:
            cur = (m.group(1), None, [])
            out.append(cur)
            continue
        m = INSTR.search(line)
        if m:
            if cur is None:
                cur = ("start", None, [])
                out.append(cur)
            if cur[1] is None:
                out[-1] = cur = (cur[0], int(m.group(1), 16), cur[2])
            cur[2].append(re.sub(r"^@!?U?P\w+\s+", "", m.group(2)))
    return out


def per_point(listing: str, chunks: int):
    """(dynamic warp-instructions a point, opcode counter of them, static total)."""
    bl = blocks(listing)
    where = {name: addr for name, addr, _ in bl}
    slow = {name for name, _, instrs in bl if any(i.startswith("ENDCOLLECTIVE") for i in instrs)}
    loops = []   # (first, last) addresses of backward-branch spans, but the slow paths' jumps back
    cur = "start"
    for line in listing.splitlines():
        lab = LABEL.match(line)
        if lab:
            cur = lab.group(1)
            continue
        m = INSTR.search(line)
        if m and cur not in slow and re.search(r"\bBRA\b", m.group(2)) and re.search(r"\.L_x_\d+", m.group(2)):
            target = re.search(r"(\.L_x_\d+)", m.group(2)).group(1)
            here = int(m.group(1), 16)
            if where.get(target) is not None and where[target] <= here:
                loops.append((where[target], here))
    # the chunk loops are the innermost ones: the outermost is Warp's grid-stride loop over threads
    loops = [(a, b) for a, b in loops if not any((a, b) != (c, d) and a <= c and d <= b for c, d in loops)]
    ops, total, static = collections.Counter(), 0, 0
    for name, addr, instrs in bl:
        static += len(instrs)
        if name in slow or addr is None:
            continue
        times = chunks if any(a <= addr <= b for a, b in loops) else 1
        total += times * len(instrs)
        for i in instrs:
            ops[i.split()[0].split(".")[0]] += times
    return total, ops, static


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("name")
    ap.add_argument("K", type=int)
    ap.add_argument("--keep", type=int, default=2, help="MmaNetwork keep (chunks whose features are kept)")
    ap.add_argument("--sum", action="store_true", help="the kernel's Eqn. 2 sum (kernel_sum)")
    ap.add_argument("--no-store-w", action="store_true")
    ap.add_argument("--arch", type=int, default=90)
    ap.add_argument("--ptx-version", default="9.0")
    ap.add_argument("--out")
    a = ap.parse_args()
    wp.config.quiet = True
    model = load_model(ROOT / f"data/models/{a.name}/model.safetensors", device="cpu")[0]
    net = fused_mma.MmaNetwork(model, keep=a.keep)
    const = net.constants(a.K, not net.direct, not a.no_store_w, a.sum)
    kernel = fused_mma.build_kernel(tuple(sorted(const.items())))
    out = Path(a.out or tempfile.mkdtemp(prefix="mma_aot_"))
    out.mkdir(parents=True, exist_ok=True)
    wp.compile_aot_module(kernel.module, arch=a.arch, module_dir=str(out), use_ptx=True)
    ptx = next(out.glob("*.ptx")).read_bytes().replace(b"\0", b"").decode()
    (out / "kernel.ptx").write_text(re.sub(r"^\.version .*$", f".version {a.ptx_version}", ptx, flags=re.M))
    ptxas = os.environ.get("PTXAS") or shutil.which("ptxas")
    if not ptxas:
        sys.exit("no ptxas (set PTXAS)")
    log = subprocess.run([ptxas, f"-arch=sm_{a.arch}", "-v", str(out / "kernel.ptx"), "-o", str(out / "kernel.cubin")],
                         capture_output=True, text=True)
    text = log.stdout + log.stderr
    if log.returncode:
        sys.exit(text[-3000:])
    regs = int(re.search(r"Used (\d+) registers", text).group(1))
    spill = re.search(r"(\d+) bytes spill stores", text)
    smem = re.search(r"(\d+) bytes smem", text)
    chunks = math.ceil(a.K / net.rows)
    n, ops, static = per_point(listing_of(str(out / "kernel.cubin")), chunks)
    warps = 65536 // (32 * (8 * math.ceil(regs / 8)))   # the register file's limit, allocation unit 8
    print(f"{a.name} K={a.K} ({chunks} chunks of {net.rows} rows, {'pooled only' if net.direct else 'kept' if const['KEEP'] else 'recomputed'}; "
          f"sum {int(a.sum)}, store_w {int(not a.no_store_w)}; sm_{a.arch}): registers {regs}, spill stores "
          f"{spill.group(1) if spill else '?'} B, shared {smem.group(1) if smem else '?'} B a block of "
          f"{fused_mma.WARPS_PER_BLOCK} warps; <= {warps} warps an SM by registers; files in {out}")
    print(f"SASS: {static} instructions static, {n} warp-instructions a point: "
          + ", ".join(f"{o} {c}" for o, c in ops.most_common(10)))


if __name__ == "__main__":
    main()
