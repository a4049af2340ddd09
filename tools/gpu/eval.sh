#!/usr/bin/env bash
# Issue 16 on one GPU, one device command: the six evaluation scenes (512x512) -> G-buffers ->
# ground truth -> evaluate (every classical method and the committed networks, data/models/) ->
# report -> the photon-budget rows checked against the committed run's (REF); wall time per stage
# printed and written to $OUT/timing.txt; results tarred under $OUT
# (at most 8 files come back: 3 logs + up to 5 tar parts of 15 MB).
#
#   run: bash tools/gpu/eval.sh        (device: PYTHONPATH=/tmp/site holds the staged packages)
#   a CPU dry run of the script itself: OUT=/tmp/o DEVICE=cpu SCENE_DIR=dir SCENES=name GT_PATHS=400000 \
#     MODELS='[]' EVAL_ARGS='evaluate.k=[16] evaluate.pass_paths=5000' bash tools/gpu/eval.sh
#
# Ground truth: GT_PATHS (default 4e9) emitted paths per scene in passes of 2^24 paths, initial
# radius 0.5 px (the gt default; benchmarks/gt_bias.py: mean |bias| over the 4 px around a sharp
# caustic edge 0.2-0.4%, against 4-8% at 2 px); 4x the paths of the 1e9 run buy back most of the
# smaller radius's noise (2.3x at equal paths and 240 passes;
# 4x the paths: ~3.2% against 2.8% per pixel there). A per-scene time budget guards the total.
# Estimate on an H100 (measured pieces, docs/benchmarks.md "Evaluation (issue 16)"): G-buffers
# ~50 s, gt ~80 s, evaluate ~2 min with the fused DPM inference (~3.5 min with HDR-FLIP in 14
# worker processes; ~5 min more without the fused kernel), report ~30 s. evaluate is stopped so that report + tar still fit in LIMIT_S (540 s): its tables are
# rewritten after every scene, so a stop leaves the scenes it finished.
set -u
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
R=${RUN:-data/runs/eval}
DEVICE=${DEVICE:-cuda}
SCENE_DIR=${SCENE_DIR:-data/scenes}
SCENES=${SCENES:-glass_egg red_wine rings water_pool water_pool_deep complex_glass}
GT_PATHS=${GT_PATHS:-4000000000}
MODELS=${MODELS:-[data/models/*/model.safetensors]}
EVAL_ARGS=${EVAL_ARGS:-}
REPORT_ARGS=${REPORT_ARGS:-}   # e.g. report.reference=dpm_k50_l2, to match another run's report
LIMIT_S=${LIMIT_S:-540}
T0=$(date +%s)
mark() { echo "$1: $(( $(date +%s) - $2 )) s (total $(( $(date +%s) - T0 )) s)" | tee -a $OUT/timing.txt; }
quiet() { grep -v "^Warp\|^Module\|^   \|CUDA Toolkit\|Devices:\|Kernel cache"; }

T=$(date +%s)
for s in $SCENES; do   # imports each scene into the run folder and renders its G-buffer (no photon sets)
  python3 -m pipeline.trace device=$DEVICE scenes.file=$SCENE_DIR/$s.yaml paths.out=$R \
    trace.sets.train.seeds=0 trace.sets.eval.seeds=0 2>&1 | quiet
done > $OUT/gt.log
mark "trace (G-buffers)" $T

T=$(date +%s)
python3 -m pipeline.gt device=$DEVICE paths.out=$R gt.paths=$GT_PATHS gt.paths_per_pass=16777216 \
  gt.log_every=16 gt.time_budget_s=40 2>&1 | quiet | grep "\[gt\]" | tee -a $OUT/gt.log
mark "gt" $T

# The fused kernel (dpm_core.nn.fused, experimental) only where it matches the eager networks on
# this card: FUSED=auto (default) checks dpm_k50, direct_k50_l2, dpm_l_k500 and dpm_k500 on padded
# neighbourhoods (tools/gpu/fused_check.py, within 1% of the peak) and turns it on if all pass;
# FUSED=true / false force it.
FUSED=${FUSED:-auto}
[ "$FUSED" = auto ] && FUSED=$(bash tools/gpu/fused_ok.sh)   # or the result of nn.sh on this machine
echo "evaluate.fused=$FUSED" | tee -a $OUT/timing.txt
EVAL_ARGS="evaluate.fused=$FUSED $EVAL_ARGS"

# HDR-FLIP needs flip-evaluator, which the device image lacks (stage its wheel into /tmp/site to
# get it): without it the run scores relMSE, PSNR and SSIM and says so.
METRICS=${METRICS:-$(python3 -c "import flip_evaluator" 2>/dev/null && echo "[relmse,psnr,ssim,flip]" || echo "[relmse,psnr,ssim]")}
echo "metrics: $METRICS" | tee -a $OUT/timing.txt
T=$(date +%s)
LEFT=$(( LIMIT_S - ($(date +%s) - T0) - 75 ))   # 75 s kept for report + tar
timeout --signal=INT --kill-after=20 $LEFT python3 -m pipeline.evaluate device=$DEVICE paths.out=$R "evaluate.models=$MODELS" \
  'evaluate.time_budgets_s=[0.1,1.0]' 'evaluate.photon_budgets=[15000,1500000]' "evaluate.metrics=$METRICS" $EVAL_ARGS 2>&1 | quiet | tee $OUT/evaluate.log
mark "evaluate (limit $LEFT s)" $T

T=$(date +%s)
python3 -m pipeline.report paths.out=$R $REPORT_ARGS 2>&1 | quiet | tail -3 | tee -a $OUT/evaluate.log
mark "report" $T

# a rerun's photon-budget rows must equal the committed run's (same seeds, exact kNN): any row that
# differs is listed (REF= another metrics.csv, or REF= to skip); the committed run is eager, so
# with the fused kernel only the classical rows are expected to agree
REF=${REF-docs/results/h200_512/metrics.csv}
FAM=$([ "$FUSED" = true ] && echo "--families pm progressive")
[ -n "$REF" ] && [ -f "$R/eval/metrics.csv" ] && python3 tools/compare_methods.py $R/eval/metrics.csv --against $REF $FAM \
  | awk 'NR <= 10 || /rows compared/' | tee -a $OUT/timing.txt

T=$(date +%s)
(cd $R && tar -cf - eval/report.md eval/report.html eval/*.csv eval/*.parquet eval/*/curves.png eval/*/grid.png \
   eval/*/gt.png eval/*/timing.csv eval/*/metrics.parquet eval/*/*__photons1.5e+06.png \
   scenes/*/gt_preview.png scenes/*/gt_convergence.csv scenes/*/_manifest.json stages/*/_manifest.json 2>/dev/null \
   | split -b 15M - $OUT/eval.tar.)
mark "tar" $T
ls -la $OUT | tee -a $OUT/timing.txt
