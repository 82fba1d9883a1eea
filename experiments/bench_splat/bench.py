"""Benchmark of `nvs_jax.render.splat.splat_points` (SynSin Eq. 1-2).

    nice -n 10 python experiments/bench_splat/bench.py            # full CPU run, ~10 min on 2 cores
    python experiments/bench_splat/bench.py --quick               # smaller sweep, ~3 min
    python experiments/bench_splat/bench.py --gpu --out DIR       # accelerator variant, < 3 min on one H100

Writes ``results.json`` (``results_gpu.json`` with --gpu) and PNG plots into the output folder
(default: this folder). Times are medians of repeated runs of a jitted function after a warm-up
call; memory is XLA's own buffer plan for the compiled function (arguments + outputs + temporaries, less
aliased bytes: ``live_bytes`` of `nvs_jax.train.compiled_memory`), the peak a run needs. Sections:

* ``scaling``: forward and forward+backward time and memory vs N, image size, radius, K and C,
  plus SynSin's configuration (256^2, 65,536 points, r = 4, K = 128, C = 64, batch 1 and 6).
* ``pareto``: time against max / mean error relative to the exhaustive K, for K = 1..128 and the
  transmittance early stop, on point clouds unprojected from ``room`` depth maps (nvs_jax.data) and
  seen from the paired view; and the K that `choose_points_per_pixel` recommends.
* ``baselines``: a dense brute-force JAX renderer (every point against every pixel, then top-K) and
  a naive NumPy loop, side by side with `splat_points`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from nvs_jax import camera, results, train
from nvs_jax.render.splat import SplatOptions, choose_points_per_pixel, splat_points

HERE = Path(__file__).resolve().parent


# --------------------------------------------------------------------------------------------------
# Inputs


def uniform_cloud(n, image_size, c, seed=0, zmin=2.0, zmax=4.0):
    """n points whose projections are uniform over the image, at uniform depths; [N, 3], [N, C]."""
    h, w = image_size
    rng = np.random.default_rng(seed)
    kmat = camera.intrinsics_from_fov(60.0, image_size)
    uv = np.stack([rng.uniform(-0.5, w - 0.5, n), rng.uniform(-0.5, h - 0.5, n)], -1).astype(np.float32)
    z = rng.uniform(zmin, zmax, n).astype(np.float32)
    pts = np.asarray(camera.unproject(jnp.asarray(uv), jnp.asarray(z), kmat))
    return pts, rng.uniform(0.0, 1.0, (n, c)).astype(np.float32), kmat


def room_clouds(size, seed=0):
    """Point clouds of the ``room`` family: each pair's source depth map unprojected (RGB features)
    and moved into the target camera. Returns [(points [N, 3], rgb [N, 3])], intrinsics, source."""
    try:
        from nvs_jax.data import generate, load_dataset
    except ImportError:  # the data module is optional for this benchmark
        return None, None, "unavailable"
    out = Path(tempfile.gettempdir()) / f"nvs_jax_bench_splat_room{size}_s{seed}"
    generate("room", out, size=size, seed=seed, scenes=3, views=4, progress=False)
    ds = load_dataset(out, split="train")
    clouds = []
    for src, tgt in ds.pairs:
        depth = ds.depths[src]
        pts_src = np.asarray(camera.unproject_depth(jnp.asarray(depth), ds.intrinsics[src])).reshape(-1, 3)
        keep = depth.reshape(-1) > 0
        tgt_from_src = np.asarray(camera.relative_transform(ds.c2w[src], ds.c2w[tgt]))
        pts = np.asarray(camera.transform_points(tgt_from_src, jnp.asarray(pts_src[keep])), np.float32)
        clouds.append((pts, ds.images[src].reshape(-1, 3)[keep].astype(np.float32)))
    return clouds, ds.intrinsics[0], f"nvs_jax.data room, size {size}, seed {seed}, {len(clouds)} pairs"


# --------------------------------------------------------------------------------------------------
# Timing


def _block(x):
    return jax.block_until_ready(x)


def time_fn(fn, *args, reps=5, budget_s=4.0):
    """Median seconds of fn(*args) after one warm-up call (which compiles); fewer reps when slow."""
    t0 = time.perf_counter()
    _block(fn(*args))
    first = time.perf_counter() - t0
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        _block(fn(*args))
        ts.append(time.perf_counter() - t)
        if sum(ts) > budget_s:
            break
    return float(np.median(ts)), first, len(ts)


def memory_bytes(fn, *args):
    m = train.compiled_memory(fn.lower(*args).compile())  # None where the backend does not report it
    return None if m is None else m["live_bytes"]


def make_fns(kmat, image_size, batch=None, options=None, **opts):
    def render(p, f):
        return splat_points(p, f, kmat, image_size=image_size, options=options, **opts)

    if batch:
        render_b = jax.vmap(render)
    else:
        render_b = render

    def loss(p, f):
        o = render_b(p, f)
        return jnp.sum(o.features * o.features) + jnp.sum(o.depth) + jnp.sum(o.alpha)

    fwd = jax.jit(render_b)
    fwdbwd = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))
    return fwd, fwdbwd


def measure(pts, feat, kmat, image_size, *, batch=None, backward=True, reps=5, options=None, **opts):
    fwd, fwdbwd = make_fns(kmat, image_size, batch=batch, options=options, **opts)
    row = dict(opts, **(dataclasses.asdict(options) if options is not None else {}))
    row.update(n=int(pts.shape[-2]), c=int(feat.shape[-1]), image=list(image_size), batch=batch or 1)
    row["fwd_s"], row["fwd_first_s"], row["fwd_reps"] = time_fn(fwd, pts, feat, reps=reps)
    row["fwd_mem"] = memory_bytes(fwd, pts, feat)
    if backward:
        row["fwdbwd_s"], row["fwdbwd_first_s"], row["fwdbwd_reps"] = time_fn(fwdbwd, pts, feat, reps=reps)
        row["fwdbwd_mem"] = memory_bytes(fwdbwd, pts, feat)
    print("  ", {k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()}, flush=True)
    return row


# --------------------------------------------------------------------------------------------------
# Baselines


def dense_splat(points, features, kmat, *, image_size, radius, points_per_pixel, near=1e-2, chunk=1024):
    """Brute force: every pixel against every point (chunks of pixels), then top-K by z, alpha
    compositing with gamma = 1. Unbatched; the comparison renderer of the ``baselines`` section."""
    h, w = image_size
    n = points.shape[0]
    uv, z = camera.project(points, kmat)
    ok = jnp.all(jnp.isfinite(points), axis=-1) & (z > near)
    grid = camera.pixel_grid(image_size).reshape(-1, 2)
    pad = (-grid.shape[0]) % chunk
    grid = jnp.concatenate([grid, jnp.full((pad, 2), -1e6, grid.dtype)]).reshape(-1, chunk, 2)
    k = min(points_per_pixel, n)

    uv_ng, z_ng = jax.lax.stop_gradient(uv), jax.lax.stop_gradient(z)

    def one_chunk(pix):
        d2 = jnp.sum((uv_ng[None, :, :] - pix[:, None, :]) ** 2, axis=-1)  # [P, N], every pair
        cover = (d2 <= radius * radius) & ok[None, :]
        key = jnp.where(cover, -z_ng[None, :], -jnp.inf)
        _, idx = jax.lax.top_k(key, k)  # [P, K] nearest first
        sel_c = jnp.take_along_axis(cover, idx, axis=1)
        diff = uv[idx] - pix[:, None, :]  # recompute the kept K differentiably
        sel_d = jnp.sqrt(jnp.where(sel_c, jnp.sum(diff * diff, axis=-1), 1.0))
        wgt = jnp.where(sel_c, jnp.maximum(1.0 - sel_d / radius, 0.0), 0.0)
        trans = jnp.cumprod(1.0 - wgt, axis=1)
        trans = jnp.concatenate([jnp.ones_like(trans[:, :1]), trans[:, :-1]], axis=1)
        cw = wgt * trans
        return (jnp.einsum("pk,pkc->pc", cw, features[idx]), jnp.sum(cw * z[idx], axis=1),
                1.0 - jnp.prod(1.0 - wgt, axis=1))

    f, dz, a = jax.lax.map(one_chunk, grid)
    hw = h * w
    return f.reshape(-1, features.shape[1])[:hw].reshape(h, w, -1), dz.reshape(-1)[:hw].reshape(h, w), \
        a.reshape(-1)[:hw].reshape(h, w)


def numpy_splat(points, features, kmat, image_size, radius, k, near=1e-2):
    """Naive loops in float64 (alpha, gamma = 1), the same algorithm as the tests' reference."""
    h, w = image_size
    lists = [[[] for _ in range(w)] for _ in range(h)]
    for n, (x, y, z) in enumerate(np.asarray(points, np.float64)):
        if not z > near:
            continue
        u = kmat[0, 0] * x / z + kmat[0, 1] * y / z + kmat[0, 2]
        v = kmat[1, 1] * y / z + kmat[1, 2]
        for i in range(h):
            for j in range(w):
                d = math.hypot(u - j, v - i)
                if d <= radius:
                    lists[i][j].append((z, n, 1.0 - d / radius))
    out = np.zeros((h, w, features.shape[1]))
    for i in range(h):
        for j in range(w):
            t = 1.0
            for z, n, rho in sorted(lists[i][j])[:k]:
                out[i, j] += rho * t * features[n]
                t *= 1.0 - rho
    return out


