"""DeepVoxels against its baselines and its ablations on synthetic objects (supplement Table 1 and the
ablation tables), at the cpu preset, one evaluation record per object, row and seed.

    PYOPENGL_PLATFORM=egl python experiments/deepvoxels/run.py --main          # DeepVoxels vs baselines
    PYOPENGL_PLATFORM=egl python experiments/deepvoxels/run.py                 # every row, every object
        [--objects pedestal,chair,mug] [--seeds 0,1,2] [--rows deepvoxels,dv_pix2pix,...] [--steps 2000]
    python experiments/deepvoxels/run.py --report-only                         # tables from the records
    PYOPENGL_PLATFORM=egl python experiments/deepvoxels/run.py --main --steps 6000 \
        --out experiments/deepvoxels/results/steps6000 --workdirs out/deepvoxels_runs6k  # three times the steps

Data: one ``object`` dataset per object (64², ``--views`` training views on the upper hemisphere,
`nvs_jax.data.generate`), generated on first use under ``--data``. The held-out views scored are the
``spiral`` split (``--split``): 24 views on a spiral over the upper hemisphere, as DeepVoxels' test sets.

Every learned row trains with `nvs_jax.train.fit` (``--workdirs/OBJECT/ROW/seedS``, resumable) and is
scored on the held-out views by `nvs_jax.train.score_run` at its last step: DeepVoxels renders each test
pose from its persistent grid alone; the learned baselines take the target's nearest *training* view as
their source. Each (object, row, seed) writes an evaluation record (``--out/runs/OBJECT/ROW/seedS/``:
``metrics.json`` + ``per_example.csv``, `nvs_jax.results`) as soon as it is scored, and a rerun skips
what is recorded. The non-learned rows are records too (``ref_*``, seed 0): nearest neighbour (the
training image whose camera position has the highest cosine with the target's) and the training views'
mean colour, each also with the reduced view sets of the view ablation.

Metrics: PSNR / SSIM on the image with DeepVoxels' border left out (5 px at 512², 1 px at 64²), depth
AbsRel on object pixels where the model renders depth (the paper could not measure depth; the data has
it). From the records: ``results.md`` / ``results.json`` (mean ± standard deviation across seeds of the
mean over every object's test views, and one table per object, the paper's numbers beside), and
``findings.md`` / ``.json``: each claim with a two-level paired bootstrap 95 % interval over test views
(pooled over the objects: the same views for both rows) and seeds (`nvs_jax.results.finding`), "held"
only when it excludes zero. ``grid.png`` (ground truth, each row's prediction and DeepVoxels' depth on
the first object's first test views, seed 0) and ``curves.png`` (validation PSNR against wall-clock).

Rows (the ablations follow the paper's, scaled to the cpu preset): ``deepvoxels``; its baselines
``dv_tatarchenko``, ``dv_worrall``, ``dv_pix2pix``; ``deepvoxels_no_occlusion``; training on ~40 % and
~20 % of the views (``deepvoxels_views40``, ``deepvoxels_views20``: evenly spaced in view order); coarser grids
(``deepvoxels_grid8``, ``deepvoxels_grid4``: R = 8, 4 with D = 2R planes, against the cpu preset's 16);
the official code's widths at the cpu configuration (``deepvoxels_wide``: 2D width cap 64, a 4-level
occlusion U-Net, against the cpu preset's 32 and 2); the integration GRU with a tanh candidate instead
of the official ReLU (``deepvoxels_tanh``,
``deepvoxels_no_occlusion_tanh``: the ReLU lets the persistent grid run away); rotational pose noise on
the training views (``deepvoxels_noise1``, ``deepvoxels_noise5``: each camera
turned about its centre by Euler angles uniform in ±1°, ±5°, the same draw for every seed; positions and
test poses clean). Nearest neighbour picks by camera position, which the noise leaves alone. Beyond the
paper, ``deepvoxels_noise1_refined`` / ``deepvoxels_noise5_refined`` train half the steps on the noisy
poses, refine every training rotation against the model's own render (`nvs_jax.pose_tools.refine_rotation`,
Levenberg-Marquardt with optimistix on the photometric residual) and train the other half on the refined
poses; their records carry the mean rotation error before and after the refinement. The ``_dir`` rows
(``deepvoxels_noise1_refined_dir``, ``deepvoxels_noise5_refined_dir``) refine the viewing direction alone
and keep each camera's roll, which a model trained on upright cameras hardly constrains (`refine_check.py`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
OBJECTS = ("pedestal", "chair", "mug")

# (row, model, model-config overrides, training-view fraction, label, paper: (PSNR, SSIM) or None)
ROWS = [
    ("deepvoxels", "deepvoxels", {}, 1.0, "DeepVoxels", (31.78, 0.98)),
    ("dv_tatarchenko", "dv_tatarchenko", {}, 1.0, "Tatarchenko et al.", (22.58, 0.94)),
    ("dv_worrall", "dv_worrall", {}, 1.0, "Worrall et al.", (19.30, 0.91)),
    ("dv_pix2pix", "dv_pix2pix", {}, 1.0, "Pix2Pix", (24.41, 0.95)),
    ("deepvoxels_no_occlusion", "deepvoxels_no_occlusion", {}, 1.0, "DeepVoxels, no occlusion net", None),
    ("deepvoxels_tanh", "deepvoxels", {"gru_candidate": "tanh"}, 1.0, "DeepVoxels, tanh GRU candidate", None),
    ("deepvoxels_wide", "deepvoxels", {"max_features": "64", "occlusion_levels": "4"}, 1.0,
     "DeepVoxels, the official widths (2D cap 64, 4-level occlusion U-Net)", None),
    ("deepvoxels_no_occlusion_tanh", "deepvoxels_no_occlusion", {"gru_candidate": "tanh"}, 1.0,
     "DeepVoxels, no occlusion net, tanh GRU candidate", None),
    ("deepvoxels_views40", "deepvoxels", {}, 0.4, "DeepVoxels, ~40 % of the views", (30.65, None)),
    ("deepvoxels_views20", "deepvoxels", {}, 0.2, "DeepVoxels, ~20 % of the views", (26.15, None)),
    ("deepvoxels_grid8", "deepvoxels", {"grid_resolution": "8"}, 1.0, "DeepVoxels, grid 8³ (D 16)", (30.13, None)),
    ("deepvoxels_grid4", "deepvoxels", {"grid_resolution": "4"}, 1.0, "DeepVoxels, grid 4³ (D 8)", (25.15, None)),
    ("deepvoxels_noise1", "deepvoxels", {}, 1.0, "DeepVoxels, training rotations ±1°", (26.98, None)),
    ("deepvoxels_noise5", "deepvoxels", {}, 1.0, "DeepVoxels, training rotations ±5°", (23.33, None)),
    ("deepvoxels_noise1_refined", "deepvoxels", {}, 1.0, "DeepVoxels, ±1°, poses refined at half time", None),
    ("deepvoxels_noise5_refined", "deepvoxels", {}, 1.0, "DeepVoxels, ±5°, poses refined at half time", None),
    ("deepvoxels_noise1_refined_dir", "deepvoxels", {}, 1.0,
     "DeepVoxels, ±1°, viewing directions refined at half time (roll kept)", None),
    ("deepvoxels_noise5_refined_dir", "deepvoxels", {}, 1.0,
     "DeepVoxels, ±5°, viewing directions refined at half time (roll kept)", None),
]
# Rotational pose noise (degrees, uniform per Euler angle) on the training views of a row.
NOISE = {"deepvoxels_noise1": 1.0, "deepvoxels_noise5": 5.0, "deepvoxels_noise1_refined": 1.0,
         "deepvoxels_noise5_refined": 5.0, "deepvoxels_noise1_refined_dir": 1.0, "deepvoxels_noise5_refined_dir": 5.0}
# Rows whose training rotations are refined by the model itself halfway through (`refine_training_poses`),
# with the rotation components left free: all three, or the viewing direction alone (the model trained on
# upright cameras hardly constrains roll: `refine_check.py`).
REFINED = {"deepvoxels_noise1_refined": (0, 1, 2), "deepvoxels_noise5_refined": (0, 1, 2),
           "deepvoxels_noise1_refined_dir": (0, 1), "deepvoxels_noise5_refined_dir": (0, 1)}
NOISE_SEED = 0  # the same perturbed poses for every training seed
REFERENCES = [
    ("ref_nn", 1.0, "nearest neighbour", (17.96, 0.89)),
    ("ref_mean_colour", 1.0, "the training views' mean colour", None),
    ("ref_nn_views40", 0.4, "nearest neighbour, ~40 % of the views", None),
    ("ref_nn_views20", 0.2, "nearest neighbour, ~20 % of the views", None),
]
LABEL = {r[0]: r[4] for r in ROWS} | {r[0]: r[2] for r in REFERENCES}
PAPER = {r[0]: r[5] for r in ROWS} | {r[0]: r[3] for r in REFERENCES}
FRACTION = {r[0]: r[3] for r in ROWS} | {r[0]: r[1] for r in REFERENCES}
MAIN = ["deepvoxels", "dv_tatarchenko", "dv_worrall", "dv_pix2pix"]
# The train order puts cheap rows first so that a stopped run leaves complete seeds of them.
TRAIN_ORDER = ["dv_tatarchenko", "dv_worrall", "dv_pix2pix", "deepvoxels", "deepvoxels_no_occlusion",
               "deepvoxels_tanh", "deepvoxels_no_occlusion_tanh", "deepvoxels_wide",
               "deepvoxels_views40", "deepvoxels_views20", "deepvoxels_grid8", "deepvoxels_grid4",
               "deepvoxels_noise1", "deepvoxels_noise5", "deepvoxels_noise1_refined", "deepvoxels_noise5_refined",
               "deepvoxels_noise5_refined_dir", "deepvoxels_noise1_refined_dir"]
METRICS = ["psnr", "ssim", "abs_rel"]
IMAGE_METRICS = ("psnr", "ssim")
CLAIMS = [
    ("DeepVoxels beats nearest neighbour", "deepvoxels", "ref_nn", IMAGE_METRICS),
    ("DeepVoxels beats Tatarchenko et al.", "deepvoxels", "dv_tatarchenko", IMAGE_METRICS),
    ("DeepVoxels beats Worrall et al.", "deepvoxels", "dv_worrall", IMAGE_METRICS),
    ("DeepVoxels beats Pix2Pix", "deepvoxels", "dv_pix2pix", IMAGE_METRICS),
    ("the occlusion net helps", "deepvoxels", "deepvoxels_no_occlusion", IMAGE_METRICS + ("abs_rel",)),
    ("the occlusion net helps (tanh GRU)", "deepvoxels_tanh", "deepvoxels_no_occlusion_tanh", IMAGE_METRICS),
    ("the tanh GRU candidate vs the official ReLU", "deepvoxels_tanh", "deepvoxels", IMAGE_METRICS),
    ("the official widths beat the cpu preset's", "deepvoxels_wide", "deepvoxels", IMAGE_METRICS),
    ("DeepVoxels at the official widths beats nearest neighbour", "deepvoxels_wide", "ref_nn", IMAGE_METRICS),
    ("more views help (all vs ~40 %)", "deepvoxels", "deepvoxels_views40", IMAGE_METRICS),
    ("more views help (~40 % vs ~20 %)", "deepvoxels_views40", "deepvoxels_views20", IMAGE_METRICS),
    ("more views help (all vs ~20 %)", "deepvoxels", "deepvoxels_views20", IMAGE_METRICS),
    ("a finer grid helps (16 vs 8)", "deepvoxels", "deepvoxels_grid8", IMAGE_METRICS),
    ("a finer grid helps (8 vs 4)", "deepvoxels_grid8", "deepvoxels_grid4", IMAGE_METRICS),
    ("DeepVoxels on ~40 % of the views beats nearest neighbour on them", "deepvoxels_views40", "ref_nn_views40",
     IMAGE_METRICS),
    ("DeepVoxels on ~20 % of the views beats nearest neighbour on them", "deepvoxels_views20", "ref_nn_views20",
     IMAGE_METRICS),
    ("Pix2Pix beats nearest neighbour (its source)", "dv_pix2pix", "ref_nn", IMAGE_METRICS),
    ("pose noise hurts (0 vs ±1°)", "deepvoxels", "deepvoxels_noise1", IMAGE_METRICS),
    ("pose noise hurts (±1° vs ±5°)", "deepvoxels_noise1", "deepvoxels_noise5", IMAGE_METRICS),
    ("pose noise hurts (0 vs ±5°)", "deepvoxels", "deepvoxels_noise5", IMAGE_METRICS),
    ("pose refinement recovers ±1° noise", "deepvoxels_noise1_refined", "deepvoxels_noise1", IMAGE_METRICS),
    ("pose refinement recovers ±5° noise", "deepvoxels_noise5_refined", "deepvoxels_noise5", IMAGE_METRICS),
    ("refining the viewing direction recovers ±1° noise", "deepvoxels_noise1_refined_dir", "deepvoxels_noise1",
     IMAGE_METRICS),
    ("refining the viewing direction recovers ±5° noise", "deepvoxels_noise5_refined_dir", "deepvoxels_noise5",
     IMAGE_METRICS),
    ("refining the viewing direction beats refining all three axes (±5°)", "deepvoxels_noise5_refined_dir",
     "deepvoxels_noise5_refined", IMAGE_METRICS),
]


def view_subset(ds, fraction: float):
    """round(fraction · V) of the V training views, evenly spaced in the data's (random) view order."""
    if fraction >= 1.0:
        return ds
    v = len(ds.images)
    idx = np.unique(np.round(np.linspace(0, v - 1, max(1, int(round(fraction * v))))).astype(np.int64))
    return dataclasses.replace(ds, images=ds.images[idx], depths=None if ds.depths is None else ds.depths[idx],
                               intrinsics=ds.intrinsics[idx], c2w=ds.c2w[idx], scene=ds.scene[idx],
                               meta={**ds.meta, "views_kept": [int(i) for i in idx]})


