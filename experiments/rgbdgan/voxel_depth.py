"""Does the DeepVoxels-based generator's depth have relief that the Δ recovery misses, or none?

    PYOPENGL_PLATFORM=egl .venv/bin/python experiments/rgbdgan/experiment.py run --rows rgbdgan_deepvoxels \
        --seeds 0 --out out/rgbdgan_dvgen_retrain          # the run (its checkpoint is not committed), ≈ 70 min
    PYOPENGL_PLATFORM=egl .venv/bin/python experiments/rgbdgan/voxel_depth.py \
        out/rgbdgan_runs/rgbdgan_deepvoxels/seed0 --out experiments/rgbdgan/results/voxel_depth
    PYOPENGL_PLATFORM=egl .venv/bin/python experiments/rgbdgan/voxel_depth.py \
        out/rgbdgan_runs/rgbdgan_deepvoxels_binary/seed0 --out experiments/rgbdgan/results/voxel_depth_binary

The generator (`nvs_jax.rgbdgan_voxel.VoxelSynthesis`, opacity occlusion as the car config) renders one
volume from two cameras, so the truth of a pair is known: view a + Δ is view a's volume turned by Δ.
For each of the 48 objects the measures score (latent seeds 10,000 + i at the commanded cameras of
`rgbdgan_measures.run_measures`, Δ = 0.5 rad) the probe reads the generator's own occlusion weights
(``return_aux``: w_d = min(σ_d, max(0, 1 − Σ_{e<d} σ_e))) and compares three depths of one render:

* ``reported``: the model's depth, Σ_d w_d z_d + (1 − Σ_d w_d) z_mid (the official map: the weight the
  opacities leave over goes to the middle plane, which is where a rotation about the centre moves nothing);
* ``normalised``: Σ_d w_d z_d / Σ_d w_d where Σ_d w_d >= 0.5, no surface (0) elsewhere: the volume's own
  expected surface without the leftover;
* ``first``: the first plane whose cumulative opacity reaches 0.5, no surface where none does;
* ``hard``: the volume's own surface, the first plane whose opacity σ_d reaches 0.5 (a property of the
  sample, not of the ray, so the same 3D surface from both cameras), with the images rendered again
  through hard weights (``occlusion_logits``: that plane opaque, nothing elsewhere), so each pixel
  shows one surface point: the pair then is that surface turned by Δ, up to what the 2D renderer adds;
* ``features``: ``hard``'s depth with the renderer left out: the composited volume features of the
  hard render (three fixed random projections of the C channels) in place of the images. Sampled from
  one volume, they are the surface turned by Δ up to trilinear sampling;
* ``truth``: the control with the truth known: the same frustum, cameras, hard compositing and
  recovery on a hand-made volume in place of the generated one (a box of half-sides 0.3 × 0.15 × 0.1
  of the scene's unit, textured by smooth random features, empty outside; its surface the first plane
  where the box's occupancy channel reaches 0.5), read through its composited features.

Per depth: its relief over the foreground (P90 − P10, `trajectory.relief`) against the real cars' GT
relief (val), the background-nearer rate, and the azimuth change recovered from the pair
(`pose_tools.recover_azimuth`) against the commanded Δ; per object the total opacity Σ w on the
foreground and on the background. Findings: paired intervals over the objects (`nvs_jax.results`).
Writes probe.json (per checkpoint step: summary, per-object columns, findings; a rerun at another
``--checkpoint`` adds its step), findings.json (every step's findings), and per_object.csv and
probe.png of the step just measured, atomically.
"""

from __future__ import annotations

import argparse
import csv
import functools
import io
import json
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
DEPTHS = ("reported", "normalised", "first", "hard", "features", "truth")
HARD = 30.0  # |logit| of the hard render: sigmoid(30) = 1 - 9e-14


def weights_of(logits) -> np.ndarray:
    """Opacity compositing weights [..., D, H, W] of opacity logits (`voxels.composite_depth`'s opacity
    mode, written out): w_d = min(σ_d, max(0, 1 − Σ_{e<d} σ_e))."""
    s = 1.0 / (1.0 + np.exp(-np.asarray(logits, np.float64)))
    before = np.cumsum(s, axis=-3) - s
    return np.minimum(s, np.maximum(0.0, 1.0 - before))


