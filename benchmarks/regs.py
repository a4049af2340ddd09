"""Registers, stack frame and spills per CUDA kernel of a Warp module, and what that allows per
SM: the occupancy side of a kernel change, checked on a machine without a GPU.

The module is compiled ahead of time to PTX for one architecture (``wp.compile_aot_module``,
Warp's own NVRTC: the same code a GPU run would load) and assembled by ``ptxas -v`` (CUDA
toolkit on PATH). Where that ptxas is older than Warp's NVRTC, the PTX ``.version`` line is
lowered to the newest one ptxas accepts (said in the output; the instructions are unchanged).

Columns: registers per thread, stack frame and spill bytes per thread (local memory), and the
resident warps per SM with blocks of ``--block-dim`` threads (register file 65,536, at most 64
warps and 32 blocks: sm_80/sm_90), limited by registers alone (shared memory is not counted).

Example::

    .venv/bin/python benchmarks/regs.py dpm_core.render.photons
    .venv/bin/python benchmarks/regs.py dpm_core.render.photons --block-dim 128 256
    .venv/bin/python benchmarks/regs.py dpm_core.render.photons --max-registers 128
    .venv/bin/python benchmarks/regs.py "dpm_core.render.photons:trace_photons_kernel(False)"

A ``module:expression`` target compiles the Warp module of the kernel that the expression
(evaluated in that module's namespace) returns: kernels made by a factory live in modules of
their own (``@wp.kernel(module="unique")``).
"""

from __future__ import annotations

import argparse
import importlib
import re
import shutil
import subprocess
import tempfile
from pathlib import Path

import warp as wp

REGISTER_FILE = 65536
MAX_WARPS = 64
MAX_BLOCKS = 32


def warps_per_sm(regs: int, block_dim: int) -> int:
    """Resident warps per SM allowed by the register file (allocation: 256 registers per warp
    granule, whole blocks)."""
    per_warp = -(-regs * 32 // 256) * 256
    warps_per_block = -(-block_dim // 32)
    blocks = min(MAX_BLOCKS, REGISTER_FILE // (per_warp * warps_per_block), MAX_WARPS // warps_per_block)
    return blocks * warps_per_block


def ptxas_report(ptx: Path, arch: int) -> tuple[str, str]:
    """``ptxas -v`` output for ``ptx`` and a note ('' or how the PTX was adapted)."""
    exe = shutil.which("ptxas")
    if exe is None:
        raise SystemExit("benchmarks/regs.py: ptxas not found on PATH (it comes with the CUDA toolkit)")
    src = ptx.read_bytes().replace(b"\0", b"")  # NVRTC's PTX ends in a NUL, which ptxas rejects
    fixed = ptx.with_suffix(".as.ptx")
    note = ""
    for _ in range(2):
        fixed.write_bytes(src)
        r = subprocess.run([exe, f"-arch=sm_{arch}", "-v", str(fixed), "-o", str(fixed.with_suffix(".cubin"))],
                           capture_output=True, text=True)
        m = re.search(r"Unsupported \.version (\S+); current version is '(\S+)'", r.stderr)
        if r.returncode == 0:
            return r.stderr, note
        if not m:
            raise SystemExit(f"benchmarks/regs.py: ptxas failed on {ptx}: {r.stderr.strip().splitlines()[-1]}")
        src = re.sub(rb"^\.version \S+", b".version " + m.group(2).encode(), src, count=1, flags=re.M)
        note = f"PTX .version {m.group(1)} (Warp's NVRTC) lowered to {m.group(2)} for this ptxas"
    raise SystemExit(f"benchmarks/regs.py: ptxas failed on {ptx}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("module", help="importable module holding Warp kernels, e.g. dpm_core.render.photons, "
                                   "or module:expression returning a kernel")
    ap.add_argument("--arch", type=int, default=90, help="CUDA architecture (90: H100/H200)")
    ap.add_argument("--block-dim", type=int, nargs="*", default=[256], help="block sizes for the warps/SM column")
    ap.add_argument("--max-registers", type=int, default=None,
                    help="compile with the module option cuda_max_registers (as benchmarks/trace.py --max-registers)")
    args = ap.parse_args()
    wp.config.quiet = True
    wp.init()
    name, _, expr = args.module.partition(":")
    mod = importlib.import_module(name)
    if expr:
        kernel = eval(expr, vars(mod))  # noqa: S307 (a developer's own command line)
        if not isinstance(kernel, wp.Kernel):
            raise SystemExit(f"benchmarks/regs.py: {args.module} is not a Warp kernel")
        wmod = kernel.module
    else:
        kernels = [v for v in vars(mod).values() if isinstance(v, wp.Kernel)]
        if not kernels:
            raise SystemExit(f"benchmarks/regs.py: no Warp kernel in module {args.module}")
        wmod = kernels[0].module
    if args.max_registers:
        wp.set_module_options({"cuda_max_registers": args.max_registers}, module=wmod)
    with tempfile.TemporaryDirectory() as tmp:
        wp.compile_aot_module(wmod, arch=args.arch, module_dir=tmp, use_ptx=True)
        ptx = next(Path(tmp).glob("*.ptx"))
        log, note = ptxas_report(ptx, args.arch)
    rows, name, frame = [], None, None
    for line in log.splitlines():
        if m := re.search(r"entry function '(\w+?)_[0-9a-f]{8}_cuda_kernel_forward'", line):
            name = m.group(1).split("__locals__")[-1]  # a factory-made kernel: its own name
        elif m := re.search(r"(\d+) bytes stack frame, (\d+) bytes spill stores, (\d+) bytes spill loads", line):
            frame = tuple(int(x) for x in m.groups())
        elif (m := re.search(r"Used (\d+) registers", line)) and name and frame:
            rows.append((name, int(m.group(1)), *frame))
            name = None
    print(f"module {args.module}, sm_{args.arch}" + (f" ({note})" if note else ""))
    head = " ".join(f"{f'warps/SM @{b}':>14s}" for b in args.block_dim)
    print(f"{'kernel':36s} {'regs':>5s} {'stack B':>8s} {'spill st/ld B':>14s} {head}")
    for name, regs, stack, st, ld in sorted(rows):
        occ = " ".join(f"{warps_per_sm(regs, b):>14d}" for b in args.block_dim)
        print(f"{name:36s} {regs:5d} {stack:8d} {f'{st}/{ld}':>14s} {occ}")


if __name__ == "__main__":
    main()