def euler_rotation(angles) -> np.ndarray:
    """[N, 3, 3] rotations R_z(a) R_y(b) R_x(c) of ``angles`` [N, 3] = (a, b, c) in radians."""
    a, b, c = np.moveaxis(np.asarray(angles, np.float64), -1, 0)
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    one, zero = np.ones_like(a), np.zeros_like(a)
    rz = np.stack([ca, -sa, zero, sa, ca, zero, zero, zero, one], -1).reshape(-1, 3, 3)
    ry = np.stack([cb, zero, sb, zero, one, zero, -sb, zero, cb], -1).reshape(-1, 3, 3)
    rx = np.stack([one, zero, zero, zero, cc, -sc, zero, sc, cc], -1).reshape(-1, 3, 3)
    return rz @ ry @ rx


def rotation_noise(ds, degrees: float, seed: int = NOISE_SEED):
    """``ds`` with each camera rotated about its own centre by Euler angles uniform in ±``degrees``
    (c2w[:3, :3] ← c2w[:3, :3] · R_noise; positions unchanged), the paper's pose-noise ablation."""
    if degrees <= 0:
        return ds
    rng = np.random.default_rng([seed, 7])
    noise = euler_rotation(np.deg2rad(rng.uniform(-degrees, degrees, (len(ds.c2w), 3))))
    c2w = np.asarray(ds.c2w, np.float64).copy()
    c2w[:, :3, :3] = c2w[:, :3, :3] @ noise
    return dataclasses.replace(ds, c2w=c2w.astype(np.float32), meta={**ds.meta, "rotation_noise_deg": degrees})


