"""SynSin's Table 1 on nvs_jax's `room` data: every variant and baseline, same data, schedule and seeds.

    .venv/bin/python experiments/synsin/experiment.py run --main --lanes 2   # SynSin, Im2Im, w/ GT: 88 min measured
    .venv/bin/python experiments/synsin/experiment.py run --lanes 2          # every row, 3 seeds: ~6 h measured
    .venv/bin/python experiments/synsin/experiment.py report                 # tables and findings from the records

Cost (measured, 2-core machine shared with another job): 1,000 steps at the ``cpu`` preset (64², batch
4) take 1–22 min per row and seed (step time 0.06 s for pixel regression, 0.9 s for SynSin, 1.3 s for
hard z); the reference rows about a minute.

Data: `nvs_jax.data.generate("room")`, 40 rooms × 8 pairs at 64², seed 0: 32 rooms train, 4 validate, 4
held-out rooms (32 pairs) are scored. A room's pairs are consecutive in the split
(`nvs_jax.data.generation`), so pair i is in room i // 8: the findings count rooms, not pairs, as the
independent units, and seed s of every row shares its batch order (batches are drawn by (seed, step)),
so rows pair by seed.

What it shows: at this scale SynSin beats its appearance-flow baseline by a wide margin, its
ground-truth-depth upper bound and its renderer ablations are separated from it only on SSIM, and none
of the learned rows reaches the non-learned ground-truth-depth splat of the input (README.md).
"""

from __future__ import annotations

import sys
from pathlib import Path

from nvs_jax import experiment as ex

HERE = Path(__file__).resolve().parent
PAIRS_PER_ROOM = 8
METRICS = ("psnr", "psnr_vis", "psnr_invis", "ssim")


def paper(psnr_b, psnr_i, psnr_v, ssim_b, ssim_i, ssim_v):
    """The paper's Matterport3D row (Table 1)."""
    return {"psnr": psnr_b, "psnr_invis": psnr_i, "psnr_vis": psnr_v, "ssim": ssim_b, "ssim_invis": ssim_i,
            "ssim_vis": ssim_v}


def reference(kind: str):
    """A non-learned row scored by the models' evaluator on the task's held-out pairs."""

    def compute(task, split):
        from nvs_jax import evaluation, synsin, view_references

        ds = task.dataset(split)
        radius = synsin.variant_config("synsin", "cpu").splat_radius(ds.image_size[0])
        ev = evaluation.view_synthesis_evaluator(vis_masks=True, ssim_padding="zero")
        per = view_references.score_pairs(ds, kind, radius, ev)
        return ex.Measured(per, dict(ev.directions), pairs=ds.pairs, meta={"ssim_padding": "zero", "reference": True})

    return compute


