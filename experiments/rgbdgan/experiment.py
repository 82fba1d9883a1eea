"""RGBD-GAN on the procedural car category at the cpu preset (32², batch 16): does each generator obey its
camera, with and without the 3D loss? One evaluation record per variant and seed.

    PYOPENGL_PLATFORM=egl .venv/bin/python experiments/rgbdgan/experiment.py run --main --lanes 2
    PYOPENGL_PLATFORM=egl .venv/bin/python experiments/rgbdgan/experiment.py run --lanes 2   # every variant
    .venv/bin/python experiments/rgbdgan/experiment.py report                                # from the records

Cost (measured, 2-core machine): 3,000 steps take 20–25 min per 2D-generator run (0.4 s a step) and
85 min per DeepVoxels-generator run (1.7 s a step); the measures a minute per run.

Data: `nvs_jax.data.generate("category", size=32, seed=0)`, 200 train cars, one random view each; the
GAN never sees a pose. Measures (`nvs_jax.rgbdgan_measures.run_measures`) on the same 48 generated
objects at the same commanded cameras for every run, so runs pair by object, and seed s of every
variant shares its batch order, so variants pair by seed: the azimuth a pose regressor reads
(trained once on the real train cars, its weights committed: `results/pose_regressor.msgpack`) against
the commanded one, mod 180° under its own front/back-blind fit, and its chance level (the same
readings against shuffled commands); the warp consistency of the pair (a, a + Δ) at +Δ and −Δ; the
camera change recovered from the RGBD pair; the object's depth. "Beats its own chance level" is a
sign-flip permutation test over the objects on the run's own two readings.

What it shows: camera-conditioned generators read closer to their commands than chance, with the 3D
loss or without it; the 3D loss's own effect on camera control is not separated (README.md).
"""

from __future__ import annotations

import sys
from pathlib import Path

from nvs_jax import experiment as ex

HERE = Path(__file__).resolve().parent
REGRESSOR = HERE / "results" / "pose_regressor.msgpack"
REGRESSOR_ID = "3b3607c1f9619abb"  # the committed weights: every recorded run was read by them
AZ, AZ_CHANCE = "az_err_mod180_aligned", "az_err_mod180_aligned_shuffled"


def _regressor(task):
    import numpy as np

    from nvs_jax import rgbdgan, rgbdgan_measures as rm

    tr = task.dataset("train")
    az, el = (np.asarray(a) for a in rgbdgan.angles_from_c2w(tr.c2w))
    params, rid = rm.cached_pose_regressor(tr.images, az, el, REGRESSOR)
    if rid != REGRESSOR_ID:
        raise SystemExit(f"{REGRESSOR}: pose regressor {rid}, not the {REGRESSOR_ID} that read every record; its "
                         "readings would not pair with theirs (restore the committed file)")
    return params, rid