# --------------------------------------------------------------------------------------------------
# Sections


def section_scaling(quick):
    rows = []
    base = dict(n=65536, size=256, radius=4.0, k=16, c=16)
    sweeps = {
        "n": [1024, 16384, 65536] + ([] if quick else [262144, 1048576]),
        "size": [64, 128, 256] + ([] if quick else [512]),
        "radius": [0.5, 2.0, 4.0] + ([] if quick else [6.0]),
        "k": [1, 4, 16] + ([] if quick else [64, 128]),
        "c": [1, 16] + ([] if quick else [64]),
    }
    done = {}
    for axis, values in sweeps.items():
        print(f"scaling vs {axis}", flush=True)
        for val in values:
            cfg = dict(base, **{axis: val})
            if axis == "size":  # keep one point per pixel
                cfg["n"] = val * val
            key = tuple(sorted(cfg.items()))
            if key not in done:  # the base configuration sits on every sweep; measure it once
                pts, feat, kmat = uniform_cloud(cfg["n"], (cfg["size"],) * 2, cfg["c"])
                done[key] = measure(pts, feat, kmat, (cfg["size"],) * 2, radius=cfg["radius"],
                                    points_per_pixel=cfg["k"], reps=3)
            rows.append(dict(done[key], sweep=axis))
    print("SynSin configuration", flush=True)
    pts, feat, kmat = uniform_cloud(65536, (256, 256), 64)
    paper = dict(radius=4.0, points_per_pixel=128, gamma=1.0, compositor="alpha")
    for sel in ("auto", "scan"):  # auto = the tiled path on CPU at this K; scan = the slot table
        row = measure(pts, feat, kmat, (256, 256), reps=3, options=SplatOptions(selection=sel), **paper)
        row["sweep"] = "paper"
        rows.append(row)
    if not quick:
        pb = np.stack([uniform_cloud(65536, (256, 256), 64, seed=s)[0] for s in range(6)])
        fb = np.stack([uniform_cloud(65536, (256, 256), 64, seed=s)[1] for s in range(6)])
        row = measure(pb, fb, kmat, (256, 256), batch=6, reps=2, **paper)
        row["sweep"] = "paper"
        rows.append(row)
    return rows


