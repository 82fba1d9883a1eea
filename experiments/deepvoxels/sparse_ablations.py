"""DeepVoxels' ablations at the 10-view regime of `sparse.py`: the occlusion net, the grid, the view count
and pose noise (with and without joint refinement), each against DeepVoxels itself on three of its
objects, three seeds.

    PYOPENGL_PLATFORM=egl .venv/bin/python experiments/deepvoxels/sparse_ablations.py run --lanes 2
    .venv/bin/python experiments/deepvoxels/sparse_ablations.py report

The DeepVoxels row is `sparse.py`'s (its records are read from ``results/sparse``, never retrained
here), so each ablation pairs with it by seed. Objects: cube, chair, mug (a box, thin legs, a curved
handle; those `features.py` chose on val). The rows are the paper's ablations (Sec. 4, "Ablation
studies": no occlusion network, a coarser grid, fewer views, ±5° rotation noise on the training poses) at
the cpu preset's 2,000 steps; the 5-view row takes 5 of the 10 views evenly in view order and is
compared with nearest neighbour on the same 5 views as well as with DeepVoxels on all 10. Beyond the
paper, the noisy poses refined jointly with the model (`DeepVoxelsConfig.pose_refine`, its rate chosen
on val by `pose_lr.py`), with the rotation error before and after in its records.

Two sets of rows: the cpu preset's nets (the official blocks and the tanh GRU candidate, rows ``*_official``,
paired with sparse.py's ``deepvoxels`` row), and the compact nets the table was first measured with (paired
with sparse.py's ``deepvoxels_compact``). The joint refinement's rate was chosen on val with the compact nets.

Cost (measured in the records, 2-core machine): a DeepVoxels run ≈ 3–8 min per object and seed (the 8³
grid 2.6 min); each set's 45 runs ≈ 2 h on two lanes. The official set's joint-refinement row is not run yet.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

from nvs_jax import experiment as ex

HERE = Path(__file__).resolve().parent
DENSE = ex.load_module(HERE / "experiment.py")  # the 48-view spec's module: its view subsets, noise, references
SPARSE = ex.load(HERE / "sparse.py")
OBJECTS = ("cube", "chair", "mug")
IMAGE = ("psnr", "ssim")

# Two sets of rows, each against its own DeepVoxels row of sparse.py: the cpu preset's nets (the official
# blocks, the tanh GRU candidate; rows named ``*_official``), and the compact nets the table was first
# measured with, before `blocks.py` chose the official blocks (every compact ablation keeps its nets).
_DV = next(r for r in SPARSE.rows if r.name == "deepvoxels_compact")
_PRESET = next(r for r in SPARSE.rows if r.name == "deepvoxels")


def ablation(name, label, model="deepvoxels", *, fraction=1.0, noise=0.0, paper=None, train=None, base=_DV, **over):
    prepare = DENSE.views(fraction, noise) if fraction < 1.0 or noise > 0 else None
    return ex.Row(name, model, label, {**base.overrides, **over}, prepare=prepare, paper=paper or {}, train=train)


def joint_refined(spec, train_ds, workdir, train_cfg, model_cfg, val_ds, clean_ds):
    """Train with the training rotations refined jointly with the model (`DeepVoxelsConfig.pose_refine`,
    beyond the paper) and record their error against the clean poses, before and after; the row is
    then scored and referenced with the refined poses."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from nvs_jax import pose_tools, train

    result = train.fit(spec, train_ds, workdir, train_cfg, model_cfg, val_ds=val_ds, preset="cpu")
    v = jnp.asarray(jax.device_get(result.state.params["pose"]), jnp.float32)
    turned = np.asarray(jax.vmap(pose_tools.turn_camera)(jnp.asarray(train_ds.c2w), v))
    before = pose_tools.rotation_error_deg(train_ds.c2w, clean_ds.c2w)
    after = pose_tools.rotation_error_deg(turned, clean_ds.c2w)
    extra = {"rotation_error_deg_noisy": float(np.mean(before)), "rotation_error_deg_refined": float(np.mean(after)),
             "rotation_error_deg_noisy_median": float(np.median(before)),
             "rotation_error_deg_refined_median": float(np.median(after)),
             "rotation_error_deg_refined_per_view": [round(float(x), 4) for x in after],
             "pose_turn_deg": float(np.rad2deg(np.mean(np.linalg.norm(np.asarray(v), axis=-1))))}
    return result, dataclasses.replace(train_ds, c2w=turned), extra