def measure(scored, task, train_ds):
    """The camera-control measures of one trained run, its split-level SWD, and its sample row."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from nvs_jax import camera, rgbdgan_measures as rm

    spec, cfg, state = scored.spec, scored.model_cfg, scored.state
    predict = jax.jit(lambda st, inp: spec.predict(cfg, st, inp))

    def render(az, el, seeds):
        c2w = camera.spherical_pose_jax(jnp.asarray(az, jnp.float32), jnp.asarray(el, jnp.float32), cfg.camera_radius)
        pred = predict(state, {"tgt_c2w": c2w, "seed": jnp.asarray(seeds, jnp.int32)})
        return np.asarray(pred["image"]), np.asarray(pred["depth"])

    regressor, rid = _regressor(task)
    k = np.asarray(scored.dataset.intrinsics[0])
    per, extra = rm.run_measures(render, regressor, k, cfg.azimuth_range, cfg.elevation_range, cfg.camera_radius)
    rgb, _ = render(np.linspace(-np.pi, np.pi, 8, endpoint=False), np.zeros(8), np.zeros(8))
    return ex.Measured(per, {k2: v for k2, v in rm.DIRECTIONS.items() if k2 in per},
                       summary=dict(scored.evaluation.summary), unsummarised=rm.ANGLES,
                       meta={**extra, "pose_regressor": rid}, samples={"prediction": rgb})


def real_reference(task, split):
    """The regressor on the real test cars at their true cameras (the floor), their depth, and the SWD
    of the real train cars against them."""
    import jax
    import numpy as np

    from nvs_jax import metrics, rgbdgan, rgbdgan_measures as rm

    te, tr = task.dataset(split), task.dataset("train")
    regressor, rid = _regressor(task)
    az, el = (np.asarray(a) for a in rgbdgan.angles_from_c2w(te.c2w))
    per = rm.real_measures(regressor, te.images, te.depths, az, el)
    swd = np.asarray(metrics.sliced_wasserstein_distance(tr.images[:len(te.images)], te.images, key=jax.random.key(0)))
    return ex.Measured(per, {k: v for k, v in rm.DIRECTIONS.items() if k in per}, summary={"swd": float(swd.mean() * 1e3)},
                       unsummarised=rm.ANGLES, meta={"pose_regressor": rid})


def curriculum_train(spec, train_ds, workdir, train_cfg, model_cfg, val_ds, clean_ds):
    """`nvs_jax.rgbdgan_curriculum.fit`: the 3D loss off until the images follow the camera (checked
    every 250 steps by the committed pose regressor's permutation test on objects the measures never
    see), on from there."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from nvs_jax import camera, rgbdgan_curriculum as rc

    regressor, _ = _regressor(EXPERIMENT.tasks[0])
    compiled = {}  # one jitted predict per config, not one per check (each new jit would compile again)

    def follows(state, cfg):
        if cfg not in compiled:
            compiled[cfg] = jax.jit(lambda st, inp, cfg=cfg: spec.predict(cfg, st, inp))
        predict = compiled[cfg]

        def render(az, el, seeds):
            c2w = camera.spherical_pose_jax(jnp.asarray(az), jnp.asarray(el), cfg.camera_radius)
            return np.asarray(predict(state, {"tgt_c2w": c2w, "seed": jnp.asarray(seeds, jnp.int32)})["image"])
        return rc.camera_following(render, regressor, cfg.azimuth_range, cfg.elevation_range)

    fitted, meta = rc.fit(spec, train_ds, workdir, train_cfg, model_cfg, follows=follows, check_every=250,
                          val_ds=val_ds, preset="cpu")
    return fitted, train_ds, meta


CAMERA_MOTION = HERE / "results" / "geometry" / "camera_motion.json"


def pggan_camera_gain() -> float:
    """The PGGAN camera gain (`RGBDGANConfig.camera_gain`) of the row ``rgbdgan_pggan_camera_gain``, by a rule
    fixed before it was trained: of the gains `camera_motion.py` measured at initialisation, the one whose
    image motion (0.5 rad of azimuth over a new z) is nearest that of the StyleGAN embedding styling every
    level (``camera_levels`` 4, the embedding of ``rgbdgan_stylegan_camera_all``)."""
    import json

    if not CAMERA_MOTION.is_file():
        raise SystemExit(f"{CAMERA_MOTION}: missing; run experiments/rgbdgan/camera_motion.py first")
    rows = json.loads(CAMERA_MOTION.read_text())["rows"]
    target = next(r["ratio_mean"] for r in rows if r["generator"] == "stylegan" and r["camera_levels"] == 4
                  and r["camera_gain"] == 1.0)
    pggan = [r for r in rows if r["generator"] == "pggan"]
    return float(min(pggan, key=lambda r: abs(r["ratio_mean"] - target))["camera_gain"])


def variant(name, label, fid=None, main=False):
    return ex.Row(name, name, label, {"tensorboard": False}, paper={"fid": fid} if fid else {}, main=main)


