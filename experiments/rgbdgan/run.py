"""RGBD-GAN on the procedural car category at the cpu preset (32², batch 16), one evaluation record per
variant and seed, with camera control measured (`nvs_jax.rgbdgan_measures`).

    PYOPENGL_PLATFORM=egl python experiments/rgbdgan/run.py --main        # PGGAN / StyleGAN ± the 3D loss
    PYOPENGL_PLATFORM=egl python experiments/rgbdgan/run.py [--variants rgbdgan_pggan,...] [--seeds 0,1,2]
        [--steps 3000]
    python experiments/rgbdgan/run.py --report-only                       # tables from the records

Data: ``--data`` (generated on first use: `nvs_jax.data.generate("category", ..., size=32)`, 200 train
cars, one random view each). Every run trains with `nvs_jax.train.fit` (``--workdirs/VARIANT/seedS``,
resumable) and writes its record (``--out/runs/VARIANT/seedS/``: ``metrics.json`` + ``per_example.csv``,
`nvs_jax.results`) as soon as it is measured; a rerun skips what is recorded.

Measures, on the same N generated objects for every run (object i = latent seed 10,000 + i, at a
commanded camera drawn once from the data's prior, rng 0) — per example, so that two runs are paired:

* ``az_err_mod180`` / ``az_err`` / ``flipped`` / ``el_err``: the pose a regressor reads from the image
  (`rgbdgan_measures.fit_pose_regressor`, trained once on the *real* train split's ground-truth cameras;
  its weights are committed, ``--regressor``) against the commanded camera, after the best global sign and offset (`pose_accuracy`);
  ``az_err_mod180_shuffled``: the same with the commands permuted (8 permutations averaged per object:
  the chance level of this run). Each record names its regressor (``pose_regressor``, a hash of its
  weights); a claim on these measures between rows read by different regressors is reported as not
  paired instead of being computed. ``az_err_mod180`` folds the error of the full-circle fit, which
  is biased when about half the images are flipped; records written since carry
  ``az_err_mod180_aligned`` (the mod-180 error under its own front/back-blind fit) and its
  ``_shuffled`` chance, and the read and commanded angles (``pred_az``, ``pred_el``, ``cmd_az``,
  ``cmd_el``, degrees), which `remeasure_pose.py` also writes for older runs whose work dirs are here
  (``pose_mod180_aligned.json``, merged into those records when read). The table and the claims read the
  aligned error over the seeds that carry it, and the folded one only where a row has none (`AZ`);
* ``cons_rgb_fwd`` / ``cons_rgb_rev`` / ``cons_gap`` / ``valid_fwd``: the warp consistency of view a and
  view a + Δ (Δ = 0.5 rad) judged at the commanded +Δ and the reversed −Δ (foreground only), their
  difference (positive: the commanded direction explains the pair better) and the valid share;
* ``pose_rec_err``: |Δ recovered from the RGBD pair − Δ| in degrees (`pose_tools.recover_azimuth`);
* ``fg_depth_median``, ``bg_nearer``: the object's median depth and whether the background is nearer;
* summary only: SWD × 10³ against the test images (the model's evaluator), the fitted sign and offset.

Reference records (non-learned, seed 0): ``ref_real`` — the regressor on the real test images against
their true cameras (the floor of the pose measures) and their real depth statistics; the SWD of real
train against real test images is in its summary. Findings (`nvs_jax.results.finding`, two-level paired
bootstrap over the objects and seeds; "held" only when the interval excludes zero): the 3D loss improves
camera control for each generator, a conditional generator beats its own chance level, the depth floor
and the occlusion-aware masking matter. Writes ``results.md`` / ``.json``, ``findings.md`` / ``.json`` and
from the work dirs, for every recorded run found there, ``samples_VARIANT.png`` (seed 0; other seeds
``samples_VARIANT_seedS.png``: four latents swept over eight azimuths and five elevations, RGB and depth
rows) and ``turntable_VARIANT[_seedS].gif``, and ``curves.png``
(validation SWD, the 3D loss and the depth spread against the step, every seed).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
# (variant, label, the paper's FID on ShapeNet car at 128², Table 1 — another metric, data and scale)
VARIANTS = [
    ("rgbdgan_pggan_uncond", "PGGAN, unconditional", 16.7),
    ("rgbdgan_pggan_no3d", "PGGAN, camera, no 3D loss", None),
    ("rgbdgan_pggan", "PGGAN + 3D loss", 14.5),
    ("rgbdgan_stylegan_uncond", "StyleGAN, unconditional", 15.5),
    ("rgbdgan_stylegan_no3d", "StyleGAN, camera, no 3D loss", None),
    ("rgbdgan_stylegan", "StyleGAN + 3D loss", 13.5),
    ("rgbdgan_stylegan_no_floor", "StyleGAN + 3D loss, no depth floor", None),
    ("rgbdgan_stylegan_no_occlusion", "StyleGAN + 3D loss, no occlusion masking", None),
    ("rgbdgan_hologan", "HoloGAN-like", 33.5),
    ("rgbdgan_deepvoxels_no3d", "DeepVoxels (opacity)", 28.6),
    ("rgbdgan_deepvoxels", "DeepVoxels (opacity) + 3D loss", 31.2),
    ("rgbdgan_deepvoxels_softmax", "DeepVoxels (softmax) + 3D loss", None),
]
LABEL = {v: lab for v, lab, _ in VARIANTS} | {"ref_real": "real images (the regressor's floor)"}
PAPER_FID = {v: f for v, _, f in VARIANTS}
MAIN = ["rgbdgan_pggan", "rgbdgan_pggan_no3d", "rgbdgan_stylegan", "rgbdgan_stylegan_no3d"]
TRAIN_ORDER = MAIN + [v for v, _, _ in VARIANTS if v not in MAIN]
DELTA = 0.5
NUM_OBJECTS = 48
METRICS = {"az_err_mod180": "min", "az_err": "min", "flipped": "min", "el_err": "min", "az_err_mod180_shuffled": "min",
           "az_err_mod180_aligned": "min", "az_err_mod180_aligned_shuffled": "min", "cons_rgb_fwd": "min", "cons_rgb_rev": "min", "cons_gap": "max", "valid_fwd": "max", "pose_rec_err": "min",
           "fg_depth_median": "min", "bg_nearer": "min"}
# The measures read by the pose regressor: two runs are paired on them only when one regressor read both.
POSE_METRICS = ("az_err_mod180", "az_err", "flipped", "el_err", "az_err_mod180_shuffled", "az_err_mod180_aligned",
                "az_err_mod180_aligned_shuffled")
# The azimuth error the claims and the table read: the mod-180 error under its own front/back-blind fit,
# over the seeds whose records carry it (from the run or from `remeasure_pose.py`'s re-read); a claim
# whose two rows have no such seed falls back to the folded error of the full-circle fit, over all seeds.
AZ, AZ_CHANCE = "az_err_mod180_aligned", "az_err_mod180_aligned_shuffled"
FOLDED = {AZ: "az_err_mod180", AZ_CHANCE: "az_err_mod180_shuffled"}
ANGLES = ("pred_az", "pred_el", "cmd_az", "cmd_el")  # per-example data for later fits, not metrics
# (claim, A, metric of A, B, metric of B, direction): "A is better than B"
CLAIMS = []
for gen in ("pggan", "stylegan", "deepvoxels"):
    a, b = f"rgbdgan_{gen}", f"rgbdgan_{gen}_no3d"
    CLAIMS += [(f"the 3D loss improves camera control ({gen})", a, m, b, m, METRICS[m])
               for m in (AZ, "cons_gap", "pose_rec_err")]
for v in ("rgbdgan_pggan", "rgbdgan_stylegan", "rgbdgan_deepvoxels", "rgbdgan_pggan_no3d", "rgbdgan_stylegan_no3d",
          "rgbdgan_deepvoxels_no3d", "rgbdgan_stylegan_no_floor", "rgbdgan_stylegan_no_occlusion"):
    CLAIMS.append((f"{v[8:]} obeys its camera (beats its own chance level)", v, AZ, v, AZ_CHANCE, "min"))
CLAIMS += [
    ("the depth floor prevents collapsed depth", "rgbdgan_stylegan", "valid_fwd", "rgbdgan_stylegan_no_floor",
     "valid_fwd", "max"),
    ("the depth floor keeps the background behind", "rgbdgan_stylegan", "bg_nearer", "rgbdgan_stylegan_no_floor",
     "bg_nearer", "min"),
    ("occlusion-aware masking matters (pose)", "rgbdgan_stylegan", AZ, "rgbdgan_stylegan_no_occlusion", AZ, "min"),
    ("occlusion-aware masking matters (consistency)", "rgbdgan_stylegan", "cons_gap", "rgbdgan_stylegan_no_occlusion",
     "cons_gap", "max"),
]


def _write(path: Path, content: str | bytes) -> None:
    from nvs_jax.io import atomic_write_bytes

    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, content.encode() if isinstance(content, str) else content)


def _fmt(x, digits=2):
    return "—" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


def pose_regressor(data: Path, cache: Path):
    """The pose regressor of the real train split's images and cameras (trained once, cached)."""
    import jax
    from flax import serialization

    from nvs_jax import rgbdgan, rgbdgan_measures as rm
    from nvs_jax.data import load_dataset

    if cache.is_file():
        return serialization.msgpack_restore(cache.read_bytes())
    tr = load_dataset(data, "train")
    az, el = (np.asarray(a) for a in rgbdgan.angles_from_c2w(tr.c2w))
    params = rm.fit_pose_regressor(tr.images, az, el, key=jax.random.key(0), steps=1500)
    params = jax.device_get(params)
    _write(cache, serialization.msgpack_serialize(params))
    return params


