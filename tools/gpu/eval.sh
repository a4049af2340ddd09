#!/usr/bin/env bash
# Issue 16 on the GPU: the six evaluation scenes (512x512) -> gt (1e9 paths) -> evaluate (every
# classical method, the committed networks) -> report; then the shard benchmark if time is left.
set -u
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
R=data/runs/eval
T0=$(date +%s)
for s in glass_egg red_wine rings water_pool water_pool_deep complex_glass; do
  python3 -m pipeline.run device=cuda 'stages=[trace,gt]' scenes.file=data/scenes/$s.yaml paths.out=$R \
    trace.sets.train.seeds=0 trace.sets.eval.seeds=0 gt.paths=1000000000 gt.paths_per_pass=4194304 gt.log_every=8 2>&1 | grep "\[gt\].*paths in\|error" 
done | tee $OUT/gt.log
echo "gt: $(( $(date +%s) - T0 )) s" | tee -a $OUT/gt.log
T1=$(date +%s)
python3 -m pipeline.evaluate device=cuda paths.out=$R 'evaluate.models=[data/models/*/model.safetensors]' \
  'evaluate.metrics=[relmse,psnr,ssim]' 'evaluate.time_budgets_s=[0.1,1.0]' 'evaluate.photon_budgets=[15000,1500000]' \
  2>&1 | grep -v "^Warp\|^ \|^Module" | tail -30 | tee $OUT/evaluate.log
echo "evaluate: $(( $(date +%s) - T1 )) s" | tee -a $OUT/evaluate.log
python3 -m pipeline.report device=cuda paths.out=$R 2>&1 | tail -3 | tee -a $OUT/evaluate.log
(cd $R && tar -cf - --exclude='*.exr' eval scenes/*/gt_preview.png scenes/*/gt_convergence.csv | split -b 15M - $OUT/eval.tar.)
ls -la $OUT
timeout 90 python3 benchmarks/shard.py --device cuda --photons 4000000 --queries 262144 --rows 65536 2>&1 | grep -v "^Warp\|^ *CUDA\|^   \|Kernel\|Devices" | tee $OUT/shard2.txt
