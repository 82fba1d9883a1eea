"""RGBD-GAN step-time benchmark at the cpu preset (32², batch 16): G's update with and without the 3D
loss, D's update (with R1), the whole train step, and the 3D loss's share of G's update.

    nice -n 10 .venv/bin/python experiments/bench_rgbdgan/bench.py [--variant pggan] [--repeats 10]

One run, medians over ``--repeats`` timed calls after one warm-up call (compilation excluded). Writes
``experiments/bench_rgbdgan/results_<variant>.json``. Expected: a few hundred ms per step on an idle
2-core CPU; the 3D loss (two warps per pair) a small share of G's update, which the convolutions set.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from nvs_jax import camera, losses, rgbdgan, train

HERE = Path(__file__).resolve().parent


def median_seconds(fn, *args, repeats):
    jax.block_until_ready(fn(*args))
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        out.append(time.perf_counter() - t)
    return float(np.median(out))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--variant", default="pggan", choices=["pggan", "stylegan"])
    p.add_argument("--repeats", type=int, default=10)
    args = p.parse_args(argv)
    cfg = rgbdgan.variant_config(args.variant, "cpu")
    b, s = 16, cfg.image_size
    half = b // 2
    k = jnp.asarray(camera.intrinsics_from_fov(40.0, (s, s)), jnp.float32)
    rng = np.random.default_rng(0)
    batch = {"image": rng.uniform(0, 1, (b, s, s, 3)).astype(np.float32),
             "intrinsics": np.repeat(np.asarray(k)[None], b, 0), "seed": np.arange(b, dtype=np.int32)}
    results = {"variant": args.variant, "batch": b, "image_size": s, "repeats": args.repeats,
               "machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
               "backend": jax.default_backend()}
    with train.dtype_policy():
        params, _ = rgbdgan.init(cfg, batch, key=jax.random.key(0))
        g = {n: params[n] for n in ("gen", "map") if n in params}
        cams = rgbdgan.sample_cameras(cfg, jax.random.key(1), half)
        az = jnp.concatenate([cams.azimuth1, cams.azimuth2])
        el = jnp.concatenate([cams.elevation1, cams.elevation2])
        c1, c2 = cams.poses()
        z, nk = rgbdgan._latents(cfg, jnp.concatenate([jnp.arange(half), jnp.arange(half)]))
        real = 2.0 * jnp.asarray(batch["image"]) - 1.0

        def g_loss(gp, use_3d):
            rgb, depth = rgbdgan.generate(cfg, gp, z, az, el, nk)
            loss = losses.nonsaturating_g(rgbdgan._discriminate(cfg, params["dis"], rgb))
            if use_3d:
                l3d = rgbdgan.consistency_loss(rgb[:half], depth[:half], rgb[half:], depth[half:], k, c1, c2,
                                               occlusion_aware=True, depth_weight=cfg.geo_weight)
                loss = loss + cfg.lambda_3d * (l3d + cfg.lambda_depth * rgbdgan.depth_floor(depth, cfg.depth_min))
            return loss

        g3 = jax.jit(jax.grad(lambda gp: g_loss(gp, True)))
        g2 = jax.jit(jax.grad(lambda gp: g_loss(gp, False)))
        rgb, depth = jax.jit(lambda gp: rgbdgan.generate(cfg, gp, z, az, el, nk))(g)

        def l3d_only(rgb, depth):
            return rgbdgan.consistency_loss(rgb[:half], depth[:half], rgb[half:], depth[half:], k, c1, c2,
                                            occlusion_aware=True, depth_weight=cfg.geo_weight)

        l3 = jax.jit(jax.grad(l3d_only, argnums=(0, 1)))

        def d_loss(dp):
            adv = losses.nonsaturating_d(rgbdgan._discriminate(cfg, dp, real), rgbdgan._discriminate(cfg, dp, rgb))
            return adv + losses.r1_penalty(lambda x: rgbdgan._discriminate(cfg, dp, x), real)

        dg = jax.jit(jax.grad(d_loss))
        spec = __import__("nvs_jax.models", fromlist=["get"]).get(f"rgbdgan_{args.variant}")
        state = train.init_state(spec, cfg, batch, jax.random.key(0))
        step = jax.jit(train.step_function(spec, cfg))
        results["g_step_with_3d_s"] = median_seconds(g3, g, repeats=args.repeats)
        results["g_step_without_3d_s"] = median_seconds(g2, g, repeats=args.repeats)
        results["loss_3d_fwd_bwd_s"] = median_seconds(l3, rgb, depth, repeats=args.repeats)
        results["d_step_with_r1_s"] = median_seconds(dg, params["dis"], repeats=args.repeats)
        results["train_step_s"] = median_seconds(lambda st: step(st, batch, jax.random.key(2), jnp.float32(0.9)),
                                                 state, repeats=args.repeats)
    results["loss_3d_share_of_g_step"] = results["loss_3d_fwd_bwd_s"] / results["g_step_with_3d_s"]
    results["g_step_3d_overhead"] = results["g_step_with_3d_s"] / results["g_step_without_3d_s"] - 1.0
    path = HERE / f"results_{args.variant}.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(results, indent=1))
    os.replace(tmp, path)
    print(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
