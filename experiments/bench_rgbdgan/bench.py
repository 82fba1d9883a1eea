"""RGBD-GAN step-time benchmark at the cpu preset, one row per generator: the whole train step, G's
update with and without the 3D loss, the 3D loss alone (forward + backward, two warps per pair), D's
update with R1, the step's compile time and its memory.

    nice -n 10 .venv/bin/python experiments/bench_rgbdgan/bench.py                # every generator
    .venv/bin/python experiments/bench_rgbdgan/bench.py --variants pggan --repeats 3

One run: every timed function is compiled and called once first (compilation excluded from the
timings), then the repeats go round the variants in turn, so that a change in the machine's load
falls on every row alike; each number is the median of ``--repeats`` calls. Writes ``results.json``
and ``step_time.png`` beside this file (``--out`` elsewhere). The batch is random images with the
preset's batch size and the generator's own intrinsics; the step's arithmetic does not depend on the
pixel values.

``memory`` is XLA's buffer assignment for the compiled train step (``compiled.memory_analysis()``):
arguments, outputs and temporaries; ``peak_bytes`` is their sum, an upper bound on what one step holds.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from nvs_jax import losses, models, results, rgbdgan, train
from nvs_jax.io import atomic_write_bytes
from nvs_jax.render import warp

HERE = Path(__file__).resolve().parent
# the five generators of the paper's Table 1 (the 3D-loss-free and unconditional variants share a step
# shape with one of these)
VARIANTS = ["pggan", "stylegan", "deepvoxels", "deepvoxels_softmax", "hologan"]
PARTS = ["train_step", "g_with_3d", "g_without_3d", "loss_3d", "d_with_r1"]


def progress(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def n_params(tree) -> int:
    return int(sum(np.prod(a.shape) for a in jax.tree.leaves(tree)))


class Case:
    """One generator's five timed functions, compiled, with their arguments bound."""

    def __init__(self, variant: str):
        self.variant = variant
        spec = models.get(f"rgbdgan_{variant}")
        sched, cfg = spec.presets["cpu"]
        self.cfg, b, s = cfg, int(sched["batch_size"]), cfg.image_size
        half = b // 2
        k = np.asarray(cfg.intrinsics(), np.float32)
        rng = np.random.default_rng(0)
        batch = {"image": rng.uniform(0, 1, (b, s, s, 3)).astype(np.float32),
                 "intrinsics": np.repeat(k[None], b, 0), "seed": np.arange(b, dtype=np.int32)}
        self.batch_size, self.image_size = b, s
        kj = jnp.asarray(k)
        with train.dtype_policy():
            state = train.init_state(spec, cfg, batch, jax.random.key(0))
            params = state.params
            g = {n: params[n] for n in ("gen", "map") if n in params}
            cams = rgbdgan.sample_cameras(cfg, jax.random.key(1), half)
            az = jnp.concatenate([cams.azimuth1, cams.azimuth2])
            el = jnp.concatenate([cams.elevation1, cams.elevation2])
            c1, c2 = cams.poses()
            z, nk = rgbdgan._latents(cfg, jnp.concatenate([jnp.arange(half), jnp.arange(half)]))
            real = 2.0 * jnp.asarray(batch["image"]) - 1.0

            def l3d(rgb, depth):
                one = functools.partial(warp.rgbd_consistency_loss, occlusion_aware=True, normalize="all",
                                        occlusion_tolerance=0.0, depth_weight=cfg.geo_weight)
                return jnp.mean(jax.vmap(one, in_axes=(0, 0, 0, 0, None, 0, 0))(
                    rgb[:half], depth[:half], rgb[half:], depth[half:], kj, c1, c2))

            def g_loss(gp, use_3d):
                rgb, depth = rgbdgan.generate(cfg, gp, z, az, el, nk)
                loss = losses.nonsaturating_g(rgbdgan._discriminate(cfg, params["dis"], rgb))
                if use_3d:
                    floor = warp.depth_floor_penalty(depth, cfg.depth_min, reduce="mean")
                    loss = loss + cfg.lambda_3d * (l3d(rgb, depth) + cfg.lambda_depth * floor)
                return loss

            rgb, depth = jax.jit(lambda gp: rgbdgan.generate(cfg, gp, z, az, el, nk))(g)

            def d_loss(dp):
                fake = rgbdgan._discriminate(cfg, dp, rgb)
                adv = losses.nonsaturating_d(rgbdgan._discriminate(cfg, dp, real), fake)
                return adv + losses.r1_penalty(lambda x: rgbdgan._discriminate(cfg, dp, x), real)

            step = train.step_function(spec, cfg)
            key, frac = jax.random.key(2), jnp.float32(0.9)  # past the warm-up: the 3D loss is on
            t = time.perf_counter()
            compiled = jax.jit(step).lower(state, batch, key, frac).compile()
            self.compile_s = time.perf_counter() - t
            self.memory = train.compiled_memory(compiled)
            self.fns = {
                "train_step": (compiled, (state, batch, key, frac)),
                "g_with_3d": (jax.jit(jax.grad(lambda gp: g_loss(gp, True))), (g,)),
                "g_without_3d": (jax.jit(jax.grad(lambda gp: g_loss(gp, False))), (g,)),
                "loss_3d": (jax.jit(jax.grad(l3d, argnums=(0, 1))), (rgb, depth)),
                "d_with_r1": (jax.jit(jax.grad(d_loss)), (params["dis"],)),
            }
            self.params = {n: n_params(p) for n, p in params.items()}
            self.times = {p: [] for p in PARTS}
            for fn, args in self.fns.values():  # compile and warm every function before any timing
                jax.block_until_ready(fn(*args))

    def run_once(self) -> None:
        for part in PARTS:
            fn, args = self.fns[part]
            t = time.perf_counter()
            jax.block_until_ready(fn(*args))
            self.times[part].append(time.perf_counter() - t)

    def row(self) -> dict:
        med = {p: float(np.median(v)) for p, v in self.times.items()}
        cfg = self.cfg
        return {"variant": self.variant, "generator": cfg.generator, "occlusion": cfg.occlusion,
                "use_3d": cfg.use_3d, "batch_size": self.batch_size, "image_size": self.image_size,
                "params": self.params, "compile_s": self.compile_s, "memory": self.memory,
                **{f"{p}_s": med[p] for p in PARTS}, "all_s": self.times,
                "loss_3d_share_of_g": med["loss_3d"] / med["g_with_3d"],
                "g_3d_overhead": med["g_with_3d"] / med["g_without_3d"] - 1.0}


