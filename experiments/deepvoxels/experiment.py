"""DeepVoxels against its baselines and its ablations on three synthetic objects (supplement Table 1 and
the ablation tables), at the cpu preset, one evaluation record per object, row and seed.

    PYOPENGL_PLATFORM=egl .venv/bin/python experiments/deepvoxels/experiment.py run --main --lanes 2
    PYOPENGL_PLATFORM=egl .venv/bin/python experiments/deepvoxels/experiment.py run --lanes 2    # every row
    .venv/bin/python experiments/deepvoxels/experiment.py report                                # from the records
    .venv/bin/python experiments/deepvoxels/experiment.py report --steps 6000 --out experiments/deepvoxels/results/steps6000

Cost (measured, 2-core machine): at 2,000 steps a DeepVoxels run takes 8.5 min per object and seed, a
baseline 1–2 min; the main comparison (3 objects × 4 rows × 3 seeds) about 2.5 h one at a time. At
6,000 steps a DeepVoxels run takes 21 min.

Data: one `object` dataset per object (64², 48 training views on the upper hemisphere, seed 0); the
views scored are the `spiral` split, 24 views on a spiral over the hemisphere as in DeepVoxels' test
sets. Neighbouring spiral views are correlated (lag-1 0.12–0.31 in the records), so the findings resample
blocks of 4 consecutive views and treat the objects as fixed strata; seed s of every row shares its
batch order, so rows pair by seed. The learned baselines take the target's nearest training view as
their source. Ablations are rows: fewer views, coarser grids, no occlusion net, the official widths, a
tanh GRU candidate, rotational pose noise on the training views and, beyond the paper, the same noise
refined halfway through by the model itself (`nvs_jax.pose_tools.refine_training_poses`); the ablations
were trained on the pedestal only.

What it shows: pooled over the objects, DeepVoxels at 2,000 steps is below nearest neighbour; at ~20 %
of the views it is above it; per object the ordering splits (README.md).
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np

from nvs_jax import experiment as ex
from nvs_jax import results

HERE = Path(__file__).resolve().parent
OBJECTS = ("pedestal", "chair", "mug")
BLOCK = 4  # consecutive spiral views per cluster
IMAGE = ("psnr", "ssim")
COMMON = {"num_devices": 1}


def views(fraction: float, noise_deg: float = 0.0):
    """The training split a row sees: ``fraction`` of the views, then rotational noise (the same draw
    for every seed)."""
    def prepare(ds):
        from nvs_jax import pose_tools

        return pose_tools.rotation_noise(pose_tools.view_subset(ds, fraction), noise_deg, seed=0)
    return prepare


def refined(axes):
    """Half the steps on the noisy poses, refine every training rotation against the model's own render
    (``axes``: the free rotation components; (0, 1) keeps the roll), then the rest on the refined poses."""
    def train_fn(spec, train_ds, workdir, train_cfg, model_cfg, val_ds, clean_ds):
        import time

        import jax
        import jax.numpy as jnp

        from nvs_jax import deepvoxels as dv
        from nvs_jax import pose_tools, train

        half = dataclasses.replace(train_cfg, steps=train_cfg.steps // 2)
        first = train.fit(spec, train_ds, workdir, half, model_cfg, val_ds=val_ds, preset="cpu")
        t0 = time.perf_counter()

        def render(state, c2w):
            inputs = {"tgt_c2w": c2w[None], "intrinsics": jnp.asarray(train_ds.intrinsics[:1])}
            return dv.predict(model_cfg, state, inputs, pose_gradient=True)["image"][0]

        train_ds, before, after = pose_tools.refine_training_poses(
            render, jax.device_get(first.state), train_ds, Path(workdir) / "refined_poses.npz", clean_ds.c2w,
            axes=axes, border=dv.border_pixels(model_cfg.image_size))
        extra = {"rotation_error_deg_noisy": float(np.mean(before)), "rotation_error_deg_refined": float(np.mean(after)),
                 "rotation_error_deg_noisy_median": float(np.median(before)),
                 "rotation_error_deg_refined_median": float(np.median(after)),
                 "refine_time_s": time.perf_counter() - t0}
        result = train.fit(spec, train_ds, workdir, train_cfg, model_cfg, val_ds=val_ds, preset="cpu")
        return result, train_ds, extra
    return train_fn


def reference(kind: str, fraction: float):
    def compute(task, split):
        from nvs_jax import deepvoxels as dv
        from nvs_jax import evaluation, pose_tools, view_references

        tr = pose_tools.view_subset(task.dataset("train", 64), fraction)
        ev = evaluation.view_synthesis_evaluator(vis_masks=False, border=dv.border_pixels(64))
        per = view_references.deepvoxels_reference(tr, task.dataset(split, 64), kind, ev)
        return ex.Measured(per, {k: v for k, v in ev.directions.items() if k in per}, meta={"object": task.name,
                           "training_views": len(tr.images)})
    return compute


# The 48-view table was trained with the compact nets and the ReLU GRU candidate, before the cpu preset took the
# official blocks and tanh (`blocks.py`, on val); its DeepVoxels rows keep them, so that its records are the
# rows' runs (a row naming its own candidate keeps it).
DENSE_BLOCKS = {"blocks": "compact", "gru_candidate": "relu"}


def row(name, model, label, *, fraction=1.0, noise=0.0, paper=None, train=None, **over):
    prepare = views(fraction, noise) if fraction < 1.0 or noise > 0 else None
    over = (DENSE_BLOCKS | over) if model.startswith("deepvoxels") else over
    return ex.Row(name, model, label, COMMON | over, paper=paper or {}, prepare=prepare, train=train,
                  main=name in ("deepvoxels", "dv_tatarchenko", "dv_worrall", "dv_pix2pix"))


def dv(psnr, ssim=None):
    return {"psnr": psnr} | ({"ssim": ssim} if ssim is not None else {})


ROWS = (
    row("deepvoxels", "deepvoxels", "DeepVoxels", paper=dv(31.78, 0.98)),
    row("dv_tatarchenko", "dv_tatarchenko", "Tatarchenko et al.", paper=dv(22.58, 0.94)),
    row("dv_worrall", "dv_worrall", "Worrall et al.", paper=dv(19.30, 0.91)),
    row("dv_pix2pix", "dv_pix2pix", "Pix2Pix", paper=dv(24.41, 0.95)),
    row("deepvoxels_no_occlusion", "deepvoxels_no_occlusion", "DeepVoxels, no occlusion net"),
    row("deepvoxels_tanh", "deepvoxels", "DeepVoxels, tanh GRU candidate", gru_candidate="tanh"),
    row("deepvoxels_no_occlusion_tanh", "deepvoxels_no_occlusion", "DeepVoxels, no occlusion net, tanh GRU candidate",
        gru_candidate="tanh"),
    row("deepvoxels_wide", "deepvoxels", "DeepVoxels, the official widths (2D cap 64, 4-level occlusion U-Net)",
        max_features=64, occlusion_levels=4),
    row("deepvoxels_views40", "deepvoxels", "DeepVoxels, ~40 % of the views", fraction=0.4, paper=dv(30.65)),
    row("deepvoxels_views20", "deepvoxels", "DeepVoxels, ~20 % of the views", fraction=0.2, paper=dv(26.15)),
    row("deepvoxels_grid8", "deepvoxels", "DeepVoxels, grid 8³ (D 16)", grid_resolution=8, paper=dv(30.13)),
    row("deepvoxels_grid4", "deepvoxels", "DeepVoxels, grid 4³ (D 8)", grid_resolution=4, paper=dv(25.15)),
    row("deepvoxels_noise1", "deepvoxels", "DeepVoxels, training rotations ±1°", noise=1.0, paper=dv(26.98)),
    row("deepvoxels_noise5", "deepvoxels", "DeepVoxels, training rotations ±5°", noise=5.0, paper=dv(23.33)),
    row("deepvoxels_noise1_refined", "deepvoxels", "DeepVoxels, ±1°, poses refined at half time", noise=1.0,
        train=refined((0, 1, 2))),
    row("deepvoxels_noise5_refined", "deepvoxels", "DeepVoxels, ±5°, poses refined at half time", noise=5.0,
        train=refined((0, 1, 2))),
    row("deepvoxels_noise1_refined_dir", "deepvoxels",
        "DeepVoxels, ±1°, viewing directions refined at half time (roll kept)", noise=1.0, train=refined((0, 1))),
    row("deepvoxels_noise5_refined_dir", "deepvoxels",
        "DeepVoxels, ±5°, viewing directions refined at half time (roll kept)", noise=5.0, train=refined((0, 1))),
)
REFERENCES = (
    ex.Reference("ref_nn", "nearest neighbour", reference("nn", 1.0), paper=dv(17.96, 0.89)),
    ex.Reference("ref_mean_colour", "the training views' mean colour", reference("mean_colour", 1.0)),
    ex.Reference("ref_nn_views40", "nearest neighbour, ~40 % of the views", reference("nn", 0.4)),
    ex.Reference("ref_nn_views20", "nearest neighbour, ~20 % of the views", reference("nn", 0.2)),
)


def claim(text, a, b, metrics=IMAGE, per_task=True):
    return ex.Claim(text, a, b, metrics, per_task=per_task)


CLAIMS = (
    claim("DeepVoxels beats nearest neighbour", "deepvoxels", "ref_nn"),
    claim("DeepVoxels beats Tatarchenko et al.", "deepvoxels", "dv_tatarchenko"),
    claim("DeepVoxels beats Worrall et al.", "deepvoxels", "dv_worrall"),
    claim("DeepVoxels beats Pix2Pix", "deepvoxels", "dv_pix2pix"),
    claim("Pix2Pix beats nearest neighbour (its source)", "dv_pix2pix", "ref_nn"),
    claim("the occlusion net helps", "deepvoxels", "deepvoxels_no_occlusion", IMAGE + ("abs_rel",)),
    claim("the occlusion net helps (tanh GRU)", "deepvoxels_tanh", "deepvoxels_no_occlusion_tanh"),
    claim("the tanh GRU candidate vs the official ReLU", "deepvoxels_tanh", "deepvoxels"),
    claim("the official widths beat the cpu preset's", "deepvoxels_wide", "deepvoxels"),
    claim("DeepVoxels at the official widths beats nearest neighbour", "deepvoxels_wide", "ref_nn"),
    claim("more views help (all vs ~40 %)", "deepvoxels", "deepvoxels_views40"),
    claim("more views help (~40 % vs ~20 %)", "deepvoxels_views40", "deepvoxels_views20"),
    claim("more views help (all vs ~20 %)", "deepvoxels", "deepvoxels_views20"),
    claim("a finer grid helps (16 vs 8)", "deepvoxels", "deepvoxels_grid8"),
    claim("a finer grid helps (8 vs 4)", "deepvoxels_grid8", "deepvoxels_grid4"),
    claim("DeepVoxels on ~40 % of the views beats nearest neighbour on them", "deepvoxels_views40", "ref_nn_views40"),
    claim("DeepVoxels on ~20 % of the views beats nearest neighbour on them", "deepvoxels_views20", "ref_nn_views20"),
    claim("pose noise hurts (0 vs ±1°)", "deepvoxels", "deepvoxels_noise1"),
    claim("pose noise hurts (±1° vs ±5°)", "deepvoxels_noise1", "deepvoxels_noise5"),
    claim("pose noise hurts (0 vs ±5°)", "deepvoxels", "deepvoxels_noise5"),
    claim("pose refinement recovers ±1° noise", "deepvoxels_noise1_refined", "deepvoxels_noise1"),
    claim("pose refinement recovers ±5° noise", "deepvoxels_noise5_refined", "deepvoxels_noise5"),
    claim("refining the viewing direction recovers ±1° noise", "deepvoxels_noise1_refined_dir", "deepvoxels_noise1"),
    claim("refining the viewing direction recovers ±5° noise", "deepvoxels_noise5_refined_dir", "deepvoxels_noise5"),
    claim("refining the viewing direction beats refining all three axes (±5°)", "deepvoxels_noise5_refined_dir",
          "deepvoxels_noise5_refined"),
)

EXPERIMENT = ex.Experiment(
    name="deepvoxels", title="DeepVoxels and its baselines on synthetic objects, cpu preset",
    rows=ROWS, references=REFERENCES, claims=CLAIMS, steps=2000, seeds=(0, 1, 2), split="spiral",
    tasks=tuple(ex.Task(o, path=f"out/data/deepvoxels/{o}", folder=o,
                        generate=dict(family="object", size=64, views=48, seed=0, object_name=o)) for o in OBJECTS),
    columns=(ex.Column("psnr", "PSNR"), ex.Column("ssim", "SSIM", 3), ex.Column("abs_rel", "depth AbsRel", 3)),
    clusters=lambda index: results.blocks(index, BLOCK, path_size=ex.POOL), strata=lambda index: index // ex.POOL,
    pool=True, curve=("loss", "val/psnr"),
    note="64², 48 training views per object, the 24-view spiral scored; cpu preset, batch 1. \"all\" pools the "
         "objects (a row appears there only when every object has it; the ablations ran on the pedestal). "
         "The paper's column is supplement Table 1 (bus, 512², 479 views) and its ablations: the ordering "
         "only.",
    out=str(HERE / "results"), workdirs="out/deepvoxels_runs")

if __name__ == "__main__":
    sys.exit(ex.main(EXPERIMENT, spec_path=__file__))