def section_pareto(quick, size=256):
    clouds, kmat, source = room_clouds(size)
    if clouds is None:
        print("room data unavailable; skipping the Pareto section", flush=True)
        return {"source": source}
    if quick:
        clouds = clouds[:2]
    image_size = (size, size)
    radius = 4.0
    counts = []  # the most points any pixel can see: the exhaustive K
    for pts, _ in clouds:
        uv, z = camera.project(jnp.asarray(pts), kmat)
        uv, z = np.asarray(uv), np.asarray(z)
        hist = np.zeros(image_size, np.int64)
        ok = z > 1e-2
        for di in range(-int(radius), int(radius) + 1):
            for dj in range(-int(radius), int(radius) + 1):
                j = np.round(uv[:, 0]).astype(np.int64) + dj
                i = np.round(uv[:, 1]).astype(np.int64) + di
                m = ok & (i >= 0) & (i < size) & (j >= 0) & (j < size)
                m &= np.hypot(uv[:, 0] - j, uv[:, 1] - i) <= radius
                np.add.at(hist, (i[m], j[m]), 1)
        counts.append(int(hist.max()))
    k_exh = max(counts)
    print(f"pareto: {len(clouds)} room clouds, {[p.shape[0] for p, _ in clouds]} points, exhaustive K = {k_exh}",
          flush=True)
    refs = [splat_points(p, f, kmat, image_size=image_size, radius=radius, points_per_pixel=k_exh)
            for p, f in clouds]
    rows = []
    ks = [1, 2, 4, 8, 16, 32, 64, 128]
    # "auto" is the slot table up to K = 64 and the tiled path above; "tiles" forces the tiled path
    settings = ([(k, None, "auto") for k in ks] + [(64, None, "tiles"), (128, None, "tiles")]
                + [(16, 1e-2, "auto"), (16, 1e-3, "auto"), (128, 1e-2, "auto")])
    if quick:
        settings = [(k, None, "auto") for k in (1, 4, 16, 64)] + [(64, None, "tiles"), (16, 1e-2, "auto")]
    pts0, f0 = clouds[0]
    for k, tol, sel in settings:
        fwd, fwdbwd = make_fns(kmat, image_size, radius=radius, points_per_pixel=k, transmittance_tol=tol,
                               options=SplatOptions(selection=sel))
        t_b = time_fn(fwdbwd, pts0, f0, reps=2)[0]
        errs = []
        for (p, f), ref in zip(clouds, refs):
            out = fwd(p, f)
            errs.append(np.abs(np.asarray(out.features) - np.asarray(ref.features)))
        row = dict(k=k, transmittance_tol=tol, selection=sel, fwdbwd_s=t_b, max_err=float(max(e.max() for e in errs)),
                   mean_err=float(np.mean([e.mean() for e in errs])))
        print("  ", row, flush=True)
        rows.append(row)
    t_exh = time_fn(make_fns(kmat, image_size, radius=radius, points_per_pixel=k_exh)[1], pts0, f0, reps=2)[0]
    t_exh_tiles = time_fn(make_fns(kmat, image_size, radius=radius, points_per_pixel=k_exh,
                                   options=SplatOptions(selection="tiles"))[1], pts0, f0, reps=2)[0]
    chosen = {}
    for tol in (1e-2, 1e-3):
        k, errors = choose_points_per_pixel(clouds, kmat, image_size=image_size, candidates=ks, exhaustive=k_exh,
                                            tol=tol, radius=radius)
        same = [r["fwdbwd_s"] for r in rows if r["k"] == k and r["transmittance_tol"] is None
                and r["selection"] == "auto"]
        t_k = same[0] if same else None
        chosen[str(tol)] = dict(k=k, errors={str(a): b for a, b in errors.items()}, fwdbwd_s=t_k)
        print(f"  choose_points_per_pixel(tol={tol}) -> K = {k}", flush=True)
    return dict(source=source, n_points=[int(p.shape[0]) for p, _ in clouds], radius=radius,
                image=list(image_size), exhaustive_k=k_exh, exhaustive_fwdbwd_s=t_exh,
                exhaustive_fwdbwd_tiles_s=t_exh_tiles, rows=rows, chosen=chosen)


