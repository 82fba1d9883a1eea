"""The official DeepVoxels blocks against the cpu preset's compact nets at the 10-view regime, on val at
equal step budget (2,000 steps), three objects, seeds 0–2 (the occlusion-widths row seed 0).

    PYOPENGL_PLATFORM=egl .venv/bin/python experiments/deepvoxels/features.py run --rows deepvoxels --seeds 0,1,2
    PYOPENGL_PLATFORM=egl .venv/bin/python experiments/deepvoxels/blocks.py run --lanes 2
    .venv/bin/python experiments/deepvoxels/blocks.py report

Rows (`DeepVoxelsConfig.blocks`, ``occlusion_widths``): the compact nets (the cpu preset's before this study: one conv per
U-Net level, a one-conv rendering tail; `features.py`'s 16² row, its records read from
``results/features``); the official blocks (in-layers, prep and post convs, BN + ReLU out-layers where
the official U-Nets are not linear, the rendering head nf0 -> nf0/2 -> 3; G 393 k -> 541 k parameters at
the cpu preset); those with the tanh GRU candidate (the official ReLU let a `sparse.py` grid run away);
those and the official occlusion widths (4 -> 8 -> 16, G 565 k). Kept ours in every row:
bilinear upsampling in 2D, each level's down conv at the preset's widths. Scored as `features.py`: the 8
val views of each of cube, chair and mug, each view its own cluster, the objects strata.

Cost: ≈ 6–9 min a run on one core; a seed's 6 runs ≈ 25 min on two lanes.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

from nvs_jax import experiment as ex

HERE = Path(__file__).resolve().parent
FEATURES = ex.load(HERE / "features.py")
_DV = next(r for r in FEATURES.rows if r.name == "deepvoxels")

ROWS = (
    dataclasses.replace(_DV, label="DeepVoxels, compact nets (the cpu preset's before)", records=FEATURES.out),
    dataclasses.replace(_DV, name="deepvoxels_official_blocks", label="DeepVoxels, the official blocks",
                        overrides={**_DV.overrides, "blocks": "official", "gru_candidate": "relu"}),
    # The integration GRU's candidate with the official blocks: the official ReLU let a sparse.py run's grid run
    # away (pedestal, seed 0); the rule, fixed before this row ran: tanh (bounded) replaces it in the preset
    # unless on val it is separated below the ReLU row
    dataclasses.replace(_DV, name="deepvoxels_official_blocks_tanh",
                        label="DeepVoxels, the official blocks, tanh GRU candidate",
                        overrides={**_DV.overrides, "blocks": "official", "gru_candidate": "tanh"}),
    dataclasses.replace(_DV, name="deepvoxels_official_blocks_occ",
                        label="DeepVoxels, the official blocks and occlusion widths",
                        overrides={**_DV.overrides, "blocks": "official", "gru_candidate": "relu",
                                   "occlusion_widths": "official"}),
)
REFERENCES = FEATURES.references
CLAIMS = (
    ex.Claim("the official blocks beat the compact nets", "deepvoxels_official_blocks", "deepvoxels",
             ("psnr", "ssim"), per_task=True),
    ex.Claim("the tanh GRU candidate is not worse than the official ReLU (both with the official blocks)",
             "deepvoxels_official_blocks_tanh", "deepvoxels_official_blocks", ("psnr", "ssim"), per_task=True),
    ex.Claim("the official occlusion widths help (both with the official blocks)", "deepvoxels_official_blocks_occ",
             "deepvoxels_official_blocks", ("psnr", "ssim", "abs_rel"), per_task=True),
    ex.Claim("the official blocks beat nearest neighbour on val", "deepvoxels_official_blocks", "ref_nn",
             ("psnr", "ssim"), per_task=True),
)

EXPERIMENT = dataclasses.replace(
    FEATURES, name="deepvoxels_blocks", title="DeepVoxels' official blocks at 10 views, on val, equal steps",
    rows=ROWS, references=REFERENCES, claims=CLAIMS, seeds=(0, 1, 2),
    note="64², 10 training views per object (sparse.py's data), the 8 val views scored; cpu preset, batch 1, "
         "seeds 0–2 (the occlusion-widths row seed 0), 2,000 steps every row. \"all\" pools the three objects. The compact row is features.py's.",
    out=str(HERE / "results" / "blocks"), workdirs="out/deepvoxels_blocks_runs")

if __name__ == "__main__":
    sys.exit(ex.main(EXPERIMENT, spec_path=__file__))
