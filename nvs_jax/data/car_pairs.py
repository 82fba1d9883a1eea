"""Ground-truth RGBD pairs of procedural cars at camera pairs from RGBD-GAN's prior, for studying the 3D
loss where the answer is known (`nvs_jax.rgbdgan_probe`, `experiments/rgbdgan/loss_landscape.py`,
`depth_descent.py`).

``fraction`` renders the second view at that fraction of the drawn camera change (0: both views at the
first camera, what a generator that ignores the camera draws; 1: the truth) while the returned cameras
stay the commanded ones, so a loss scored on them tells whether it prefers images that follow the camera.
"""

from __future__ import annotations

import numpy as np

__all__ = ["render_car_pairs"]


def render_car_pairs(n: int, seed: int, size: int, *, fov: float = 40.0, fraction: float = 1.0):
    """``n`` cars (car i from rng 50,000 + 1,000·seed + i), each rendered at a camera pair of
    `nvs_jax.rgbdgan_camera.sample_camera_pair` (key ``seed``) at distance 1 looking at the origin, the second view
    at ``fraction`` of the pair's change. Returns (intrinsics [3, 3], ``{"rgb1", "d1", "rgb2", "d2", "c2w1",
    "c2w2"}`` with RGB in [−1, 1] ``[n, size, size, 3]``, depth ``[n, size, size]`` (0 = background) and the
    commanded poses ``[n, 4, 4]``, |Δ azimuth| [n] of the commanded pair in radians)."""
    import jax

    from nvs_jax import camera, rgbdgan_camera
    from nvs_jax.data import scenes
    from nvs_jax.data.render import Renderer

    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    if size < 4:
        raise ValueError(f"size must be >= 4, got {size}")
    if not 0.0 <= fraction <= 1.0:
        raise ValueError(f"fraction must be in [0, 1], got {fraction}")
    cams = rgbdgan_camera.sample_camera_pair(jax.random.key(seed), n)
    az1, el1, az2, el2 = (np.asarray(x, np.float64) for x in (cams.azimuth1, cams.elevation1,
                                                               cams.azimuth2, cams.elevation2))
    daz = np.angle(np.exp(1j * (az2 - az1)))  # the change as drawn, wrapped into (-π, π]
    k = camera.intrinsics_from_fov(fov, (size, size)).astype(np.float32)
    out = {"rgb1": [], "d1": [], "rgb2": [], "d2": [], "c2w1": [], "c2w2": []}
    with Renderer((size, size)) as r:
        for i in range(n):
            spec = scenes.car_scene(np.random.default_rng(50_000 + seed * 1000 + i))
            shown = ((az1[i], el1[i]), (az1[i] + fraction * daz[i], el1[i] + fraction * (el2[i] - el1[i])))
            for tag, (a, e), (ca, ce) in zip("12", shown, ((az1[i], el1[i]), (az2[i], el2[i]))):
                rgb, d = r.render(spec, camera.spherical_pose(a, e, 1.0), k, znear=0.05, zfar=100.0)
                out["rgb" + tag].append(rgb * 2.0 - 1.0)
                out["d" + tag].append(d)
                out["c2w" + tag].append(camera.spherical_pose(ca, ce, 1.0))
    return k, {name: np.stack(v).astype(np.float32) for name, v in out.items()}, np.abs(az2 - az1)
