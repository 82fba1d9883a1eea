"""The cross-model benchmark: SynSin, DeepVoxels and RGBD-GAN side by side on the same unseen cars.

    PYOPENGL_PLATFORM=egl .venv/bin/python experiments/compare/experiment.py run --lanes 2 --seeds 0
    PYOPENGL_PLATFORM=egl .venv/bin/python experiments/compare/experiment.py run --lanes 2   # 3 seeds
    .venv/bin/python experiments/compare/experiment.py report

The task (`nvs_jax.benchmark`): a novel view of a car none of the models saw, from posed source views.
Data: `generate("category", size=32, scenes=200, views=2, pair_azimuth=45, orbit=24)`: 180 training
cars, two views each within ±45° of azimuth of each other (SynSin's pairs; the GAN sees view 0 of each,
without its pose), and a held-out ``orbit`` split of 24 cars, each seen from 12 azimuths × 2 elevations
with exact depth; all of them are scored. A car's source is orbit view 0 (the
3-source rows add views 4 and 8, 120° apart); the targets are its other 21 views — the same targets
for every row — at 17.5°–180° from view 0.

Rows, each through its own paper's recipe at the cpu preset, 32² (RGBD-GAN's resolution):

* SynSin, trained on pairs of the training cars (3,000 steps), predicts each target from the source
  (and, as a diagnostic, the same network given the source's ground-truth depth);
* DeepVoxels, fitted per car on its 1 or 3 source views (`DV_STEPS` steps per car), renders the targets;
* RGBD-GAN (StyleGAN-like), trained on single images of the training cars (3,000 steps), reaches the
  task by inversion — beyond its paper: its latent z is fitted so that G(z, source camera) matches the
  source (`nvs_jax.rgbdgan_inversion`, 4 Adam starts × 200 steps), then G(z*, target camera) renders
  each target;
* references: copy the source (its RGBD); the nearest of 3 sources; the source's mean colour with a flat
  depth at the orbit's centre; the source's RGB
  splatted into the target with its ground-truth depth (`nvs_jax.render.splat`) and the source's
  background colour as fill; and, for the consistency column only, the targets' ground-truth RGBD.

Every row is scored by `nvs_jax.benchmark.score_views` on the same targets; findings pair targets and
resample cars (the clusters), seeds pair by index. Each record holds per target the offset from view 0
and per-offset columns (``psnr_obj_b<offset>``, NaN outside the bin) that the offset curves and
findings read, the time to train / fit / invert and to render a view.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

from nvs_jax import benchmark as bm
from nvs_jax import experiment as ex

HERE = Path(__file__).resolve().parent
DATA = "out/data/compare_cars"
HELD = 3  # the views of the 3-source layout are never targets, so every row scores the same targets
TARGETS = 2 * 12 - HELD  # per car
DV_STEPS = 800
# DeepVoxels is fitted per car, and its fits dominate the cost: it runs on the first DV_CARS unseen cars;
# every table and claim is repeated on them (`SUBSET`), where every row scored the same targets
DV_CARS = 12
SUBSET = (f"the {DV_CARS} cars DeepVoxels is fitted on", lambda index: np.asarray(index) // TARGETS < DV_CARS)
SAMPLE_VIEWS = (1, 2, 3, 6)  # car 0's targets in the grid: 30°, 60°, 90°, 180° from view 0
IMAGE = ("psnr", "psnr_obj", "ssim", "ssim_obj")
BINNED = tuple(f"psnr_obj_b{o}" for o in bm.OFFSET_LABELS)
SIZE = {"image_size": 32}
# The splat footprint (pixels) of the GT-depth reference, chosen on the val split's pairs (image PSNR of
# radius 0.5 / 0.75 / 1 / 1.5 / 2: 19.0 / 21.5 / 23.9 / 25.6 / 24.0 dB; SynSin's 4 px at 256² scales to
# 0.5 px here, which leaves most target pixels uncovered); SynSin renders through the same footprint.
SPLAT_RADIUS = 1.5
SYNSIN = {**SIZE, "min_depth": 0.5, "max_depth": 1.5, "depth_features": "16,32,64,128,128", "radius_px": SPLAT_RADIUS}
# The compact nets and the ReLU GRU candidate: the benchmark's DeepVoxels was fitted before the cpu preset took
# the official blocks and tanh (experiments/deepvoxels/blocks.py), and its records are those runs.
DEEPVOXELS = {**SIZE, "feature_size": 16, "grid_side": 0.8, "blocks": "compact", "gru_candidate": "relu",
              "num_devices": 1}


def task_of(task, sources: int = 1, cars: int | None = None):
    """The benchmark on ``task``'s orbit split with ``sources`` source views, on its first ``cars``
    cars (default all)."""
    ds = task.dataset("orbit")
    n = bm.orbit_layout(ds)[0]
    return bm.orbit_task(ds, sources, None if cars is None else range(min(cars, n)), held=HELD)


def example_index(t) -> np.ndarray:
    """Each pair's example index: car i's j-th target is i·TARGETS + j, whichever cars ``t`` holds."""
    first = np.searchsorted(t.instance, t.instance, side="left")  # instances are in orbit order
    return t.instance * TARGETS + (np.arange(len(t.instance)) - first)


def measured(t, image, depth, *, extra=None, meta=None, consistency=True, source=None):
    """The record of predictions ``image`` [P, H, W, 3] / ``depth`` [P, H, W] (or None) on task ``t``."""
    from nvs_jax.data import get_batch

    b = get_batch(t.pairs, np.arange(len(t.pairs)))
    per = bm.score_views(image, depth, b["tgt_image"], b["tgt_depth"])
    if depth is not None and consistency:
        per["consistency"] = bm.self_consistency(t, image, depth, b["intrinsics"], b["tgt_c2w"])
    for k, label in enumerate(bm.OFFSET_LABELS):
        per[f"psnr_obj_b{label}"] = np.where(t.bin_first == k, per["psnr_obj"], np.nan)
    per["offset"] = t.offset_first
    per.update(extra or {})
    per["index"] = example_index(t)
    directions = {k: ("min" if k.startswith(("abs_rel", "consistency", "seconds")) else "max")
                  for k in per if k not in ("offset", "index")}
    sel = [int(np.flatnonzero((t.instance == 0) & (t.target_view == v))[0]) for v in SAMPLE_VIEWS]
    samples = {"input": b["src_image"][sel] if source is None else source[sel], "target": b["tgt_image"][sel],
               "prediction": np.clip(np.asarray(image)[sel], 0, 1)}
    return ex.Measured(per, directions, pairs=t.pairs.pairs, meta=meta or {}, samples=samples,
                       unsummarised=("offset",))


# ------------------------------------------------------------------------------------------ references


def reference(kind: str, sources: int = 1):
    def compute(task, split):
        from nvs_jax import view_references
        from nvs_jax.data import get_batch

        t = task_of(task, sources)
        b = get_batch(t.pairs, np.arange(len(t.pairs)))
        t0 = time.perf_counter()
        if kind == "gt_rgbd":
            m = measured(t, b["tgt_image"], b["tgt_depth"])
            keep = {k: m.per_example[k] for k in ("index", "consistency", "offset")}
            return ex.Measured(keep, {"consistency": "min"}, pairs=t.pairs.pairs, meta={"reference": True},
                               unsummarised=("offset",))
        if kind == "gt_depth_splat_fill":
            image, depth = splat_with_depth(b, SPLAT_RADIUS)
        else:
            image = np.asarray(view_references.synsin_reference(b, kind, 0.0))
            # copying the source copies its RGBD; the mean colour comes with a flat depth at the orbit's
            # centre (the camera distance): the depth a model that knows nothing of the shape renders
            depth = (np.asarray(b["src_depth"]) if kind == "copy_input" else
                     np.full(b["tgt_depth"].shape, float(t.pairs.meta.get("camera_distance", 1.0)), np.float32))
        sec = (time.perf_counter() - t0) / len(t.pairs)
        return measured(t, image, depth, meta={"reference": True, "seconds_per_view": sec})

    return compute


def splat_with_depth(b, radius: float):
    """The source's RGB splatted into the target with its ground-truth depth (footprint ``radius`` px,
    K = 16, γ = 1, alpha compositing, as `view_references`), the uncovered pixels filled with the
    source's background colour (the mean over its no-surface pixels: the cars stand in empty space), and
    the splatted depth."""
    from nvs_jax.view_references import splat_source

    src, sd = np.asarray(b["src_image"]), np.asarray(b["src_depth"])
    bg = (sd == 0)[..., None]  # the source's background colour: the fill of the uncovered pixels
    fill = (np.sum(src * bg, axis=(1, 2)) / np.maximum(np.sum(bg, axis=(1, 2)), 1))[:, None, None]
    r = splat_source(b, radius)
    image = np.asarray(r.features + (1.0 - r.alpha[..., None]) * fill)
    # depth where the splat covers at least half a pixel, normalised by the coverage; none elsewhere
    depth = np.where(np.asarray(r.alpha) > 0.5, np.asarray(r.depth) / np.maximum(np.asarray(r.alpha), 1e-6), 0.0)
    return image, depth


# ------------------------------------------------------------------------------------------ learned rows


def synsin_score(workdir, task, split, train_ds, seed):
    from nvs_jax import train

    t = task_of(task)
    pred, info = train.predict_dataset(workdir, t.pairs)
    return measured(t, pred["image"], pred["depth"], meta={"step": info["step"],
                                                           "seconds_per_view": info["seconds_per_item"]})


def deepvoxels_train(sources: int):
    """Fit DeepVoxels on each scored car's source views (the row's steps, one work dir per car)."""

    def fit_all(spec, train_ds, workdir, train_cfg, model_cfg, val_ds, clean_ds):
        from nvs_jax import train

        from nvs_jax.data import load_dataset

        ds = load_dataset(train_ds.meta["dataset_root"], "orbit")
        t = bm.orbit_task(ds, sources, range(min(DV_CARS, bm.orbit_layout(ds)[0])), held=HELD)
        seconds, rates, starts = [], [], []
        for i in t.instances:
            fit_ds = bm.instance_views(t.pairs, i, t.sources)
            t0 = time.perf_counter()
            r = train.fit(spec, fit_ds, Path(workdir) / f"car{i:02d}", train_cfg, model_cfg, preset="cpu")
            seconds.append(time.perf_counter() - t0)
            rates.append(r.steps_per_second)
            starts.append(r.start_step)
        fitted = train.FitResult(None, Path(workdir), int(min(starts)), float(np.median(rates)))
        return fitted, fit_ds, {"fit_seconds_per_car": float(np.median(seconds)), "fit_steps": train_cfg.steps,
                                "source_views": len(t.sources)}

    return fit_all


def deepvoxels_score(sources: int):
    def score(workdir, task, split, train_ds, seed):
        from nvs_jax import train

        t = task_of(task, sources, DV_CARS)
        images, depths, secs, step = [], [], [], 0
        for i in t.instances:
            sel = np.flatnonzero(t.instance == i)
            tgt = bm.instance_views(t.pairs, i, t.target_view[sel])
            pred, info = train.predict_dataset(Path(workdir) / f"car{i:02d}", tgt)
            images.append(pred["image"])
            depths.append(pred["depth"])
            secs.append(info["seconds_per_item"])
            step = info["step"]
        return measured(t, np.concatenate(images), np.concatenate(depths),
                        meta={"step": step,
                              "seconds_per_view": float(np.median(secs))})

    return score


def gan_score(workdir, task, split, train_ds, seed):
    import jax

    from nvs_jax import rgbdgan_inversion as inv
    from nvs_jax import train
    from nvs_jax.data import get_batch

    spec, train_cfg, cfg, _ = train.load_run(workdir)
    state = train.restore_state(spec, train_cfg, cfg, workdir, None, train.make_mesh(1), "latest")
    g = inv.generator_params(state.params)
    t = task_of(task)
    b = get_batch(t.pairs, np.arange(len(t.pairs)))
    images, depths, fits, secs, render_secs = [], [], [], [], []
    for i in t.instances:
        sel = np.flatnonzero(t.instance == i)
        src = int(sel[0])
        r = inv.invert(cfg, g, b["src_image"][src][None], b["src_c2w"][src][None],
                       key=jax.random.fold_in(jax.random.key(seed), int(i)))
        t0 = time.perf_counter()
        image, depth = inv.render_targets(cfg, g, r.best_latent, b["tgt_c2w"][sel], noise_key=r.noise_key)
        render_secs.append((time.perf_counter() - t0) / len(sel))
        images.append(image)
        depths.append(depth)
        fits.append(float(r.psnr[r.best].mean()))
        secs.append(r.seconds)
    fit_psnr = np.repeat(fits, TARGETS)
    return measured(t, np.concatenate(images), np.concatenate(depths), extra={"inversion_psnr": fit_psnr},
                    meta={"step": int(jax.device_get(state.step)), "inversion_seconds_per_car": float(np.median(secs)),
                          "seconds_per_view": float(np.median(render_secs))})


def gan_train(spec, train_ds, workdir, train_cfg, model_cfg, val_ds, clean_ds):
    """The GAN's training: view 0 of each training car (its validation likewise), poses never read."""
    from nvs_jax import train

    train_ds, val_ds = bm.first_views(train_ds), bm.first_views(val_ds)
    return train.fit(spec, train_ds, workdir, train_cfg, model_cfg, val_ds=val_ds, preset="cpu"), train_ds, {}