def section_baselines(quick):
    out = {}
    # 128^2, 16k points, r = 2, K = 8: ours vs the dense brute force, forward and forward+backward.
    size, n, r, k, c = 128, 16384, 2.0, 8, 16
    pts, feat, kmat = uniform_cloud(n, (size, size), c)
    ours = measure(pts, feat, kmat, (size, size), radius=r, points_per_pixel=k, reps=5)

    def dense_loss(p, f):
        o = dense_splat(p, f, kmat, image_size=(size, size), radius=r, points_per_pixel=k)
        return jnp.sum(o[0] * o[0]) + jnp.sum(o[1]) + jnp.sum(o[2])

    dense_f = jax.jit(lambda p, f: dense_splat(p, f, kmat, image_size=(size, size), radius=r, points_per_pixel=k))
    dense_b = jax.jit(jax.value_and_grad(dense_loss, argnums=(0, 1)))
    d_f = time_fn(dense_f, pts, feat, reps=2)[0]
    d_b = time_fn(dense_b, pts, feat, reps=2)[0]
    ref = dense_f(pts, feat)[0]
    got = splat_points(pts, feat, kmat, image_size=(size, size), radius=r, points_per_pixel=k).features
    out["dense_128"] = dict(size=size, n=n, radius=r, k=k, c=c, ours_fwd_s=ours["fwd_s"], ours_fwdbwd_s=ours["fwdbwd_s"],
                            dense_fwd_s=d_f, dense_fwdbwd_s=d_b, dense_fwd_mem=memory_bytes(dense_f, pts, feat),
                            dense_fwdbwd_mem=memory_bytes(dense_b, pts, feat), ours_fwd_mem=ours["fwd_mem"],
                            ours_fwdbwd_mem=ours["fwdbwd_mem"],
                            speedup_fwd=d_f / ours["fwd_s"], speedup_fwdbwd=d_b / ours["fwdbwd_s"],
                            max_abs_diff=float(jnp.max(jnp.abs(ref - got))))
    print("  ", out["dense_128"], flush=True)
    # Small scene: all three side by side.
    size, n, r, k, c = 32, 256, 2.0, 8, 3
    pts, feat, kmat = uniform_cloud(n, (size, size), c, seed=1)
    t0 = time.perf_counter()
    ref = numpy_splat(pts, feat, kmat, (size, size), r, k)
    t_np = time.perf_counter() - t0
    ours_f = jax.jit(lambda p, f: splat_points(p, f, kmat, image_size=(size, size), radius=r, points_per_pixel=k))
    dense_f = jax.jit(lambda p, f: dense_splat(p, f, kmat, image_size=(size, size), radius=r, points_per_pixel=k))
    t_o = time_fn(ours_f, pts, feat, reps=20)[0]
    t_d = time_fn(dense_f, pts, feat, reps=20)[0]
    out["small_32"] = dict(size=size, n=n, radius=r, k=k, c=c, numpy_fwd_s=t_np, ours_fwd_s=t_o, dense_fwd_s=t_d,
                           ours_vs_numpy_max_abs_diff=float(np.abs(np.asarray(ours_f(pts, feat).features) - ref).max()),
                           dense_vs_numpy_max_abs_diff=float(np.abs(np.asarray(dense_f(pts, feat)[0]) - ref).max()))
    print("  ", out["small_32"], flush=True)
    return out


