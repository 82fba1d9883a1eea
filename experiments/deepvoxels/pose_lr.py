"""The joint pose refinement's learning rate, chosen on val before its row in `sparse_ablations.py` is
scored: ±5° rotation noise on the 10 training views of the cube, seed 0, 2,000 steps, Adam on the
rotations at 3e-4, 1e-3 and 3e-3 against no refinement.

    PYOPENGL_PLATFORM=egl .venv/bin/python experiments/deepvoxels/pose_lr.py run --lanes 2
    .venv/bin/python experiments/deepvoxels/pose_lr.py report

The rule, fixed before the runs: the rate with the lowest mean rotation error of the refined training
poses against the clean ones (`rotation_error_deg_refined` in the records), provided its val PSNR is
not below the unrefined row's; no rate that qualifies keeps refinement out of the ablations. Scored as
`features.py`: the 8 val views of the cube, each its own cluster.

Cost: ≈ 8–12 min a run on one core.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

from nvs_jax import experiment as ex

HERE = Path(__file__).resolve().parent
FEATURES = ex.load(HERE / "features.py")
ABLATIONS = ex.load(HERE / "sparse_ablations.py")
_NOISE = next(r for r in ABLATIONS.rows if r.name == "deepvoxels_noise5")
_JOINT = next(r for r in ABLATIONS.rows if r.name == "deepvoxels_noise5_joint")
RATES = ("3e-4", "1e-3", "3e-3")

ROWS = (_NOISE,) + tuple(
    dataclasses.replace(_JOINT, name=f"deepvoxels_noise5_joint_lr{lr}", label=f"DeepVoxels, ±5°, rotations refined "
                        f"jointly, Adam {lr}", overrides={**_JOINT.overrides, "pose_lr": float(lr)}) for lr in RATES)
CLAIMS = tuple(ex.Claim(f"joint refinement at {lr} recovers ±5° noise on val", r.name, "deepvoxels_noise5",
                        ("psnr", "ssim")) for lr, r in zip(RATES, ROWS[1:]))

EXPERIMENT = dataclasses.replace(
    FEATURES, name="deepvoxels_pose_lr", title="DeepVoxels' joint pose refinement: its rate on val",
    rows=ROWS, references=tuple(r for r in FEATURES.references if r.name == "ref_nn"), claims=CLAIMS, seeds=(0,),
    tasks=tuple(t for t in FEATURES.tasks if t.name == "cube"), pool=False,
    note="64², the cube's 10 training views with ±5° rotation noise (sparse.py's data), its 8 val views scored; "
         "cpu preset, batch 1, seed 0, 2,000 steps every row.",
    out=str(HERE / "results" / "pose_lr"), workdirs="out/deepvoxels_pose_lr_runs")

if __name__ == "__main__":
    sys.exit(ex.main(EXPERIMENT, spec_path=__file__))
