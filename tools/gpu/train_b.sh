#!/usr/bin/env bash
# Pretrained weights, part B (same warm machine: data/runs/pretrain from part A): K=500 networks,
# one network for every K, and the training/inference benchmark. As run on 2026-12-16 (a minute a
# network). data/models/dpm_k500 has since been replaced by an 840-step CPU fine-tune from the
# K = 50 network (train.init, data/models/README.md): copy a GPU dpm_k500 over it only from a run
# that beats it on the same val rows.
set -u
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
R=data/runs/pretrain
COMMON="experiment=pretrain procedural.count=64 train.lr=1e-3"
for spec in "model=dpm k=500 train.name=dpm_k500" "model=dpm_l k=500 train.name=dpm_l_k500" "model=dpm_any_k train.name=dpm_any_k"; do
  t=$(date +%s)
  python3 -m pipeline.train $COMMON $spec train.time_budget_s=60 2>&1 | grep -v "^Warp\|^ \|^Module" | tail -4
  echo "$spec: $(( $(date +%s) - t )) s"
done 2>&1 | tee $OUT/train_b.log
tar -cf $OUT/models_b.tar -C $R models
timeout 150 python3 benchmarks/train.py --device cuda --batch 2000 --points 262144 --k 50 500 --amp 2>&1 | grep -v "^Warp\|^ \|^Module" | tee $OUT/train_bench.txt
