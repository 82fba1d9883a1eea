"""Turntable GIFs of a trained RGBD-GAN run: a few generated objects swept once round in azimuth, each
frame the image beside its depth, so a reader sees at once whether the object turns and whether its
depth turns with it.

    PYOPENGL_PLATFORM=egl .venv/bin/python experiments/rgbdgan/turntable.py out/rgbdgan_runs/rgbdgan_deepvoxels/seed0 \
        --out experiments/rgbdgan/results/turntable_deepvoxels_seed0.gif

The EMA generator (``spec.predict``) at ``--frames`` azimuths over 360° and a fixed elevation, latent
seeds 10,000 + i (the first of the objects the measures score, `rgbdgan_measures`). Depth in one
colour scale per object over all its frames (viridis, near dark), so a change between frames is a change
of the depth, not of the scale.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


def depth_colours(depth: np.ndarray) -> np.ndarray:
    """[F, H, W] depth of one object over its frames -> [F, H, W, 3] viridis colours in [0, 1] on one
    scale (the 2nd to 98th percentile of all its frames; flat depth maps to the middle colour)."""
    import matplotlib

    lo, hi = np.percentile(depth, [2, 98])
    t = np.full(depth.shape, 0.5) if hi - lo < 1e-9 else np.clip((depth - lo) / (hi - lo), 0.0, 1.0)
    return matplotlib.colormaps["viridis"](t)[..., :3]


def frames_of(rgb: np.ndarray, depth: np.ndarray, scale: int = 4) -> np.ndarray:
    """rgb [O, F, H, W, 3] in [0, 1], depth [O, F, H, W] -> uint8 frames [F, O·H·scale, 2·W·scale, 3]:
    one row per object, image then depth, each pixel repeated ``scale`` times."""
    rows = [np.concatenate([rgb[o], depth_colours(depth[o])], axis=2) for o in range(rgb.shape[0])]
    video = np.concatenate(rows, axis=1)
    video = np.repeat(np.repeat(video, scale, axis=1), scale, axis=2)
    return (np.clip(video, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("workdir")
    p.add_argument("--out", required=True, help="OUT.gif")
    p.add_argument("--objects", type=int, default=4)
    p.add_argument("--frames", type=int, default=24)
    p.add_argument("--elevation", type=float, default=0.2, help="radians")
    p.add_argument("--fps", type=float, default=8.0)
    p.add_argument("--checkpoint", default="latest", help="a kept step, or latest")
    args = p.parse_args(argv)
    out = Path(args.out)
    if out.suffix.lower() != ".gif":
        raise SystemExit(f"--out must end in .gif, got {out.name!r}")
    for name in ("objects", "frames"):
        if getattr(args, name) < 1:
            raise SystemExit(f"--{name} must be >= 1, got {getattr(args, name)}")
    if not args.fps > 0:
        raise SystemExit(f"--fps must be > 0, got {args.fps}")

    import imageio.v3 as iio
    import jax
    import jax.numpy as jnp

    from nvs_jax import camera, train
    from nvs_jax.records_io import write_bytes_atomically

    wd = Path(args.workdir)
    spec, tc, cfg, _ = train.load_run(wd)
    if not spec.name.startswith("rgbdgan_"):
        raise SystemExit(f"{wd}: a run of {spec.name}, not of an RGBD-GAN variant")
    which = "latest" if args.checkpoint == "latest" else int(args.checkpoint)
    state = train.restore_state(spec, tc, cfg, wd, None, train.make_mesh(1), which)
    predict = jax.jit(lambda st, inp: spec.predict(cfg, st, inp))
    az = np.linspace(-np.pi, np.pi, args.frames, endpoint=False).astype(np.float32)
    rgb, depth = [], []
    for i in range(args.objects):
        c2w = camera.spherical_pose_jax(jnp.asarray(az), jnp.full(az.shape, args.elevation, jnp.float32),
                                        cfg.camera_radius)
        pred = predict(state, {"tgt_c2w": c2w, "seed": jnp.full(az.shape, 10_000 + i, jnp.int32)})
        rgb.append(np.asarray(pred["image"], np.float64))
        depth.append(np.asarray(pred["depth"], np.float64))
    video = frames_of(np.stack(rgb), np.stack(depth))
    out.parent.mkdir(parents=True, exist_ok=True)
    write_bytes_atomically(out, iio.imwrite("<bytes>", video, extension=".gif", duration=1000.0 / args.fps, loop=0))
    print(f"{out}: {args.objects} objects × {args.frames} frames, step {int(state.step)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
