#!/usr/bin/env bash
# Issue 15 on one GPU, one device call that needs no Warp library (so it can share the first,
# staging call of a session): the fused kernel checked against the eager networks on padded
# neighbourhoods (tools/gpu/fused_check.py, within 1% of the peak), its timing at 512x512 points,
# the eager network's rows (one pass, and the evaluation's chunks), then the training-step modes at batch 2000, K = 50 (`legacy` is the same-run baseline). If a
# check fails, tools/gpu/fused_check.py's options localise it. Results under $OUT; /tmp/fused_ok holds
# true/false for a later `FUSED=$(cat /tmp/fused_ok) bash tools/gpu/eval.sh` on the same machine.
#   run: [TRAIN=0] [ROWS=0] bash tools/gpu/nn.sh        (PYTHONPATH=/tmp/site holds hydra etc., as in eval.sh)
set -u
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
T0=$(date +%s)
quiet() { grep -v "^Warp\|^   "; }
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader | tee $OUT/card.txt
python3 -c "import triton, torch; print('triton', triton.__version__, 'torch', torch.__version__)" | tee -a $OUT/card.txt
bash tools/gpu/fused_ok.sh > /dev/null; cat $OUT/fused_check.txt
echo "checks: $(( $(date +%s) - T0 )) s"
timeout 60 python3 benchmarks/train.py --device cuda --points 262144 --k 50 500 --arch dpm dpm_l --fused-only \
  --precisions fp16 --repeat 3 2>&1 | quiet > $OUT/fused_bench.txt
tail -14 $OUT/fused_bench.txt
# DPM K=50, tiles never timed: 16-row point-level tensors (QP) beside the default 64 (matched on the
# GPU), and one point per 2-warp program (the fewest instructions per point offline, docs/benchmarks.md)
timeout 40 python3 benchmarks/train.py --device cuda --points 262144 --k 50 --arch dpm --fused-only \
  --precisions fp16 --tiles 2,64,4,16 1,64,2 --repeat 3 2>&1 | quiet > $OUT/fused_tiles.txt
grep fused $OUT/fused_tiles.txt
echo "fused timing: $(( $(date +%s) - T0 )) s"
# ROWS=0 stops here: the eager and compiled rows below were measured on 2026-12-17 (H200) and only
# need rerunning after a change to the eager network
[ "${ROWS:-1}" = 0 ] && { echo "all (checks and fused timing only): $(( $(date +%s) - T0 )) s"; exit 0; }
# the eager network after the split first predictor layer (78c952f), one pass and the evaluation's chunks
timeout 60 python3 benchmarks/train.py --device cuda --points 262144 --k 50 --arch dpm dpm_l --infer-only --amp \
  --no-compile --repeat 3 2>&1 | quiet > $OUT/eager_infer.txt
cat $OUT/eager_infer.txt; echo "eager rows: $(( $(date +%s) - T0 )) s"
# torch.compile of the split network, DPM K=50 (the compiled row was last measured before the split)
timeout 120 python3 benchmarks/train.py --device cuda --points 262144 --k 50 --arch dpm --infer-only --amp \
  --repeat 3 2>&1 | quiet > $OUT/compiled_infer.txt
cat $OUT/compiled_infer.txt; echo "compiled rows: $(( $(date +%s) - T0 )) s"
# TRAIN=0 leaves the training-step modes (~2 min) for a later call when device time is short
[ "${TRAIN:-1}" = 0 ] && { echo "all (no training modes): $(( $(date +%s) - T0 )) s"; exit 0; }
timeout 110 python3 benchmarks/train.py --device cuda --batch 2000 --points 4096 --k 50 --arch dpm --amp \
  --train-steps 200 --repeat 2 --train-modes legacy eager-sync eager graphed compiled compiled+graphed 2>&1 \
  | quiet > $OUT/train_k50.txt
tail -20 $OUT/train_k50.txt
echo "all: $(( $(date +%s) - T0 )) s"