ROWS = (
    ex.Row("synsin_small_footprint", "synsin_small_footprint", "SynSin (small ft)",
           paper=paper(21.14, 20.19, 21.84, 0.71, 0.70, 0.69)),
    ex.Row("synsin_hard_z", "synsin_hard_z", "SynSin (hard z)", paper=paper(21.08, 20.23, 21.70, 0.70, 0.70, 0.67)),
    ex.Row("synsin_rgb", "synsin_rgb", "SynSin (rgb)", paper=paper(20.64, 19.87, 21.21, 0.67, 0.69, 0.65)),
    ex.Row("synsin", "synsin", "SynSin", paper=paper(20.91, 19.80, 21.62, 0.71, 0.71, 0.70), main=True),
    ex.Row("synsin_gt_depth", "synsin_gt_depth", "SynSin (w/ GT)", paper=paper(22.65, 19.64, 26.19, 0.78, 0.71, 0.82),
           main=True),
    ex.Row("synsin_depth_supervised", "synsin_depth_supervised", "SynSin (sup. by GT)",
           paper=paper(21.59, 20.32, 22.46, 0.72, 0.71, 0.71)),
    ex.Row("im2im", "im2im", "Im2Im (appearance flow)", paper=paper(15.87, 16.20, 15.97, 0.53, 0.60, 0.48), main=True),
    ex.Row("im2im_pixels", "im2im_pixels", "pixel regression (L1)"),
    ex.Row("synsin_vox_unet", "synsin_vox_unet", "Vox w/ UNet", paper=paper(18.52, 17.85, 19.05, 0.57, 0.57, 0.57)),
    ex.Row("synsin_vox_ours", "synsin_vox_ours", "Vox w/ ours", paper=paper(20.62, 19.64, 21.22, 0.70, 0.69, 0.68)),
    ex.Row("synsin_released_noise", "synsin_released_noise", "SynSin (released noise init)"),
)
REFERENCES = (
    ex.Reference("ref_copy_input", "copy the input", reference("copy_input")),
    ex.Reference("ref_mean_colour", "the input's mean colour", reference("mean_colour")),
    ex.Reference("ref_gt_depth_splat_fill", "GT-depth splat of the input's RGB + mean-colour fill",
                 reference("gt_depth_splat_fill")),
    ex.Reference("ref_gt_depth_splat_fill_16", "the same splat through a 16² bottleneck (diagnostic)",
                 reference("gt_depth_splat_fill_16")),
    ex.Reference("ref_gt_depth_splat_fill_32", "the same splat through a 32² bottleneck (diagnostic)",
                 reference("gt_depth_splat_fill_32")),
)
CLAIMS = (
    ex.Claim("SynSin beats Im2Im", "synsin", "im2im", METRICS),
    ex.Claim("SynSin beats Vox w/ UNet", "synsin", "synsin_vox_unet", METRICS),
    ex.Claim("SynSin beats Vox w/ ours", "synsin", "synsin_vox_ours", METRICS),
    ex.Claim("the soft renderer beats hard z", "synsin", "synsin_hard_z", METRICS),
    ex.Claim("the soft renderer beats the small footprint", "synsin", "synsin_small_footprint", METRICS),
    ex.Claim("features beat rgb", "synsin", "synsin_rgb", METRICS),
    ex.Claim("GT depth is an upper bound", "synsin_gt_depth", "synsin", ("psnr", "psnr_vis", "ssim")),
    ex.Claim("depth supervision helps", "synsin_depth_supervised", "synsin", ("psnr", "psnr_vis", "ssim")),
    ex.Claim("SynSin w/ GT beats the GT-depth splat it is given", "synsin_gt_depth", "ref_gt_depth_splat_fill", METRICS),
    ex.Claim("the cpu preset's zero noise init beats the released one", "synsin", "synsin_released_noise", METRICS),
    ex.Claim("SynSin w/ GT beats its splat through g's 16² bottleneck", "synsin_gt_depth", "ref_gt_depth_splat_fill_16",
             METRICS),
    ex.Claim("SynSin beats copying the input", "synsin", "ref_copy_input", METRICS),
    ex.Claim("SynSin beats the input's mean colour", "synsin", "ref_mean_colour", METRICS),
    ex.Claim("Im2Im beats the input's mean colour", "im2im", "ref_mean_colour", METRICS),
    ex.Claim("Im2Im beats copying the input (its identity flow)", "im2im", "ref_copy_input", METRICS),
)

EXPERIMENT = ex.Experiment(
    name="synsin", title="SynSin (Table 1) on the room data, cpu preset",
    rows=ROWS, references=REFERENCES, claims=CLAIMS, steps=1000, seeds=(0, 1, 2), split="test",
    tasks=(ex.Task("room (64², 4 test rooms × 8 pairs)", path="out/data/room_synsin",
                   generate=dict(family="room", size=64, scenes=40, views=PAIRS_PER_ROOM, seed=0)),),
    columns=(ex.Column("psnr", "PSNR Both"), ex.Column("psnr_invis", "PSNR InVis"), ex.Column("psnr_vis", "PSNR Vis"),
             ex.Column("ssim", "SSIM Both", 3), ex.Column("ssim_invis", "SSIM InVis", 3),
             ex.Column("ssim_vis", "SSIM Vis", 3), ex.Column("abs_rel", "depth AbsRel", 3)),
    clusters=lambda index: index // PAIRS_PER_ROOM, curve=("loss/l1", "val/psnr"),
    note="cpu preset: 64², batch 4, 1,000 steps, no content loss. Mean ± standard deviation over seeds; the "
         "paper's column is its Matterport3D row (256², 50k steps): the ordering, not the values, compares.",
    out=str(HERE / "results"), workdirs="out/synsin_runs")

if __name__ == "__main__":
    sys.exit(ex.main(EXPERIMENT, spec_path=__file__))
