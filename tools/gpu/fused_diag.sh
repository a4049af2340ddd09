#!/usr/bin/env bash
# Localise the fused kernel's GPU defect (docs/benchmarks.md, "Fused inference kernel"): each
# variant of tools/gpu/fused_check.py in its own process (an illegal address ends the CUDA
# context), compute-sanitizer on the failing case first if the image has it; the failing
# kernel's Triton IR/PTX is tarred to $OUT/fused_ir.tar. Output: $OUT/fused_diag.txt.
#   run: bash tools/gpu/fused_diag.sh        (PYTHONPATH as in tools/gpu/eval.sh)
set -u
export PYTHONUNBUFFERED=1 CUDA_LAUNCH_BLOCKING=1 PYTHONPATH=/tmp/site:$PWD   # the staged packages, as eval.sh
C=tools/gpu/fused_check.py
log=$OUT/fused_diag.txt
one() {  # one variant: its arguments, then its result line or the last line of its error
  local r; r=$(timeout 60 python3 $C "$@" 2>&1 | grep -v "^Warp\|^   " | tail -1)
  echo "$* => $r" | tee -a $log
}
with() {  # one variant under an environment setting (VAR=value, then the variant's arguments)
  local e=$1 r; shift; r=$(env $e TRITON_CACHE_DIR=$(mktemp -d) timeout 60 python3 $C "$@" 2>&1 | grep -v "^Warp\|^   " | tail -1)
  echo "$e $* => $r" | tee -a $log
}
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader | tee -a $log
TRITON_CACHE_DIR=/tmp/tc_fail one dpm_k50 1001 50 --point-rows 16
# first the sanitizer on the failing case: it names the faulting SASS address (disassemble the
# cubin in fused_ir.tar) and whether the access is to shared or global memory
CS=$(command -v compute-sanitizer || ls /usr/local/cuda*/bin/compute-sanitizer 2>/dev/null | head -1)
if [ "${SANITIZER:-1}" != 1 ]; then
  echo "compute-sanitizer skipped (SANITIZER=${SANITIZER})" | tee -a $log
elif [ -n "$CS" ]; then
  timeout 90 $CS --tool memcheck --show-backtrace no env TRITON_CACHE_DIR=/tmp/tc_fail python3 $C dpm_k50 1001 50 --point-rows 16 2>&1 | grep -v "^Warp" | head -40 >> $log
else
  echo "no compute-sanitizer in the image" | tee -a $log
fi
# 2026-12-17 (H100, Triton 3.6.0, docs/benchmarks.md): the 2-D rewrite faulted for fp16 at K = 50
# with padded and full neighbourhoods, B = 1024, K = 64, a float32 mask and multi-pass alike, gave
# NaN for dpm_k500, and passed with --precision ieee (no tensor cores) and for dpm_l_k500 (8 warps).
# Its IR has Hopper warp-group products (wgmma) for the 128-row tiles and Ampere mma for the
# 16-row point products: which part breaks?
# point-level tensors of 64 rows (one warp-group product tile with 4 warps): no Ampere mma, no
# mma v2 -> v3 conversion and no tensor smaller than its layout's tile left in the TTGIR (offline
# sm_90 compile, 2026-12-17): DPM K=50 162 registers (148 at 16 rows), no spills. The default
# since (FusedNetwork point_rows: 64 with 4 warps); fused_ok.sh checks it on the four networks.
one dpm_k50 1001 50
one direct_k50_l2 1001 50
one dpm_k500 1001 500
with DISABLE_MMA_V3=1 dpm_k50 1001 50 --point-rows 16
with DISABLE_MMA_V3=1 direct_k50_l2 1001 50 --point-rows 16
one dpm_k50 1001 50 --tile 2 64 8
one dpm_k500 1001 500 --tile 1 128 8
one dpm_k50 1001 50 --tile 1 64 4 --point-rows 16
one dpm_k50 1001 50 --precision tf32 --point-rows 16
one dpm_k50 1001 50 --precision bf16
with DISABLE_MMA_V3=1 dpm_k500 1001 500 --point-rows 16
one dpm_k500 1001 500 --precision ieee --point-rows 16
tar -C /tmp -cf $OUT/fused_ir.tar tc_fail 2>/dev/null
