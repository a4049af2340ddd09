#!/usr/bin/env bash
# Build, on this machine (it needs the package registry), the git-ignored folders that the device
# calls in docs/benchmarks.md "Owed on a GPU" carry; a fresh checkout has none of them (~5 min):
#   .devpkg/a, .devpkg/b  the Warp library in two parts and the other packages (../shared/tools/device-packages.sh)
#   .gpu                  hydra-core, omegaconf, antlr4 and OpenEXR without Warp (site.tar.xz), and the
#                         cp312 flip-evaluator wheel: what nn.sh and eval.sh need beside the device image
#   .bench_base           the 4d99dbc tree, shard.sh's same-lease baseline
#   .bench_knn            the dpm_core of 835db38 (before the super-cell walk), knn.sh's baseline
#   run: bash tools/gpu/stage.sh
set -euo pipefail
root=$(git rev-parse --show-toplevel)
cd "$root"
bash ../shared/tools/device-packages.sh
for d in /.gpu/ /.bench_base/ /.bench_knn/; do grep -qxF "$d" .git/info/exclude || echo "$d" >> .git/info/exclude; done
whl=${XDG_CACHE_HOME:-$HOME/.cache}/dpm-devpkg/whl
rm -rf .gpu && mkdir -p .gpu/whl
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
  -d .gpu/whl flip-evaluator==1.7
site=$(mktemp -d)
for w in "$whl"/hydra_core-* "$whl"/omegaconf-* "$whl"/antlr4_python3_runtime-* "$whl"/openexr-*; do
  unzip -q -o "$w" -d "$site"
done
tar -C "$site" -cJf .gpu/site.tar.xz . && rm -rf "$site"
rm -rf .bench_base && mkdir .bench_base && git archive 4d99dbc | tar -x -C .bench_base
rm -rf .bench_knn && mkdir .bench_knn && git archive 835db38 dpm_core | tar -x -C .bench_knn
du -sh .devpkg/a .devpkg/b .gpu .bench_base .bench_knn
