#!/usr/bin/env bash
# The tensor-core kernel (dpm_core.nn.fused_mma) on one GPU, after .devpkg/b/install.sh (it needs
# Warp): checked against the eager networks on padded neighbourhoods (tools/gpu/fused_check.py
# --backend mma, within 1% of the peak; kernel weights and, with --sum, Eqn. 2's sum), then timed
# at 512x512 points beside the Triton kernel (benchmarks/train.py --mma), DPM K = 50 and 500.
# Results: $OUT/mma_check.txt, $OUT/mma_bench.txt; /tmp/mma_ok holds true/false (all checks
# passed), for a later eval.sh on the same machine: EVAL_ARGS=evaluate.fused_kernel=mma.
# ~2 min (the first launch of each configuration compiles it with NVRTC).   run: bash tools/gpu/mma.sh
set -u
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
T0=$(date +%s)
ok=true
for c in "dpm_k50 1001 50 --sum" "dpm_k50 1001 50 --full" "dpm_k50 1001 50 --multi-pass --sum" "dpm_k500 1001 500 --sum" \
         "direct_k50_l2 1001 50" "dpm_k50 1001 37"; do
  out=$(timeout 90 python3 tools/gpu/fused_check.py $c --backend mma --tol 0.01 2>&1); rc=$?
  echo "mma_check $c: rc=$rc $(echo "$out" | grep -v '^Warp\|^   ' | tail -2 | tr '\n' ' ')" | tee -a $OUT/mma_check.txt
  [ $rc = 0 ] || { ok=false; echo "$out" | tail -30 >> $OUT/mma_errors.txt; }
done
echo $ok > /tmp/mma_ok
echo "mma checks: $(( $(date +%s) - T0 )) s"
timeout 150 python3 benchmarks/train.py --device cuda --points 262144 --k 50 500 --arch dpm --fused-only --mma \
  --precisions fp16 --repeat 5 2>&1 | grep -v "^Warp\|^   " > $OUT/mma_bench.txt
grep -E "fused|mma|pm_uniform" $OUT/mma_bench.txt
echo "mma all: $(( $(date +%s) - T0 )) s"
