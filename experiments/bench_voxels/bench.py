"""Benchmark of `nvs_jax.render.voxels`: lift, sample_frustum + composite_depth, ray clipping and
occupancy skipping against the exhaustive frustum, and DeepVoxels' configuration.

    nice -n 10 .venv/bin/python experiments/bench_voxels/bench.py                 # CPU: 734 s on 2 busy cores
    .venv/bin/python experiments/bench_voxels/bench.py --preset gpu --out DIR     # one GPU, < 2 min
    .venv/bin/python experiments/bench_voxels/bench.py --preset smoke --out /tmp/x   # seconds, a check

Scene: a solid textured sphere (radius 0.3) inside a unit grid at the origin, cameras on the northern
hemisphere at distance 2 looking at it (DeepVoxels' setting), 45° field of view. The fixed frustum
[near, far] = [2 - √3/2, 2 + √3/2] encloses the grid from every such view. The volume holds C feature
channels and a density channel (zero off the sphere, so occupancy skipping is exact). Frames are
composited with ``mode="opacity"``; each sample's opacity is 1 - exp(-ρ δ) for its spacing δ
(logit = log(expm1(ρ δ))), so the composite has a limit as D grows and the exhaustive frustum with
``ref_depth`` planes is the reference. Errors: relative L1 of the composited features and mean
absolute depth error (scene units, on the pixels the object covers) against that reference.

Variants: ``exhaustive`` (D planes over [near, far]), ``clip`` (each ray's [near, far] clipped to the
grid), ``occ`` (occupancy mask, compacted into a static buffer sized to the busiest view) and
``clip+occ``. Times are medians of repeated calls of one jitted function (forward, and forward +
backward with respect to the volume), measured within one run; compile time is excluded.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import time
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from nvs_jax import camera
from nvs_jax.render import voxels as vx
from nvs_jax.results import machine_info

HERE = os.path.dirname(os.path.abspath(__file__))

PRESETS = {
    "cpu": dict(res=[8, 16, 32, 64], depth=[8, 16, 32, 64, 128], image=[32, 64, 128], channels=16,
                ref_depth=512, views=2, repeats=5, max_time=2.0, dv_repeats=5),
    "gpu": dict(res=[16, 32, 64, 128], depth=[16, 64, 256], image=[64, 256, 512], channels=16,
                ref_depth=1024, views=4, repeats=20, max_time=1.0, dv_repeats=20),
    "smoke": dict(res=[8], depth=[8, 16], image=[16], channels=4, ref_depth=32, views=1, repeats=2,
                  max_time=0.1, dv_repeats=1, dv_small=True),
}
VARIANTS = ("exhaustive", "clip", "occ", "clip+occ")
SIDE, OBJECT_RADIUS, DISTANCE, FOV = 1.0, 0.3, 2.0, 45.0
DENSITY = 40.0  # per scene unit inside the sphere: optical depth 1 within 0.025 units
NEAR, FAR = DISTANCE - math.sqrt(3) / 2 * SIDE, DISTANCE + math.sqrt(3) / 2 * SIDE


# --------------------------------------------------------------------------------------------------
# Utilities


def timed(fn, *args, repeats: int, max_time: float):
    """(median seconds, first-call seconds) of ``fn(*args)`` over ``repeats`` calls after the first
    (which compiles and is excluded); slow cases stop after 3 calls once ``max_time`` is spent."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    times = []
    while len(times) < repeats and (len(times) < 3 or sum(times) < max_time):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), first


def scene(grid: vx.VoxelGrid, channels: int):
    """[R, R, R, C + 1] volume (features, then density in [0, 1]) that is zero off the sphere, and
    its occupancy."""
    p = np.asarray(grid.centers(jnp.float32), np.float64)
    r = np.linalg.norm(p - np.array([0.05, -0.03, 0.02]), axis=-1)
    density = np.clip((OBJECT_RADIUS - r) / grid.voxel_size + 0.5, 0.0, 1.0)
    occupied = density > 0
    rng = np.random.default_rng(0)
    freq, phase = rng.normal(0, 8, (channels, 3)), rng.uniform(0, 2 * np.pi, channels)
    feats = (0.5 + 0.5 * np.sin(p @ freq.T + phase)) * occupied[..., None]
    volume = np.concatenate([feats, density[..., None]], axis=-1).astype(np.float32)
    return jnp.asarray(volume), jnp.asarray(occupied)