def section_selection(quick):
    """Which exact selection wins at which K (the paper's r = 4 at 256^2, 65,536 points, C = 16 and
    C = 64), forward and forward+backward; the tiled path with two tile sizes."""
    rows = []
    clouds = {c: uniform_cloud(65536, (256, 256), c) for c in (16, 64)}
    tiles = {"tiles": dict(tile_size=4, tile_capacity=32), "tiles8": dict(tile_size=8, tile_capacity=64)}
    for c in (16, 64):
        pts, feat, kmat = clouds[c]
        for k in ([4, 16, 128] if quick else [2, 4, 16, 32, 64, 128]):
            for sel in ("scan", "sort", "peel", "tiles", "tiles8"):
                if (sel == "peel" and k > 16) or (sel == "sort" and (k != 4 or c != 16)):
                    continue  # both grow with K or stay slow; enough points to show the trend
                if sel == "tiles8" and (quick or k not in (16, 128)):
                    continue
                options = SplatOptions(selection="tiles" if sel in tiles else sel, **tiles.get(sel, {}))
                fwd, fwdbwd = make_fns(kmat, (256, 256), radius=4.0, points_per_pixel=k, options=options)
                row = dict(k=k, c=c, selection=sel, **tiles.get(sel, {}))
                row["fwd_s"] = time_fn(fwd, pts, feat, reps=3)[0]
                row["fwdbwd_s"] = time_fn(fwdbwd, pts, feat, reps=3)[0]
                rows.append(row)
                print("  ", rows[-1], flush=True)
    return rows


