"""Where the 3D loss of RGBD-GAN (Eq. 5, the official formula: `nvs_jax.render.warp.rgbd_consistency_loss`
with ``normalize="all"``, as `nvs_jax.rgbdgan` trains) is lowest, on ground-truth renders of the category
cars: does it prefer the true geometry to a generator that ignores the camera?

    PYOPENGL_PLATFORM=egl python experiments/rgbdgan/loss_landscape.py [--pairs 64] [--out DIR]

Pairs of cameras come from the training's own sampler (`rgbdgan_camera.sample_camera_pair`, the cars' prior:
azimuth full circle, elevation ±17.5°, the second camera within 0.5 rad in azimuth), one procedural car
per pair (`scenes.car_scene`), rendered at ``--size``² (32² default) as `generate("category")` renders
them. RGB is in the GAN's [−1, 1]; the depth of the background (where the render hits nothing) is set
to the ``--background`` values, or put on a sphere around the orbit's centre (`nvs_jax.rgbdgan_probe.sphere_depth`: the same
depth map from every camera, so a background there is consistent between views). Each configuration is
scored with the PGGAN settings (λ_geo = 1, occlusion-aware masking on, as after the warm-up; the
official strict occlusion test unless ``--tolerance`` is given), mean over the pairs, with the RGB and
depth parts separately and the share of pixels the loss counts:

* ``truth``: view 1 and view 2 rendered at their cameras, with their true depth;
* ``truth, flat depth c``: the true views with a constant depth c in both;
* ``ignores the camera, flat depth c``: view 1's image at both cameras (a generator that ignores the
  camera), with a constant depth c;
* ``ignores the camera, view 1's depth``: the same image at both cameras with view 1's true depth;
* ``ignores the camera, sphere depth``: the same image at both cameras, its depth a sphere's.

Writes ``landscape.json`` (every value) and ``landscape.md`` into ``--out`` (default
``out/rgbdgan_loss_landscape``; a work folder, out of git: its conclusions are in the README).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
FOV = 40.0
FLAT = (0.6, 0.8, 0.9, 1.0, 1.1, 1.25, 1.5, 2.0, 3.0)
SPHERES = (1.25, 1.5, 2.0, 3.0)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pairs", type=int, default=64, help="camera pairs, one car each")
    p.add_argument("--seed", type=int, default=0, help="cameras and cars")
    p.add_argument("--size", type=int, default=32, help="image side (the cpu preset's 32; the paper's 128)")
    p.add_argument("--tolerance", type=float, default=0.0,
                   help="occlusion tolerance: a pixel counts when its projected depth <= the warped depth × (1 + "
                        "tolerance); 0 is the official strict test")
    p.add_argument("--background", default="1.0,1.25,1.5,2.0,3.0", help="comma-separated depths for background pixels")
    p.add_argument("--out", default="out/rgbdgan_loss_landscape")
    args = p.parse_args(argv)
    if args.size < 8:
        raise SystemExit(f"--size must be >= 8, got {args.size}")
    if not args.tolerance >= 0:
        raise SystemExit(f"--tolerance must be >= 0, got {args.tolerance}")
    if args.pairs < 1:
        raise SystemExit(f"--pairs must be >= 1, got {args.pairs}")
    try:
        backgrounds = [float(x) for x in args.background.split(",") if x]
    except ValueError:
        raise SystemExit(f"--background must be comma-separated numbers, got {args.background!r}")
    if not backgrounds or min(backgrounds) <= 0:
        raise SystemExit(f"--background depths must be positive, got {args.background!r}")

    import jax
    import jax.numpy as jnp

    from nvs_jax import rgbdgan, rgbdgan_probe as probe
    from nvs_jax.data.car_pairs import render_car_pairs
    from nvs_jax.io import atomic_write_bytes
    from nvs_jax.render import warp

    k, v, daz = render_car_pairs(args.pairs, args.seed, args.size, fov=FOV)
    hit1, hit2 = v["d1"] > 0, v["d2"] > 0

    @jax.jit
    def parts(rgb1, d1, rgb2, d2):
        kw = dict(intrinsics=jnp.asarray(k), c2w1=jnp.asarray(v["c2w1"]), c2w2=jnp.asarray(v["c2w2"]),
                  occlusion_aware=True, occlusion_tolerance=args.tolerance)
        def l3d(depth_weight):  # RGBD-GAN's L_3D: the shared op over all pixels, mean over the pairs
            one = lambda a, b, c, d, e, f: warp.rgbd_consistency_loss(  # noqa: E731
                a, b, c, d, kw["intrinsics"], e, f, occlusion_aware=True, occlusion_tolerance=args.tolerance,
                depth_weight=depth_weight, normalize="all")
            return jnp.mean(jax.vmap(one)(rgb1, d1, rgb2, d2, kw["c2w1"], kw["c2w2"]))

        both, rgb = l3d(1.0), l3d(0.0)
        counts = jax.vmap(lambda a, b, c, d, e, f: warp.rgbd_consistency_terms(
            a, b, c, d, kw["intrinsics"], e, f, occlusion_aware=True,
            occlusion_tolerance=args.tolerance).count)(rgb1, d1, rgb2, d2, kw["c2w1"], kw["c2w2"])
        return both, rgb, both - rgb, jnp.mean(counts) / (d1.shape[1] * d1.shape[2])

    def score(rgb1, d1, rgb2, d2):
        return dict(zip(("loss", "rgb", "depth", "valid"), (float(x) for x in parts(rgb1, d1, rgb2, d2))))

    rows = []
    for bg in backgrounds:
        d1 = np.where(hit1, v["d1"], bg).astype(np.float32)
        d2 = np.where(hit2, v["d2"], bg).astype(np.float32)
        rows.append({"case": "truth", "background": bg, **score(v["rgb1"], d1, v["rgb2"], d2)})
        rows.append({"case": "ignores the camera, view 1's depth", "background": bg,
                     **score(v["rgb1"], d1, v["rgb1"], d1)})
    for radius in SPHERES:
        sph = np.broadcast_to(probe.sphere_depth(k, args.size, radius), v["d1"].shape)
        d1 = np.where(hit1, v["d1"], sph).astype(np.float32)
        d2 = np.where(hit2, v["d2"], sph).astype(np.float32)
        rows.append({"case": "truth", "sphere": radius, **score(v["rgb1"], d1, v["rgb2"], d2)})
        rows.append({"case": "ignores the camera, sphere depth", "sphere": radius,
                     **score(v["rgb1"], np.ascontiguousarray(sph), v["rgb1"], np.ascontiguousarray(sph))})
    for c in FLAT:
        flat = np.full_like(v["d1"], c)
        rows.append({"case": "truth, flat depth", "flat": c, **score(v["rgb1"], flat, v["rgb2"], flat)})
        rows.append({"case": "ignores the camera, flat depth", "flat": c, **score(v["rgb1"], flat, v["rgb1"], flat)})

    fg = float(np.median(np.concatenate([v["d1"][hit1], v["d2"][hit2]])))
    record = {"pairs": args.pairs, "seed": args.seed, "occlusion_tolerance": args.tolerance, "size": args.size,
              "fov": FOV, "mean_abs_delta_azimuth_rad": float(daz.mean()), "foreground_depth_median": fg,
              "object_share": float(hit1.mean()), "rows": rows}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out / "landscape.json", json.dumps(record, indent=1).encode())
    best_truth = min(r["loss"] for r in rows if r["case"] == "truth")
    lines = [f"L_3D (PGGAN weights: λ_geo 1, occlusion-aware, tolerance {args.tolerance:g}) on {args.pairs} "
             f"ground-truth car pairs at {args.size}², cameras "
             f"from the training sampler (mean |Δ azimuth| {daz.mean():.2f} rad); the car covers "
             f"{100 * hit1.mean():.0f} % of the pixels at a median depth of {fg:.2f}. Lower is what training prefers.",
             "", "| case | depth | L_3D | RGB part | depth part | valid share |", "|---|---|---|---|---|---|"]
    for r in rows:
        if "background" in r:
            where = f"true, background at {r['background']:g}"
        elif "sphere" in r:
            where = (f"true, background on the sphere of radius {r['sphere']:g}" if r["case"] == "truth"
                     else f"the sphere of radius {r['sphere']:g} everywhere")
        else:
            where = f"{r['flat']:g} everywhere"
        mark = " **(below the truth)**" if r["case"] != "truth" and r["loss"] < best_truth else ""
        lines.append(f"| {r['case']}{mark} | {where} | {r['loss']:.4f} | {r['rgb']:.4f} | {r['depth']:.4f} "
                     f"| {r['valid']:.3f} |")
    atomic_write_bytes(out / "landscape.md", ("\n".join(lines) + "\n").encode())
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