def regressor_id(cache: Path) -> str:
    """The pose regressor's identity, recorded with every measured run: the SHA-256 of its saved weights
    (first 16 hex digits). The same code, data and key retrained on another machine reads the same floor
    but other per-image angles, so pose measures from two regressors are not paired."""
    import hashlib

    return hashlib.sha256(cache.read_bytes()).hexdigest()[:16]


def commanded_cameras(cfg, n: int):
    """The N commanded cameras (azimuth, elevation) every run is measured at: uniform over the prior."""
    rng = np.random.default_rng(0)
    az = rng.uniform(cfg.azimuth_range[0], cfg.azimuth_range[1], n)
    el = rng.uniform(cfg.elevation_range[0], cfg.elevation_range[1], n)
    return az.astype(np.float32), el.astype(np.float32)


def read_pose(regressor, rgb, az, el):
    """The regressor's reading of generated images at commanded cameras: the read angles, `pose_accuracy`
    and its chance level (8 permutations, rng 1), the same for every run."""
    from nvs_jax import rgbdgan_measures as rm

    pa, pe = rm.predict_pose(regressor, rgb)
    acc = rm.pose_accuracy(pa, pe, az, el)
    shuf = rm.shuffled_pose_accuracy(pa, pe, az, el, rng=np.random.default_rng(1), permutations=8)
    return pa, pe, acc, shuf