def training_views(ds, row: str):
    """The training split as row ``row`` sees it: its view subset, then its pose noise."""
    return rotation_noise(view_subset(ds, FRACTION[row]), NOISE.get(row, 0.0))


def refine_training_poses(model_cfg, state, ds, path: Path, truth_c2w, axes=(0, 1, 2)) -> tuple:
    """Each training view's rotation refined against the model's own render of it
    (`nvs_jax.pose_tools.refine_rotation`: Levenberg-Marquardt on the photometric residual, DeepVoxels'
    border left out), from the grid and networks in ``state``; ``axes``: the free components of the
    rotation (`refine_rotation`). Saved to ``path`` (``.npz``, atomic) and
    read back on a resumed run. Returns (the dataset with refined poses, rotation errors in degrees
    against ``truth_c2w`` before and after)."""
    import io

    import jax
    import jax.numpy as jnp

    from nvs_jax import deepvoxels as dv
    from nvs_jax import pose_tools
    from nvs_jax.io import atomic_write_bytes

    if path.is_file():
        c2w = np.load(path)["c2w"]
    else:
        def render(st, c2w1):
            inputs = {"tgt_c2w": c2w1[None], "intrinsics": jnp.asarray(ds.intrinsics[:1])}
            return dv.predict(model_cfg, st, inputs, pose_gradient=True)["image"][0]

        border = dv.border_pixels(model_cfg.image_size)
        state = jax.device_get(state)
        c2w = np.stack([pose_tools.refine_rotation(render, state, ds.images[i], ds.c2w[i], border=border,
                                                   axes=axes).c2w
                        for i in range(len(ds.images))]).astype(np.float32)
        buf = io.BytesIO()
        np.savez(buf, c2w=c2w)
        atomic_write_bytes(path, buf.getvalue())
    before = pose_tools.rotation_error_deg(ds.c2w, truth_c2w)
    after = pose_tools.rotation_error_deg(c2w, truth_c2w)
    return dataclasses.replace(ds, c2w=c2w, meta={**ds.meta, "poses_refined": True}), before, after


