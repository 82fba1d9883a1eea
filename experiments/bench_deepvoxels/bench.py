"""DeepVoxels' train step on this machine: compile time, step time, and the share of the 3D networks.

    nice -n 10 python experiments/bench_deepvoxels/bench.py [--preset cpu] [--repeats 10] [--data DIR]

One run, medians over ``--repeats`` steps after a warm-up step; the compiled step's memory (XLA's
buffer plan, `nvs_jax.train.compiled_memory`) and the load average beside them. The 3D share is measured by timing,
at the step's own shapes, forward + backward of the three 3D networks alone (integration GRU, inpainting
U-Net, occlusion net on the two target frusta), all of whose convolutions are `nvs_jax.nets.conv3d`'s,
and dividing their sum by the step's median. Writes results.json next to this file.
Expected: cpu preset on an idle 2-core machine, well under a second a step.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from nvs_jax import models, train
from nvs_jax import deepvoxels as dv
from nvs_jax.data import generate, load_dataset

HERE = Path(__file__).resolve().parent


def median_time(fn, *args, repeats: int) -> float:
    jax.block_until_ready(fn(*args))
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--data", type=Path, default=Path("/tmp/dv_object64"))
    args = ap.parse_args(argv)
    spec = models.get("deepvoxels")
    tc, mc = train.resolve_config(spec, args.preset, {"num_devices": "1"})
    if not (args.data / "meta.json").exists():
        generate("object", args.data, size=64, views=48, seed=0, progress=False)
    ds = load_dataset(args.data, "train", image_size=tc.image_size)
    batch = train.train_batch(spec, mc, ds, tc, 0)
    state = train.init_state(spec, mc, batch, jax.random.key(0, impl="rbg"))
    step = jax.jit(train.step_function(spec, mc))
    key = jax.random.key(1, impl="rbg")
    t = time.perf_counter()
    compiled = step.lower(state, batch, key).compile()
    compile_s = time.perf_counter() - t
    memory = train.compiled_memory(compiled) or {}
    ts = []
    for i in range(args.repeats + 1):
        b = train.train_batch(spec, mc, ds, tc, i)
        t = time.perf_counter()
        state, m = compiled(state, b, key)
        jax.block_until_ready(state)
        ts.append(time.perf_counter() - t)
    step_s = float(np.median(ts[1:]))

    # The 3D networks alone, forward + backward, at the step's shapes.
    r, c, d, s = mc.grid_resolution, mc.grid_features, mc.depth_planes, mc.feature_size
    k = jax.random.split(jax.random.key(0), 4)
    gru = dv.IntegrationGRU(c, mc.gru_dropout, mc.conv3d_impl)
    vol = jax.random.normal(k[0], (1, r, r, r, c))
    inpaint = dv.UNet((c, 2 * c), c, dim=3, impl=mc.conv3d_impl)
    vol3 = jax.random.normal(k[1], (1, r, r, r, c + 3))
    occ = dv.OcclusionNet(mc)
    fr = jax.random.normal(k[2], (2, d, s, s, c))
    parts = {}
    for name, net, x, extra in (("gru", gru, vol, (vol,)), ("inpainting", inpaint, vol3, ()),
                                ("occlusion", occ, fr, ())):
        v = net.init(k[3], x, *extra, train=False)

        def loss(p, x, v=v, net=net, extra=extra):
            out, _ = net.apply({**v, "params": p}, x, *extra, train=True, mutable=["batch_stats"],
                               rngs={"dropout": k[3]})
            out = out[0] if isinstance(out, tuple) else out
            return jnp.sum(jnp.square(out))

        g = jax.jit(jax.grad(loss, argnums=(0, 1)))
        parts[name] = median_time(g, v["params"], x, repeats=args.repeats)
    share = sum(parts.values()) / step_s
    res = {"preset": args.preset, "config": {k2: getattr(mc, k2) for k2 in ("image_size", "feature_size",
           "grid_resolution", "grid_features", "depth_planes", "nf0", "conv3d_impl", "blocks")} | {"depth_planes": d},
           "backend": jax.default_backend(), "compile_s": compile_s, "step_s": step_s, "step_times_s": ts,
           "parts_fwd_bwd_s": parts, "share_3d": share, "memory_bytes": memory,
           "loadavg": list(__import__("os").getloadavg())}
    (HERE / "results.json").write_text(json.dumps(res, indent=2))
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
