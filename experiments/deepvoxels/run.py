"""DeepVoxels vs its baselines on one synthetic object (supplement Table 1), at the cpu preset.

    nice -n 10 python experiments/deepvoxels/run.py --data /tmp/dv_object64 [--models deepvoxels nn ...]
        [--seeds 0] [--steps 2000] [--views 48]

Generates the ``object`` data (64², ``--views`` training views) if ``--data`` is empty, trains every
model of ``--models`` per seed with `nvs_jax.train.fit` (each in ``runs/<model>_s<seed>``, resumable)
and scores it on the held-out test views: PSNR / SSIM on the image with the border cropped, depth
AbsRel on object pixels (where the model predicts depth). DeepVoxels renders from the test pose and
its grid alone (`nvs_jax.train.score_run`); the learned baselines get the nearest *training* view as
their source; nearest neighbour is scored directly. Finished rows of results.json are skipped, so
re-running after an interruption resumes. Writes results.json (atomically), results.md (the paper's
numbers beside) and grid.png (ground truth, then one row per model, on the first test views).

Expected cost on a 2-core CPU: a few minutes per baseline, DeepVoxels ~15 min at 2,000 steps.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import jax
import numpy as np

from nvs_jax import deepvoxels as dv
from nvs_jax import deepvoxels_baselines as dvb
from nvs_jax import evaluation, models, train, visual
from nvs_jax.data import generate, load_dataset

HERE = Path(__file__).resolve().parent
# Supplement Table 1 (bus scene, 512², 479 training views): PSNR / SSIM.
PAPER = {"nn": (17.96, 0.89), "dv_tatarchenko": (22.58, 0.94), "dv_worrall": (19.30, 0.91),
         "dv_pix2pix": (24.41, 0.95), "deepvoxels": (31.78, 0.98), "deepvoxels_no_occlusion": (None, None)}
NAMES = {"nn": "Nearest neighbour", "dv_tatarchenko": "Tatarchenko et al.", "dv_worrall": "Worrall et al.",
         "dv_pix2pix": "Pix2Pix", "deepvoxels": "DeepVoxels", "deepvoxels_no_occlusion": "DeepVoxels, no occlusion net"}
GRID_VIEWS = 6


def atomic_json(path: Path, obj) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=True))
    os.replace(tmp, path)


def score_baseline(workdir: Path, train_ds, test_ds):
    """A learned baseline on the test views, each with its nearest training view as the source."""
    spec, tc, mc, _ = train.load_run(workdir)
    mesh = train.make_mesh(1)
    ev = spec.evaluator(mc)
    rng = np.random.default_rng(0)
    first = dv.neighbour_batch(mc, test_ds, [0], rng=rng, source_ds=train_ds, pick="nearest")
    state = train.restore_state(spec, tc, mc, workdir, first, mesh, "best")
    step = train.make_eval_step(spec, mc, mesh)
    acc, preds = ev.init(), []
    for i in range(len(test_ds)):
        host = dv.neighbour_batch(mc, test_ds, [i], rng=rng, source_ds=train_ds, pick="nearest")
        pred, out = step(state, train.put_batch(host, mesh))
        acc = ev.update(acc, {k: np.asarray(v) for k, v in out.items()}, host)
        preds.append(np.asarray(pred["image"])[0])
    summary, _ = ev.result(acc)
    return summary, np.stack(preds)


def score_nn(train_ds, test_ds, image_size):
    ev = evaluation.view_synthesis_evaluator(vis_masks=False, border=dv.border_pixels(image_size))
    pred = dvb.nearest_neighbour(train_ds.c2w, train_ds.images, test_ds.c2w)
    b = {"tgt_image": test_ds.images, "tgt_depth": test_ds.depths}
    out = ev.per_batch(b, {"image": pred})
    acc = ev.update(ev.init(), {k: np.asarray(v) for k, v in out.items()}, b)
    return ev.result(acc)[0], pred


def write_markdown(results: dict, path: Path, meta: dict) -> None:
    lines = ["# DeepVoxels and baselines on one synthetic object (cpu preset)", "",
             f"Data: `object` family, {meta['views']} training views at {meta['size']}², {meta['test']} test views, "
             f"seed {meta['data_seed']}. {meta['steps']} steps per learned model, batch 1 (schedule `object/cpu`). "
             "PSNR / SSIM on the image with the border cropped; AbsRel of the depth on object pixels. "
             "The paper's column is supplement Table 1 (bus, 512², 479 views) — a different scene and scale, "
             "for the ordering only.", "",
             "| model | seed | PSNR | SSIM | AbsRel | train s | paper PSNR / SSIM |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for key in sorted(results, key=lambda k: (list(NAMES).index(results[k]["model"]), results[k]["seed"])):
        r = results[key]
        p = PAPER.get(r["model"], (None, None))
        paper = f"{p[0]:.2f} / {p[1]:.2f}" if p[0] is not None else "–"
        ab = r.get("abs_rel")
        ab = f"{ab:.3f}" if ab is not None and np.isfinite(ab) else "–"
        lines.append(f"| {NAMES[r['model']]} | {r['seed']} | {r['psnr']:.2f} | {r['ssim']:.3f} | {ab} | "
                     f"{r.get('train_seconds', 0):.0f} | {paper} |")
    path.write_text("\n".join(lines) + "\n")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--out", type=Path, default=HERE)
    ap.add_argument("--models", nargs="+", default=["nn", "deepvoxels", "dv_pix2pix", "dv_tatarchenko", "dv_worrall"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0])
    ap.add_argument("--steps", type=int, default=0, help="override the cpu schedule's steps (0: keep)")
    ap.add_argument("--views", type=int, default=48)
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--preset", default="cpu")
    args = ap.parse_args(argv)

    if not (args.data / "meta.json").exists():
        generate("object", args.data, size=args.size, views=args.views, seed=0, progress=False)
    train_ds = load_dataset(args.data, "train", image_size=args.size)
    val_ds = load_dataset(args.data, "val", image_size=args.size)
    test_ds = load_dataset(args.data, "test", image_size=args.size)
    out = args.out
    (out / "runs").mkdir(parents=True, exist_ok=True)
    res_path = out / "results.json"
    results = json.loads(res_path.read_text()) if res_path.exists() else {}
    preds = {}
    steps = None
    for model in args.models:
        for seed in args.seeds:
            key = f"{model}_s{seed}"
            workdir = out / "runs" / key
            if model == "nn":
                t0 = time.time()
                summary, preds[model] = score_nn(train_ds, test_ds, args.size)
                row = {"model": model, "seed": seed, "train_seconds": 0.0, "score_seconds": time.time() - t0}
            else:
                spec = models.get(model)
                over = {"seed": str(seed), "progress": "false", "tensorboard": "false", "num_devices": "1"}
                if args.steps:
                    over["steps"] = str(args.steps)
                tc, mc = train.resolve_config(spec, args.preset, over)
                steps = tc.steps
                if key in results and results[key].get("steps") == tc.steps:
                    print(f"{key}: done, skipped", flush=True)
                    continue
                t0 = time.time()
                ckpt = train.Checkpoints(workdir, tc.keep, read_only=True) if (workdir / "config.json").exists() else None
                done = ckpt is not None and ckpt.latest_step() == tc.steps
                if ckpt is not None:
                    ckpt.close()
                if not done:  # trained runs are only re-scored
                    train.fit(spec, train_ds, workdir, tc, mc, val_ds=val_ds, preset=args.preset)
                t_train = time.time() - t0 if not done else results.get(key, {}).get("train_seconds", float("nan"))
                t0 = time.time()
                if model.startswith("deepvoxels"):
                    sc = train.score_run(workdir, test_ds, "test", mesh=train.make_mesh(1))
                    summary = sc.evaluation.summary
                    render = train.make_predict(spec, mc, train.make_mesh(1))
                    preds[model] = np.concatenate([np.asarray(render(sc.state, train.put_batch(
                        train.eval_batch(spec, mc, test_ds, [i], seed), train.make_mesh(1)))["image"])
                        for i in range(min(GRID_VIEWS, len(test_ds)))])
                else:
                    summary, preds[model] = score_baseline(workdir, train_ds, test_ds)
                row = {"model": model, "seed": seed, "steps": tc.steps, "train_seconds": t_train,
                       "score_seconds": time.time() - t0}
            row.update({k: float(v) for k, v in summary.items()})
            results[key] = row
            atomic_json(res_path, results)
            print(f"{key}: PSNR {row['psnr']:.2f} SSIM {row['ssim']:.3f} AbsRel {row.get('abs_rel', float('nan')):.3f}",
                  flush=True)
            write_markdown(results, out / "results.md", {"views": len(train_ds), "size": args.size,
                                                         "test": len(test_ds), "data_seed": 0,
                                                         "steps": steps or "–"})
    if preds:
        n = min(GRID_VIEWS, len(test_ds))
        rows = {"ground truth": test_ds.images[:n], **{m: np.asarray(p)[:n] for m, p in preds.items()}}
        visual.save_png(out / "grid.png", visual.image_grid(rows))
        (out / "grid_rows.txt").write_text("\n".join(rows) + "\n")
    write_markdown(results, out / "results.md", {"views": len(train_ds), "size": args.size, "test": len(test_ds),
                                                 "data_seed": 0, "steps": steps or "–"})


if __name__ == "__main__":
    sys.exit(main())
