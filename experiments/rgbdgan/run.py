"""RGBD-GAN on the procedural car category at the cpu preset (32², batch 16, 3,000 steps), per variant.

Command (resumable: re-running continues each unfinished run from its latest checkpoint and skips
finished ones; every output is written atomically):

    PYOPENGL_PLATFORM=egl nice -n 10 .venv/bin/python experiments/rgbdgan/run.py \\
        --variants rgbdgan_pggan rgbdgan_pggan_no3d --seeds 0 [--steps N]

Data: ``experiments/rgbdgan/data`` (generated on first use: `nvs_jax.data.generate("category", ...,
size=32)`, 200 train instances, one random view each). Writes ``results/results.json``,
``results/results.md`` and ``results/samples_<run>.png`` (4 seeds swept over 8 azimuths at elevation 0,
RGB and depth rows). Measures per run:

* SWD × 10³ (PGGAN's multi-scale sliced Wasserstein distance, `nvs_jax.metrics`) between images
  generated at the test split's cameras and the test images (the model's evaluator, `train.score_run`);
* camera obedience on generated pairs (one seed, azimuth a and a + Δ, elevation 0, Δ = 0.2 and 0.5 rad):
  the azimuth change recovered from the RGBD pair (`nvs_jax.pose_tools.recover_azimuth`), its error
  in degrees, and the warp consistency (`rgbd_consistency_terms`, mean over valid pixels) at the
  commanded Δ against the reversed -Δ -- a generator that obeys its camera is more consistent at +Δ;
* step time (median of the logged intervals) and total train time.

Expected cost on a shared 2-core CPU: about 0.5-1 s per step for the PGGAN-like generator.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from nvs_jax import camera, metrics, models, pose_tools, train, visual
from nvs_jax.data import generate, load_dataset
from nvs_jax.render import warp

HERE = Path(__file__).resolve().parent
PAPER_FID = {  # RGBD-GAN Table 1, ShapeNet car, 128² (FID; not comparable with SWD at 32²). The paper's
    # "PGGAN" / "StyleGAN" rows are unconditional GANs; the camera-conditioned *_no3d runs have no paper row.
    "rgbdgan_pggan_uncond": 16.7, "rgbdgan_pggan": 14.5, "rgbdgan_stylegan_uncond": 15.5, "rgbdgan_stylegan": 13.5}
DELTAS = (0.2, 0.5)


def atomic_write(path: Path, text: str) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def train_run(name, seed, data_dir, out, steps):
    """Train (or resume) one run; returns its record of time spent (accumulated over resumed segments)."""
    spec = models.get(name)
    overrides = {"seed": str(seed), "progress": "false", "tensorboard": "false"}
    if steps:
        overrides["steps"] = str(steps)
    tc, mc = train.resolve_config(spec, "cpu", overrides)
    workdir = out / "runs" / f"{name}_s{seed}"
    timing_path = workdir.parent / f"{workdir.name}_timing.json"
    timing = json.loads(timing_path.read_text()) if timing_path.exists() else {"train_seconds": 0.0, "segments": []}
    if timing.get("finished_steps") == tc.steps:
        return workdir, timing
    train_ds = load_dataset(data_dir, "train")
    val_ds = load_dataset(data_dir, "val")
    t = time.perf_counter()
    res = train.fit(spec, train_ds, workdir, tc, mc, val_ds=val_ds, preset="cpu", data_path=data_dir)
    wall = time.perf_counter() - t
    timing["train_seconds"] += wall
    timing["segments"].append({"start_step": res.start_step, "wall_seconds": wall,
                               "steps_per_second": res.steps_per_second, "seconds": res.seconds})
    timing["finished_steps"] = tc.steps
    timing_path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(timing_path, json.dumps(timing, indent=1))
    return workdir, timing


def median_step_seconds(workdir: Path) -> float | None:
    """Median seconds per step from the wall-clock stamps of metrics.jsonl (logged every log_every steps)."""
    path = workdir / "metrics.jsonl"
    if not path.exists():
        return None
    rows = [json.loads(l) for l in path.read_text().splitlines() if l.strip()]
    stamps = [(r["step"], r["time"]) for r in rows if "time" in r and "step" in r and "loss" in r]
    dt = [(t2 - t1) / (s2 - s1) for (s1, t1), (s2, t2) in zip(stamps, stamps[1:]) if s2 > s1]
    return float(np.median(dt)) if dt else None


def untrained_swd(spec, cfg, train_cfg, ds) -> float:
    """The evaluator's SWD of a freshly initialised generator (the run's own init key) on ``ds``."""
    mesh = train.make_mesh(train_cfg.num_devices)
    example = train.eval_batch(spec, cfg, ds, np.arange(train_cfg.batch_size) % len(ds))
    state = train.init_state(spec, cfg, example, train.root_keys(train_cfg.seed)[0])
    ev = train.evaluate_dataset(spec, cfg, state, ds, train.eval_batch_size(train_cfg, mesh), mesh)
    return float(ev.summary["swd"])


def wall_seconds_from_log(workdir: Path) -> float:
    """Seconds between the first and the last record of metrics.jsonl (a run still in progress)."""
    rows = [json.loads(l) for l in (workdir / "metrics.jsonl").read_text().splitlines() if l.strip()]
    return float(rows[-1]["time"] - rows[0]["time"]) if len(rows) > 1 else 0.0


def camera_measures(spec, cfg, state, intrinsics, num_seeds=8):
    """Pose recovery and forward / reversed consistency on generated pairs (see the module docstring)."""
    predict = jax.jit(lambda st, inp: spec.predict(cfg, st, inp))
    rng = np.random.default_rng(0)
    rows = []
    for seed in range(num_seeds):
        a = float(rng.uniform(-np.pi, np.pi))
        az = np.array([a] + [a + d for d in DELTAS], np.float32)
        c2w = camera.spherical_pose_jax(jnp.asarray(az), jnp.zeros(len(az)), 1.0)
        pred = predict(state, {"tgt_c2w": c2w, "seed": jnp.full((len(az),), 10_000 + seed, jnp.int32)})
        rgb, depth = np.asarray(pred["image"]), np.asarray(pred["depth"])
        for i, d in enumerate(DELTAS, start=1):
            fit = pose_tools.recover_azimuth(rgb[0], depth[0], rgb[i], depth[i], intrinsics, c2w[0],
                                             search=(-1.0, 1.0), num=41)
            fwd = warp.rgbd_consistency_terms(rgb[0], depth[0], rgb[i], depth[i], intrinsics, c2w[0], c2w[i])
            rev_c2w = pose_tools.rotate_about_z(c2w[0], -d)
            rev = warp.rgbd_consistency_terms(rgb[0], depth[0], rgb[i], depth[i], intrinsics, c2w[0], rev_c2w)
            rows.append({"seed": seed, "delta": d, "recovered": fit.delta,
                         "error_deg": float(np.rad2deg(abs(fit.delta - d))),
                         "consistency_fwd": float(jnp.sum(fwd.rgb)), "consistency_rev": float(jnp.sum(rev.rgb))})
    out = {}
    for d in DELTAS:
        sel = [r for r in rows if r["delta"] == d]
        out[f"pose_error_deg@{d}"] = float(np.median([r["error_deg"] for r in sel]))
        out[f"recovered_median@{d}"] = float(np.median([r["recovered"] for r in sel]))
        out[f"consistency_fwd@{d}"] = float(np.mean([r["consistency_fwd"] for r in sel]))
        out[f"consistency_rev@{d}"] = float(np.mean([r["consistency_rev"] for r in sel]))
        out[f"fwd_better_share@{d}"] = float(np.mean([r["consistency_fwd"] < r["consistency_rev"] for r in sel]))
    return out, rows


def sample_grid(spec, cfg, state, path: Path, seeds=(0, 1, 2, 3), num_az=8):
    predict = jax.jit(lambda st, inp: spec.predict(cfg, st, inp))
    az = np.linspace(-np.pi, np.pi, num_az, endpoint=False).astype(np.float32)
    rows = {}
    for s in seeds:
        c2w = camera.spherical_pose_jax(jnp.asarray(az), jnp.zeros(num_az), 1.0)
        pred = predict(state, {"tgt_c2w": c2w, "seed": jnp.full((num_az,), s, jnp.int32)})
        rows[f"rgb seed {s}"] = np.asarray(pred["image"])
        rows[f"depth seed {s}"] = np.stack([visual.colorize_depth(d, 0.5, 1.5) for d in np.asarray(pred["depth"])])
    visual.save_png(path, visual.image_grid(rows))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--variants", nargs="+", default=["rgbdgan_pggan", "rgbdgan_pggan_no3d"])
    p.add_argument("--seeds", nargs="+", type=int, default=[0])
    p.add_argument("--steps", type=int, default=0, help="override the cpu schedule's 3,000 steps (0 = keep)")
    p.add_argument("--data", type=Path, default=HERE / "data")
    p.add_argument("--out", type=Path, default=HERE / "results")
    p.add_argument("--score-only", action="store_true",
                   help="score the latest checkpoint of each run as it stands, without training further")
    args = p.parse_args(argv)
    if not (args.data / "meta.json").exists():
        generate("category", args.data, size=32, seed=0, progress=False)
    args.out.mkdir(parents=True, exist_ok=True)
    results_path = args.out / "results.json"
    results = json.loads(results_path.read_text()) if results_path.exists() else {}
    for name in args.variants:
        for seed in args.seeds:
            key = f"{name}_s{seed}"
            if args.score_only:
                workdir = args.out / "runs" / key
                timing_path = workdir.parent / f"{key}_timing.json"
                timing = (json.loads(timing_path.read_text()) if timing_path.exists() else
                          {"train_seconds": wall_seconds_from_log(workdir), "unfinished": True})
                scored = train.score_run(workdir, args.data, "test", checkpoint="latest")
            else:
                workdir, timing = train_run(name, seed, args.data, args.out, args.steps)
                scored = train.score_run(workdir, args.data, "test")
            spec, cfg, state = scored.spec, scored.model_cfg, scored.state
            k = np.asarray(scored.dataset.intrinsics[0])
            # References: the untrained generator (step 0) and real training images against the test images.
            swd0 = untrained_swd(spec, cfg, scored.train_cfg, scored.dataset)
            test_real = scored.dataset.images
            train_real = load_dataset(args.data, "train", image_size=test_real.shape[1]).images[:len(test_real)]
            swd_real = float(np.mean(np.asarray(metrics.sliced_wasserstein_distance(
                train_real, test_real, key=jax.random.key(0), patches_per_image=cfg.eval_swd_patches))) * 1e3)
            cam, _ = camera_measures(spec, cfg, state, k)
            sample_grid(spec, cfg, state, args.out / f"samples_{key}.png")
            results[key] = {"model": name, "seed": seed, "step": scored.step, "checkpoint": scored.checkpoint,
                            **{f"test/{m}": v for m, v in scored.evaluation.summary.items()}, **cam,
                            "test/swd_step0": swd0, "reference_swd_train_vs_test_real": swd_real,
                            "num_test_images": int(len(test_real)),
                            "median_step_seconds": median_step_seconds(workdir),
                            "train_seconds": timing["train_seconds"], "finished": not timing.get("unfinished", False),
                            "paper_fid_shapenet_car": PAPER_FID.get(name)}
            # One file per run, merged into results.json: runs of several processes never overwrite each other.
            atomic_write(args.out / "runs" / f"{key}_result.json", json.dumps(results[key], indent=1))
            results = {f.name[:-len("_result.json")]: json.loads(f.read_text())
                       for f in sorted((args.out / "runs").glob("*_result.json"))}
            atomic_write(results_path, json.dumps(results, indent=1, sort_keys=True))
            write_markdown(results, args.out / "results.md")
            print(key, json.dumps(results[key], indent=1), flush=True)


def write_markdown(results, path: Path):
    cols = ["test/swd", "test/swd_step0", "reference_swd_train_vs_test_real", "test/depth_mean",
            "test/depth_std_per_image", "pose_error_deg@0.2", "pose_error_deg@0.5",
            "consistency_fwd@0.2", "consistency_rev@0.2", "consistency_fwd@0.5", "consistency_rev@0.5",
            "fwd_better_share@0.5", "median_step_seconds", "train_seconds", "step", "paper_fid_shapenet_car"]
    lines = ["# RGBD-GAN, car category, cpu preset (32², batch 16)", "",
             "SWD × 10³ on the test split (lower is better); pose error: median |recovered − commanded| azimuth "
             "change in degrees over 8 generated objects; consistency: mean colour warp error at the commanded "
             "(fwd) and reversed (rev) azimuth change. The paper's FID (ShapeNet car, 128², Table 1) is shown "
             "beside for orientation only: a different metric, data and scale.", "",
             "| run | " + " | ".join(cols) + " |", "|" + "---|" * (len(cols) + 1)]
    for key, r in sorted(results.items()):
        vals = []
        for c in cols:
            v = r.get(c)
            vals.append("—" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v)))
        lines.append(f"| {key} | " + " | ".join(vals) + " |")
    atomic_write(path, "\n".join(lines) + "\n")


if __name__ == "__main__":
    sys.exit(main())