PGGAN_CAMERA_GAIN = pggan_camera_gain()
ROWS = (
    variant("rgbdgan_pggan", "PGGAN + 3D loss", 14.5, main=True),
    variant("rgbdgan_pggan_no3d", "PGGAN, camera, no 3D loss", main=True),
    variant("rgbdgan_stylegan", "StyleGAN + 3D loss", 13.5, main=True),
    variant("rgbdgan_stylegan_no3d", "StyleGAN, camera, no 3D loss", main=True),
    variant("rgbdgan_pggan_uncond", "PGGAN, unconditional", 16.7),
    variant("rgbdgan_stylegan_uncond", "StyleGAN, unconditional", 15.5),
    variant("rgbdgan_stylegan_no_floor", "StyleGAN + 3D loss, no depth floor"),
    variant("rgbdgan_stylegan_no_occlusion", "StyleGAN + 3D loss, no occlusion masking"),
    variant("rgbdgan_hologan", "HoloGAN-like", 33.5),
    variant("rgbdgan_deepvoxels_no3d", "DeepVoxels (opacity)", 28.6),
    variant("rgbdgan_deepvoxels", "DeepVoxels (opacity) + 3D loss", 31.2),
    variant("rgbdgan_deepvoxels_softmax", "DeepVoxels (softmax) + 3D loss"),
    # beyond the paper: each sample's opacity pushed to empty or opaque (`rgbdgan.opacity_prior`, λ 10)
    variant("rgbdgan_deepvoxels_binary", "DeepVoxels (opacity) + 3D loss, opacities pushed to 0 or 1 (beyond the paper)"),
    # beyond the paper (issue of the geometry study): L_3D shapes the depth only, the camera-contrast term the images
    variant("rgbdgan_stylegan_contrast", "StyleGAN + 3D loss on depth + camera contrast (beyond the paper)"),
    # beyond the paper: the mapping and camera MLPs at G's learning rate (the official 1e-5 is 100x below it)
    ex.Row("rgbdgan_stylegan_fast_mapping", "rgbdgan_stylegan",
           "StyleGAN + 3D loss, mapping and camera MLPs at G's rate (beyond the paper)",
           {"tensorboard": False, "lr_mapping": 1e-3}),
    # beyond the paper: the camera MLP styles all four synthesis levels (official: 4² and 8²), which at init
    # moves the image as much with 0.5 rad of azimuth as with a new z (`camera_motion.py`; official ~0.55)
    ex.Row("rgbdgan_stylegan_camera_all", "rgbdgan_stylegan",
           "StyleGAN + 3D loss, the camera styles every level (beyond the paper)",
           {"tensorboard": False, "camera_levels": 4}),
    # beyond the paper: PGGAN's camera code scaled so that at init it moves the image as much as the StyleGAN
    # embedding above does (`pggan_camera_gain`; official PGGAN ~0.55 of a new z)
    ex.Row("rgbdgan_pggan_camera_gain", "rgbdgan_pggan",
           "PGGAN + 3D loss, the camera code's gain raised (beyond the paper)",
           {"tensorboard": False, "camera_gain": PGGAN_CAMERA_GAIN}),
    # beyond the paper: that gain, and L_3D shaping the depth only (no gradient to the RGB, which at the flat
    # initial depth points toward images that ignore the camera: the probe)
    ex.Row("rgbdgan_pggan_camera_gain_depth3d", "rgbdgan_pggan",
           "PGGAN, the camera code's gain raised, 3D loss on depth only (beyond the paper)",
           {"tensorboard": False, "camera_gain": PGGAN_CAMERA_GAIN, "rgb_grad_3d": False}),
    # the faithful long run of PGGAN (one seed): the official 32² stage is ~100k steps with the 3D loss on from
    # step ~2k; 30,000 steps, as StyleGAN's (`results/geometry/long_run/`), checkpoints every 2,000 for
    # `trajectory.py`
    ex.Row("rgbdgan_pggan_long", "rgbdgan_pggan", "PGGAN + 3D loss, 30,000 steps (the official 32² schedule)",
           {"tensorboard": False, "warmup": 2000 / 30000, "ckpt_every": 2000, "keep": 16, "eval_every": 2000},
           steps=30000),
    # beyond the paper: the same embedding, L_3D shaping the depth only (no gradient to the RGB), switched on
    # once the images follow the camera (`nvs_jax.rgbdgan_curriculum`)
    ex.Row("rgbdgan_stylegan_curriculum", "rgbdgan_stylegan",
           "StyleGAN, camera styles every level, 3D loss on depth from when the images follow the camera (beyond "
           "the paper)", {"tensorboard": False, "camera_levels": 4, "rgb_grad_3d": False}, train=curriculum_train),
)
CLAIMS = tuple(
    ex.Claim(f"the 3D loss improves camera control ({g})", f"rgbdgan_{g}", f"rgbdgan_{g}_no3d",
             (AZ, "cons_gap", "pose_rec_err")) for g in ("pggan", "stylegan", "deepvoxels")
) + tuple(
    ex.Claim(f"{v[8:]} obeys its camera (beats its own chance level)", v, v, (AZ,), chance={AZ: AZ_CHANCE},
             per_seed=True)
    for v in ("rgbdgan_pggan", "rgbdgan_stylegan", "rgbdgan_deepvoxels", "rgbdgan_pggan_no3d", "rgbdgan_stylegan_no3d",
              "rgbdgan_deepvoxels_no3d", "rgbdgan_stylegan_no_floor", "rgbdgan_stylegan_no_occlusion",
              "rgbdgan_stylegan_contrast", "rgbdgan_stylegan_fast_mapping", "rgbdgan_stylegan_camera_all",
              "rgbdgan_pggan_camera_gain", "rgbdgan_pggan_camera_gain_depth3d", "rgbdgan_stylegan_curriculum",
              "rgbdgan_deepvoxels_binary",
              "rgbdgan_pggan_uncond", "rgbdgan_stylegan_uncond")  # the unconditional rows: the negative control
) + (
    ex.Claim("the depth floor prevents collapsed depth", "rgbdgan_stylegan", "rgbdgan_stylegan_no_floor", ("valid_fwd",)),
    ex.Claim("the depth floor keeps the background behind", "rgbdgan_stylegan", "rgbdgan_stylegan_no_floor",
             ("bg_nearer",)),
    ex.Claim("occlusion-aware masking matters", "rgbdgan_stylegan", "rgbdgan_stylegan_no_occlusion", (AZ, "cons_gap")),
    ex.Claim("the camera contrast improves geometry over the 3D loss alone", "rgbdgan_stylegan_contrast",
             "rgbdgan_stylegan", (AZ, "pose_rec_err", "bg_nearer")),
    ex.Claim("a faster camera pathway improves geometry over the official rate", "rgbdgan_stylegan_fast_mapping",
             "rgbdgan_stylegan", (AZ, "pose_rec_err", "bg_nearer")),
    ex.Claim("the camera styling every level improves geometry over the official embedding",
             "rgbdgan_stylegan_camera_all", "rgbdgan_stylegan", (AZ, "pose_rec_err", "bg_nearer")),
    ex.Claim("a raised camera gain improves PGGAN's geometry over the official embedding", "rgbdgan_pggan_camera_gain",
             "rgbdgan_pggan", (AZ, "pose_rec_err", "bg_nearer")),
    ex.Claim("the 3D loss on depth only improves the raised-gain PGGAN's geometry", "rgbdgan_pggan_camera_gain_depth3d",
             "rgbdgan_pggan_camera_gain", (AZ, "pose_rec_err", "bg_nearer")),
    ex.Claim("binary opacities improve the voxel generator's geometry", "rgbdgan_deepvoxels_binary",
             "rgbdgan_deepvoxels", (AZ, "pose_rec_err", "bg_nearer")),
    ex.Claim("the curriculum improves geometry over the camera styling every level", "rgbdgan_stylegan_curriculum",
             "rgbdgan_stylegan_camera_all", (AZ, "pose_rec_err", "bg_nearer")),
)

