#!/usr/bin/env bash
# Set everything up, then run the main job, all under out/ (or the directory given as $1):
#   1. render the three synthetic dataset families at 64x64 and write a contact sheet for each;
#   2. a short SynSin run on the room data beside the Im2Im baseline (a few minutes on 2 cores),
#      scored on held-out rooms and compared in one table with an image grid (nvs-jax report).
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

# A short run: the cpu preset's networks for a few hundred steps (the full cpu schedule is 1,000 steps).
STEPS="${NVS_DEMO_STEPS:-150}"
for model in synsin im2im; do
  $NVS train "$model" --data "$OUT/data/room" --workdir "$OUT/runs/$model" --preset cpu steps="$STEPS" tensorboard=false
  $NVS evaluate "$model" --workdir "$OUT/runs/$model" --data "$OUT/data/room" --split test
done
$NVS report "$OUT/runs/synsin/eval_test" "$OUT/runs/im2im/eval_test" --out "$OUT/report.md"
cat "$OUT/report.md"
echo "main job done: datasets in $OUT/data, contact sheets $OUT/contact_sheet_*.png, report $OUT/report.md"