def views(n: int):
    rng = np.random.default_rng(1)
    poses = camera.sample_hemisphere(n, radius=DISTANCE, rng=rng, min_elevation_deg=10, max_elevation_deg=70)
    return jnp.asarray(poses, jnp.float32)


def render(volume, pose, occupancy, *, grid, k, image_size, depth, clip, budget):
    """Opacity compositing of the density channel: features [H, W, C + 1] (last = coverage Σ w), depth."""
    skip = dict(occupancy=occupancy, max_samples=budget) if budget else {}
    f, d = vx.sample_frustum(volume, grid, k, pose, image_size=image_size, num_depth=depth, near=NEAR, far=FAR,
                             clip_to_grid=clip, **skip)
    spacing = d[1] - d[0]  # [] or [H, W] with clipping
    logits = jnp.log(jnp.expm1(jnp.maximum(DENSITY * f[..., -1] * spacing, 1e-6)))
    feats = jnp.concatenate([f[..., :-1], jnp.ones_like(f[..., -1:])], axis=-1)
    return vx.composite_depth(feats, logits, d, mode="opacity")


def loss_of(render_fn):
    def loss(volume, pose, occupancy):
        feats, depth = render_fn(volume, pose, occupancy)
        return jnp.mean(feats ** 2) + jnp.mean(depth)
    return loss


def errors(out, ref):
    feats, depth = (np.asarray(x) for x in out)
    rfeats, rdepth = (np.asarray(x) for x in ref)
    covered = rfeats[..., -1] > 0.5
    feat_err = np.abs(feats[..., :-1] - rfeats[..., :-1]).mean() / max(np.abs(rfeats[..., :-1]).mean(), 1e-12)
    depth_err = np.abs(depth - rdepth)[covered].mean() if covered.any() else 0.0
    return float(feat_err), float(depth_err)


occupied_samples = jax.jit(vx.occupied_samples, static_argnames=(
    "grid", "image_size", "num_depth", "near", "far", "clip_to_grid"))
ray_grid_bounds = jax.jit(vx.ray_grid_bounds, static_argnames=("grid", "image_size", "near", "far"))


def budget_for(grid, occupancy, k, poses, image_size, depth, clip):
    counts = [int(occupied_samples(occupancy, grid, k, p, image_size=image_size, num_depth=depth, near=NEAR,
                                   far=FAR, clip_to_grid=clip).sum()) for p in poses]
    return max(256, int(math.ceil(max(counts) / 256) * 256)), counts


def saved_fractions(grid, occupancy, k, poses, image_size, depth):
    """What the exhaustive frustum spends on zeros, per view, averaged."""
    everything = jnp.ones_like(occupancy)
    out = {"clip_length_saved": [], "exhaustive_samples_outside_grid": [], "exhaustive_samples_empty": [],
           "clipped_samples_empty": []}
    h, w = image_size
    for p in poses:
        z0, z1, hit = (np.asarray(a) for a in ray_grid_bounds(grid, k, p, image_size=image_size, near=NEAR, far=FAR))
        out["clip_length_saved"].append(1.0 - float(((z1 - z0) * hit).sum() / (h * w * (FAR - NEAR))))
        kw = dict(image_size=image_size, num_depth=depth, near=NEAR, far=FAR)
        out["exhaustive_samples_outside_grid"].append(
            1.0 - float(np.asarray(occupied_samples(everything, grid, k, p, **kw)).mean()))
        out["exhaustive_samples_empty"].append(1.0 - float(np.asarray(occupied_samples(occupancy, grid, k, p, **kw)).mean()))
        out["clipped_samples_empty"].append(
            1.0 - float(np.asarray(occupied_samples(occupancy, grid, k, p, **kw, clip_to_grid=True)).mean()))
    return {key: float(np.mean(v)) for key, v in out.items()}


