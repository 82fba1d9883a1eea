"""When does geometry appear in an RGBD-GAN run? Every kept checkpoint of one work dir measured on the same
generated objects: the azimuth change recovered from a generated RGB-D pair, the background-nearer rate,
the object's depth relief against the real cars', and camera following by the pose regressor against
its own chance level (commands permuted).

    PYOPENGL_PLATFORM=egl python experiments/rgbdgan/trajectory.py WORKDIR --data DATA --out OUT.json
        [--objects 100] [--every 2000]

Objects: latent seeds 10,000 + i at the commanded cameras of `nvs_jax.rgbdgan_measures.run_measures`
(uniform over the prior, rng 0), each rendered at azimuth a and a + 0.5 rad. The split scored for the model's own evaluator is val
(nothing here is chosen on it). Writes OUT.json atomically after each checkpoint, so a stopped run keeps
what it measured; a rerun measures only the missing steps. Then, beside it, findings.json / .md: per
step, "follows its camera beyond chance" (`nvs_jax.results.finding` with the sign-flip permutation test
over the objects, on the run's own two readings) and the geometry criteria of the study (the Δ recovered
within a third of the commanded change, the background farther than the car in >= 90 % of images, the
object's relief against the real cars'), each with the Holm-adjusted verdicts of the table.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def relief(depth, mask) -> np.ndarray:
    """Per image: the 90th minus the 10th percentile of depth over ``mask`` (NaN where the mask is empty)."""
    out = np.full(len(depth), np.nan)
    for i, (d, m) in enumerate(zip(depth, mask)):
        if m.sum() >= 4:
            lo, hi = np.percentile(d[m], [10, 90])
            out[i] = hi - lo
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("workdir")
    p.add_argument("--data", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--objects", type=int, default=100)
    p.add_argument("--every", type=int, default=2000, help="measure checkpoints whose step is a multiple of this")
    p.add_argument("--regressor", default=str(HERE / "results" / "pose_regressor.msgpack"))
    p.add_argument("--findings-only", action="store_true", help="rewrite the findings from OUT.json; measure nothing")
    args = p.parse_args(argv)
    if args.findings_only:
        write_findings(json.loads(Path(args.out).read_text()), Path(args.out).parent)
        return 0

    import jax
    import jax.numpy as jnp

    from nvs_jax import camera, rgbdgan, rgbdgan_measures as rm, train
    from nvs_jax.data import load_dataset
    from nvs_jax.io import atomic_write_bytes

    wd, out = Path(args.workdir), Path(args.out)
    steps = sorted(int(d.name) for d in (wd / "checkpoints").iterdir() if d.name.isdigit())
    steps = [s for s in steps if s % args.every == 0]
    rec = json.loads(out.read_text()) if out.is_file() else {"workdir": str(wd), "objects": args.objects, "steps": {}}
    val = load_dataset(args.data, "val")
    real_mask = val.depths > 0
    rec["real_relief_median"] = float(np.nanmedian(relief(val.depths, real_mask)))
    tr = load_dataset(args.data, "train")
    regressor, _ = rm.cached_pose_regressor(tr.images, *(np.asarray(a) for a in rgbdgan.angles_from_c2w(tr.c2w)),
                                            Path(args.regressor))
    for s in steps:
        if str(s) in rec["steps"]:
            continue
        t0 = time.perf_counter()
        scored = train.score_run(wd, args.data, "val", checkpoint=s, keep_predictions=0)
        spec, cfg = scored.spec, scored.model_cfg
        k = np.asarray(scored.dataset.intrinsics[0])
        predict = jax.jit(lambda st, inp: spec.predict(cfg, st, inp))

        def render(az, el, seeds):
            c2w = camera.spherical_pose_jax(jnp.asarray(az, jnp.float32), jnp.asarray(el, jnp.float32),
                                            cfg.camera_radius)
            pred = predict(scored.state, {"tgt_c2w": c2w, "seed": jnp.asarray(seeds, jnp.int32)})
            return np.asarray(pred["image"]), np.asarray(pred["depth"])

        per, _ = rm.run_measures(render, regressor, k, cfg.azimuth_range, cfg.elevation_range, cfg.camera_radius,
                                 n=args.objects)
        az, el = rm.commanded_cameras(cfg.azimuth_range, cfg.elevation_range, args.objects)
        rgb, d = render(az, el, np.arange(10_000, 10_000 + args.objects))
        m = rm.foreground_mask(rgb)
        rel = relief(d, m)
        err, chance = per["az_err_mod180_aligned"], per["az_err_mod180_aligned_shuffled"]
        rec["steps"][str(s)] = {
            "pose_rec_err_deg": float(np.mean(per["pose_rec_err"])),
            "pose_rec_err_deg_median": float(np.median(per["pose_rec_err"])),
            "bg_nearer": float(np.nanmean(per["bg_nearer"])),
            "relief_median": float(np.nanmedian(rel)),
            "fg_depth_median": float(np.nanmedian(per["fg_depth_median"])),
            "az_err_mod180_aligned": float(np.mean(err)), "az_err_chance": float(np.mean(chance)),
            "swd": float(scored.evaluation.summary.get("swd", np.nan)),
            "per_example": {"pose_rec_err": per["pose_rec_err"].tolist(), "bg_nearer": per["bg_nearer"].tolist(),
                            "relief": rel.tolist(), "az_err": np.asarray(err).tolist(),
                            "az_err_chance": np.asarray(chance).tolist()},
            "measure_s": time.perf_counter() - t0}
        r = rec["steps"][str(s)]
        print(f"step {s}: Δ err {r['pose_rec_err_deg']:.1f}° bg nearer {r['bg_nearer']:.2f} relief "
              f"{r['relief_median']:.4f} (real {rec['real_relief_median']:.4f}) az err {r['az_err_mod180_aligned']:.1f}° "
              f"(chance {r['az_err_chance']:.1f}°) swd {r['swd']:.1f}", flush=True)
        out.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(out, json.dumps(rec, indent=1).encode())
    write_findings(rec, out.parent)
    return 0


def write_findings(rec: dict, folder: Path) -> None:
    """findings.json / .md of a trajectory record (see the module docstring)."""
    from nvs_jax import results
    from nvs_jax.io import atomic_write_bytes

    found, lines = [], ["| step | Δ err ° (≤ 9.5 wanted) | bg nearer (≤ 0.10 wanted) | relief (real "
                        f"{rec['real_relief_median']:.3f}) | az err − chance ° [95 %], p | verdict |", "|---|---|---|---|---|---|"]
    for step in sorted(rec["steps"], key=int):
        r, per = rec["steps"][step], rec["steps"][step]["per_example"]
        f = results.finding(f"step {step} follows its camera beyond chance", np.asarray(per["az_err"])[None],
                            np.asarray(per["az_err_chance"])[None], direction="min", chance=True)
        found.append({**f, "step": int(step), "pose_rec_err_deg": r["pose_rec_err_deg"], "bg_nearer": r["bg_nearer"],
                      "relief_median": r["relief_median"], "real_relief_median": rec["real_relief_median"],
                      "geometry": bool(r["pose_rec_err_deg"] <= 28.65 / 3 and r["bg_nearer"] <= 0.10)})
    found = results.adjust(found)
    for f in found:
        lines.append(f"| {f['step']} | {f['pose_rec_err_deg']:.1f} | {f['bg_nearer']:.2f} | {f['relief_median']:.4f} | "
                     f"{f['mean']:+.3g} [{f['lo']:+.3g}, {f['hi']:+.3g}], p = {f['p']:.2g} | {f['verdict']} |")
    atomic_write_bytes(folder / "findings.json", json.dumps(found, indent=1).encode())
    atomic_write_bytes(folder / "findings.md", ("\n".join(lines) + "\n").encode())


if __name__ == "__main__":
    sys.exit(main())
