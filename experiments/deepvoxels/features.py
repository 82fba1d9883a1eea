"""DeepVoxels' feature resolution at the 10-view regime, chosen on val at equal wall time: the cpu preset's
16² feature maps (¼ of the 64² image: lifting, frustum and rendering all pass through them) against 32² (½).

    PYOPENGL_PLATFORM=egl .venv/bin/python experiments/deepvoxels/feature_steps.py        # the step times, first
    PYOPENGL_PLATFORM=egl .venv/bin/python experiments/deepvoxels/features.py run --lanes 2
    .venv/bin/python experiments/deepvoxels/features.py report

Why: the ground truth pushed through 16² and bilinearly back scores 25.3 / 24.8 / 21.1 dB on val (chair /
pedestal / mug), through 32² 30.0 / 29.1 / 25.4 dB (`resolution_cap.py`) — the 16² maps bound what a
bilinear upsampling of them can carry (the rendering net's learned upsampling is not bound by it). A 32²
step costs 4.6× a 16² one (`results/features/step_time.json`, one core), so at equal wall time the 32²
row gets 2,000 / 4.6 ≈ 430 steps. Scored on the val split (8 views per object, the cameras
`view_rule.py` scored), each view its own cluster, three of `sparse.py`'s objects (cube, chair, mug: a
box, thin legs, a curved handle), seed 0; the official ratio (features at ⅛ of the image) would be 8²
at 64², whose ceiling (15.4–23.8 dB on val, `resolution_cap.py`) is above the preset's spiral renders on
five of the six objects; it is not run.

The 16² row also has seed 1 (`run --rows deepvoxels --seeds 1`), which `blocks.py` pairs with.

Cost: ≈ 6 min a 16² run and ≈ 9 min a 32² run per object on one core; ≈ 25 min on two lanes.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

from nvs_jax import experiment as ex

HERE = Path(__file__).resolve().parent
SPARSE = ex.load(HERE / "sparse.py")
OBJECTS = ("cube", "chair", "mug")
STEPS = 2000
STEP_TIME = HERE / "results" / "features" / "step_time.json"


def _equal_time_steps(features: int) -> int:
    if not STEP_TIME.is_file():
        raise SystemExit(f"{STEP_TIME}: missing; run experiments/deepvoxels/feature_steps.py first")
    ratio = json.loads(STEP_TIME.read_text())["features"][str(features)]["ratio_to_16"]
    return int(round(STEPS / ratio))


# Measured with the compact nets, before `blocks.py` chose the official blocks for the cpu preset.
_DV = dataclasses.replace(next(r for r in SPARSE.rows if r.name == "deepvoxels_compact"), name="deepvoxels")
ROWS = (
    dataclasses.replace(_DV, label="DeepVoxels, 16² features (compact nets)", main=True),
    dataclasses.replace(_DV, name="deepvoxels_f32", label="DeepVoxels, 32² features, equal wall time",
                        overrides={**_DV.overrides, "feature_size": 32}, steps=_equal_time_steps(32), main=True),
)
REFERENCES = tuple(r for r in SPARSE.references if r.name == "ref_nn")
CLAIMS = (
    ex.Claim("32² features beat 16² at equal wall time", "deepvoxels_f32", "deepvoxels", ("psnr", "ssim"),
             per_task=True),
    ex.Claim("DeepVoxels (16²) beats nearest neighbour on val", "deepvoxels", "ref_nn", ("psnr", "ssim"),
             per_task=True),
    ex.Claim("DeepVoxels (32²) beats nearest neighbour on val", "deepvoxels_f32", "ref_nn", ("psnr", "ssim"),
             per_task=True),
)

EXPERIMENT = ex.Experiment(
    name="deepvoxels_features", title="DeepVoxels' feature resolution at 10 views, on val, equal wall time",
    rows=ROWS, references=REFERENCES, claims=CLAIMS, steps=STEPS, seeds=(0,), split="val",
    tasks=tuple(t for t in SPARSE.tasks if t.name in OBJECTS),
    columns=SPARSE.columns, clusters=lambda index: np.asarray(index), strata=SPARSE.strata,
    pool=True, curve=("loss", "val/psnr", "train/psnr"),
    note="64², 10 training views per object (sparse.py's data), the 8 val views scored; cpu preset, batch 1, "
         "seed 0. \"all\" pools the three objects. The 32² row's steps give it the 16² row's wall time "
         "(feature_steps.py).",
    out=str(HERE / "results" / "features"), workdirs="out/deepvoxels_features_runs")

if __name__ == "__main__":
    sys.exit(ex.main(EXPERIMENT, spec_path=__file__))
