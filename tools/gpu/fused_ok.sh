#!/usr/bin/env bash
# Does the fused kernel (dpm_core.nn.fused) match the eager networks on this card? Runs
# tools/gpu/fused_check.py (padded neighbourhoods, within 1% of the peak) for dpm_k50, direct_k50_l2,
# dpm_l_k500 and dpm_k500, appends each result to $OUT/fused_check.txt, writes true/false to
# /tmp/fused_ok and prints it. Used by tools/gpu/nn.sh and eval.sh (FUSED=auto).
export PYTHONPATH=/tmp/site:$PWD   # the staged packages (Warp, hydra), as eval.sh
ok=true
for c in "dpm_k50 1001 50" "direct_k50_l2 1001 50" "dpm_l_k500 257 500" "dpm_k500 1001 500"; do
  out=$(timeout 60 python3 tools/gpu/fused_check.py $c --tol 0.01 2>&1); rc=$?
  echo "fused_check $c: rc=$rc $(echo "$out" | grep -v '^Warp\|^   ' | tail -1)" >> $OUT/fused_check.txt
  [ $rc = 0 ] || ok=false
done
echo $ok > /tmp/fused_ok
echo $ok
