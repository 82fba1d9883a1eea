"""Benchmark of `nvs_jax.render.warp`: backward warp and RGBD-GAN's consistency loss (Eq. 5),
forward + backward, against image size and batch, with kornia's ``warp_frame_depth`` (torch) as a
baseline measured in the same run.

CPU (the committed numbers; 4-6 minutes on 2 shared cores, most of it XLA compilation)::

    nice -n 10 .venv/bin/python experiments/bench_warp/bench.py

GPU (under 2 minutes on one H100; needs a CUDA build of jax, and of torch for the kornia column)::

    python experiments/bench_warp/bench.py --gpu --out /path/to/folder

Each configuration is compiled once (compile time reported separately), run once more as a warm-up,
then timed ``--repeats`` times or until ``--budget`` seconds are spent; the medians are reported.
Writes ``results.json`` and PNG plots into ``--out`` (default: this folder).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np


def parse_args():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", type=Path, default=Path(__file__).resolve().parent)
    p.add_argument("--gpu", action="store_true", help="run on the GPU with larger sizes and batches")
    p.add_argument("--sizes", type=int, nargs="+", default=None)
    p.add_argument("--batches", type=int, nargs="+", default=None)
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--budget", type=float, default=None, help="seconds of timed runs per configuration")
    p.add_argument("--no-kornia", action="store_true")
    p.add_argument("--kornia-max-pixels", type=int, default=None,
                   help="skip kornia above this many pixels per call (default: 256*256 on CPU, no limit on GPU)")
    return p.parse_args()


def scene(rng, b, h, w):
    """A batch of plausible RGBD pairs: smooth colour, a tilted plane plus bumps for depth, and a second
    camera a few degrees away, so most pixels are valid in both directions."""
    from nvs_jax import camera

    yy, xx = np.meshgrid(np.linspace(0, 1, h), np.linspace(0, 1, w), indexing="ij")
    rgb, depth = [], []
    for _ in range(2 * b):
        f = rng.uniform(2, 8, 3)
        ph = rng.uniform(0, 2 * np.pi, 3)
        rgb.append(np.stack([0.5 + 0.5 * np.sin(f[c] * 2 * np.pi * xx + ph[c]) * np.cos(f[c] * yy) for c in range(3)], -1))
        depth.append(2.0 + 0.3 * xx + 0.2 * yy + 0.1 * np.sin(6 * xx + ph[0]) * np.sin(5 * yy))
    rgb = np.asarray(rgb, np.float32).reshape(2, b, h, w, 3)
    depth = np.asarray(depth, np.float32).reshape(2, b, h, w)
    k = camera.intrinsics_from_fov(50.0, (h, w))
    c2w1 = np.stack([camera.spherical_pose(a, 0.5, 2.5) for a in rng.uniform(0, 2 * np.pi, b)])
    c2w2 = np.stack([camera.perturb_pose(c, rng=rng, max_angle_deg=5.0, max_translation=0.05) for c in c2w1])
    t21 = np.stack([np.linalg.inv(c2w2[i]) @ c2w1[i] for i in range(b)])  # 2_from_1
    return dict(rgb1=rgb[0], rgb2=rgb[1], d1=depth[0], d2=depth[1], k=k.astype(np.float32),
                c2w1=c2w1.astype(np.float32), c2w2=c2w2.astype(np.float32), t21=t21.astype(np.float32))


def timed(fn, args, repeats, budget, block):
    t0 = time.perf_counter()
    block(fn(*args))  # compile + first run
    compile_s = time.perf_counter() - t0
    block(fn(*args))  # warm-up
    times = []
    start = time.perf_counter()
    while len(times) < repeats and (len(times) < 3 or time.perf_counter() - start < budget):
        t = time.perf_counter()
        block(fn(*args))
        times.append(time.perf_counter() - t)
    return compile_s, float(np.median(times)), len(times)


def main():
    args = parse_args()
    if not args.gpu:
        os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax
    import jax.numpy as jnp

    from nvs_jax.render import warp

    if args.gpu and jax.default_backend() != "gpu":
        raise SystemExit(f"--gpu asked for, but jax runs on {jax.default_backend()}")
    sizes = args.sizes or ([64, 128, 256, 512, 1024] if args.gpu else [64, 128, 256, 512])
    batches = args.batches or ([1, 16] if args.gpu else [1, 4])
    budget = args.budget or (1.0 if args.gpu else 3.0)
    kornia_max = args.kornia_max_pixels or (1 << 62 if args.gpu else 256 * 256)

    def block(x):
        return jax.block_until_ready(x)

    # Forward + backward of the warp in the image, the target depth and the pose (all three get a
    # gradient in RGBD-GAN's loss and in pose refinement).
    def warp_sum(src, d, k, t):
        out, valid = jax.vmap(warp.backward_warp, in_axes=(0, 0, None, 0))(src, d, k, t)
        return jnp.sum(out), jnp.mean(valid.astype(jnp.float32))

    warp_fb = jax.jit(jax.value_and_grad(warp_sum, argnums=(0, 1, 3), has_aux=True))
    warp_f = jax.jit(warp_sum)

    def loss_mean(rgb1, d1, rgb2, d2, k, c2w1, c2w2):
        losses = jax.vmap(warp.rgbd_consistency_loss, in_axes=(0, 0, 0, 0, None, 0, 0))(rgb1, d1, rgb2, d2, k, c2w1, c2w2)
        return jnp.mean(losses)

    # Gradients to both images and both depths, as in a generator update.
    loss_fb = jax.jit(jax.value_and_grad(loss_mean, argnums=(0, 1, 2, 3)))

    kornia_fb = None
    if not args.no_kornia:
        try:
            import torch
            from kornia.geometry.depth import warp_frame_depth

            dev = "cuda" if args.gpu and torch.cuda.is_available() else "cpu"
            if not args.gpu:
                torch.set_num_threads(os.cpu_count() or 1)

            def kornia_fb(s):  # noqa: F811
                src = torch.tensor(s["rgb2"], device=dev).permute(0, 3, 1, 2).requires_grad_(True)
                d = torch.tensor(s["d1"], device=dev)[:, None].requires_grad_(True)
                t = torch.tensor(s["t21"], device=dev).requires_grad_(True)
                k = torch.tensor(np.broadcast_to(s["k"], (len(s["t21"]), 3, 3)).copy(), device=dev)

                def run():
                    out = warp_frame_depth(src, d, t, k)
                    out.sum().backward()
                    if dev == "cuda":
                        torch.cuda.synchronize()
                    return out

                return run
        except ImportError:
            kornia_fb = None

    rng = np.random.default_rng(0)
    rows = []
    load_start = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    t_start = time.perf_counter()
    for b in batches:
        for s in sizes:
            sc = scene(rng, b, s, s)
            dev_args = {k: jax.device_put(v) for k, v in sc.items()}
            wargs = (dev_args["rgb2"], dev_args["d1"], dev_args["k"], dev_args["t21"])
            largs = (dev_args["rgb1"], dev_args["d1"], dev_args["rgb2"], dev_args["d2"], dev_args["k"],
                     dev_args["c2w1"], dev_args["c2w2"])
            row = {"batch": b, "size": s, "pixels": b * s * s}
            for name, fn, a in (("warp_fwd", warp_f, wargs), ("warp_fwd_bwd", warp_fb, wargs),
                                ("loss_fwd_bwd", loss_fb, largs)):
                c, m, n = timed(fn, a, args.repeats, budget, block)
                row[name] = {"median_s": m, "compile_s": c, "runs": n}
            if kornia_fb is not None and b * s * s <= kornia_max:
                run = kornia_fb(sc)
                c, m, n = timed(lambda: run(), (), args.repeats, budget, lambda x: x)
                row["kornia_warp_fwd_bwd"] = {"median_s": m, "compile_s": c, "runs": n}
            # Sanity: the fraction of valid pixels and the loss value of the benchmark scene.
            row["valid_fraction"] = float(warp_f(*wargs)[1])
            row["loss_value"] = float(loss_fb(*largs)[0])
            rows.append(row)
            msg = "  ".join(f"{k}={v['median_s'] * 1e3:8.2f}ms" for k, v in row.items() if isinstance(v, dict))
            print(f"B={b:3d} {s:4d}^2  {msg}  valid={row['valid_fraction']:.2f}", flush=True)

    from nvs_jax.results import machine_info

    result = {
        "backend": jax.default_backend(),
        "device": str(jax.devices()[0]),
        "cpu_count": os.cpu_count(),
        "machine": machine_info(),
        "jax": jax.__version__,
        "total_s": time.perf_counter() - t_start,
        # Other jobs share the cores: the load average says how much of them this run had.
        "load_average_1_5_15": {"start": load_start,
                                "end": list(os.getloadavg()) if hasattr(os, "getloadavg") else None},
        "rows": rows,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(result, indent=1))
    plot(rows, args.out, result["backend"])
    print(f"wrote {args.out / 'results.json'} in {result['total_s']:.0f} s")


def plot(rows, out: Path, backend: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [k for k in ("warp_fwd", "warp_fwd_bwd", "loss_fwd_bwd", "kornia_warp_fwd_bwd") if any(k in r for r in rows)]
    batches = sorted({r["batch"] for r in rows})
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for b, ls in zip(batches, ("-", "--", ":", "-.")):
        for key, color in zip(keys, ("C0", "C1", "C3", "C7")):
            rs = [r for r in rows if r["batch"] == b and key in r]
            if not rs:
                continue
            x = [r["size"] for r in rs]
            t = [r[key]["median_s"] * 1e3 for r in rs]
            mpix = [r["pixels"] / r[key]["median_s"] / 1e6 for r in rs]
            axes[0].plot(x, t, ls, color=color, marker="o", label=f"{key} B={b}")
            axes[1].plot(x, mpix, ls, color=color, marker="o", label=f"{key} B={b}")
    for ax, ylabel in zip(axes, ("median time per call [ms]", "throughput [Mpixel/s]")):
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.set_xlabel("image side [px]")
        ax.set_ylabel(ylabel)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=7, ncol=2)
    fig.suptitle(f"nvs_jax.render.warp on {backend}: backward warp and RGBD consistency loss")
    fig.tight_layout()
    fig.savefig(out / "time_vs_size.png", dpi=110)
    plt.close(fig)

    # Cost of the backward pass and of the loss relative to the plain warp, and kornia relative to ours.
    fig, ax = plt.subplots(figsize=(6, 4))
    for b, ls in zip(batches, ("-", "--", ":", "-.")):
        rs = [r for r in rows if r["batch"] == b]
        x = [r["size"] for r in rs]
        ax.plot(x, [r["warp_fwd_bwd"]["median_s"] / r["warp_fwd"]["median_s"] for r in rs], ls, marker="o",
                color="C1", label=f"warp fwd+bwd / fwd, B={b}")
        ax.plot(x, [r["loss_fwd_bwd"]["median_s"] / r["warp_fwd_bwd"]["median_s"] for r in rs], ls, marker="o",
                color="C3", label=f"loss fwd+bwd / warp fwd+bwd, B={b}")
        rk = [r for r in rs if "kornia_warp_fwd_bwd" in r]
        if rk:
            ax.plot([r["size"] for r in rk], [r["kornia_warp_fwd_bwd"]["median_s"] / r["warp_fwd_bwd"]["median_s"]
                                               for r in rk], ls, marker="o", color="C7",
                    label=f"kornia / ours (warp fwd+bwd), B={b}")
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ax.set_xlabel("image side [px]")
    ax.set_ylabel("time ratio")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "ratios.png", dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
