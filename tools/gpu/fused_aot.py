"""Compile the fused kernel (dpm_core.nn.fused) for a GPU architecture without a GPU, and report
its shared memory, registers and spills: what decides whether a tile fits and how it occupies.

    python3 tools/gpu/fused_aot.py dpm_k50 50 [--tile 2 64 4] [--point-rows 64] [--arch 90] [--sum] [--stages 1] [--out DIR]

The model's widths come from data/models/<name>; K picks the tile as FusedNetwork does (or
``--tile``). ``--out`` keeps the TTIR/TTGIR/LLIR/PTX. Registers and spills come from running the
Triton wheel's own ptxas on the PTX; the SASS instruction count (the wheel's nvdisasm), per
program and per shading point (x warps / points per program), and its commonest opcodes: for a
kernel bound by instruction issue, a proxy for its time where the body has no loop (K <= rows).
Use the Triton of the target machine (the GPU image had
3.6.0: ``pip download triton==3.6.0`` and put it first on PYTHONPATH; the wheel's ptxas may need
``chmod +x``). Figures in docs/benchmarks.md ("Fused inference kernel").
"""

import argparse
import collections
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import triton
from triton.backends.compiler import GPUTarget
from triton.compiler import ASTSource

sys.path.insert(0, str(Path(__file__).resolve().parent))
from sass_hazards import listing_of, parse  # noqa: E402

from dpm_core.nn import fused  # noqa: E402
from dpm_core.nn.checkpoint import load_model  # noqa: E402

ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
ap.add_argument("name")
ap.add_argument("K", type=int)
ap.add_argument("--tile", type=int, nargs=3)
ap.add_argument("--point-rows", type=int, help="rows of the point-level tensors (FusedNetwork point_rows)")
ap.add_argument("--arch", type=int, default=90)
ap.add_argument("--sum", action="store_true", help="Eqn. 2's sum in the kernel (kernel_sum)")
ap.add_argument("--stages", type=int, default=1, help="num_stages (the launch uses 1)")
ap.add_argument("--out")
a = ap.parse_args()

net = fused.FusedNetwork(load_model(f"data/models/{a.name}/model.safetensors", device="cpu")[0],
                         tile=tuple(a.tile) if a.tile else None, point_rows=a.point_rows)
const, options = net.launch_config(a.K, predict=not net.direct, with_sum=a.sum and not net.direct)
options["num_stages"] = a.stages
bq, ch, warps = const["BQ"], const["CH"], options["num_warps"]
fp16 = ["w1", "w2", "w3"] + ([] if net.direct else ["wpf", "wpm", "wpa", "wp2"])
ptrs = ["feat_ptr", "mask_ptr", "flux_ptr", "s_ptr", "w1", "b1", "w2", "b2", "w3", "b3", "wpf", "wpm", "wpa",
        "wps", "bp1", "wp2", "bp2", "wp3", "bp3", "zero_b", "w_out", "e_out", "ctx_out"]
sig = {p: "*i8" if p == "mask_ptr" else "*fp16" if p in fp16 else "*fp32" for p in ptrs}
sig.update(B="i32", K="i32")
sig.update({k: "constexpr" for k in const})
names = list(sig)
src = ASTSource(fn=fused._dpm_kernel, signature=sig, constexprs={(names.index(k),): v for k, v in const.items()},
                attrs={(i,): [["tt.divisibility", 16]] for i in range(len(ptrs))})
with fused.compiling(warps):   # as the launch compiles it
    k = triton.compile(src, target=GPUTarget("cuda", a.arch, 32), options=options)
out = Path(a.out or tempfile.mkdtemp(prefix="fused_aot_"))
out.mkdir(parents=True, exist_ok=True)
for ir in ("ttir", "ttgir", "llir", "ptx"):
    (out / f"kernel.{ir}").write_text(k.asm[ir])
ptxas = Path(triton.__file__).parent / "backends/nvidia/bin/ptxas"
try:
    log = subprocess.run([str(ptxas), f"-arch=sm_{a.arch}a", "-v", str(out / "kernel.ptx"), "-o", str(out / "kernel.cubin")],
                         capture_output=True, text=True).stderr
except OSError as e:   # e.g. the wheel's ptxas without its execute bit
    log = f"{ptxas}: {e}"
regs = re.search(r"Used (\d+) registers", log)
spill = re.search(r"(\d+) bytes spill stores", log)
print(f"{a.name} K={a.K} tile {bq}x{ch} warps {warps} stages {a.stages} (Triton {triton.__version__}, sm_{a.arch}): "
      f"shared {k.metadata.shared} B, registers {regs.group(1) if regs else '?'}, "
      f"spill stores {spill.group(1) if spill else '?'} B; IR in {out}")
if not regs:
    print("ptxas gave no register count:", log.strip().splitlines()[-1] if log.strip() else "(no output)")
else:
    ops = collections.Counter(op.split(".")[0] for _, op, _, _ in parse(listing_of(str(out / "kernel.cubin")))
                              if op != "LABEL")
    n = sum(ops.values())
    print(f"SASS: {n} instructions a program, {n * warps / bq:.0f} warp-instructions a point "
          f"({'one pass' if const['NCH'] == 1 else 'chunk loops: counted once'}); "
          + ", ".join(f"{o} {c}" for o, c in ops.most_common(8)))