def measure(spec, cfg, state, regressor, intrinsics, n: int = NUM_OBJECTS) -> tuple[dict, dict]:
    """Per-object measures of one trained run (see the module docstring) and its summary extras."""
    import jax.numpy as jnp

    from nvs_jax import camera, pose_tools, rgbdgan_measures as rm

    render = _renderer(spec, cfg, state)
    seeds = np.arange(10_000, 10_000 + n)
    az, el = commanded_cameras(cfg, n)
    rgb1, d1 = render(az, el, seeds)
    rgb2, d2 = render(az + DELTA, el, seeds)
    pa, pe, acc, shuf = read_pose(regressor, rgb1, az, el)
    c2w1 = np.asarray(camera.spherical_pose_jax(jnp.asarray(az), jnp.asarray(el), cfg.camera_radius))
    m1, m2 = rm.foreground_mask(rgb1), rm.foreground_mask(rgb2)
    cons = rm.consistency_forward_reversed(rgb1, d1, rgb2, d2, intrinsics, c2w1, DELTA, mask1=m1, mask2=m2)
    rec = np.array([abs(pose_tools.recover_azimuth(rgb1[i], d1[i], rgb2[i], d2[i], intrinsics, c2w1[i]).delta - DELTA)
                    for i in range(n)])
    bg = rm.background_nearer_rate(d1, m1)
    fg_med = rm.depth_percentiles(d1, m1, q=(50.0,))[:, 0]
    per = {"index": np.arange(n), "az_err_mod180": acc["azimuth_error_mod180_deg"], "az_err": acc["azimuth_error_deg"],
           "flipped": acc["flipped"].astype(np.float64), "el_err": acc["elevation_error_deg"],
           "az_err_mod180_shuffled": _shuffled_per_example(shuf, n),
           "cons_rgb_fwd": cons["forward"]["rgb_error"], "cons_rgb_rev": cons["reversed"]["rgb_error"],
           "cons_gap": cons["rgb_difference"], "valid_fwd": cons["forward"]["valid_fraction"],
           "pose_rec_err": np.rad2deg(rec), "fg_depth_median": fg_med,
           "bg_nearer": np.where(bg["defined"], bg["nearer"].astype(np.float64), np.nan),
           **_pose_columns(acc, shuf, pa, pe, az, el, n)}
    extra = {"pose_sign": int(acc["sign"]), "pose_offset_deg": float(acc["offset_deg"]),
             "pose_sign_mod180": int(acc["sign_mod180"]), "pose_offset_mod180_deg": float(acc["offset_mod180_deg"]),
             "forward_better_rate": float(cons["forward_better_rate"])}
    return per, extra


def _shuffled_per_example(shuf, n, key: str = "azimuth_error_mod180_deg"):
    """Each example's error against the permuted commands, averaged over the permutations: [N]."""
    return np.asarray(shuf[key], np.float64).reshape(-1, n).mean(0)


def _pose_columns(acc, shuf, pa, pe, az, el, n) -> dict:
    """The per-example columns that let a record be refitted later: the mod-180 error under its own
    front/back-blind fit (`pose_accuracy`'s ``azimuth_error_mod180_aligned_deg``) and its chance level,
    and the read and commanded angles in degrees."""
    deg = lambda a: np.rad2deg(np.asarray(a, np.float64))
    return {"az_err_mod180_aligned": acc["azimuth_error_mod180_aligned_deg"],
            "az_err_mod180_aligned_shuffled": _shuffled_per_example(shuf, n, "azimuth_error_mod180_aligned_deg"),
            "pred_az": deg(pa), "pred_el": deg(pe), "cmd_az": deg(az), "cmd_el": deg(el)}