POSE_LR = 3e-3  # the joint refinement's Adam rate, chosen on val by pose_lr.py (the largest of its three)


def _ablations(suffix="", label="", base=_DV):
    return (
        ablation(f"deepvoxels_no_occlusion{suffix}", f"DeepVoxels{label}, no occlusion net", "deepvoxels_no_occlusion",
                 base=base),
        ablation(f"deepvoxels_grid8{suffix}", f"DeepVoxels{label}, grid 8³ (D 16)", grid_resolution=8,
                 paper={"psnr": 30.13}, base=base),
        ablation(f"deepvoxels_views5{suffix}", f"DeepVoxels{label}, 5 of the 10 views", fraction=0.5, base=base),
        ablation(f"deepvoxels_noise5{suffix}", f"DeepVoxels{label}, training rotations ±5°", noise=5.0,
                 paper={"psnr": 23.33}, base=base),
        ablation(f"deepvoxels_noise5_joint{suffix}", f"DeepVoxels{label}, ±5°, rotations refined jointly with the model",
                 noise=5.0, train=joint_refined, pose_refine=True, pose_lr=POSE_LR, base=base))


ROWS = (
    dataclasses.replace(_PRESET, label="DeepVoxels (10 views, sparse.py's row: official blocks, tanh GRU)",
                        records=SPARSE.out),
    *_ablations("_official", " (official blocks, tanh)", _PRESET),
    dataclasses.replace(_DV, label="DeepVoxels (10 views, sparse.py's compact row)", records=SPARSE.out),
    *_ablations("", " (compact nets)"),
)
REFERENCES = (
    next(r for r in SPARSE.references if r.name == "ref_nn"),
    ex.Reference("ref_nn_views5", "nearest neighbour, 5 of the 10 views", DENSE.reference("nn", 0.5)),
)


def claim(text, a, b, metrics=IMAGE):
    return ex.Claim(text, a, b, metrics, per_task=True)


def _claims(dv, suffix="", nets=""):
    return (
        claim(f"the occlusion net helps{nets}", dv, f"deepvoxels_no_occlusion{suffix}", IMAGE + ("abs_rel",)),
        claim(f"a finer grid helps (16³ vs 8³){nets}", dv, f"deepvoxels_grid8{suffix}", IMAGE + ("abs_rel",)),
        claim(f"more views help (10 vs 5){nets}", dv, f"deepvoxels_views5{suffix}"),
        claim(f"pose noise hurts (0 vs ±5°){nets}", dv, f"deepvoxels_noise5{suffix}"),
        claim(f"joint pose refinement recovers ±5° noise{nets}", f"deepvoxels_noise5_joint{suffix}",
              f"deepvoxels_noise5{suffix}"),
        claim(f"DeepVoxels beats nearest neighbour{nets}", dv, "ref_nn"),
        claim(f"DeepVoxels on 5 views beats nearest neighbour on them{nets}", f"deepvoxels_views5{suffix}",
              "ref_nn_views5"))


CLAIMS = _claims("deepvoxels", "_official", " (official blocks)") + _claims("deepvoxels_compact", nets=" (compact nets)")

EXPERIMENT = ex.Experiment(
    name="deepvoxels_sparse_ablations", title="DeepVoxels' ablations at 10 training views, three objects, cpu preset",
    rows=ROWS, references=REFERENCES, claims=CLAIMS, steps=SPARSE.steps, seeds=SPARSE.seeds, split=SPARSE.split,
    tasks=tuple(t for t in SPARSE.tasks if t.name in OBJECTS),
    columns=SPARSE.columns, clusters=SPARSE.clusters, strata=SPARSE.strata,
    pool=True, curve=SPARSE.curve,
    note="64², 10 training views per object (sparse.py's data), the 24-view spiral scored; cpu preset, batch 1. "
         "\"all\" pools the three objects. The DeepVoxels rows are sparse.py's records.",
    out=str(HERE / "results" / "sparse_ablations"), workdirs="out/deepvoxels_sparse_ablations_runs")

if __name__ == "__main__":
    sys.exit(ex.main(EXPERIMENT, spec_path=__file__))