ROWS = (
    ex.Row("synsin", "synsin", "SynSin (trained on car pairs)", overrides=SYNSIN, score=synsin_score, main=True),
    ex.Row("synsin_gt_depth", "synsin_gt_depth", "SynSin w/ GT depth (diagnostic)", overrides=SYNSIN,
           score=synsin_score),
    ex.Row("deepvoxels_src1", "deepvoxels", "DeepVoxels (fitted per car, 1 source)", overrides=DEEPVOXELS,
           train=deepvoxels_train(1), score=deepvoxels_score(1), steps=DV_STEPS, main=True),
    ex.Row("deepvoxels_src3", "deepvoxels", "DeepVoxels (fitted per car, 3 sources)", overrides=DEEPVOXELS,
           train=deepvoxels_train(3), score=deepvoxels_score(3), steps=DV_STEPS),
    ex.Row("rgbdgan", "rgbdgan_stylegan", "RGBD-GAN (StyleGAN) + inversion", train=gan_train,
           score=gan_score, main=True),
)
REFERENCES = (
    ex.Reference("ref_copy_source", "copy the source (RGBD)", reference("copy_input")),
    ex.Reference("ref_nearest_of_3", "the nearest of 3 sources", reference("copy_input", 3)),
    ex.Reference("ref_mean_colour", "the source's mean colour, flat depth", reference("mean_colour")),
    ex.Reference("ref_gt_depth_splat_fill", "GT-depth splat of the source + background fill",
                 reference("gt_depth_splat_fill")),
    ex.Reference("ref_gt_rgbd", "the targets' ground-truth RGBD (consistency only)", reference("gt_rgbd")),
)