def first_plane(mask, planes):
    """Per pixel of ``mask`` [N, D, H, W] (bool): the first plane where it holds ([N, D, H, W], one True
    at most per pixel) and that plane's depth [N, H, W] (0, no surface, where it never holds)."""
    first = mask & (np.cumsum(mask, axis=1) == 1)
    return first, np.where(first.any(axis=1), np.asarray(planes)[np.argmax(first, axis=1)], 0.0)


def depths_of(weights, planes, middle) -> dict:
    """The three depths of the module docstring from weights [N, D, H, W] and plane depths [D]."""
    z = np.asarray(planes, np.float64)[None, :, None, None]
    total = weights.sum(axis=1)
    reported = (weights * z).sum(axis=1) + (1.0 - total) * middle
    surface = total >= 0.5
    normalised = np.where(surface, (weights * z).sum(axis=1) / np.maximum(total, 1e-12), 0.0)
    _, first = first_plane(np.cumsum(weights, axis=1) >= 0.5, planes)
    return {"reported": reported, "normalised": normalised, "first": first, "total": total}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("workdir")
    p.add_argument("--data", default=str(HERE / "data"))
    p.add_argument("--out", required=True, help="folder for probe.json, per_object.csv, probe.png")
    p.add_argument("--objects", type=int, default=48)
    p.add_argument("--checkpoint", default="latest", help="a kept step, or latest")
    p.add_argument("--baseline", default=None, help="another run's probe.json: this run against it at the same "
                   "step, paired by object (the same latents and commanded cameras)")
    args = p.parse_args(argv)

    import jax
    import jax.numpy as jnp

    from nvs_jax import camera, pose_tools, results, rgbdgan, rgbdgan_measures as rm, rgbdgan_voxel as rv, train
    from nvs_jax.data import load_dataset
    from nvs_jax.io import atomic_write_bytes

    sys.path.insert(0, str(HERE))
    from trajectory import relief

    wd, out = Path(args.workdir), Path(args.out)
    spec, tc, cfg, _ = train.load_run(wd)
    if not spec.name.startswith("rgbdgan_") or cfg.generator != "deepvoxels" or cfg.occlusion != "opacity":
        raise SystemExit(f"{wd}: the probe reads the opacity generator's weights; this run is "
                         f"{cfg.generator} / {cfg.occlusion}")
    which = "latest" if args.checkpoint == "latest" else int(args.checkpoint)
    state = train.restore_state(spec, tc, cfg, wd, None, train.make_mesh(1), which)
    step = int(state.step)
    gen = cfg.voxel_synthesis()
    nets, _ = rgbdgan._networks(cfg)
    k = np.asarray(cfg.intrinsics(), np.float32)

    @functools.partial(jax.jit, static_argnames="keys")
    def render(params, az, el, seeds, volume=None, logits=None, *, keys):
        """The EMA generator at cameras (az, el) for latent seeds, as `rgbdgan.generate` calls it, with
        ``volume`` / ``logits`` replacing the generated ones: (RGB in [0, 1], depth, {key: aux[key]})."""
        z, _ = rgbdgan._latents(cfg, seeds)
        z1, z2 = jnp.split(z, 2, axis=-1)
        w, w2 = (nets["map"].apply({"params": params["map"]}, zz) for zz in (z1, z2))
        c2w = camera.spherical_pose_jax(az, el, cfg.camera_radius)
        rgb, depth, aux = gen.apply({"params": params["gen"]}, w, c2w, jnp.asarray(k), w_render=w2, volume=volume,
                                    occlusion_logits=logits, return_aux=True)
        return jnp.clip(0.5 * (rgb + 1.0), 0.0, 1.0), depth, {key: aux[key] for key in keys}

    n, delta = args.objects, rm.DELTA
    seeds = jnp.arange(10_000, 10_000 + n, dtype=jnp.int32)
    az, el = rm.commanded_cameras(cfg.azimuth_range, cfg.elevation_range, n)
    views = []
    for a in (az, az + delta):
        rgb, depth, aux = render(state.params["gen_ema"], jnp.asarray(a), jnp.asarray(el), seeds,
                                 keys=("logits", "plane_depths"))
        logits, planes = np.asarray(aux["logits"]), np.asarray(aux["plane_depths"])
        wts = weights_of(logits)
        d = depths_of(wts, planes, rv.middle_depth(gen.num_depth, gen.near, gen.far))
        # the model's own depth is the reported one: a check that the weights are read as the model reads them
        np.testing.assert_allclose(d["reported"], np.asarray(depth), rtol=1e-4, atol=1e-5)
        pred = spec.predict(cfg, state, {"tgt_c2w": camera.spherical_pose_jax(jnp.asarray(a), jnp.asarray(el),
                                                                               cfg.camera_radius), "seed": seeds})
        np.testing.assert_allclose(np.asarray(pred["depth"]), np.asarray(depth), rtol=1e-5, atol=1e-6)
        first, hard = first_plane(1.0 / (1.0 + np.exp(-logits.astype(np.float64))) >= 0.5, planes)  # σ >= 0.5
        surf = first.any(axis=1)
        hard_rgb, hard_depth, aux = render(state.params["gen_ema"], jnp.asarray(a), jnp.asarray(el), seeds,
                                           logits=jnp.asarray(np.where(first, HARD, -HARD), jnp.float32),
                                           keys=("features",))
        feats = aux["features"]
        np.testing.assert_allclose(np.asarray(hard_depth)[surf], hard[surf], rtol=1e-5, atol=1e-5)
        proj = np.asarray(feats, np.float64) @ np.random.default_rng(0).normal(size=(feats.shape[-1], 3))
        views.append({"rgb": np.asarray(rgb), **d, "hard": hard, "hard_rgb": np.asarray(hard_rgb),
                      "features": hard, "features_rgb": proj})

    real = load_dataset(args.data, "val")
    real_relief = relief(real.depths, real.depths > 0)
    box = jnp.asarray(_box_volume(gen, n))
    for v, a in zip(views, (az, az + delta)):
        _, _, aux = render(state.params["gen_ema"], jnp.asarray(a), jnp.asarray(el), seeds, box, keys=("frustum",))
        first, v["truth"] = first_plane(np.asarray(aux["frustum"])[..., 0] >= 0.5, planes)  # the box's occupancy
        surf = first.any(axis=1)
        _, tdepth, aux = render(state.params["gen_ema"], jnp.asarray(a), jnp.asarray(el), seeds, box,
                                jnp.asarray(np.where(first, HARD, -HARD), jnp.float32), keys=("features",))
        np.testing.assert_allclose(np.asarray(tdepth)[surf], v["truth"][surf], rtol=1e-5, atol=1e-5)
        v["truth_rgb"] = np.asarray(aux["features"])[..., 1:4]
    lo = min(v["features_rgb"].min() for v in views)
    hi = max(v["features_rgb"].max() for v in views)
    for v in views:  # one affine map for both views, into [0, 1]
        v["features_rgb"] = ((v["features_rgb"] - lo) / max(hi - lo, 1e-12)).astype(np.float32)
        v["truth_rgb"] = np.clip(v["truth_rgb"], 0.0, 1.0).astype(np.float32)
    fg = rm.foreground_mask(views[0]["rgb"])
    c2w1 = np.asarray(camera.spherical_pose_jax(jnp.asarray(az), jnp.asarray(el), cfg.camera_radius))
    per = {"index": np.arange(n),
           "opacity_fg": np.array([views[0]["total"][i][fg[i]].mean() if fg[i].any() else np.nan for i in range(n)]),
           "opacity_bg": np.array([views[0]["total"][i][~fg[i]].mean() if (~fg[i]).any() else np.nan
                                   for i in range(n)])}
    t0 = time.perf_counter()
    for name in DEPTHS:
        d1, d2 = views[0][name], views[1][name]
        region = (d1 > 0) if name == "truth" else fg & (d1 > 0)  # the box is its own foreground
        per[f"relief_{name}"] = relief(d1, region)
        bg = rm.background_nearer_rate(d1, d1 > 0 if name == "truth" else fg)  # no surface: in neither region
        per[f"bg_nearer_{name}"] = np.where(bg["defined"], bg["nearer"].astype(np.float64), np.nan)
        per[f"surface_{name}"] = (d1 > 0).mean(axis=(1, 2))
        im = {"hard": "hard_rgb", "features": "features_rgb", "truth": "truth_rgb"}.get(name, "rgb")
        rec = [pose_tools.recover_azimuth(views[0][im][i], d1[i], views[1][im][i], d2[i], k, c2w1[i]).delta
               for i in range(n)]
        per[f"pose_rec_err_{name}"] = np.rad2deg(np.abs(np.asarray(rec) - delta))
        print(f"{name}: Δ err {per[f'pose_rec_err_{name}'].mean():.1f}° relief "
              f"{_summary(per[f'relief_{name}'], np.nanmedian)} (real {np.nanmedian(real_relief):.4f}) bg nearer "
              f"{_summary(per[f'bg_nearer_{name}'], np.nanmean)}, surface share {per[f'surface_{name}'].mean():.3f}",
              flush=True)

    found = []
    for name in DEPTHS[1:4]:
        found.append(results.finding(f"the {name} depth recovers Δ better than the reported one",
                                     per[f"pose_rec_err_{name}"][None], per["pose_rec_err_reported"][None],
                                     direction="min"))
        found.append(results.finding(f"the {name} depth has more relief than the reported one",
                                     np.nan_to_num(per[f"relief_{name}"])[None],
                                     np.nan_to_num(per["relief_reported"])[None]))
    found.append(results.finding("the known box gives Δ better than the generated volume's own surface",
                                 per["pose_rec_err_truth"][None], per["pose_rec_err_features"][None],
                                 direction="min"))
    if args.baseline:
        base = json.loads(Path(args.baseline).read_text())["steps"].get(str(step))
        if base is None:
            raise SystemExit(f"{args.baseline}: no probe at step {step}; probe the baseline run at that step first")
        bp = {c: np.asarray(v, np.float64) for c, v in base["per_object"].items()}
        if len(bp["index"]) != n:
            raise SystemExit(f"{args.baseline}: {len(bp['index'])} objects at step {step}, this probe {n}")
        for col, direction, what in (("pose_rec_err_reported", "min", "recovers Δ from its reported depth better"),
                                     ("pose_rec_err_hard", "min", "recovers Δ from its σ ≥ 0.5 surface better"),
                                     ("pose_rec_err_features", "min", "recovers Δ from that surface's features better"),
                                     ("opacity_fg", "max", "has more opacity on the car"),
                                     ("opacity_bg", "min", "has less opacity off the car"),
                                     ("surface_hard", "max", "has a σ ≥ 0.5 surface at more pixels")):
            a_, b_ = np.asarray(per[col], np.float64), bp[col]
            keep = np.isfinite(a_) & np.isfinite(b_)  # an object without a car (or background) pixel: left out
            found.append(results.finding(f"this run {what} than the baseline", a_[keep][None], b_[keep][None],
                                         direction=direction))
    found = results.adjust(found)
    summary = {"workdir": str(wd), "baseline": args.baseline, "step": step, "objects": n, "delta_deg": float(np.rad2deg(delta)),
               "real_relief_median": float(np.nanmedian(real_relief)),
               "opacity_fg_mean": float(np.nanmean(per["opacity_fg"])),
               "opacity_bg_mean": float(np.nanmean(per["opacity_bg"])),
               "recover_s": time.perf_counter() - t0,
               **{f"{m}_{name}": _summary(per[f"{m}_{name}"], np.nanmedian if m == "relief" else np.nanmean)
                  for name in DEPTHS for m in ("pose_rec_err", "relief", "bg_nearer", "surface")}}
    out.mkdir(parents=True, exist_ok=True)
    rec = json.loads((out / "probe.json").read_text()) if (out / "probe.json").is_file() else {"steps": {}}
    rec["steps"][str(step)] = {"summary": summary, "findings": found,
                               "per_object": {c: np.asarray(v).tolist() for c, v in per.items()}}
    atomic_write_bytes(out / "probe.json", json.dumps(rec, indent=1).encode())
    flat = [{**f, "step": int(st), "claim": f"step {st}: {f['claim']}"} for st in sorted(rec["steps"], key=int)
            for f in rec["steps"][st]["findings"]]  # what the README may quote (tests/test_readme_intervals.py)
    atomic_write_bytes(out / "findings.json", json.dumps(flat, indent=1).encode())
    buf = io.StringIO()
    wr = csv.writer(buf)
    wr.writerow(list(per))
    for i in range(n):
        wr.writerow([f"{per[c][i]:.6g}" for c in per])
    atomic_write_bytes(out / "per_object.csv", buf.getvalue().encode())
    _figure(views[0], out / "probe.png", summary)
    print(json.dumps(summary, indent=1))
    for f in found:
        print(f"{f['claim']}: {f['mean']:+.3g} [{f['lo']:+.3g}, {f['hi']:+.3g}] {f['holm_verdict']}")
    return 0


