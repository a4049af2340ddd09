#!/usr/bin/env bash
# Pretrained weights, part A: data on the device (experiment=pretrain), then the K=50 networks.
# As run on 2026-12-16 (45 s a network). data/models/dpm_k50_l2 has since been replaced by a
# 9,818-step CPU run, and direct_k50 by the 10,094-step CPU direct_k50_l2 (data/models/README.md):
# copy a GPU network over them only from a run at least that long and better on the same val rows.
set -u
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
R=data/runs/pretrain
COMMON="experiment=pretrain procedural.count=64 train.lr=1e-3"
T0=$(date +%s)
python3 -m pipeline.run $COMMON 2>&1 | grep -v "^Warp\|^ \|^Module" | tail -25 | tee $OUT/data.log
echo "data: $(( $(date +%s) - T0 )) s" | tee -a $OUT/data.log
du -sh $R/shards/* | tee -a $OUT/data.log
for spec in "model=dpm k=50 train.name=dpm_k50" "model=dpm k=50 train.loss=l2 train.name=dpm_k50_l2" "model=direct k=50 train.name=direct_k50"; do
  t=$(date +%s)
  python3 -m pipeline.train $COMMON $spec train.time_budget_s=45 2>&1 | grep -v "^Warp\|^ \|^Module" | tail -4
  echo "$spec: $(( $(date +%s) - t )) s"
done 2>&1 | tee $OUT/train_a.log
tar -cf $OUT/models_a.tar -C $R models
