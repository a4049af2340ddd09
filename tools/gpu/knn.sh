#!/usr/bin/env bash
# The super-cell ring walk (a677a58) on one GPU: the warp variant's exactness tests (the CPU skips
# them), then benchmarks/density.py (dense plane, sparse room, pool deck) on this tree and on the
# dpm_core of 835db38 (the tree before; carried as .bench_knn, built by tools/gpu/stage.sh), the
# same script for both. Results under $OUT; ~3 min.
#   run: bash tools/gpu/knn.sh        (carry [".bench_knn"], Warp staged as for eval.sh)
set -u
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
quiet() { grep -v "^Warp\|^   \|^Module"; }
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader | tee $OUT/knn_card.txt
timeout 200 python3 -m pytest -q -p no:cacheprovider tests/density/test_knn.py -k "warp]" 2>&1 | tail -3 \
  | tee $OUT/knn_warp_tests.txt
B="--device cuda --no-kdtree --no-variants"
timeout 150 python3 benchmarks/density.py $B 2>&1 | quiet | tee $OUT/density_new.txt
BASE=$PWD/.bench_knn
[ -d $BASE/dpm_core ] || { echo "no baseline tree in $BASE (carry .bench_knn)"; exit 0; }
mkdir -p $BASE/benchmarks && cp benchmarks/density.py $BASE/benchmarks/
(cd $BASE && PYTHONPATH=/tmp/site:$BASE timeout 150 python3 benchmarks/density.py $B) 2>&1 | quiet \
  | tee $OUT/density_base.txt
