"""Can the 3D loss of RGBD-GAN teach depth when the RGB already obeys the camera? Gradient descent on
L_3D (Eq. 5, the official formula: `nvs_jax.render.warp.rgbd_consistency_loss`, ``normalize="all"``)
plus the depth floor (Eq. 6) over the depth alone, with the RGB fixed to ground-truth renders of the
category cars at the commanded cameras, from the generator's own start (depth 1 everywhere).

    PYOPENGL_PLATFORM=egl python experiments/rgbdgan/depth_descent.py [--size 32] [--tolerance 0.01]
        [--param pixels|net] [--rgb truth|ignores|generator --workdir RUN] [--steps 600] [--out DIR]

`loss_landscape.py` shows where L_3D is lowest; this script asks whether its gradient leads there from
the flat start. In the GAN the depth and the image come from one generator, and the image's camera
control and the depth's shape need each other; here the image is perfect, so a depth that stays flat
means the loss's gradient cannot shape depth even in the best case, and a depth that finds the car's
shape means the GAN's bottleneck is the image's camera control.

The pairs are `loss_landscape.render_pairs` (the training sampler's cameras, one car per pair). The
depth is the RGBD head's: d = 1 / (softplus(h) + 1e-4) with h = softplus⁻¹(1) at the start, for

* ``pixels``: h free at every pixel of every view (the loss landscape descended directly);
* ``net`` (default): h from a small convolutional net of the view's RGB (five 3×3 convs, 32 channels, dilations
  1, 2, 4, 8, 1, leaky ReLU; the last one's weights zero, its bias softplus⁻¹(1): the generator's head).

The loss is the PGGAN generator's 3D terms: L_3D with λ_geo = 1, occlusion-aware (tolerance
``--tolerance``; 0 is the official strict test) + λ_d mean(relu(0.6 − d)²) with λ_d = 10, minimised with
Adam (β 0, 0.999, the generator's; ``--lr``) on all pairs at once. The control, ``--rgb ignores``, puts
view 1's render at both cameras (the image of a generator that ignores the camera; its depth is scored
against view 1's depth in both views). ``--rgb generator --workdir RUN`` takes the pairs from a trained
RGBD-GAN's EMA generator instead (one z per pair, the same sampler's cameras): its own depth stands in for
the truth, on every pixel, and the record adds the L_3D of that depth, to say whether the generator's depth
is the best one for its own images. Every ``--every`` steps the record
takes L_3D and, on the car's pixels (where the render hit it), the depth's AbsRel against the truth, the
ratio of the depth's spread to the truth's and the mean per-view correlation with the true depth; the
flat start's values are step 0. Writes ``descent.json`` and ``descent.md`` into ``--out`` (default
``out/rgbdgan_depth_descent/SIZE_tolT_PARAM[_RGB]``) and, with ``--plot``, ``descent.png`` comparing
every run under the parent folder. Measured: `experiments/rgbdgan/README.md`.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def depth_net(x, params):
    """h [B, H, W] from rgb [B, H, W, 3]: five 3×3 convs (dilations 1, 2, 4, 8, 1), leaky ReLU between."""
    import jax
    from jax import lax

    for i, (dil, (w, b)) in enumerate(zip((1, 2, 4, 8, 1), params)):
        x = lax.conv_general_dilated(x, w, (1, 1), "SAME", rhs_dilation=(dil, dil),
                                     dimension_numbers=("NHWC", "HWIO", "NHWC")) + b
        if i < 4:
            x = jax.nn.leaky_relu(x, 0.2)
    return x[..., 0]


def init_net(key, width: int = 32):
    import jax
    import jax.numpy as jnp

    from nvs_jax.rgbdgan import DEPTH_BIAS

    params, cin = [], 3
    for i, k in enumerate(jax.random.split(key, 5)):
        cout = 1 if i == 4 else width
        if i == 4:  # the RGBD head: weight 0, bias softplus⁻¹(1) -> depth 1 everywhere at the start
            w, b = jnp.zeros((3, 3, cin, cout)), jnp.full((cout,), DEPTH_BIAS)
        else:
            w = jax.random.normal(k, (3, 3, cin, cout)) * np.sqrt(2.0 / (9 * cin))
            b = jnp.zeros((cout,))
        params.append((w, b))
        cin = cout
    return params


def generated_pairs(workdir, n: int, seed: int, size: int):
    """Pairs from a trained RGBD-GAN's EMA generator, laid out as `loss_landscape.render_pairs`: one z per
    pair (item seeds 10⁶ + i, unseen in training's fixed samples), the cameras from the training sampler;
    "d1" / "d2" are the generator's own depth."""
    import jax
    import jax.numpy as jnp

    from nvs_jax import rgbdgan, train

    spec, train_cfg, cfg, _ = train.load_run(workdir)
    if not spec.name.startswith("rgbdgan"):
        raise SystemExit(f"--workdir {workdir} holds a {spec.name} run, not an RGBD-GAN one")
    if cfg.image_size != size:
        raise SystemExit(f"--size {size} differs from the run's image size {cfg.image_size}")
    state = train.restore_state(spec, train_cfg, cfg, workdir, None, train.make_mesh(1), "latest")
    cams = rgbdgan.sample_cameras(cfg, jax.random.key(seed), n)
    z, nk = rgbdgan._latents(cfg, jnp.arange(n, dtype=jnp.int32) + 1_000_000)
    g = state.params["gen_ema"]
    rgb1, d1 = rgbdgan.generate(cfg, g, z, cams.azimuth1, cams.elevation1, nk)
    rgb2, d2 = rgbdgan.generate(cfg, g, z, cams.azimuth2, cams.elevation2, nk)
    c2w1, c2w2 = cams.poses(cfg.camera_radius)
    v = {"rgb1": rgb1, "d1": d1, "rgb2": rgb2, "d2": d2, "c2w1": c2w1, "c2w2": c2w2}
    v = {name: np.asarray(x, np.float32) for name, x in v.items()}
    daz = np.abs(np.asarray(cams.azimuth2) - np.asarray(cams.azimuth1))
    return cfg.intrinsics().astype(np.float32), v, daz


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pairs", type=int, default=32, help="camera pairs, one car each")
    p.add_argument("--seed", type=int, default=0, help="cameras and cars (and the net's initialisation)")
    p.add_argument("--size", type=int, default=32, help="image side (the cpu preset's 32; the paper's 128)")
    p.add_argument("--tolerance", type=float, default=0.0, help="occlusion tolerance (0: the official strict test)")
    p.add_argument("--param", choices=("pixels", "net"), default="net", help="what parameterises the depth")
    p.add_argument("--rgb", choices=("truth", "ignores", "generator"), default="truth",
                   help="truth: each view's own render; ignores: view 1's render at both cameras (a generator that "
                        "ignores the camera, the control); generator: a trained RGBD-GAN's images (--workdir)")
    p.add_argument("--workdir", default=None, help="with --rgb generator: the RGBD-GAN run whose EMA generator "
                                                   "draws the pairs (its latest checkpoint)")
    p.add_argument("--steps", type=int, default=600)
    p.add_argument("--lr", type=float, default=1e-3, help="Adam's learning rate (the generator's 1e-3)")
    p.add_argument("--every", type=int, default=50, help="steps between records")
    p.add_argument("--out", default=None, help="default out/rgbdgan_depth_descent/SIZE_tolT_PARAM[_RGB]")
    p.add_argument("--plot", action="store_true", help="also plot every run under the output's parent folder")
    args = p.parse_args(argv)
    for name in ("pairs", "steps", "every"):
        if getattr(args, name) < 1:
            raise SystemExit(f"--{name} must be >= 1, got {getattr(args, name)}")
    if args.size < 8:
        raise SystemExit(f"--size must be >= 8, got {args.size}")
    if not args.tolerance >= 0:
        raise SystemExit(f"--tolerance must be >= 0, got {args.tolerance}")
    if not args.lr > 0:
        raise SystemExit(f"--lr must be positive, got {args.lr}")
    if (args.rgb == "generator") != (args.workdir is not None):
        raise SystemExit("--workdir goes with --rgb generator, and --rgb generator needs --workdir")
    out = Path(args.out or Path("out/rgbdgan_depth_descent") /
               (f"{args.size}_tol{args.tolerance:g}_{args.param}" + ("" if args.rgb == "truth" else "_" + args.rgb)))

    import jax
    import jax.numpy as jnp
    import optax
    from tqdm import tqdm

    from nvs_jax.data.car_pairs import render_car_pairs
    from nvs_jax import rgbdgan
    from nvs_jax.io import atomic_write_bytes
    from nvs_jax.render import warp

    if args.rgb == "generator":
        k, v, daz = generated_pairs(args.workdir, args.pairs, args.seed, args.size)
    else:
        k, v, daz = render_car_pairs(args.pairs, args.seed, args.size)
    second = v["rgb1"] if args.rgb == "ignores" else v["rgb2"]
    rgb = jnp.asarray(np.concatenate([v["rgb1"], second]))   # [2N, H, W, 3]: views 1 then views 2
    true = np.concatenate([v["d1"], v["d1"] if args.rgb == "ignores" else v["d2"]])
    hit = true > 0  # for the generator: every pixel (its own depth stands in for the truth)
    n = args.pairs
    cfg = rgbdgan.variant_config("pggan", "cpu")  # the PGGAN generator's λ_geo, d_min and λ_d
    kw = dict(intrinsics=jnp.asarray(k), c2w1=jnp.asarray(v["c2w1"]), c2w2=jnp.asarray(v["c2w2"]),
              occlusion_aware=True, occlusion_tolerance=args.tolerance)

    if args.param == "pixels":
        params = jnp.full(true.shape, rgbdgan.DEPTH_BIAS, jnp.float32)
        to_h = lambda prm: prm  # noqa: E731
    else:
        params = init_net(jax.random.key(args.seed))
        to_h = lambda prm: depth_net(rgb, prm)  # noqa: E731

    def depth_of(prm):
        return 1.0 / (jax.nn.softplus(to_h(prm)) + rgbdgan.DEPTH_EPS)

    def l3d(d):
        one = lambda a, b, c, e, f, g: warp.rgbd_consistency_loss(  # noqa: E731
            a, b, c, e, kw["intrinsics"], f, g, occlusion_aware=True, occlusion_tolerance=args.tolerance,
            depth_weight=cfg.geo_weight, normalize="all")
        return jnp.mean(jax.vmap(one)(rgb[:n], d[:n], rgb[n:], d[n:], kw["c2w1"], kw["c2w2"]))

    def loss_fn(prm):
        d = depth_of(prm)
        return l3d(d) + cfg.lambda_depth * warp.depth_floor_penalty(d, cfg.depth_min, reduce="mean")

    opt = optax.adam(args.lr, b1=0.0, b2=0.999)

    @jax.jit
    def step(prm, opt_state):
        loss, g = jax.value_and_grad(loss_fn)(prm)
        upd, opt_state = opt.update(g, opt_state, prm)
        return optax.apply_updates(prm, upd), opt_state, loss

    @jax.jit
    def measure(prm):
        d = depth_of(prm)
        return d, l3d(d)

    def record(i, prm):
        d, loss = measure(prm)
        d = np.asarray(d, np.float64)
        abs_rel = float(np.mean(np.abs(d[hit] - true[hit]) / true[hit]))
        spreads, corrs = [], []
        for j in range(len(true)):
            a, b = d[j][hit[j]], true[j][hit[j]]
            if a.size > 2 and b.std() > 0:
                spreads.append(a.std() / b.std())
                corrs.append(0.0 if a.std() == 0 else float(np.corrcoef(a, b)[0, 1]))
        return {"step": i, "l3d": float(loss), "abs_rel": abs_rel, "fg_median": float(np.median(d[hit])),
                "spread_ratio": float(np.mean(spreads)), "correlation": float(np.mean(corrs))}

    opt_state = opt.init(params)
    rows = [record(0, params)]
    for i in tqdm(range(1, args.steps + 1), desc=f"depth descent {out.name}", mininterval=5):
        params, opt_state, _ = step(params, opt_state)
        if i % args.every == 0 or i == args.steps:
            rows.append(record(i, params))
    own = None
    if args.rgb == "generator":  # the generator's own depth for its images, scored the same way
        own = float(l3d(jnp.asarray(true)))
    first, last = rows[0], rows[-1]
    best = min(rows, key=lambda r: r["abs_rel"])
    summary = {"pairs": n, "seed": args.seed, "size": args.size, "occlusion_tolerance": args.tolerance,
               "param": args.param, "rgb": args.rgb, "steps": args.steps, "lr": args.lr,
               "workdir": args.workdir, "generator_depth_l3d": own,
               "mean_abs_delta_azimuth_rad": float(daz.mean()), "true_fg_median": float(np.median(true[hit])),
               "rows": rows}
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out / "descent.json", json.dumps(summary, indent=1).encode())
    what = {"truth": "the truth", "ignores": "view 1 at both cameras",
            "generator": f"the generator of {args.workdir} (its own depth stands in for the truth, on every pixel)"}
    lines = [f"Depth by gradient descent on L_3D + depth floor, the RGB fixed: {n} car pairs at "
             f"{args.size}², RGB {what[args.rgb]}, "
             f"occlusion tolerance {args.tolerance:g}, depth from {args.param}, Adam {args.lr:g}, "
             f"{args.steps} steps. "
             + (f"Car pixels only; the true depth's median is {summary['true_fg_median']:.3f}." if args.rgb != "generator"
                else f"Every pixel; the generator's own depth's median is {summary['true_fg_median']:.3f}."),
             "", "| step | L_3D | AbsRel | median depth | spread / true spread | correlation with truth |",
             "|---|---|---|---|---|---|"]
    shown = rows if len(rows) <= 12 else rows[:: max(1, len(rows) // 10)]
    for r in shown + ([] if shown[-1] is last else [last]):
        lines.append(f"| {r['step']} | {r['l3d']:.4f} | {r['abs_rel']:.4f} | {r['fg_median']:.3f} | "
                     f"{r['spread_ratio']:.3f} | {r['correlation']:+.3f} |")
    lines += ["", f"AbsRel {first['abs_rel']:.4f} at the flat start, {last['abs_rel']:.4f} at the end "
                  f"(lowest {best['abs_rel']:.4f} at step {best['step']}); correlation {last['correlation']:+.3f}."]
    if own is not None:
        lines += ["", f"L_3D of the generator's own depth for these images: {own:.4f}; descended from the flat start: "
                      f"{last['l3d']:.4f} (flat: {first['l3d']:.4f})."]
    atomic_write_bytes(out / "descent.md", ("\n".join(lines) + "\n").encode())
    print("\n".join(lines))
    if args.plot:
        plot(out.parent)
    return 0


def plot(folder: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = sorted(folder.glob("*/descent.json"))
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    for path in runs:
        rec = json.loads(path.read_text())
        s = [r["step"] for r in rec["rows"]]
        for ax, key in zip(axes, ("l3d", "abs_rel", "correlation")):
            ax.plot(s, [r[key] for r in rec["rows"]], label=path.parent.name)
    for ax, title in zip(axes, ("L_3D", "depth AbsRel on the car", "correlation with the true depth")):
        ax.set_title(title)
        ax.set_xlabel("step")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(folder / "descent.png", dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