# --------------------------------------------------------------------------------------------------
# Measurements


def frustum_case(res, depth, image, cfg, refs, done):
    """Time and error of every variant for one (R, D, image size); ``done`` caches measured cases."""
    if (res, depth, image) in done:
        return done[(res, depth, image)]
    grid = vx.VoxelGrid(center=(0.0, 0.0, 0.0), side=SIDE, resolution=res)
    volume, occupancy = scene(grid, cfg["channels"])
    poses = views(cfg["views"])
    image_size = (image, image)
    k = jnp.asarray(camera.intrinsics_from_fov(FOV, image_size))
    key = (res, image)
    # The reference for every variant at this (R, image): exhaustive with ref_depth planes, fewer where
    # its frustum would pass 2^26 samples (large images on a GPU).
    ref_depth = min(cfg["ref_depth"], max(2 * depth, 2 ** 26 // (image * image)))
    if key not in refs:
        ref_fn = jax.jit(lambda v, p: render(v, p, None, grid=grid, k=k, image_size=image_size,
                                             depth=ref_depth, clip=False, budget=None))
        refs[key] = (ref_depth, [ref_fn(volume, p) for p in poses])
    ref_depth, ref_outs = refs[key]
    rows = []
    for variant in VARIANTS:
        clip = variant.startswith("clip")
        budget, counts = (budget_for(grid, occupancy, k, poses, image_size, depth, clip) if "occ" in variant
                          else (None, None))
        fn = partial(render, grid=grid, k=k, image_size=image_size, depth=depth, clip=clip, budget=budget)
        fwd = jax.jit(fn)
        outs = [fwd(volume, p, occupancy) for p in poses]
        errs = np.array([errors(o, r) for o, r in zip(outs, ref_outs)]).mean(axis=0)
        t_fwd, c_fwd = timed(fwd, volume, poses[0], occupancy, repeats=cfg["repeats"], max_time=cfg["max_time"])
        bwd = jax.jit(jax.grad(loss_of(fn)))
        t_bwd, c_bwd = timed(bwd, volume, poses[0], occupancy, repeats=cfg["repeats"], max_time=cfg["max_time"])
        rows.append(dict(res=res, depth=depth, image=image, variant=variant, feature_error=float(errs[0]),
                         depth_error=float(errs[1]), fwd_s=t_fwd, fwd_bwd_s=t_bwd, first_call_fwd_s=c_fwd,
                         first_call_fwd_bwd_s=c_bwd, max_samples=budget,
                         occupied_samples=None if counts is None else counts,
                         total_samples=depth * image * image, ref_depth=ref_depth))
        print(f"  R={res:3d} D={depth:4d} {image:4d}² {variant:10s} feat err {errs[0]:.2e} depth err {errs[1]:.2e} "
              f"fwd {t_fwd * 1e3:8.2f} ms  fwd+bwd {t_bwd * 1e3:8.2f} ms", flush=True)
    done[(res, depth, image)] = rows
    return rows


def lift_case(res, image, channels, cfg):
    grid = vx.VoxelGrid(center=(0.0, 0.0, 0.0), side=SIDE, resolution=res)
    image_size = (image, image)
    k = jnp.asarray(camera.intrinsics_from_fov(FOV, image_size))
    pose = views(1)[0]
    feats = jnp.asarray(np.random.default_rng(2).uniform(size=image_size + (channels,)).astype(np.float32))
    fwd = jax.jit(lambda f, p: vx.lift(f, k, p, grid))
    bwd = jax.jit(jax.grad(lambda f, p: jnp.mean(vx.lift(f, k, p, grid)[0] ** 2)))
    t_fwd, _ = timed(fwd, feats, pose, repeats=cfg["repeats"], max_time=cfg["max_time"])
    t_bwd, _ = timed(bwd, feats, pose, repeats=cfg["repeats"], max_time=cfg["max_time"])
    hit = float(np.asarray(fwd(feats, pose)[1]).mean())
    print(f"  lift R={res:3d} {image:4d}² C={channels}: fwd {t_fwd * 1e3:8.2f} ms  fwd+bwd {t_bwd * 1e3:8.2f} ms", flush=True)
    return dict(res=res, image=image, channels=channels, fwd_s=t_fwd, fwd_bwd_s=t_bwd, hit_fraction=hit)


def memory_of(compiled):
    try:
        ma = compiled.memory_analysis()
    except Exception as e:  # some backends do not report it
        return {"error": repr(e)}
    if ma is None:
        return {"error": "memory_analysis() returned None"}
    keys = ("temp_size_in_bytes", "argument_size_in_bytes", "output_size_in_bytes", "alias_size_in_bytes",
            "generated_code_size_in_bytes")
    return {key: int(getattr(ma, key)) for key in keys if hasattr(ma, key)}


def deepvoxels_case(cfg):
    """DeepVoxels' sizes: 32³ × 64 features, 64² feature maps, 64 depth planes (2R), softmax occlusion.

    One step of the image formation: lift a 64² × 64 feature map into the grid and add it to the
    persistent volume (the integration network's place), sample the frustum, score each plane with a
    linear 64 -> 1 map (the occlusion network's place), softmax-composite, L1 to a target. Gradients
    with respect to the feature map, the persistent volume and the scoring weights.
    """
    r, c, image, depth = (8, 8, 16, 16) if cfg.get("dv_small") else (32, 64, 64, 64)
    grid = vx.VoxelGrid(center=(0.0, 0.0, 0.0), side=SIDE, resolution=r)
    image_size = (image, image)
    k = jnp.asarray(camera.intrinsics_from_fov(FOV, image_size))
    pose = views(1)[0]
    rng = np.random.default_rng(3)
    feature_map = jnp.asarray(rng.normal(size=image_size + (c,)).astype(np.float32))
    volume = jnp.asarray(rng.normal(size=(r, r, r, c)).astype(np.float32))
    w_occ = jnp.asarray(rng.normal(size=(c,)).astype(np.float32) / np.sqrt(c))
    target = jnp.asarray(rng.normal(size=image_size + (c,)).astype(np.float32))
    _, occupancy = scene(grid, 1)  # the sphere's voxels: what an occupancy mask would keep

    def step_loss(feature_map, volume, w_occ, *, clip=False, budget=None):
        lifted, _ = vx.lift(feature_map, k, pose, grid)
        skip = dict(occupancy=occupancy, max_samples=budget) if budget else {}
        f, d = vx.sample_frustum(volume + lifted, grid, k, pose, image_size=image_size, num_depth=depth,
                                 near=NEAR, far=FAR, clip_to_grid=clip, **skip)
        feats, dmap = vx.composite_depth(f, f @ w_occ, d, mode="softmax")
        return jnp.mean(jnp.abs(feats - target)) + 1e-3 * jnp.mean(dmap)

    budget, _ = budget_for(grid, occupancy, k, pose[None], image_size, depth, False)
    out = {"resolution": r, "channels": c, "image": image, "depth": depth, "variants": {}}
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    args = (feature_map, volume, w_occ)
    for name, kw in (("exhaustive", {}), ("clip", dict(clip=True)), ("occ", dict(budget=budget))):
        loss = partial(step_loss, **kw)
        t0 = time.perf_counter()
        fwd = jax.jit(loss).lower(*args).compile()
        grad = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2))).lower(*args).compile()
        compile_s = time.perf_counter() - t0
        t_fwd, _ = timed(fwd, *args, repeats=cfg["dv_repeats"], max_time=cfg["max_time"])
        t_bwd, _ = timed(grad, *args, repeats=cfg["dv_repeats"], max_time=cfg["max_time"])
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        try:  # accelerators report their allocator's peak; the CPU backend may not
            stats = jax.devices()[0].memory_stats() or {}
        except Exception:
            stats = {}
        out["variants"][name] = dict(fwd_s=t_fwd, fwd_bwd_s=t_bwd, compile_s=compile_s,
                                     memory_fwd=memory_of(fwd), memory_fwd_bwd=memory_of(grad),
                                     peak_rss_mib_after=rss / 1024.0,
                                     device_peak_bytes_in_use=stats.get("peak_bytes_in_use"))
        mem = out["variants"][name]["memory_fwd_bwd"]
        print(f"  DeepVoxels config ({name}): fwd {t_fwd * 1e3:.1f} ms, fwd+bwd {t_bwd * 1e3:.1f} ms, "
              f"XLA temp {mem.get('temp_size_in_bytes', 0) / 2 ** 20:.1f} MiB, peak RSS {rss / 1024:.0f} MiB", flush=True)
    out["occ_max_samples"] = budget
    out["peak_rss_mib_before"] = rss_before / 1024.0
    return out