def claim(text, a, b, metrics=IMAGE):
    return ex.Claim(text, a, b, metrics)


LEARNED = ("synsin", "deepvoxels_src1", "rgbdgan")
SHORT = {"synsin": "SynSin", "deepvoxels_src1": "DeepVoxels (1 source)", "deepvoxels_src3": "DeepVoxels (3 sources)",
         "rgbdgan": "RGBD-GAN + inversion"}
RGBD = ("abs_rel", "abs_rel_med", "consistency")
CLAIMS = tuple(
    [claim(f"{SHORT[a]} beats copying the source", a, "ref_copy_source", IMAGE + BINNED)
     for a in LEARNED + ("deepvoxels_src3",)]
    + [claim(f"{SHORT[a]} beats the GT-depth splat", a, "ref_gt_depth_splat_fill", IMAGE + BINNED) for a in LEARNED]
    + [claim(f"{SHORT[a]} beats {SHORT[b]}", a, b, IMAGE + BINNED + RGBD)
       for a, b in (("synsin", "deepvoxels_src1"), ("synsin", "rgbdgan"), ("deepvoxels_src1", "rgbdgan"))]
    + [claim("two more sources help DeepVoxels", "deepvoxels_src3", "deepvoxels_src1", IMAGE + BINNED + RGBD),
       claim("DeepVoxels (3 sources) beats the nearest of its sources", "deepvoxels_src3", "ref_nearest_of_3",
             IMAGE + BINNED)]
    + [claim(f"the ground truth's RGBD is more self-consistent than {SHORT[a]}'s", "ref_gt_rgbd", a,
             ("consistency",)) for a in LEARNED]
    + [claim(f"{SHORT[a]}'s depth beats a flat depth", a, "ref_mean_colour", ("abs_rel", "abs_rel_med"))
       for a in LEARNED]
    + [claim("GT depth helps SynSin (its depth is the bottleneck)", "synsin_gt_depth", "synsin", IMAGE + BINNED),
       claim("SynSin w/ GT depth beats the GT-depth splat", "synsin_gt_depth", "ref_gt_depth_splat_fill",
             IMAGE + BINNED)])