def write_reference(data: Path, out: Path, regressor, rid: str | None = None) -> None:
    """``ref_real``: the regressor on the real test images (the floor), real depth statistics, real SWD."""
    import jax

    from nvs_jax import metrics, rgbdgan, rgbdgan_measures as rm
    from nvs_jax import results
    from nvs_jax.data import load_dataset

    rec = out / "runs" / "ref_real" / "seed0"
    if (rec / "metrics.json").is_file():
        return
    te, tr = load_dataset(data, "test"), load_dataset(data, "train")
    az, el = (np.asarray(a) for a in rgbdgan.angles_from_c2w(te.c2w))
    pa, pe = rm.predict_pose(regressor, te.images)
    acc = rm.pose_accuracy(pa, pe, az, el, align=False)
    shuf = rm.shuffled_pose_accuracy(pa, pe, az, el, rng=np.random.default_rng(1), permutations=8, align=False)
    fg = te.depths > 0
    bg = rm.background_nearer_rate(te.depths, fg)
    n = len(te.images)
    per = {"index": np.arange(n), "az_err_mod180": acc["azimuth_error_mod180_deg"], "az_err": acc["azimuth_error_deg"],
           "flipped": acc["flipped"].astype(np.float64), "el_err": acc["elevation_error_deg"],
           "az_err_mod180_shuffled": _shuffled_per_example(shuf, n),
           "fg_depth_median": rm.depth_percentiles(te.depths, fg, q=(50.0,))[:, 0],
           "bg_nearer": np.where(bg["defined"], bg["nearer"].astype(np.float64), np.nan),
           **_pose_columns(acc, shuf, pa, pe, az, el, n)}
    swd = np.asarray(metrics.sliced_wasserstein_distance(tr.images[:n], te.images, key=jax.random.key(0)))
    results.write_record(rec, model="ref_real", per_example=per, directions={k: METRICS[k] for k in per if k in METRICS},
                         summary={"swd": float(np.mean(swd) * 1e3)}, unsummarised=ANGLES, preset="cpu", step=0,
                         split="test", seed=0,
                         data=str(data.absolute()), pose_regressor=rid)


def _renderer(spec, cfg, state):
    """(azimuths [N], elevations [N], latent seeds [N]) -> (RGB [N, H, W, 3] in [0, 1], depth [N, H, W])."""
    import jax
    import jax.numpy as jnp

    from nvs_jax import camera

    predict = jax.jit(lambda st, inp: spec.predict(cfg, st, inp))

    def render(az, el, seeds):
        c2w = camera.spherical_pose_jax(jnp.asarray(az, jnp.float32), jnp.asarray(el, jnp.float32),
                                        cfg.camera_radius)
        pred = predict(state, {"tgt_c2w": c2w, "seed": jnp.asarray(seeds, jnp.int32)})
        return np.asarray(pred["image"]), np.asarray(pred["depth"])

    return render


def _depth_rows(depth: np.ndarray) -> np.ndarray:
    from nvs_jax import visual

    return np.stack([visual.colorize_depth(d, 0.5, 1.5) for d in depth])


def sample_grid(render, cfg, path: Path, seeds=(0, 1, 2, 3), num_az=8, num_el=5) -> None:
    """Fixed latents swept over azimuth (elevation 0) and over the prior's elevation range (azimuth 0):
    RGB and depth rows (depth shaded on [0.5, 1.5], near is bright). ``render``: `_renderer`'s."""
    from nvs_jax import visual

    az = np.linspace(-np.pi, np.pi, num_az, endpoint=False)
    el = np.linspace(cfg.elevation_range[0], cfg.elevation_range[1], num_el)
    rows = {}
    for s in seeds:
        rgb, d = render(az, np.zeros(num_az), np.full(num_az, s))
        rows[f"azimuth rgb {s}"], rows[f"azimuth depth {s}"] = rgb, _depth_rows(d)
    for s in seeds:
        rgb, d = render(np.zeros(num_el), el, np.full(num_el, s))
        pad = num_az - num_el  # the elevation rows are shorter: fill with white
        white = np.ones((pad,) + rgb.shape[1:], np.float32)
        rows[f"elevation rgb {s}"] = np.concatenate([rgb, white])
        rows[f"elevation depth {s}"] = np.concatenate([_depth_rows(d), white])
    visual.save_png(path, visual.image_grid(rows))


def turntable(render, path: Path, seeds=(0, 1, 2, 3), frames=24, scale=2, fps=8) -> None:
    """A GIF of one azimuth turn at elevation 0 for fixed latents: an RGB row over a depth row.
    ``render``: `_renderer`'s."""
    import imageio.v3 as iio

    from nvs_jax import visual

    def up(x):
        return x.repeat(scale, axis=1).repeat(scale, axis=2)

    n = len(seeds)
    video = []
    for a in 2 * np.pi * np.arange(frames) / frames:
        rgb, d = render(np.full(n, a), np.zeros(n), np.asarray(seeds))
        video.append(visual.image_grid({"rgb": up(rgb), "depth": up(_depth_rows(d))}))
    _write(path, iio.imwrite("<bytes>", np.stack(video), extension=".gif", duration=1000.0 / fps, loop=0))