# --------------------------------------------------------------------------------------------------
# Plots


def plots(res, out_dir):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = res.get("scaling") or []
    labels = {"n": "points N", "size": "image side (N = H W)", "radius": "radius r (px)", "k": "K", "c": "C"}
    x_key = {"n": "n", "radius": "radius", "k": "points_per_pixel", "c": "c"}
    figures = (("scaling.png", "_s", 1.0, "seconds (median)",
                f"splat_points on {res['device']} (base: 256^2, N = 65,536, r = 4, K = 16, C = 16)"),
               ("memory.png", "_mem", 2.0 ** -20, "peak MiB (XLA buffer plan)", None))
    for name, suffix, scale, ylabel, title in figures if rows else ():
        fig, axes = plt.subplots(1, 5, figsize=(22, 4))
        for ax, axis in zip(axes, labels):
            sel = [r for r in rows if r.get("sweep") == axis and r.get("fwd" + suffix)]
            xs = [r["image"][0] if axis == "size" else r[x_key[axis]] for r in sel]
            ax.plot(xs, [r["fwd" + suffix] * scale for r in sel], "o-", label="forward")
            ax.plot(xs, [r["fwdbwd" + suffix] * scale for r in sel], "s-", label="forward+backward")
            ax.set_xlabel(labels[axis])
            ax.set_ylabel(ylabel)
            if axis != "radius":
                ax.set_xscale("log", base=2)
            ax.set_yscale("log")
            ax.grid(True, which="both", alpha=0.3)
        axes[0].legend()
        if title:
            fig.suptitle(title)
        fig.tight_layout()
        fig.savefig(out_dir / name, dpi=110)
        plt.close(fig)

    par = res.get("pareto", {})
    if par.get("rows"):
        fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
        for ax, err in zip(axes, ("max_err", "mean_err")):
            for tol, how, marker in ((None, "auto", "o"), (None, "tiles", "D"), (1e-2, "auto", "s"),
                                     (1e-3, "auto", "^")):
                sel = [r for r in par["rows"] if r["transmittance_tol"] == tol and r.get("selection", "auto") == how]
                if not sel:
                    continue
                label = ("default selection" if how == "auto" else "selection='tiles'") \
                    if tol is None else f"transmittance_tol={tol}"
                ax.plot([r["fwdbwd_s"] for r in sel], [max(r[err], 1e-9) for r in sel], marker + "-", label=label)
                for r in sel:
                    ax.annotate(f"K={r['k']}", (r["fwdbwd_s"], max(r[err], 1e-9)), fontsize=7,
                                textcoords="offset points", xytext=(3, 3))
            ax.axvline(par["exhaustive_fwdbwd_s"], color="gray", ls="--", label=f"exhaustive K={par['exhaustive_k']}")
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_xlabel("forward+backward seconds (median)")
            ax.set_ylabel(f"{err.replace('_', ' ')} vs exhaustive K (RGB)")
            ax.grid(True, which="both", alpha=0.3)
        axes[0].legend(fontsize=8)
        fig.suptitle(f"run time vs error, room point clouds {par['image'][0]}^2, r = {par['radius']}")
        fig.tight_layout()
        fig.savefig(out_dir / "pareto.png", dpi=110)
        plt.close(fig)


