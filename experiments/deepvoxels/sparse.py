"""DeepVoxels and its baselines where its paper measured them: sparse enough that nearest neighbour sits at the
paper's nearest-neighbour level (supplement Table 1), on all six objects of the generator.

    PYOPENGL_PLATFORM=egl .venv/bin/python experiments/deepvoxels/sparse.py run --lanes 2   # 6 objects × 4 rows × 3 seeds
    .venv/bin/python experiments/deepvoxels/sparse.py report                               # from the records

The view count was fixed before any learned model was scored, on the val split with nearest neighbour
alone (`view_rule.py`, ``results/view_rule.json``): **10 training views**, NN val PSNR 17.74 dB pooled
over the six objects (the paper's NN: 17.5–18.0 dB). Data: one `object` dataset per object (64², 10
training views on the upper hemisphere, 8 val views, seed 0: the cameras the rule scored), the 24-view
``spiral`` split scored as in `experiment.py`. Rows, clusters (blocks of 4 spiral views), strata (the
objects) and the learned baselines' source (the target's nearest training view) are those of
`experiment.py`; its 48-view table is the dense column beside this one.

DeepVoxels is the cpu preset's: the official blocks and the tanh GRU candidate, each chosen on val by
`blocks.py`. The rows ``deepvoxels_relu`` (the official blocks, ReLU) and ``deepvoxels_compact`` (the
compact nets, ReLU) are the tables trained before those choices.

Cost (measured in the records, 2-core machine): DeepVoxels 2,000 steps ≈ 6–7 min per object and seed, a
baseline 1–2 min.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

from nvs_jax import experiment as ex

HERE = Path(__file__).resolve().parent
DENSE = ex.load(HERE / "experiment.py")  # the 48-view spec: its rows, references and claims
OBJECTS = ("cube", "sphere", "vase", "chair", "pedestal", "mug")
VIEWS = 10  # view_rule.json's "chosen_views"
VAL_VIEWS = 8  # view_rule.py's VAL_VIEWS: the same val cameras as the rule scored

# DeepVoxels also scores 4 of its training views at each validation (`TrainConfig.train_eval`: the curve's
# train/psnr beside val/psnr is its overfitting; the compact row's seed 0 ran without it). The learned
# baselines would be given the training target itself as their source there, so they do not.
# DeepVoxels is the cpu preset's: the official blocks and the tanh GRU candidate (each chosen on val by
# `blocks.py`). Beside it the tables trained before each choice: the official blocks with the official ReLU
# candidate (one of its 18 grids ran away), and the compact nets (with ReLU).
def _deepvoxels(r):
    over = {k: v for k, v in r.overrides.items() if k not in ("blocks", "gru_candidate")} | {"train_eval": True}
    return (dataclasses.replace(r, label="DeepVoxels (official blocks, tanh GRU)", overrides=over),
            dataclasses.replace(r, name="deepvoxels_relu", label="DeepVoxels, official blocks, ReLU GRU",
                                overrides={**over, "gru_candidate": "relu"}, main=False),
            dataclasses.replace(r, name="deepvoxels_compact", label="DeepVoxels, compact nets",
                                overrides={**r.overrides, "train_eval": True}, main=False))


ROWS = tuple(x for r in DENSE.rows if r.main for x in (_deepvoxels(r) if r.name == "deepvoxels" else (r,)))
REFERENCES = tuple(r for r in DENSE.references if r.name in ("ref_nn", "ref_mean_colour"))
_NAMES = {r.name for r in ROWS + REFERENCES}
CLAIMS = tuple(c for c in DENSE.claims if c.a in _NAMES and c.b in _NAMES) + tuple(
    ex.Claim(f"{label} beats nearest neighbour (its source)", name, "ref_nn", ("psnr", "ssim"), per_task=True)
    for name, label in (("dv_tatarchenko", "Tatarchenko et al."), ("dv_worrall", "Worrall et al."))) + (
    ex.Claim("the official blocks beat the compact nets", "deepvoxels_relu", "deepvoxels_compact", ("psnr", "ssim"),
             per_task=True),
    ex.Claim("the tanh GRU candidate is not worse than ReLU", "deepvoxels", "deepvoxels_relu", ("psnr", "ssim"),
             per_task=True),
    ex.Claim("DeepVoxels with the ReLU GRU beats nearest neighbour", "deepvoxels_relu", "ref_nn", ("psnr", "ssim"),
             per_task=True),
    ex.Claim("DeepVoxels with the compact nets beats nearest neighbour", "deepvoxels_compact", "ref_nn",
             ("psnr", "ssim"), per_task=True))

EXPERIMENT = ex.Experiment(
    name="deepvoxels_sparse", title=f"DeepVoxels and its baselines at {VIEWS} training views, six objects, cpu preset",
    rows=ROWS, references=REFERENCES, claims=CLAIMS, steps=2000, seeds=(0, 1, 2), split="spiral",
    tasks=tuple(ex.Task(o, path=f"out/data/deepvoxels_sparse/{o}", folder=o,
                        generate=dict(family="object", size=64, views=VIEWS, val_views=VAL_VIEWS, seed=0,
                                      object_name=o)) for o in OBJECTS),
    columns=DENSE.columns, clusters=DENSE.clusters, strata=DENSE.strata,
    pool=True, curve=("loss", "val/psnr", "train/psnr"),
    note=f"64², {VIEWS} training views per object (chosen on val by nearest neighbour alone, view_rule.py), the "
         "24-view spiral scored; cpu preset, batch 1. \"all\" pools the six objects. The paper's column is "
         "supplement Table 1 (bus, 512², 479 views): the ordering only.",
    out=str(HERE / "results" / "sparse"), workdirs="out/deepvoxels_sparse_runs")

if __name__ == "__main__":
    sys.exit(ex.main(EXPERIMENT, spec_path=__file__))
