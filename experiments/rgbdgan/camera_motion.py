"""How far the camera pathway reaches the image at initialisation (`nvs_jax.rgbdgan_probe.camera_motion`):
for each 2D generator at the cpu preset and each camera embedding (`RGBDGANConfig.camera_gain`, and for
StyleGAN `camera_levels`, the synthesis levels styled by the camera MLP), the mean image change for 0.5 rad
of azimuth over the mean change for a new z, on 64 objects, at three initialisations.

    .venv/bin/python experiments/rgbdgan/camera_motion.py [--out results/geometry]

Cost: about three minutes on one core. Writes camera_motion.json (every value) into --out.

The 3D loss can teach depth only once the images follow the camera (the probe of `probe.py`); this asks
the first half of that: does the camera move the image at all before training, and how much more does
each embedding move it.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
EMBEDDINGS = (  # (generator, camera_gain, camera_levels); the official embedding first for each
    ("stylegan", 1.0, 2), ("stylegan", 4.0, 2), ("stylegan", 16.0, 2), ("stylegan", 1.0, 3), ("stylegan", 1.0, 4),
    ("pggan", 1.0, 2), ("pggan", 2.0, 2), ("pggan", 4.0, 2), ("pggan", 16.0, 2),
)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--objects", type=int, default=64)
    p.add_argument("--inits", type=int, default=3)
    p.add_argument("--delta", type=float, default=0.5, help="azimuth change, radians")
    p.add_argument("--out", default=str(HERE / "results" / "geometry"))
    args = p.parse_args(argv)

    import jax
    import jax.numpy as jnp

    from nvs_jax import rgbdgan
    from nvs_jax.io import atomic_write_bytes
    from nvs_jax.rgbdgan_probe import camera_motion

    rows = []
    for gen, gain, levels in EMBEDDINGS:
        cfg = rgbdgan.variant_config(gen, "cpu", camera_gain=gain, camera_levels=levels)
        runs = []
        for s in range(args.inits):
            params, _ = rgbdgan.init(cfg, {"image": jnp.zeros((1, cfg.image_size, cfg.image_size, 3))},
                                     key=jax.random.key(s))
            g = {k: v for k, v in params.items() if k in ("gen", "map")}
            runs.append(camera_motion(cfg, g, key=jax.random.key(1000 + s), n=args.objects, delta=args.delta))
        ratio = [r["ratio"] for r in runs]
        rows.append({"generator": gen, "camera_gain": gain, "camera_levels": levels if gen == "stylegan" else None,
                     "ratio": ratio, "ratio_mean": float(np.mean(ratio)),
                     "camera": [r["camera"] for r in runs], "latent": [r["latent"] for r in runs]})
        print(f"{gen:8s} gain {gain:4g} levels {levels}: camera / latent {np.mean(ratio):.3f} "
              f"({', '.join(f'{x:.3f}' for x in ratio)})", flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    res = {"objects": args.objects, "inits": args.inits, "delta": args.delta, "preset": "cpu", "rows": rows,
           "measure": "mean |G(z, a + delta) - G(z, a)| / mean |G(z', a) - G(z, a)|, RGB in [-1, 1], at init"}
    atomic_write_bytes(out / "camera_motion.json", json.dumps(res, indent=1).encode())
    return 0


if __name__ == "__main__":
    sys.exit(main())