# --------------------------------------------------------------------------------------------------
# Plots


def plot(results, out_dir):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    styles = {"exhaustive": "o-", "clip": "s-", "occ": "^-", "clip+occ": "d-"}
    # Time against error, D sweep.
    rows = results["depth_sweep"]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    for variant in VARIANTS:
        sel = [r for r in rows if r["variant"] == variant]
        for ax, key in zip(axes[:2], ("fwd_s", "fwd_bwd_s")):
            ax.loglog([r[key] * 1e3 for r in sel], [max(r["feature_error"], 1e-7) for r in sel], styles[variant],
                      label=variant)
            for r in sel:
                ax.annotate(str(r["depth"]), (r[key] * 1e3, max(r["feature_error"], 1e-7)), fontsize=7)
        axes[2].loglog([r["fwd_bwd_s"] * 1e3 for r in sel], [max(r["depth_error"], 1e-7) for r in sel],
                       styles[variant], label=variant)
    axes[0].set(xlabel="forward time (ms)", ylabel="relative L1 feature error", title="features vs forward time")
    axes[1].set(xlabel="forward + backward time (ms)", ylabel="relative L1 feature error",
                title="features vs fwd+bwd time")
    axes[2].set(xlabel="forward + backward time (ms)", ylabel="mean |depth error| (scene units)",
                title="depth vs fwd+bwd time")
    for ax in axes:
        ax.legend(fontsize=8)
        ax.grid(True, which="both", alpha=0.3)
    s = results["settings"]
    fig.suptitle(f"sample_frustum + composite_depth (opacity), R={s['depth_sweep_res']}, "
                 f"{s['depth_sweep_image']}², D labelled; reference D={s['ref_depth']}")
    fig.tight_layout()
    fig.savefig(os.path.join(out_dir, "time_vs_error.png"), dpi=110)
    plt.close(fig)

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    for variant in VARIANTS:
        sel = [r for r in results["res_sweep"] if r["variant"] == variant]
        axes[0].loglog([r["res"] for r in sel], [r["fwd_bwd_s"] * 1e3 for r in sel], styles[variant], label=variant)
        axes[1].semilogy([r["res"] for r in sel], [max(r["feature_error"], 1e-7) for r in sel], styles[variant],
                         label=variant)
        sel = [r for r in results["image_sweep"] if r["variant"] == variant]
        axes[2].loglog([r["image"] for r in sel], [r["fwd_bwd_s"] * 1e3 for r in sel], styles[variant], label=variant)
    lift = results["lift_res_sweep"]
    axes[0].loglog([r["res"] for r in lift], [r["fwd_bwd_s"] * 1e3 for r in lift], "k--", label="lift (fwd+bwd)")
    lift = results["lift_image_sweep"]
    axes[2].loglog([r["image"] for r in lift], [r["fwd_bwd_s"] * 1e3 for r in lift], "k--", label="lift (fwd+bwd)")
    axes[0].set(xlabel="grid resolution R (D = 2R)", ylabel="fwd+bwd time (ms)", title="time vs R")
    axes[1].set(xlabel="grid resolution R (D = 2R)", ylabel="relative L1 feature error", title="error vs R")
    axes[2].set(xlabel="image side (pixels)", ylabel="fwd+bwd time (ms)", title=f"time vs image size, R={s['image_sweep_res']}")
    for ax in axes:
        ax.legend(fontsize=8)
        ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(os.path.join(out_dir, "scaling.png"), dpi=110)
    plt.close(fig)


