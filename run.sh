#!/usr/bin/env bash
# Set everything up, then run the main job: render the three synthetic dataset families at 64x64
# and write a contact sheet for each, all under out/ (or the directory given as $1).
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
echo "main job done: datasets in $OUT/data, contact sheets $OUT/contact_sheet_{object,room,category}.png"