def plot(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from nvs_jax.visual import save_figure

    rows = res["rows"]
    names = [r["variant"] for r in rows]
    y = np.arange(len(rows))[::-1]
    fig, axes = plt.subplots(1, 3, figsize=(15, 0.6 * len(rows) + 2.2), gridspec_kw={"width_ratios": [3, 3, 2]})
    ax = axes[0]
    step = np.array([r["train_step_s"] for r in rows])
    ax.barh(y, step, color="tab:blue")
    for yi, s in zip(y, step):
        ax.text(s, yi, f" {s:.2f} s", va="center", fontsize=8)
    ax.set_yticks(y, names, fontsize=8)
    ax.set_xlabel("s per train step (median)")
    ax.set_title("the whole step (G and D updates)", fontsize=9)
    ax = axes[1]
    h = 0.2
    for i, (part, label) in enumerate([("g_without_3d", "G grad, no 3D loss"), ("g_with_3d", "G grad + 3D loss"),
                                       ("loss_3d", "3D loss alone (fwd + bwd)"), ("d_with_r1", "D grad + R1")]):
        ax.barh(y + (1.5 - i) * h, [r[f"{part}_s"] for r in rows], height=h, label=label)
    ax.set_xscale("log")
    ax.set_yticks(y, names, fontsize=8)
    ax.set_xlabel("s (median, log scale)")
    ax.set_title("its parts, each timed alone", fontsize=9, pad=28)
    ax.legend(fontsize=7, loc="lower center", bbox_to_anchor=(0.5, 1.0), ncol=2, frameon=False)
    ax = axes[2]
    ax.barh(y, [(r["memory"] or {}).get("peak_bytes", 0) / 2 ** 20 for r in rows], color="tab:gray")
    ax.set_yticks(y, names, fontsize=8)
    ax.set_xlabel("MB (XLA buffer assignment)")
    ax.set_title("compiled step memory", fontsize=9)
    r0 = rows[0]
    fig.suptitle(f"RGBD-GAN cpu preset train step ({r0['image_size']}², batch {r0['batch_size']}) on "
                 f"{res['backend']}, {res['cpus']} cores, {res['repeats']} repeats", fontsize=10)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--variants", default=",".join(VARIANTS),
                   help=f"comma-separated RGBD-GAN variants (default: {','.join(VARIANTS)})")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--out", default=str(HERE), help="folder for results.json and step_time.png")
    args = p.parse_args(argv)
    names = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = [v for v in names if v not in rgbdgan.VARIANTS]
    if unknown or not names:
        p.error(f"--variants: unknown {unknown}; choose from {sorted(rgbdgan.VARIANTS)}")
    if args.repeats < 1:
        p.error("--repeats must be >= 1")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    res = {"started": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()), "repeats": args.repeats,
           "machine": results.machine_info(), "cpus": os.cpu_count(),
           "backend": jax.default_backend(), "jax": jax.__version__, "load_avg_start": list(os.getloadavg())}
    cases = []
    for v in names:
        progress(f"compiling {v}")
        cases.append(Case(v))
        progress(f"{v}: train step compiled in {cases[-1].compile_s:.1f} s")
    for i in range(args.repeats):
        for c in cases:
            c.run_once()
            progress(f"repeat {i + 1}/{args.repeats} {c.variant}: step {c.times['train_step'][-1]:.3f} s")
    res["load_avg_end"] = list(os.getloadavg())
    res["rows"] = [c.row() for c in cases]
    atomic_write_bytes(out / "results.json", (json.dumps(res, indent=1) + "\n").encode())
    plot(res, out / "step_time.png")
    for r in res["rows"]:
        print(f"{r['variant']:>20}: step {r['train_step_s']:.3f} s, G+3D {r['g_with_3d_s']:.3f} s, "
              f"G {r['g_without_3d_s']:.3f} s, 3D loss {r['loss_3d_s']:.3f} s, D+R1 {r['d_with_r1_s']:.3f} s, "
              f"compile {r['compile_s']:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