def _box_volume(gen, n: int) -> np.ndarray:
    """[n, R, R, R, C] the control's volume on ``gen``'s grid (`render.voxels`' axis order): channel 0 the occupancy of a box of half-sides (0.3, 0.15, 0.1) at the origin, the
    others a smooth random texture in [0.1, 0.9] (a 4³ draw, rng 0, trilinearly upsampled) inside it."""
    import jax

    g = gen.grid
    r, c = g.resolution, gen.feature_channels
    centres = np.asarray(g.centers())  # [R, R, R, 3] world coordinates, in the volume axis order
    inside = np.all(np.abs(centres) <= np.array([0.3, 0.15, 0.1]), axis=-1).astype(np.float32)
    coarse = np.random.default_rng(0).uniform(0.1, 0.9, (4, 4, 4, c - 1)).astype(np.float32)
    tex = np.asarray(jax.image.resize(coarse, (r, r, r, c - 1), "trilinear"))
    vol = np.concatenate([inside[..., None], tex * inside[..., None]], axis=-1)
    return np.broadcast_to(vol, (n,) + vol.shape).copy()


def _summary(x, stat):
    """``stat`` over the finite values of x; None (null in JSON) when there are none."""
    x = np.asarray(x, np.float64)
    return float(stat(x)) if np.isfinite(x).any() else None