def record_dir(out: Path, obj: str, row: str, seed: int) -> Path:
    return Path(out) / "runs" / obj / row / f"seed{seed}"


def _write(path: Path, text: str) -> None:
    from nvs_jax.io import atomic_write_bytes

    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, text.encode())


def _fmt(x, digits=2):
    return "—" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


def object_data(root: Path, obj: str, views: int, progress: bool) -> Path:
    from nvs_jax.data import generate

    path = Path(root) / obj
    generate("object", path, size=64, views=views, seed=0, object_name=obj, progress=progress)
    return path


def run_row(row: str, data: Path, workdir: Path, record: Path, steps: int, seed: int, progress: bool,
            split: str = "spiral", old: dict | None = None) -> dict:
    """Train (or resume) one row at one seed on one object, score it on ``split``, write its record
    (``old``: the record of the same run on another split, whose training time is kept)."""
    from nvs_jax import models, pose_tools, results, train
    from nvs_jax.data import load_dataset

    _, name, over, _, _, _ = next(r for r in ROWS if r[0] == row)
    spec = models.get(name)
    overrides = {"steps": str(steps), "seed": str(seed), "progress": str(progress).lower(), "tensorboard": "false",
                 "num_devices": "1", **over}
    train_cfg, model_cfg = train.resolve_config(spec, "cpu", overrides)
    clean = load_dataset(data, "train", image_size=train_cfg.image_size)
    train_ds = training_views(clean, row)
    val_ds = load_dataset(data, "val", image_size=train_cfg.image_size)
    extra = {}
    t0 = time.perf_counter()
    if row in REFINED:  # half the steps on the noisy poses, refine them with the model, the rest on the refined
        half = dataclasses.replace(train_cfg, steps=steps // 2)
        first = train.fit(spec, train_ds, workdir, half, model_cfg, val_ds=val_ds, preset="cpu", data_path=data)
        t1 = time.perf_counter()
        train_ds, before, after = refine_training_poses(model_cfg, first.state, train_ds,
                                                        workdir / "refined_poses.npz",
                                                        view_subset(clean, FRACTION[row]).c2w, REFINED[row])
        extra = {"rotation_error_deg_noisy": float(np.mean(before)), "rotation_error_deg_refined": float(np.mean(after)),
                 "rotation_error_deg_noisy_median": float(np.median(before)),
                 "rotation_error_deg_refined_median": float(np.median(after)), "refine_time_s": time.perf_counter() - t1}
        print(f"   rotation error {np.mean(before):.2f}° -> {np.mean(after):.2f}° (mean over views)", flush=True)
    elif row in NOISE:
        before = pose_tools.rotation_error_deg(train_ds.c2w, view_subset(clean, FRACTION[row]).c2w)
        extra = {"rotation_error_deg_noisy": float(np.mean(before))}
    result = train.fit(spec, train_ds, workdir, train_cfg, model_cfg, val_ds=val_ds, preset="cpu", data_path=data)
    train_time, sps = time.perf_counter() - t0, float(result.steps_per_second)
    if old and old.get("step") == steps and result.start_step >= steps:  # only re-scored
        train_time, sps = old.get("train_time_s", train_time), old.get("steps_per_second", sps)
    scored = train.score_run(workdir, data, split, model=name, checkpoint="latest", keep_predictions=0,
                             mesh=train.make_mesh(1), sources=train_ds)
    ev = scored.evaluation
    return results.write_record(record, model=row, per_example=ev.per_example, directions=ev.directions,
                                preset="cpu", step=scored.step, split=split, seed=seed, object=data.name,
                                data=str(Path(data).absolute()), registry_model=name, overrides=over,
                                training_views=len(train_ds.images), train_time_s=train_time,
                                steps_per_second=sps, resumed_from=int(result.start_step), **extra)


def write_references(data: Path, out: Path, split: str = "spiral") -> None:
    """The non-learned rows of one object (seed 0) on ``split``, scored by DeepVoxels' evaluator."""
    from nvs_jax import deepvoxels as dv
    from nvs_jax import deepvoxels_baselines as dvb
    from nvs_jax import evaluation, results
    from nvs_jax.data import load_dataset

    train_all = load_dataset(data, "train", image_size=64)
    test = load_dataset(data, split, image_size=64)
    ev = evaluation.view_synthesis_evaluator(vis_masks=False, border=dv.border_pixels(64))
    for row, fraction, _, _ in REFERENCES:
        rec = record_dir(out, data.name, row, 0)
        if (rec / "metrics.json").is_file() and json.loads((rec / "metrics.json").read_text()).get("split") == split:
            continue
        tr = view_subset(train_all, fraction)
        if row.startswith("ref_nn"):
            pred = dvb.nearest_neighbour(tr.c2w, tr.images, test.c2w)
        else:
            pred = np.broadcast_to(tr.images.mean(axis=(0, 1, 2)), test.images.shape).astype(np.float32)
        b = {"tgt_image": test.images, "tgt_depth": test.depths}
        outputs = {k: np.asarray(v) for k, v in ev.per_batch(b, {"image": pred}).items()}
        _, per = ev.result(ev.update(ev.init(), outputs, b))
        per = {"index": np.arange(len(test.images)), **per}
        results.write_record(rec, model=row, per_example=per, directions={k: ev.directions[k] for k in per
                                                                             if k in ev.directions},
                             preset="cpu", step=0, split=split, seed=0, object=data.name,
                             data=str(Path(data).absolute()), training_views=len(tr.images))


def load_records(out: Path, objects, steps: int, split: str = "spiral") -> dict:
    """``{(object, row): [record of each seed, by seed]}`` (learned rows at ``steps`` only; ``split`` only)."""
    from nvs_jax import results

    found = {}
    for obj in objects:
        for row in list(LABEL):
            folder = Path(out) / "runs" / obj / row
            recs = []
            for d in sorted(folder.glob("seed*")) if folder.is_dir() else []:
                if (d / "metrics.json").is_file():
                    r = results.read_record(d)
                    if r.get("split") == split and (row.startswith("ref_") or r.get("step") == steps):
                        recs.append(r)
            if recs:
                found[(obj, row)] = sorted(recs, key=lambda r: r.get("seed", 0))
    return found


def pooled(records: dict, objects, row: str) -> list[dict] | None:
    """Per seed, the row's per-example values over every object (examples renumbered object by object);
    only seeds recorded for every object. None when some object has none."""
    per_obj = [records.get((o, row)) for o in objects]
    if any(p is None for p in per_obj):
        return None
    seeds = sorted(set.intersection(*[{r.get("seed") for r in p} for p in per_obj]))
    out = []
    for s in seeds:
        parts = [next(r for r in p if r.get("seed") == s)["per_example_values"] for p in per_obj]
        cols = set.intersection(*[set(p) for p in parts]) - {"src", "tgt"}
        merged = {}
        for k in cols:
            if k == "index":
                merged[k] = np.concatenate([np.asarray(p["index"]) + 100000 * j for j, p in enumerate(parts)])
            else:
                merged[k] = np.concatenate([np.asarray(p[k], np.float64) for p in parts])
        out.append(merged)
    return out or None


def summarise(records: dict, objects) -> tuple[list[dict], list[dict], dict]:
    from nvs_jax import results

    rows, per_object = [], {}
    pools = {}
    for row in LABEL:
        pool = pooled(records, objects, row)
        if pool is None:
            continue
        pools[row] = pool
        recs = [r for o in objects for r in records[(o, row)]]
        sps = [r.get("steps_per_second") for r in recs if r.get("steps_per_second")]
        tts = [r.get("train_time_s") for r in recs if r.get("train_time_s")]
        rows.append({"row": row, "label": LABEL[row], "seeds": len(pool), "objects": list(objects),
                     "metrics": results.seed_table(pool, METRICS), "paper": PAPER.get(row),
                     "step_time_s": float(np.median([1.0 / s for s in sps])) if sps else None,
                     "train_time_s": float(np.median(tts)) if tts else None,
                     "training_views": recs[0].get("training_views")})
    for (obj, row), recs in records.items():
        per_object.setdefault(obj, []).append(
            {"row": row, "label": LABEL[row], "seeds": len(recs),
             "metrics": results.seed_table([r["per_example_values"] for r in recs], METRICS)})
    claims = [(claim, a, m, b, m, "min" if m == "abs_rel" else "max") for claim, a, b, ms in CLAIMS for m in ms]
    return rows, results.claim_findings(claims, pools), per_object


def _cell(t, seeds, digits):
    if t is None:
        return "—"
    return f"{_fmt(t['mean'], digits)} ± {_fmt(t['std_seeds'], digits)}" if seeds > 1 else _fmt(t["mean"], digits)


def write_report(out: Path, rows, found, per_object, args) -> None:
    objects = ", ".join(args.objects)
    lines = [f"Objects: {objects} (64², {args.views} training views each; held-out views: the `{args.split}` split); "
             f"{args.steps} steps per learned row (cpu preset, batch 1). Mean ± standard deviation across seeds "
             "of the mean over every object's test views; the paper's column is supplement Table 1 (bus, 512², "
             "479 views) and its ablations (pedestal) — another scene and scale, for the ordering only.", "",
             "| row | seeds | training views | PSNR | SSIM | depth AbsRel | step time | train time | paper PSNR / SSIM |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        m, s = r["metrics"], r["seeds"]
        p = r["paper"]
        paper = "—" if p is None else f"{_fmt(p[0])} / {_fmt(p[1])}"
        seeds = "—" if r["row"].startswith("ref_") else str(s)
        step = "—" if r["step_time_s"] is None else f"{r['step_time_s']:.3f} s"
        tt = "—" if r["train_time_s"] is None else f"{r['train_time_s'] / 60:.1f} min"
        lines.append(f"| {r['label']} | {seeds} | {r['training_views']} | {_cell(m.get('psnr'), s, 2)} | "
                     f"{_cell(m.get('ssim'), s, 3)} | {_cell(m.get('abs_rel'), s, 3)} | {step} | {tt} | {paper} |")
    for obj in args.objects:
        if obj not in per_object:
            continue
        lines += ["", f"**{obj}**", "", "| row | seeds | PSNR | SSIM | depth AbsRel |", "|---|---|---|---|---|"]
        order = {k: i for i, k in enumerate(LABEL)}
        for r in sorted(per_object[obj], key=lambda r: order[r["row"]]):
            m, s = r["metrics"], r["seeds"]
            lines.append(f"| {r['label']} | {s} | {_cell(m.get('psnr'), s, 2)} | {_cell(m.get('ssim'), s, 3)} | "
                         f"{_cell(m.get('abs_rel'), s, 3)} |")
    diverged = sorted(Path(out).glob("runs/*/*/seed*/diverged.json"))
    if diverged:
        lines += ["", "**Runs that diverged** (the trainer stopped at a non-finite loss; no record):", ""]
        for f in diverged:
            d = json.loads(f.read_text())
            lines.append(f"- {d['object']}, {LABEL.get(d['row'], d['row'])}, seed {d['seed']}: {d['error'].split(';')[0]}")
    _write(out / "results.md", "\n".join(lines) + "\n")
    flines = ["| claim | metric | A − B | 95 % interval | n views | seeds A / B | verdict |",
              "|---|---|---|---|---|---|---|"]
    for f in found:
        flines.append(f"| {f['claim']} | {f['metric']} | {f['mean']:+.3f} | [{f['lo']:+.3f}, {f['hi']:+.3f}] | "
                      f"{f['n']} | {f['seeds_a']} / {f['seeds_b']} | **{f['verdict']}** |")
    _write(out / "findings.md", "\n".join(flines) + "\n")
    _write(out / "findings.json", json.dumps(found, indent=1))
    _write(out / "results.json", json.dumps({"args": {k: (list(v) if isinstance(v, tuple) else v)
                                                      for k, v in vars(args).items()},
                                             "rows": rows, "per_object": per_object, "findings": found},
                                            indent=1, default=str))
    print("\n".join(lines))
    print("\n".join(flines))


def write_grid(out: Path, workdirs: Path, data: Path, rows: list[str], seed: int, n: int = 6,
               split: str = "spiral") -> None:
    """``grid.png``: ground truth, nearest neighbour, each learned row's prediction and DeepVoxels' depth."""
    import jax

    from nvs_jax import deepvoxels_baselines as dvb
    from nvs_jax import train, visual
    from nvs_jax.data import load_dataset

    tr, te = load_dataset(data, "train", image_size=64), load_dataset(data, split, image_size=64)
    n = min(n, len(te.images))
    grid = {"ground truth": te.images[:n], "nearest neighbour": dvb.nearest_neighbour(tr.c2w, tr.images, te.c2w[:n])}
    depth_rows = {}
    for row in rows:
        work = Path(workdirs) / data.name / row / f"seed{seed}"
        if not (work / "config.json").is_file():
            continue
        spec, tc, mc, _ = train.load_run(work)
        mesh = train.make_mesh(1)
        sources = training_views(tr, row)
        first = train.eval_batch(spec, mc, te, np.zeros(1, np.int64), tc.seed, sources)
        state = train.restore_state(spec, tc, mc, work, first, mesh, "latest")
        render = train.make_predict(spec, mc, mesh)
        preds = [jax.device_get(render(state, train.put_batch(
            train.eval_batch(spec, mc, te, np.array([i]), tc.seed, sources), mesh))) for i in range(n)]
        grid[LABEL[row]] = np.clip(np.concatenate([np.asarray(p["image"]) for p in preds]), 0, 1)
        if row == "deepvoxels" and "depth" in preds[0]:
            depth_rows["DeepVoxels depth"] = np.concatenate([np.asarray(p["depth"]) for p in preds])
    if depth_rows:
        d = te.depths[:n]
        fg = d > 0

        def shade(x):  # near bright, far dark, each row on its own 1-99 % range over the object's pixels
            vals = x[fg] if fg.any() else x.reshape(-1)
            lo, hi = np.percentile(vals, 1), np.percentile(vals, 99)
            out = np.clip((hi - x) / max(hi - lo, 1e-6), 0, 1) * fg
            return np.repeat(out[..., None], 3, -1).astype(np.float32)

        grid["ground-truth depth"] = shade(d)
        grid.update({f"{k} (object pixels)": shade(v) for k, v in depth_rows.items()})
    img = visual.image_grid(grid)
    visual.save_png(out / "grid.png", np.repeat(np.repeat(img, 2, 0), 2, 1))
    _write(out / "grid_rows.txt", ", ".join(grid) + f" (object {data.name}, seed {seed})\n")


def plot_curves(workdirs: Path, out: Path, objects, rows, seeds) -> None:
    """``curves.png``: validation PSNR against wall-clock minutes, one line per object, row and seed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from nvs_jax.visual import save_figure

    fig, ax = plt.subplots(figsize=(8, 4.5))
    colours = {}
    for row in rows:
        for obj in objects:
            for s in seeds:
                path = Path(workdirs) / obj / row / f"seed{s}" / "metrics.jsonl"
                if not path.is_file():
                    continue
                recs = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
                if not recs:
                    continue
                t0 = recs[0]["time"]
                val = [((r["time"] - t0) / 60, r["val/psnr"]) for r in recs if "val/psnr" in r]
                if not val:
                    continue
                kw = {"color": colours[row]} if row in colours else {"label": LABEL[row]}
                (line,) = ax.plot(*zip(*val), "o-", lw=1.0, ms=3, alpha=0.8, **kw)
                colours.setdefault(row, line.get_color())
    ax.set(xlabel="wall-clock minutes (2 cores)", ylabel="PSNR (dB), validation views",
           title="validation PSNR while training (one line per object and seed)")
    ax.grid(True, alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7)
    save_figure(fig, out / "curves.png")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default="out/data/deepvoxels", help="one object dataset per object (generated when missing)")
    p.add_argument("--objects", default=",".join(OBJECTS), help="comma-separated objects (nvs_jax.data.scenes.OBJECTS)")
    p.add_argument("--views", type=int, default=48, help="training views per object when generating")
    p.add_argument("--out", default=str(HERE / "results"), help="records, tables, findings and figures")
    p.add_argument("--workdirs", default="out/deepvoxels_runs", help="one work dir per object, row and seed")
    p.add_argument("--steps", type=int, default=2000, help="steps per learned row (the cpu preset's 2,000)")
    p.add_argument("--seeds", default="0,1,2", help="comma-separated training seeds")
    p.add_argument("--split", default="spiral", help="the held-out views scored: spiral (24 views on a spiral of "
                   "the upper hemisphere, as DeepVoxels' test sets) or test (12 random held-out views)")
    p.add_argument("--rows", default=",".join(TRAIN_ORDER), help="learned rows, trained in this order")
    p.add_argument("--main", action="store_true", help="only DeepVoxels and its baselines: " + ", ".join(MAIN))
    p.add_argument("--report-only", action="store_true", help="tables and findings from the records; no training")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)

    from nvs_jax import train
    from nvs_jax.data.scenes import OBJECTS as KNOWN

    from nvs_jax import results

    args.objects = results.parse_names(args.objects, KNOWN, "--objects")
    chosen = ([r for r in TRAIN_ORDER if r in MAIN] if args.main else
              results.parse_names(args.rows, {r[0] for r in ROWS}, "--rows"))
    seeds = results.parse_seeds(args.seeds)
    if args.steps < 1 or not args.objects:
        raise SystemExit("need at least one object and --steps >= 1")
    out = Path(args.out)
    datas = {}
    if not args.report_only:
        for obj in args.objects:
            datas[obj] = object_data(Path(args.data), obj, args.views, not args.no_progress)
            write_references(datas[obj], out, args.split)
        for seed in seeds:  # seed-major, then object: a stopped run leaves complete seeds
            for obj in args.objects:
                for row in chosen:
                    rec = record_dir(out, obj, row, seed)
                    old = json.loads((rec / "metrics.json").read_text()) if (rec / "metrics.json").is_file() else {}
                    if old.get("step") == args.steps and old.get("split") == args.split:
                        print(f"== {obj} {row} seed {seed}: recorded", flush=True)
                        continue
                    if (rec / "diverged.json").is_file():
                        print(f"== {obj} {row} seed {seed}: diverged before ({rec / 'diverged.json'})", flush=True)
                        continue
                    print(f"== {obj} {row} seed {seed}", flush=True)
                    try:
                        r = run_row(row, datas[obj], Path(args.workdirs) / obj / row / f"seed{seed}", rec, args.steps,
                                    seed, not args.no_progress, args.split, old)
                    except train.NonFiniteError as e:  # a result, recorded: the other rows go on
                        _write(rec / "diverged.json", json.dumps({"row": row, "object": obj, "seed": seed,
                                                                  "error": str(e)}, indent=1))
                        print(f"   diverged: {e}", flush=True)
                        continue
                    print(f"   psnr {r['metrics']['psnr']['mean']:.2f} ssim {r['metrics']['ssim']['mean']:.3f}",
                          flush=True)
    records = load_records(out, args.objects, args.steps, args.split)
    rows, found, per_object = summarise(records, args.objects)
    write_report(out, rows, found, per_object, args)
    first = Path(args.data) / args.objects[0]
    if (first / "meta.json").is_file():
        write_grid(out, Path(args.workdirs), first, [r for r in TRAIN_ORDER if (args.objects[0], r) in records],
                   seeds[0], split=args.split)
    plot_curves(Path(args.workdirs), out, args.objects, [r["row"] for r in rows if not r["row"].startswith("ref_")],
                seeds)
    return 0


if __name__ == "__main__":
    sys.exit(main())
