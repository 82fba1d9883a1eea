#!/usr/bin/env bash
# Set everything up, then run the main job, all under out/ (or the directory given as $1):
#   1. render the three synthetic dataset families at 64x64 and write a contact sheet for each;
#   2. short runs of DeepVoxels (object) and RGBD-GAN (category) through the command line, each scored on
#      its held-out split, a DeepVoxels spiral and an RGBD-GAN turntable GIF;
#   3. the cross-model benchmark at a small size: SynSin, DeepVoxels and RGBD-GAN and the reference rows
#      on the same two unseen cars, one table and one sample grid (experiments/compare/).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")"
bash setup.sh
OUT="${1:-out}"
NVS=.venv/bin/nvs-jax
export PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-egl}"

$NVS generate object   "$OUT/data/object"   --size 64 --views 48
$NVS generate room     "$OUT/data/room"     --size 64 --scenes 10 --views 6
$NVS generate category "$OUT/data/category" --size 64 --scenes 200
for family in object room category; do
  $NVS inspect "$OUT/data/$family" --split train --out "$OUT/contact_sheet_$family.png" > "$OUT/summary_$family.json"
done

# Short runs: each paper's cpu preset networks for a few hundred steps (the full cpu schedules are
# 1,000 (SynSin), 2,000 (DeepVoxels) and 3,000 (RGBD-GAN) steps).
STEPS="${NVS_DEMO_STEPS:-150}"
run() {  # model, data family
  $NVS train "$1" --data "$OUT/data/$2" --workdir "$OUT/runs/$1" --preset cpu steps="$STEPS" tensorboard=false
  $NVS evaluate "$1" --workdir "$OUT/runs/$1" --data "$OUT/data/$2" --split test
}
run deepvoxels object
run rgbdgan_pggan category
$NVS render deepvoxels --workdir "$OUT/runs/deepvoxels" --path spiral --frames 24 --out "$OUT/deepvoxels_spiral.gif"
$NVS render rgbdgan_pggan --workdir "$OUT/runs/rgbdgan_pggan" --path orbit --frames 24 --out "$OUT/rgbdgan_turntable.gif"

# The benchmark: every model and reference on the same unseen cars (one seed, a few minutes; the full
# run and its findings are in experiments/compare/README.md).
NVS_COMPARE_ROOT="$OUT/compare" NVS_DEMO_STEPS="$STEPS" .venv/bin/python experiments/compare/demo.py run --main --lanes 2
echo "main job done: datasets in $OUT/data, contact sheets $OUT/contact_sheet_*.png, GIFs $OUT/*.gif,"
echo "benchmark table $OUT/compare/results/results.md, sample grid $OUT/compare/results/grid.png"