def learning_curves(workdirs: Path, variants, path: Path) -> None:
    """Validation SWD, the 3D loss and the per-image depth spread against the step, one line per seed,
    from each run's ``metrics.jsonl`` (nothing is written when no run has logged anything)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from nvs_jax import visual

    panels = [("val/swd", "validation SWD × 10³"), ("loss/g_3d", "3D loss (Eq. 5)"),
              ("val/depth_std_per_image", "depth std within an image")]
    fig, axes = plt.subplots(1, len(panels), figsize=(5 * len(panels), 3.6))
    drawn = False
    for c, v in enumerate(variants):
        seeds = []
        for seed_dir in sorted((workdirs / v).glob("seed*")):
            log = seed_dir / "metrics.jsonl"
            if not log.is_file():
                continue
            rows = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
            seeds.append(seed_dir.name.removeprefix("seed"))
            for ax, (key, _) in zip(axes, panels):
                pts = [(r["step"], r[key]) for r in rows if key in r and np.isfinite(r[key])]
                if pts:
                    x, y = zip(*pts)
                    ax.plot(x, y, color=f"C{c}", alpha=0.8, lw=1, marker=".", ms=3)
                    drawn = True
        if seeds:  # one legend entry per variant, naming the seeds drawn
            axes[0].plot([], [], color=f"C{c}", marker=".", label=f"{LABEL.get(v, v)} (seed{'s' if len(seeds) > 1 else ''} {', '.join(seeds)})")
    for ax, (_, title) in zip(axes, panels):
        ax.set_title(title)
        ax.set_xlabel("step")
    axes[0].legend(fontsize=7)
    if drawn:
        visual.save_figure(fig, path)
    else:
        plt.close(fig)


def write_figures(out: Path, workdirs: Path, records: dict) -> None:
    """Sample grids and turntables of every recorded run whose work dir is here (``samples_VARIANT.png``
    for seed 0, ``samples_VARIANT_seedS.png`` for the others; likewise the turntables) and the learning
    curves of every run."""
    from nvs_jax import train

    for v, recs in records.items():
        if v.startswith("ref_"):
            continue
        for seed in sorted({r.get("seed") for r in recs if isinstance(r.get("seed"), int)}):
            wd = workdirs / v / f"seed{seed}"
            if not (wd / "config.json").is_file():
                continue
            spec, tc, mc, _ = train.load_run(wd)
            state = train.restore_state(spec, tc, mc, wd, None, train.make_mesh(0), "latest")
            render = _renderer(spec, mc, state)
            tag = v if seed == 0 else f"{v}_seed{seed}"
            sample_grid(render, mc, out / f"samples_{tag}.png")
            turntable(render, out / f"turntable_{tag}.gif")
    # The curves come from the work dirs' logs, which the records do not carry: a figure drawn from only
    # some of the recorded runs would silently replace one drawn from all of them, so it is kept instead.
    missing = [f"{v} seed {r['seed']}" for v, recs in records.items() if not v.startswith("ref_")
               for r in recs if isinstance(r.get("seed"), int)
               and not (workdirs / v / f"seed{r['seed']}" / "metrics.jsonl").is_file()]
    if missing and (out / "curves.png").is_file():
        print(f"curves.png kept: {len(missing)} recorded runs have no training log under {workdirs} "
              f"({', '.join(missing[:4])}{', ...' if len(missing) > 4 else ''})", flush=True)
    else:
        learning_curves(workdirs, [v for v in records if not v.startswith("ref_")], out / "curves.png")


def run_variant(name, seed, data, workdir, record, steps, progress, regressor, out, overrides=None,
                rid: str | None = None) -> dict:
    from nvs_jax import models, results, train
    from nvs_jax.data import load_dataset

    spec = models.get(name)
    tc, mc = train.resolve_config(spec, "cpu", {**(overrides or {}), "seed": str(seed),
                                               "progress": str(progress).lower(), "tensorboard": "false",
                                               "steps": str(steps)})
    t0 = time.perf_counter()
    fit = train.fit(spec, load_dataset(data, "train"), workdir, tc, mc, val_ds=load_dataset(data, "val"),
                    preset="cpu", data_path=data)
    train_time = time.perf_counter() - t0
    scored = train.score_run(workdir, data, "test", checkpoint="latest", keep_predictions=0)
    k = np.asarray(scored.dataset.intrinsics[0])
    per, extra = measure(spec, mc, scored.state, regressor, k)
    summary = {k2: v for k2, v in scored.evaluation.summary.items()}
    return results.write_record(record, model=name, per_example=per, directions={k2: METRICS[k2] for k2 in per
                                                                                  if k2 in METRICS},
                                summary=summary, unsummarised=ANGLES, preset="cpu", step=scored.step, split="test",
                                seed=seed,
                                data=str(Path(data).absolute()), train_time_s=train_time,
                                steps_per_second=float(fit.steps_per_second), resumed_from=int(fit.start_step),
                                delta=DELTA, overrides=dict(overrides or {}), pose_regressor=rid,
                                **extra)


def load_records(out: Path, steps: int) -> dict:
    from nvs_jax import results

    found = {}
    for m in list(LABEL):
        folder = out / "runs" / m
        recs = [results.read_record(d) for d in sorted(folder.glob("seed*")) if (d / "metrics.json").is_file()] \
            if folder.is_dir() else []
        recs = [r for r in recs if m.startswith("ref_") or r.get("step") == steps]
        if recs:
            found[m] = recs
    reread = out / "pose_mod180_aligned.json"
    if reread.is_file():  # `remeasure_pose.py`'s re-read of older runs: the same renders, read with the new fit
        runs = json.loads(reread.read_text())["runs"]
        for m, recs in found.items():
            for r in recs:
                rr = runs.get(m, {}).get(str(r.get("seed")))
                per = r["per_example_values"]
                if rr and rr["step"] == r.get("step") and AZ not in per:
                    for k in (AZ, AZ_CHANCE):
                        per[k] = np.asarray(rr["per_example"][k], np.float64)
                    r["aligned_from"] = reread.name
    return found


def _carrying(recs, metric):
    return [r for r in recs if metric in r["per_example_values"]]


def pose_claim(claim, records):
    """A claim on the azimuth error resolved to what the two rows' records hold: ``(claim with metric
    names, {row: records})`` — the aligned error over the seeds that carry it when both rows have one,
    else the folded error over all seeds (see `AZ`)."""
    name, a, ma, b, mb, d = claim
    if ma not in FOLDED and mb not in FOLDED:
        return claim, {a: records[a], b: records[b]}
    ra, rb = _carrying(records[a], ma), _carrying(records[b], mb)
    if ra and rb:
        return claim, {a: ra, b: rb}
    return (name, a, FOLDED.get(ma, ma), b, FOLDED.get(mb, mb), d), {a: records[a], b: records[b]}


def summarise(records: dict):
    from nvs_jax import results

    rows = []
    for m in LABEL:
        if m not in records:
            continue
        recs = records[m]
        table = results.seed_table([r["per_example_values"] for r in recs], list(METRICS))
        aligned = _carrying(recs, AZ)  # over the seeds that carry it
        if aligned and AZ not in table:
            table |= {k: v | {"of_seeds": len(aligned)} for k, v in
                      results.seed_table([r["per_example_values"] for r in aligned], [AZ, AZ_CHANCE]).items()}
        swd = [r["metrics"].get("swd", {}).get("mean") for r in recs]
        swd = [x for x in swd if x is not None]
        sps = [r.get("steps_per_second") for r in recs if r.get("steps_per_second")]
        rows.append({"model": m, "label": LABEL[m], "seeds": len(recs), "metrics": table,
                     "swd": (float(np.mean(swd)), float(np.std(swd, ddof=1)) if len(swd) > 1 else 0.0) if swd else None,
                     "step_time_s": float(np.median([1 / s for s in sps])) if sps else None,
                     "train_time_s": float(np.median([r["train_time_s"] for r in recs if r.get("train_time_s")]))
                     if any(r.get("train_time_s") for r in recs) else None,
                     "paper_fid": PAPER_FID.get(m)})
    claims, unpaired = paired_claims(records)
    found = []
    for c in claims:
        c, recs = pose_claim(c, records)
        found += results.claim_findings([c], {m: [r["per_example_values"] for r in rs] for m, rs in recs.items()})
    return rows, found, unpaired


def paired_claims(records: dict) -> tuple[list, list[dict]]:
    """`CLAIMS` less those on a pose measure whose two rows' records were read by different pose
    regressors (`regressor_id`; a record without one counts as one unnamed regressor, that of the
    records made before the id was recorded): those come back as ``{"claim", "a", "b", "regressors"}``."""
    keep, unpaired = [], []
    for c in CLAIMS:
        if c[1] not in records or c[3] not in records:
            continue
        c, recs = pose_claim(c, records)
        claim, a, ma, b, mb, _ = c
        rids = {m: {r.get("pose_regressor") for r in rs} for m, rs in recs.items()}
        pose = ma in POSE_METRICS or mb in POSE_METRICS
        if pose and len(rids[a] | rids[b]) > 1:
            unpaired.append({"claim": claim, "a": a, "b": b, "metric": ma,
                             "regressors": sorted(x or "unrecorded" for x in rids[a] | rids[b])})
        else:
            keep.append(c)
    return keep, unpaired


def per_seed_control(records: dict) -> list[dict]:
    """For each camera-conditioned run and seed: does this one run obey its camera? Its azimuth error
    mod 180° against its own shuffled-command chance level over the objects (one seed: a bootstrap over
    the objects alone). Shows what the pooled findings average away: which seeds learned control.
    The unconditional runs, read under their own fit, are the measure's negative control: with no
    camera input they cannot follow one, so their verdict must come out not separated."""
    from nvs_jax import results

    out = []
    for v in LABEL:
        if v.startswith("ref_") or v not in records:
            continue
        for r in sorted(records[v], key=lambda r: r.get("seed", 0)):
            per = r["per_example_values"]
            ma, mc = (AZ, AZ_CHANCE) if AZ in per else (FOLDED[AZ], FOLDED[AZ_CHANCE])
            if ma not in per or (v.endswith("_uncond") and ma != AZ):
                continue
            f = results.finding(f"{v} seed {r.get('seed')} obeys its camera", per[ma], per[mc], direction="min")
            out.append({"model": v, "seed": r.get("seed"), "metric": ma, "error": float(np.nanmean(per[ma])),
                        "chance": float(np.nanmean(per[mc])), **f})
    return out


def write_report(out: Path, rows, found, args, seeds_found=(), unpaired=()) -> None:
    cols = [(AZ, 1), (AZ_CHANCE, 1), ("az_err_mod180", 1), ("flipped", 2), ("el_err", 1), ("cons_gap", 4),
            ("valid_fwd", 2), ("pose_rec_err", 1), ("fg_depth_median", 2), ("bg_nearer", 2)]
    changed = (", with " + ", ".join(args.set) + " set on every trained run") if getattr(args, "set", None) else ""
    meta = Path(args.data) / "meta.json"
    side = json.loads(meta.read_text())["image_size"][0] if meta.is_file() else 32
    lines = [f"Category cars, {side}², {args.steps} steps per run (cpu preset, batch 16{changed}). Measures on {NUM_OBJECTS} "
             f"generated objects at commanded cameras (Δ = {DELTA} rad for the pairs); mean ± standard deviation "
             "across seeds. The paper's FID (ShapeNet car, 128², Table 1) is another metric, data and scale.", "",
             "Azimuth error mod 180°: under its own front/back-blind sign and offset, and its chance level (shuffled "
             "commands), over the seeds whose records carry it (their number in brackets when fewer); the folded "
             "column is the error of the full-circle fit folded to 180°, biased when about half the images read "
             "half a turn off, kept for the records that have nothing else.", "",
             "| run | seeds | SWD×10³ | azimuth err mod 180° | chance | folded (full-circle fit) | flip rate | "
             "elevation err | consistency gap (rev − fwd) | valid share | recovered-Δ err ° | fg depth median | "
             "bg nearer | step time | paper FID |",
             "|" + "---|" * 15]
    for r in rows:
        s = r["seeds"]
        cells = []
        for k, dig in cols:
            t = r["metrics"].get(k)
            k_seeds = t.get("of_seeds", s) if t is not None else s
            cell = "—" if t is None else (f"{_fmt(t['mean'], dig)} ± {_fmt(t['std_seeds'], dig)}" if k_seeds > 1
                                          else _fmt(t["mean"], dig))
            cells.append(cell + (f" ({k_seeds})" if t is not None and k_seeds < s else ""))
        swd = "—" if r["swd"] is None else (f"{r['swd'][0]:.1f} ± {r['swd'][1]:.1f}" if s > 1 else f"{r['swd'][0]:.1f}")
        step = "—" if r["step_time_s"] is None else f"{r['step_time_s']:.2f} s"
        fid = "—" if r["paper_fid"] is None else f"{r['paper_fid']}"
        seeds = "—" if r["model"].startswith("ref_") else str(s)
        lines.append(f"| {r['label']} | {seeds} | {swd} | " + " | ".join(cells) + f" | {step} | {fid} |")
    _write(out / "results.md", "\n".join(lines) + "\n")
    fl = ["| claim | A (metric) | B (metric) | A − B | 95 % interval | n | seeds A / B | verdict |", "|---|---|---|---|---|---|---|---|"]
    for f in found:
        fl.append(f"| {f['claim']} | {LABEL[f['a']]} ({f['metric_a']}) | {LABEL[f['b']]} ({f['metric_b']}) | "
                  f"{f['mean']:+.3g} | [{f['lo']:+.3g}, {f['hi']:+.3g}] | {f['n']} | {f['seeds_a']} / {f['seeds_b']} | "
                  f"**{f['verdict']}** |")
    for u in unpaired:
        fl.append(f"| {u['claim']} | {LABEL[u['a']]} ({u['metric']}) | {LABEL[u['b']]} ({u['metric']}) | — | — | — | — | "
                  f"**not paired**: read by different pose regressors ({', '.join(u['regressors'])}) |")
    if seeds_found:
        fl += ["", "Per run: each seed's azimuth error mod 180° against its own chance level (48 objects), under "
               "its own fit where the record carries it, else folded from the full-circle fit.", "",
               "| run | seed | fit | error ° | chance ° | error − chance [95 %] | verdict |",
               "|---|---|---|---|---|---|---|"]
        for f in seeds_found:
            fit = "own mod-180" if f["metric"] == AZ else "folded"
            name = LABEL[f["model"]] + (" (no camera input: the negative control)" if f["model"].endswith("_uncond") else "")
            fl.append(f"| {name} | {f['seed']} | {fit} | {f['error']:.1f} | {f['chance']:.1f} | "
                      f"{f['mean']:+.1f} [{f['lo']:+.1f}, {f['hi']:+.1f}] | **{f['verdict']}** |")
    _write(out / "findings.md", "\n".join(fl) + "\n")
    _write(out / "findings.json", json.dumps(found, indent=1))
    _write(out / "results.json", json.dumps({"args": vars(args), "rows": rows, "findings": found,
                                             "per_seed_control": list(seeds_found), "not_paired": list(unpaired)},
                                            indent=1,
                                            default=str))
    print("\n".join(lines))
    print("\n".join(fl))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default=str(HERE / "data"), help="category dataset (generated when missing)")
    p.add_argument("--out", default=str(HERE / "results"), help="records, tables, findings and figures")
    p.add_argument("--workdirs", default="out/rgbdgan_runs", help="one work dir per variant and seed")
    p.add_argument("--regressor", default=str(HERE / "results" / "pose_regressor.msgpack"),
                   help="the pose regressor's weights (trained on the real train split and saved here when "
                        "missing; the committed file keeps the pose measures of runs on different machines paired)")
    p.add_argument("--steps", type=int, default=3000, help="steps per run (the cpu preset's 3,000)")
    p.add_argument("--seeds", default="0,1,2", help="comma-separated training seeds")
    p.add_argument("--variants", default=",".join(TRAIN_ORDER), help="trained in this order")
    p.add_argument("--main", action="store_true", help="only " + ", ".join(MAIN))
    p.add_argument("--report-only", action="store_true", help="tables and findings from the records; no training")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--no-figures", action="store_true", help="skip the sample grids, turntables and curves")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                   help="config overrides for every trained run (e.g. lambda_3d=10 warmup=0.5), recorded in each "
                        "record; needs an --out and --workdirs of their own, away from the cpu-preset table")
    args = p.parse_args(argv)

    from nvs_jax import results

    chosen = MAIN if args.main else results.parse_names(args.variants, {v for v, _, _ in VARIANTS}, "--variants")
    seeds = results.parse_seeds(args.seeds)
    if args.steps < 1:
        raise SystemExit(f"--steps must be >= 1, got {args.steps}")
    overrides = {}
    for item in args.set:
        key, eq, value = item.partition("=")
        if not eq or not key:
            raise SystemExit(f"--set expects KEY=VALUE, got {item!r}")
        overrides[key] = value
    if overrides and (Path(args.out).resolve() == (HERE / "results").resolve()
                      or Path(args.workdirs).resolve() == Path("out/rgbdgan_runs").resolve()):
        raise SystemExit("--set changes the recipe: give it an --out and --workdirs other than the defaults")
    data, out = Path(args.data), Path(args.out)
    if not args.report_only:
        from nvs_jax.data import generate

        if not (data / "meta.json").is_file():
            generate("category", data, size=32, seed=0, progress=not args.no_progress)
        cache = Path(args.regressor)
        regressor, rid = pose_regressor(data, cache), regressor_id(cache)
        write_reference(data, out, regressor, rid)
        for seed in seeds:  # seed-major: a stopped run leaves complete seeds
            for v in chosen:
                rec = out / "runs" / v / f"seed{seed}"
                old = json.loads((rec / "metrics.json").read_text()) if (rec / "metrics.json").is_file() else {}
                if old.get("step") == args.steps:
                    print(f"== {v} seed {seed}: recorded", flush=True)
                    continue
                print(f"== {v} seed {seed}", flush=True)
                r = run_variant(v, seed, data, Path(args.workdirs) / v / f"seed{seed}", rec, args.steps,
                                not args.no_progress, regressor, out, overrides, rid)
                m = r["metrics"]
                print(f"   swd {m['swd']['mean']:.1f} az err mod 180 {m[AZ]['mean']:.1f}° "
                      f"(chance {m[AZ_CHANCE]['mean']:.1f}°) cons gap {m['cons_gap']['mean']:+.4f}", flush=True)
    records = load_records(out, args.steps)
    rows, found, unpaired = summarise(records)
    write_report(out, rows, found, args, per_seed_control(records), unpaired)
    if not args.no_figures:
        write_figures(out, Path(args.workdirs), records)
    return 0


if __name__ == "__main__":
    sys.exit(main())