EXPERIMENT = ex.Experiment(
    name="rgbdgan", title="RGBD-GAN on the procedural car category, cpu preset",
    rows=ROWS, references=(ex.Reference("ref_real", "real images (the regressor's floor)", real_reference),),
    claims=CLAIMS, measure=measure, steps=3000, seeds=(0, 1, 2), split="test",
    tasks=(ex.Task("category cars (32², 48 generated objects)", path=str(HERE / "data"),
                   generate=dict(family="category", size=32, seed=0)),),
    columns=(ex.Column("swd", "SWD×10³", 1), ex.Column(AZ, "azimuth err mod 180°", 1),
             ex.Column(AZ_CHANCE, "chance", 1, best=False), ex.Column("az_err_mod180", "folded (full-circle fit)", 1),
             ex.Column("flipped", "flip rate"), ex.Column("el_err", "elevation err", 1),
             ex.Column("cons_gap", "consistency gap (rev − fwd)", 4), ex.Column("valid_fwd", "valid share"),
             ex.Column("pose_rec_err", "recovered-Δ err °", 1), ex.Column("fg_depth_median", "fg depth median", best=False),
             ex.Column("bg_nearer", "bg nearer")),
    curve=("val/swd", "loss/g_3d", "val/depth_std_per_image"),
    note="32², 3,000 steps per run (cpu preset, batch 16); measures on 48 generated objects at commanded cameras "
         "(Δ = 0.5 rad). A count in brackets: the seeds whose records carry the column (the unconditional seed 0 "
         "runs were read only by an earlier regressor, with the folded error). The paper's FID (ShapeNet car, "
         "128², Table 1) is another metric, data and scale.",
    out=str(HERE / "results"), workdirs="out/rgbdgan_runs", samples=8, step_digits=2)

if __name__ == "__main__":
    sys.exit(ex.main(EXPERIMENT, spec_path=__file__))