def summary(results) -> str:
    """Markdown tables of a results.json (what the README quotes)."""
    lines = []
    dv = results["deepvoxels"]
    lines += [f"DeepVoxels configuration ({dv['resolution']}³ × {dv['channels']} features, {dv['image']}² × "
              f"{dv['depth']} depth planes; lift + sample_frustum + softmax composite_depth, fwd+bwd w.r.t. "
              "feature map, volume and occlusion weights)", "",
              "| variant | fwd (ms) | fwd+bwd (ms) | XLA temp fwd (MiB) | XLA temp fwd+bwd (MiB) | peak RSS after (MiB) |",
              "| --- | --- | --- | --- | --- | --- |"]
    for name, v in dv["variants"].items():
        lines.append(f"| {name} | {v['fwd_s'] * 1e3:.1f} | {v['fwd_bwd_s'] * 1e3:.1f} | "
                     f"{v['memory_fwd'].get('temp_size_in_bytes', float('nan')) / 2 ** 20:.1f} | "
                     f"{v['memory_fwd_bwd'].get('temp_size_in_bytes', float('nan')) / 2 ** 20:.1f} | "
                     f"{v['peak_rss_mib_after']:.0f} |")
    peaks = {name: v.get("device_peak_bytes_in_use") for name, v in dv["variants"].items()}
    lines += ["", f"peak RSS before the DeepVoxels case: {dv['peak_rss_mib_before']:.0f} MiB; occupancy budget "
              f"{dv['occ_max_samples']} samples; device allocator peak (bytes, where reported): {peaks}", ""]
    sv = results["saved"]
    lines += [f"Saved fractions (R={sv['res']}, {sv['image']}², D={sv['depth']}, mean over views):", "",
              f"- ray length removed by clipping [near, far] to the grid: {sv['clip_length_saved']:.3f}",
              f"- exhaustive samples outside the grid (read exact zeros): {sv['exhaustive_samples_outside_grid']:.3f}",
              f"- exhaustive samples touching no occupied voxel: {sv['exhaustive_samples_empty']:.3f}",
              f"- clipped samples touching no occupied voxel: {sv['clipped_samples_empty']:.3f}", ""]
    for key, title in (("depth_sweep", "D sweep"), ("res_sweep", "R sweep (D = 2R)"), ("image_sweep", "image sweep")):
        lines += [f"{title}", "", "| R | D | image | variant | feature err | depth err | fwd (ms) | fwd+bwd (ms) | "
                  "samples read / total | reference D |", "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for r in results[key]:
            read = r["max_samples"] if r["max_samples"] else r["total_samples"]
            lines.append(f"| {r['res']} | {r['depth']} | {r['image']}² | {r['variant']} | {r['feature_error']:.2e} | "
                         f"{r['depth_error']:.2e} | {r['fwd_s'] * 1e3:.2f} | {r['fwd_bwd_s'] * 1e3:.2f} | "
                         f"{read / r['total_samples']:.3f} | {r.get('ref_depth', results['settings']['ref_depth'])} |")
        lines.append("")
    lines += ["lift (fwd, fwd+bwd w.r.t. the feature map)", "", "| R | image | C | fwd (ms) | fwd+bwd (ms) | hit fraction |",
              "| --- | --- | --- | --- | --- | --- |"]
    for r in results["lift_res_sweep"] + results["lift_image_sweep"]:
        lines.append(f"| {r['res']} | {r['image']}² | {r['channels']} | {r['fwd_s'] * 1e3:.2f} | "
                     f"{r['fwd_bwd_s'] * 1e3:.2f} | {r['hit_fraction']:.3f} |")
    m = results["machine"]
    lines += ["", f"machine: {m.get('cpu', '?')}, {m.get('cpus', m.get('cpu_count', '?'))} cores, "
              f"{m.get('backend', '?')}, jax {m.get('jax', '?')}, wall {results['wall_s']:.0f} s"]
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------------------------------


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", choices=sorted(PRESETS), default="cpu")
    parser.add_argument("--out", default=HERE, help="folder for results.json and the plots")
    parser.add_argument("--summarize", metavar="RESULTS_JSON",
                        help="only redraw the plots and write summary.md from an existing results.json")
    args = parser.parse_args()
    if args.summarize:
        with open(args.summarize) as f:
            results = json.load(f)
        out_dir = os.path.dirname(os.path.abspath(args.summarize))
        plot(results, out_dir)
        with open(os.path.join(out_dir, "summary.md"), "w") as f:
            f.write(summary(results))
        return
    cfg = PRESETS[args.preset]
    os.makedirs(args.out, exist_ok=True)
    start = time.perf_counter()
    results = {"preset": args.preset, "settings": dict(cfg, near=NEAR, far=FAR, fov_deg=FOV, distance=DISTANCE,
                                                        side=SIDE, object_radius=OBJECT_RADIUS),
               "machine": machine_info()}
    print("DeepVoxels configuration", flush=True)
    results["deepvoxels"] = deepvoxels_case(cfg)  # first, so that its RSS is not someone else's peak

    res_mid = 32 if 32 in cfg["res"] else cfg["res"][-1]
    img_mid = 64 if 64 in cfg["image"] else cfg["image"][0]
    results["settings"].update(depth_sweep_res=res_mid, depth_sweep_image=img_mid, image_sweep_res=res_mid)
    refs, done = {}, {}
    print("D sweep", flush=True)
    results["depth_sweep"] = [row for d in cfg["depth"] for row in frustum_case(res_mid, d, img_mid, cfg, refs, done)]
    print("R sweep (D = 2R)", flush=True)
    results["res_sweep"] = [row for r in cfg["res"] for row in frustum_case(r, 2 * r, img_mid, cfg, refs, done)]
    print("image sweep", flush=True)
    results["image_sweep"] = [row for im in cfg["image"]
                              for row in frustum_case(res_mid, 2 * res_mid, im, cfg, refs, done)]
    refs.clear()
    print("lift", flush=True)
    results["lift_res_sweep"] = [lift_case(r, img_mid, cfg["channels"], cfg) for r in cfg["res"]]
    results["lift_image_sweep"] = [lift_case(res_mid, im, cfg["channels"], cfg) for im in cfg["image"]]

    grid = vx.VoxelGrid(center=(0.0, 0.0, 0.0), side=SIDE, resolution=res_mid)
    _, occupancy = scene(grid, 1)
    image_size = (img_mid, img_mid)
    results["saved"] = dict(saved_fractions(grid, occupancy, jnp.asarray(camera.intrinsics_from_fov(FOV, image_size)),
                                            views(cfg["views"]), image_size, 2 * res_mid),
                            res=res_mid, image=img_mid, depth=2 * res_mid)
    results["wall_s"] = time.perf_counter() - start
    with open(os.path.join(args.out, "results.json"), "w") as f:
        json.dump(results, f, indent=1)
    plot(results, args.out)
    with open(os.path.join(args.out, "summary.md"), "w") as f:
        f.write(summary(results))
    print(json.dumps(results["saved"], indent=1))
    print(f"done in {results['wall_s']:.0f} s -> {args.out}")


if __name__ == "__main__":
    main()
