"""Can the photometric pose refinement of `run.py` recover rotations at all, given a model that was
trained on the *clean* poses? An upper bound for the ``deepvoxels_noise*_refined`` rows.

    PYOPENGL_PLATFORM=egl python experiments/deepvoxels/refine_check.py \\
        [--workdir out/deepvoxels_runs/pedestal/deepvoxels/seed0] [--data out/data/deepvoxels/pedestal] \\
        [--noise 1,5] [--views 16] [--axes 0,1,2] [--sensitivity] [--out DIR]

From the DeepVoxels run in ``--workdir`` (its latest checkpoint, trained on clean poses), each of the
first ``--views`` training views is refined three ways with the same Levenberg-Marquardt
(`pose_tools.refine_rotation`, via `run.refine_training_poses`): from its clean rotation (does the
photometric optimum sit at the truth?), and from the rotations perturbed by ±1° and ±5° per Euler angle
(the ablation's noise, `run.rotation_noise`). Writes ``refine_check.json`` (per view) and
``refine_check.md``: the rotation error against the truth before and after, mean and median, and the
error of the viewing direction alone (the optical axis; the rest of the rotation error is roll).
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
sys.path.insert(0, str(HERE))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--workdir", default="out/deepvoxels_runs/pedestal/deepvoxels/seed0")
    p.add_argument("--data", default="out/data/deepvoxels/pedestal")
    p.add_argument("--noise", default="1,5", help="comma-separated noise levels in degrees per Euler angle")
    p.add_argument("--axes", default="0,1,2", help="free rotation components: 0,1,2 (all) or 0,1 (the viewing "
                                                    "direction; the roll is kept)")
    p.add_argument("--views", type=int, default=16, help="the first N training views (each ~3 s per start)")
    p.add_argument("--sensitivity", action="store_true",
                   help="instead: the PSNR of each view's render at its true pose and turned by ±2° and ±5° about "
                        "each camera axis (sensitivity.json / .md); no refinement")
    p.add_argument("--out", default=str(HERE / "results" / "explore" / "refine_check"))
    args = p.parse_args(argv)
    try:
        levels = [float(x) for x in args.noise.split(",") if x]
    except ValueError:
        raise SystemExit(f"--noise must be comma-separated degrees, got {args.noise!r}")
    try:
        axes = tuple(int(a) for a in args.axes.split(",") if a)
    except ValueError:
        raise SystemExit(f"--axes must be comma-separated of 0, 1, 2, got {args.axes!r}")
    if args.views < 1:
        raise SystemExit(f"--views must be >= 1, got {args.views}")

    import run as dv_run

    from nvs_jax import train
    from nvs_jax.data import load_dataset
    from nvs_jax.io import atomic_write_bytes

    spec, train_cfg, model_cfg, _ = train.load_run(args.workdir)
    if not spec.name.startswith("deepvoxels"):
        raise SystemExit(f"--workdir {args.workdir} holds a {spec.name} run, not a DeepVoxels one")
    import jax

    state = train.restore_state(spec, train_cfg, model_cfg, args.workdir, None, train.make_mesh(1), "latest")
    step = int(jax.device_get(state.step))
    full = load_dataset(args.data, "train", image_size=train_cfg.image_size)
    n = min(args.views, len(full.images))

    def first(ds):  # the first n views; the noise is drawn on all of them, as the ablation draws it
        return dataclasses.replace(ds, images=ds.images[:n], depths=None if ds.depths is None else ds.depths[:n],
                                   intrinsics=ds.intrinsics[:n], c2w=ds.c2w[:n], scene=ds.scene[:n])

    clean = first(full)
    rows = []
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.sensitivity:
        return sensitivity(model_cfg, state, step, clean, out, spec.name)
    for level in [0.0] + levels:
        start = first(dv_run.rotation_noise(full, level)) if level > 0 else clean
        t0 = time.perf_counter()
        tmp = out / f".refined_{level:g}.npz"
        tmp.unlink(missing_ok=True)
        _, before, after = dv_run.refine_training_poses(model_cfg, state, start, tmp, clean.c2w, axes)
        refined = np.load(tmp)["c2w"]

        def look(c2w):  # the angle between the optical axes, degrees
            return np.rad2deg(np.arccos(np.clip(np.sum(c2w[:, :3, 2] * clean.c2w[:, :3, 2], -1), -1, 1)))

        rows.append({"noise_deg": level, "before": before.tolist(), "after": after.tolist(),
                     "look_before": look(start.c2w).tolist(), "look_after": look(refined).tolist(),
                     "seconds": time.perf_counter() - t0})
        tmp.unlink(missing_ok=True)
        print(f"noise {level:g}°: {np.mean(before):.2f}° -> {np.mean(after):.2f}° "
              f"(median {np.median(before):.2f}° -> {np.median(after):.2f}°)", flush=True)
    record = {"workdir": str(args.workdir), "model": spec.name, "step": step, "views": n, "axes": axes,
              "rows": rows}
    atomic_write_bytes(out / "refine_check.json", json.dumps(record, indent=1).encode())
    lines = [f"Rotation refinement (`pose_tools.refine_rotation`) by the {spec.name} run at step {step} "
             f"trained on clean poses (`{args.workdir}`), on its first {n} training views, rotation components "
             f"{axes} free (2 = roll). Rotation error "
             "against the true rotations, degrees.", "",
             "| start | error before (mean / median) | after (mean / median) | views improved | "
             "viewing-direction error before / after (mean) | time |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        b, a = np.asarray(r["before"]), np.asarray(r["after"])
        label = "clean" if r["noise_deg"] == 0 else f"±{r['noise_deg']:g}°"
        lines.append(f"| {label} | {b.mean():.2f} / {np.median(b):.2f} | {a.mean():.2f} / {np.median(a):.2f} "
                     f"| {int(np.sum(a < b))} of {len(b)} | {np.mean(r['look_before']):.2f} / "
                     f"{np.mean(r['look_after']):.2f} | {r['seconds']:.0f} s |")
    atomic_write_bytes(out / "refine_check.md", ("\n".join(lines) + "\n").encode())
    print("\n".join(lines))
    return 0


def sensitivity(model_cfg, state, step: int, clean, out: Path, name: str) -> int:
    """How much the render of each view changes when its camera turns about each of its own axes."""
    import jax
    import jax.numpy as jnp

    from nvs_jax import deepvoxels as dv
    from nvs_jax import pose_tools
    from nvs_jax.io import atomic_write_bytes

    state = jax.device_get(state)
    k = jnp.asarray(clean.intrinsics[:1])
    render = jax.jit(lambda c2w: dv.predict(model_cfg, state, {"tgt_c2w": c2w[None], "intrinsics": k})["image"][0])
    b = dv.border_pixels(model_cfg.image_size)
    angles = (-5.0, -2.0, 2.0, 5.0)

    def psnr(pred, img):
        return float(-10 * np.log10(np.mean(np.square(np.asarray(pred) - img)[b:-b, b:-b])))

    per = []
    for i in range(len(clean.images)):
        c2w, img = jnp.asarray(clean.c2w[i]), clean.images[i]
        row = {"view": i, "truth": psnr(render(c2w), img)}
        for axis in range(3):
            for a in angles:
                v = np.zeros(3, np.float32)
                v[axis] = np.deg2rad(a)
                row[f"axis{axis}_{a:+g}"] = psnr(render(pose_tools.turn_camera(c2w, jnp.asarray(v))), img)
        per.append(row)
    atomic_write_bytes(out / "sensitivity.json", json.dumps({"model": name, "step": step, "views": per},
                                                            indent=1).encode())
    names = {0: "x (pitch)", 1: "y (yaw)", 2: "the optical axis (roll)"}
    lines = [f"PSNR of the {name} render (step {step}) of each of {len(per)} training views against its "
             "image, at the true pose and with the camera turned about one of its own axes (mean over the views; the drop "
             f"from the true pose's {np.mean([r['truth'] for r in per]):.2f} dB in brackets).", "",
             "| turned about | " + " | ".join(f"{a:+g}°" for a in angles) + " |", "|---|" + "---|" * len(angles)]
    for axis in range(3):
        cells = []
        for a in angles:
            m = np.mean([r[f"axis{axis}_{a:+g}"] for r in per])
            cells.append(f"{m:.2f} ({m - np.mean([r['truth'] for r in per]):+.2f})")
        lines.append(f"| {names[axis]} | " + " | ".join(cells) + " |")
    atomic_write_bytes(out / "sensitivity.md", ("\n".join(lines) + "\n").encode())
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
