"""Ground-truth RGBD pairs of procedural cars at camera pairs from RGBD-GAN's prior, for studying the 3D
loss where the answer is known (`experiments/rgbdgan/loss_landscape.py`, `depth_descent.py`)."""

from __future__ import annotations

import numpy as np

__all__ = ["render_car_pairs"]


def render_car_pairs(n: int, seed: int, size: int, *, fov: float = 40.0):
    """``n`` cars (car i from rng 50,000 + 1,000·seed + i), each rendered at a camera pair of
    `nvs_jax.camera.sample_camera_pair` (key ``seed``) at distance 1 looking at the origin. Returns
    (intrinsics [3, 3], ``{"rgb1", "d1", "rgb2", "d2", "c2w1", "c2w2"}`` with RGB in [−1, 1] ``[n, size,
    size, 3]``, depth ``[n, size, size]`` and poses ``[n, 4, 4]``, |Δ azimuth| [n] in radians)."""
    import jax

    from nvs_jax import camera
    from nvs_jax.data import scenes
    from nvs_jax.data.render import Renderer

    cams = camera.sample_camera_pair(jax.random.key(seed), n)
    az1, el1, az2, el2 = (np.asarray(x, np.float64) for x in (cams.azimuth1, cams.elevation1,
                                                               cams.azimuth2, cams.elevation2))
    k = camera.intrinsics_from_fov(fov, (size, size)).astype(np.float32)
    out = {"rgb1": [], "d1": [], "rgb2": [], "d2": [], "c2w1": [], "c2w2": []}
    with Renderer((size, size)) as r:
        for i in range(n):
            spec = scenes.car_scene(np.random.default_rng(50_000 + seed * 1000 + i))
            for tag, a, e in (("1", az1[i], el1[i]), ("2", az2[i], el2[i])):
                c2w = camera.spherical_pose(a, e, 1.0)
                rgb, d = r.render(spec, c2w, k, znear=0.05, zfar=100.0)
                out["rgb" + tag].append(rgb * 2.0 - 1.0)
                out["d" + tag].append(d)
                out["c2w" + tag].append(c2w)
    return k, {name: np.stack(v).astype(np.float32) for name, v in out.items()}, np.abs(az2 - az1)