def _figure(view, path: Path, summary: dict, rows: int = 4) -> None:
    """Four objects: the render, the total opacity, four of the depths (one colour scale per panel), the
    hard render, its features and the control box."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from nvs_jax.io import atomic_write_bytes

    cols = [("rgb", "render"), ("total", "Σ w (opacity)")] + [(d, f"{d} depth") for d in DEPTHS[:4]] + [
        ("hard_rgb", "hard render"), ("features_rgb", "hard features"), ("truth_rgb", "control: box")]
    fig, axes = plt.subplots(rows, len(cols), figsize=(2.2 * len(cols), 2.2 * rows))
    for r in range(rows):
        for c, (key, title) in enumerate(cols):
            ax = axes[r, c]
            x = view[key][r]
            if key in ("rgb", "hard_rgb", "features_rgb", "truth_rgb"):
                ax.imshow(x)
            else:
                shown = np.where(x > 0, x, np.nan) if key != "total" else x
                im = ax.imshow(shown, cmap="viridis" if key != "total" else "gray",
                               vmin=0.0 if key == "total" else None, vmax=1.0 if key == "total" else None)
                fig.colorbar(im, ax=ax, fraction=0.046)
            ax.set_xticks([]), ax.set_yticks([])
            if r == 0:
                ax.set_title(title, fontsize=9)
    fig.suptitle(f"DeepVoxels-based generator, step {summary['step']}: Δ recovered within "
                 f"{summary['pose_rec_err_reported']:.1f}° (reported) / {summary['pose_rec_err_normalised']:.1f}° "
                 f"(normalised) of the commanded {summary['delta_deg']:.1f}°", fontsize=9)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


if __name__ == "__main__":
    sys.exit(main())