# --------------------------------------------------------------------------------------------------


def section_gpu():
    """The accelerator run: the paper configuration, the dense comparison and a K / selection sweep."""
    res = {}
    pts, feat, kmat = uniform_cloud(65536, (256, 256), 64)
    paper = dict(radius=4.0, points_per_pixel=128, gamma=1.0, compositor="alpha")
    rows = [measure(pts, feat, kmat, (256, 256), reps=10, **paper)]
    pb = np.stack([uniform_cloud(65536, (256, 256), 64, seed=s)[0] for s in range(6)])
    fb = np.stack([uniform_cloud(65536, (256, 256), 64, seed=s)[1] for s in range(6)])
    rows.append(measure(pb, fb, kmat, (256, 256), batch=6, reps=10, **paper))
    rows.append(measure(pts, feat, kmat, (256, 256), reps=10, options=SplatOptions(selection="tiles"), **paper))
    for k in (1, 4, 16, 64):
        for sel in ("sort", "scan", "tiles"):
            rows.append(measure(pts, feat, kmat, (256, 256), reps=10, radius=4.0, points_per_pixel=k,
                                options=SplatOptions(selection=sel)))
    res["scaling"] = rows
    res["baselines"] = section_baselines(quick=True)
    return res


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="smaller sweeps (a few minutes)")
    ap.add_argument("--gpu", action="store_true", help="accelerator variant; writes results_gpu.json")
    ap.add_argument("--out", type=Path, default=HERE, help="output folder (default: this folder)")
    ap.add_argument("--only", default="", help="comma-separated sections to rerun (baselines, selection, "
                    "scaling, pareto); the others are kept from the existing results.json")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    dev = jax.devices()[0]
    meta = dict(device=f"{dev.platform}:{getattr(dev, 'device_kind', '')}", jax=jax.__version__,
                cpu_count=os.cpu_count(), machine=results.machine_info(), quick=args.quick,
                load_avg_start=list(os.getloadavg()), started=time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()))
    t0 = time.perf_counter()
    if args.gpu:
        if jax.default_backend() == "cpu":
            print("warning: --gpu but jax sees only a CPU; install a CUDA build of jax on the device machine")
        res = dict(meta, **section_gpu())
        res["wall_s"] = time.perf_counter() - t0
        (args.out / "results_gpu.json").write_text(json.dumps(res, indent=1))
        return
    sections = {"baselines": section_baselines, "selection": section_selection, "scaling": section_scaling,
                "pareto": section_pareto}
    only = [x for x in args.only.split(",") if x] if args.only else list(sections)
    unknown = sorted(set(only) - set(sections))
    if unknown:
        raise SystemExit(f"--only: unknown section(s) {unknown}; choose from {sorted(sections)}")
    path = args.out / "results.json"
    res = json.loads(path.read_text()) if args.only and path.exists() else {}
    res.update(meta)
    for name in only:
        print(f"== {name}", flush=True)
        t = time.perf_counter()
        res[name] = sections[name](args.quick)
        res.setdefault("section_meta", {})[name] = dict(started=meta["started"], wall_s=time.perf_counter() - t,
                                                        load_avg_end=list(os.getloadavg()))
    res["load_avg_end"] = list(os.getloadavg())
    res["wall_s"] = time.perf_counter() - t0
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(res, indent=1))
    os.replace(tmp, path)
    plots(res, args.out)
    print(f"done in {res['wall_s']:.0f} s -> {args.out}", flush=True)


if __name__ == "__main__":
    main()
