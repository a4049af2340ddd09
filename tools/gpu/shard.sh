#!/usr/bin/env bash
# Issue 14 on one GPU (Warp staged): shard writing and loader throughput at GPU size, on the
# machine's disk and on tmpfs (/dev/shm: is the writer's limit the disk?), with the training
# consumption rows (the CUDA-graphed step, fed by workers and by resident shards); then the same on the tree before the loader change (4d99dbc) as the same-lease
# baseline, which the call carries (the device's copy has no git history). Results under $OUT.
#   here: rm -rf .bench_base && mkdir .bench_base && git archive 4d99dbc | tar -x -C .bench_base
#   run:  bash tools/gpu/shard.sh      (carry [".bench_base"], Warp staged as for eval.sh)
set -u
export PYTHONUNBUFFERED=1
T0=$(date +%s)
quiet() { grep -v "^Warp\|^   \|^Module"; }
B="--device cuda --photons 4000000 --queries 262144 --rows 262144 --writer-threads 8 --load-batches 400"
PYTHONPATH=/tmp/site:$PWD timeout 200 python3 benchmarks/shard.py $B --workers 1 4 8 12 --train-steps 200 --amp --profile \
  --resident --cuda-graphs 2>&1 | quiet > $OUT/shard_disk.txt
tail -30 $OUT/shard_disk.txt; echo "disk: $(( $(date +%s) - T0 )) s"
PYTHONPATH=/tmp/site:$PWD timeout 120 python3 benchmarks/shard.py $B --workers 4 8 --train-steps 0 --dir /dev/shm \
  2>&1 | quiet > $OUT/shard_shm.txt
tail -20 $OUT/shard_shm.txt; echo "tmpfs: $(( $(date +%s) - T0 )) s"
BASE=$PWD/.bench_base
[ -f $BASE/benchmarks/shard.py ] || { echo "no baseline tree in $BASE (carry .bench_base)"; exit 0; }
(cd $BASE && PYTHONPATH=/tmp/site:$BASE timeout 150 python3 benchmarks/shard.py $B --workers 1 4 8 --train-steps 0) \
  2>&1 | quiet > $OUT/shard_base.txt
tail -20 $OUT/shard_base.txt; echo "all: $(( $(date +%s) - T0 )) s"