TASK = ex.Task("cars (32², 24 unseen cars × 21 targets)", path=DATA,
               generate=dict(family="category", size=32, scenes=200, views=2, pair_azimuth=45, orbit=24, seed=0))


def _cars(recs) -> set:
    """The cars every record of one row scored."""
    return set.intersection(*(set((np.asarray(r["per_example_values"]["index"]) // TARGETS).tolist()) for r in recs))


def _curves(experiment, records, cars=None):
    """Per learned or reference row: {"label", "bins" [B, seeds, cars] mean PSNR obj per car, "records"},
    on the cars in ``cars`` (default: each row's own)."""
    out = {}
    for (task, name), recs in records.items():
        if not recs or "psnr_obj" not in recs[0]["per_example_values"]:
            continue
        per_seed = []
        for r in recs:
            pe = r["per_example_values"]
            car = np.asarray(pe["index"]) // TARGETS
            keep = np.isin(car, sorted(cars)) if cars is not None else np.ones(car.shape, bool)
            bins = bm.offset_bins(np.asarray(pe["offset"])[keep])
            per_seed.append(bm.by_offset(np.asarray(pe["psnr_obj"])[keep], bins, car[keep]))
        out[name] = {"label": experiment.labels[name], "bins": np.stack(per_seed, 1), "records": recs}
    return out


def _seconds_per_car(name, recs):
    """Wall time to answer one car's 21 targets: the training (one-off, shared by all cars, counted
    whole), plus the per-car fit or inversion, plus rendering the targets."""
    r = recs[0]
    get = lambda k: float(r.get(k, 0.0) or 0.0)  # noqa: E731
    per_view = get("seconds_per_view")
    if name.startswith("deepvoxels"):
        return get("fit_seconds_per_car") + TARGETS * per_view
    return get("train_time_s") + get("inversion_seconds_per_car") + TARGETS * per_view


def figures(experiment, records, out):
    """``offsets.png`` / ``offsets.json``: PSNR over the car's pixels by offset from the source, per row
    (mean over seeds and cars, 95 % t-interval over cars), on the cars every row scored (``rows``; the
    best row by offset is chosen there) and, where a costly row scored only part of them, every other
    row on all the cars too (``rows_all_cars``); ``cost_error.png``: that PSNR at small, medium and large
    offsets on the common cars against the wall time per car."""
    import json

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy import stats

    from nvs_jax.io import atomic_write_bytes
    from nvs_jax.visual import save_figure

    scored = {k: _cars(recs) for k, recs in records.items() if recs and "psnr_obj" in recs[0]["per_example_values"]}
    if not scored:
        return
    common = set.intersection(*scored.values())
    every = set.union(*scored.values())
    curves = _curves(experiment, records, common)  # every row on the same cars: the comparisons
    panels = [(f"the {len(common)} cars every row scored", curves)]
    if every != common:  # a costly row scored part of the cars: the rows that scored all of them, on all
        whole = {k: recs for k, recs in records.items() if scored.get(k) == every}
        panels.insert(0, (f"all {len(every)} cars", _curves(experiment, whole)))
    tables = []
    fig, axes = plt.subplots(1, len(panels), figsize=(6.4 * len(panels), 4.2), sharey=True, squeeze=False)
    x = np.asarray(bm.OFFSET_LABELS, float)
    for ax, (title, panel) in zip(axes[0], panels):
        table = {}
        for name, c in panel.items():
            cars = np.nanmean(c["bins"], axis=1)  # [B, cars], seeds averaged
            n = np.sum(np.isfinite(cars), axis=1)
            mean = np.nanmean(cars, axis=1)
            half = (stats.t.ppf(0.975, np.maximum(n - 1, 1)) * np.nanstd(cars, axis=1, ddof=1)
                    / np.sqrt(np.maximum(n, 1)))
            table[name] = {"label": c["label"], "offsets": list(bm.OFFSET_LABELS), "psnr_obj": mean.tolist(),
                           "half_width": half.tolist(), "cars": n.tolist(), "seeds": len(c["records"])}
            ref = name.startswith("ref_")
            ax.errorbar(x, mean, yerr=half, capsize=2, lw=1.0 if ref else 1.8, ls="--" if ref else "-",
                        marker="o" if not ref else ".", label=c["label"])
        ax.set(xlabel="offset from the source view (degrees, bin)", xticks=x,
               title=f"a novel view of an unseen car, by offset: {title}" if len(panels) > 1 else
               "a novel view of an unseen car, by offset")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
        tables.append(table)
    axes[0][0].set_ylabel("PSNR over the car's pixels (dB)")
    save_figure(fig, Path(out) / "offsets.png")
    table = tables[-1]
    learned = [r.name for r in experiment.rows if r.name in table]
    main = [r.name for r in experiment.rows if r.main and r.name in table]
    best = {what: dict(zip(map(str, bm.OFFSET_LABELS), [
        max(names, key=lambda n: table[n]["psnr_obj"][k]) if names else None for k in range(len(bm.OFFSET_LABELS))]))
        for what, names in (("best_main_row_by_offset", main), ("best_learned_by_offset", learned))}
    extra = {"rows_all_cars": tables[0], "all_cars": len(every)} if len(tables) > 1 else {}
    atomic_write_bytes(Path(out) / "offsets.json", json.dumps(
        {"rows": table, "cars": sorted(int(c) for c in common), **extra, **best}, indent=1).encode())
    groups = (("15–30°", (0, 1)), ("60–90°", (2, 3)), ("135–180°", (4, 5)))
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.8), sharey=True)
    for ax, (title, ks) in zip(axes, groups):
        for name in learned:
            c = curves[name]
            v = float(np.nanmean(np.nanmean(c["bins"], axis=1)[list(ks)]))
            t = _seconds_per_car(name, c["records"])
            ax.scatter([max(t, 1e-3)], [v], s=40)
            ax.annotate(c["label"], (max(t, 1e-3), v), fontsize=7, xytext=(3, 3), textcoords="offset points")
        ax.set(xscale="log", xlabel="wall time to answer one car (s, log)", title=f"offset {title}")
        ax.grid(True, alpha=0.3)
    axes[0].set_ylabel("PSNR over the car's pixels (dB)")
    fig.suptitle(f"on the {len(common)} cars every row scored", fontsize=9)
    save_figure(fig, Path(out) / "cost_error.png")
    _samples_figure(experiment, records, Path(out))


def _samples_figure(experiment, records, out: Path) -> None:
    """``samples.png``: car 0's targets at `SAMPLE_VIEWS` (30°, 60°, 90°, 180° from the source), the
    source, the truth and every row's prediction (first seed), labelled and enlarged."""
    import matplotlib.pyplot as plt

    from nvs_jax.visual import save_figure

    rows = {}
    for name in experiment.labels:
        recs = records.get((experiment.tasks[0].name, name), [])
        f = recs[0]["_dir"] / "samples.npz" if recs else None
        if f is None or not f.is_file():
            continue
        with np.load(f) as z:
            for k, label in (("input", "source"), ("target", "target")):
                if k in z and label not in rows:
                    rows[label] = z[k]
            if "prediction" in z:
                rows[experiment.labels[name]] = z["prediction"]
    if len(rows) < 3:
        return
    n = len(SAMPLE_VIEWS)
    fig, axes = plt.subplots(len(rows), n, figsize=(1.3 * n + 2.6, 1.3 * len(rows)), squeeze=False)
    for r, (label, images) in enumerate(rows.items()):
        for c in range(n):
            ax = axes[r][c]
            ax.imshow(images[c], interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(f"{30 * SAMPLE_VIEWS[c]}°", fontsize=8)
        axes[r][0].set_ylabel(label, rotation=0, ha="right", va="center", fontsize=7)
    fig.suptitle("car 0: the source, the targets and each row's prediction (seed 0)", fontsize=9)
    save_figure(fig, out / "samples.png")


EXPERIMENT = ex.Experiment(
    name="compare", title="SynSin, DeepVoxels and RGBD-GAN on the same unseen cars (cpu presets, 32²)",
    rows=ROWS, references=REFERENCES, claims=CLAIMS, steps=3000, seeds=(0, 1, 2), split="orbit",
    tasks=(TASK,),
    columns=(ex.Column("psnr", "PSNR"), ex.Column("psnr_obj", "PSNR obj"), ex.Column("ssim", "SSIM", 3),
             ex.Column("ssim_obj", "SSIM obj", 3), ex.Column("abs_rel", "AbsRel obj", 3),
             ex.Column("abs_rel_med", "AbsRel obj (med.)", 3), ex.Column("consistency", "RGBD consistency", 4))
    + tuple(ex.Column(k, f"PSNR obj {o}°") for k, o in zip(BINNED, bm.OFFSET_LABELS)),
    clusters=lambda index: index // TARGETS, curve=("loss",),
    note="cpu presets at 32²: SynSin and RGBD-GAN 3,000 steps on the training cars, DeepVoxels 800 steps per "
         "unseen car. Object columns: the target's car pixels; PSNR obj <x>°: targets whose offset from the "
         "source is in that bin. AbsRel (med.): median-scaled per view. Findings resample cars.",
    figures=figures, out=str(HERE / "results"), workdirs="out/compare_runs", subsets=(SUBSET,))



def sized(root, *, scenes: int, orbit: int, steps: int, dv_steps: int, smoke: bool = False) -> ex.Experiment:
    """The benchmark at another size, everything (data, work dirs, records) under ``root``: ``scenes``
    cars (train, val and test), ``orbit`` unseen ones, ``steps`` for SynSin and the GAN, ``dv_steps`` per
    car for DeepVoxels, one seed; ``smoke``: 16² smoke presets (every code path, none of the numbers)."""
    root = Path(root)
    over = {r.name: dict(r.overrides) for r in ROWS}
    if smoke:
        small = {**SYNSIN, "image_size": 16, "depth_features": "4,8,8"}
        over = {"synsin": small, "synsin_gt_depth": small,
                "deepvoxels_src1": {**DEEPVOXELS, "image_size": 16, "feature_size": 8},
                "deepvoxels_src3": {**DEEPVOXELS, "image_size": 16, "feature_size": 8}, "rgbdgan": {"image_size": 16}}
    rows = tuple(dataclasses.replace(r, preset="smoke" if smoke else r.preset, overrides=over[r.name],
                                     steps=dv_steps if r.steps else None) for r in ROWS)
    size = 16 if smoke else 32
    task = dataclasses.replace(TASK, name=f"cars ({size}², {orbit} unseen cars × {TARGETS} targets)",
                               path=str(root / "data"), generate=dict(TASK.generate, size=size, scenes=scenes,
                                                                      orbit=orbit))
    note = (f"{'smoke' if smoke else 'cpu'} presets at {size}²: SynSin and RGBD-GAN {steps} steps on "
            f"{scenes - 2 * max(1, scenes // 10)} training cars, DeepVoxels {dv_steps} steps per unseen car. "
            "A demonstration of the benchmark, not its result (experiments/compare/README.md).")
    return dataclasses.replace(EXPERIMENT, rows=rows, tasks=(task,), steps=steps, seeds=(0,), note=note,
                               out=str(root / "results"), workdirs=str(root / "runs"),
                               subsets=(SUBSET,) if orbit > DV_CARS else ())


def smoke(root) -> ex.Experiment:
    """The benchmark at test size under ``root``: 16² smoke presets, 20 cars and 2 unseen ones."""
    return sized(root, scenes=20, orbit=2, steps=6, dv_steps=4, smoke=True)


def demo(root, steps: int = 150) -> ex.Experiment:
    """The main job's last step (``run.sh``): cpu presets at 32², 60 cars and 2 unseen ones, ``steps``
    for SynSin and the GAN and 100 per car for DeepVoxels."""
    return sized(root, scenes=60, orbit=2, steps=steps, dv_steps=100)


if __name__ == "__main__":
    sys.exit(ex.main(EXPERIMENT, spec_path=__file__))
