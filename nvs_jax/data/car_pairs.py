"""Ground-truth RGB-D pairs of procedural cars at RGBD-GAN's camera pairs: the probe of its 3D loss.

`render_car_pairs` draws ``n`` camera pairs from the training's own sampler (`camera.sample_camera_pair`,
the cars' prior) and renders one car per pair (`scenes.car_scene`) from both cameras, as
`generate("category")` renders its images. ``fraction`` renders the second view at that fraction of
the commanded camera change (0: both views at the first camera, a generator that ignores the camera;
1: the truth) while the returned cameras stay the commanded ones, so a loss scored on them tells
whether it prefers images that follow the camera.
"""

from __future__ import annotations

import numpy as np

__all__ = ["render_car_pairs"]


def render_car_pairs(n: int, *, seed: int = 0, size: int = 32, fraction: float = 1.0, fov_deg: float = 40.0):
    """``n`` pairs -> (intrinsics [3, 3], dict of rgb1, rgb2 [n, size, size, 3] in [0, 1], d1, d2 [n, size,
    size] z-depth (0 = background), c2w1, c2w2 [n, 4, 4] the commanded OpenCV cameras, all float32)."""
    import jax

    from nvs_jax import camera
    from nvs_jax.data import scenes
    from nvs_jax.data.render import Renderer

    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    if size < 4:
        raise ValueError(f"size must be >= 4, got {size}")
    if not 0.0 <= fraction <= 1.0:
        raise ValueError(f"fraction must be in [0, 1], got {fraction}")
    cams = camera.sample_camera_pair(jax.random.key(seed), n)
    az1, el1, az2, el2 = (np.asarray(x, np.float64) for x in (cams.azimuth1, cams.elevation1,
                                                               cams.azimuth2, cams.elevation2))
    # the change as the sampler drew it (wrapped into (-pi, pi]), so that fraction f moves f of it
    daz = np.angle(np.exp(1j * (az2 - az1)))
    k = camera.intrinsics_from_fov(fov_deg, (size, size)).astype(np.float32)
    out = {name: [] for name in ("rgb1", "d1", "rgb2", "d2", "c2w1", "c2w2")}
    with Renderer((size, size)) as r:
        for i in range(n):
            spec = scenes.car_scene(np.random.default_rng(50_000 + seed * 1000 + i))
            shown = ((az1[i], el1[i]), (az1[i] + fraction * daz[i], el1[i] + fraction * (el2[i] - el1[i])))
            commanded = ((az1[i], el1[i]), (az2[i], el2[i]))
            for tag, (a, e), (ca, ce) in zip("12", shown, commanded):
                rgb, d = r.render(spec, camera.spherical_pose(a, e, 1.0), k, znear=0.05, zfar=100.0)
                out["rgb" + tag].append(rgb)
                out["d" + tag].append(d)
                out["c2w" + tag].append(camera.spherical_pose(ca, ce, 1.0))
    return k, {name: np.stack(v).astype(np.float32) for name, v in out.items()}
