#!/usr/bin/env bash
# Issue 12 re-run on the GPU: the refactored tree and the pre-refactor commit 7bb1bc7 (in .bench_base)
# in the same lease, alternating, plus the CUDA-only tests.
set -u
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader | tee $OUT/card.txt
git log -1 --format=%h > $OUT/commit.txt 2>/dev/null || true
run() { local tag=$1; shift; echo "=== $tag: $*"; timeout 200 python3 "$@" 2>&1 | grep -v "^Warp\|^Module" ; }
B=.bench_base
# trace
run new-trace benchmarks/trace.py --device cuda --repeat 3 | tee $OUT/trace_new.txt
(cd $B && PYTHONPATH=/tmp/site:$PWD run old-trace benchmarks/trace.py --device cuda --repeat 3) | tee $OUT/trace_old.txt
# kNN + PPM pass
run new-density benchmarks/density.py --device cuda --no-kdtree --no-variants --k 50 500 | tee $OUT/density_new.txt
(cd $B && PYTHONPATH=/tmp/site:$PWD run old-density benchmarks/density.py --device cuda --no-kdtree --no-variants --k 50 500) | tee $OUT/density_old.txt
# ground truth
run new-gt benchmarks/gt.py --device cuda --paths 1e9 --per-pass 16777216 | tee $OUT/gt_new.txt
(cd $B && PYTHONPATH=/tmp/site:$PWD run old-gt benchmarks/gt.py --device cuda --paths 1e9 --per-pass 16777216) | tee $OUT/gt_old.txt
# shard writing + loading (issue 14)
run shard benchmarks/shard.py --device cuda --photons 4000000 --queries 262144 --rows 65536 | tee $OUT/shard.txt
# CUDA-only tests
(timeout 120 python3 -m pytest -q tests/render/test_render_photons.py -k "launch_configuration" 2>&1 | tail -3
 timeout 200 python3 -m pytest -q tests/density/test_knn.py 2>&1 | tail -3) | tee $OUT/cuda_tests.txt
