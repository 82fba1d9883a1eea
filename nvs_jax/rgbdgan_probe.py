"""The cheap probe of RGBD-GAN's 3D loss: which RGB-D pairs does the loss prefer, on ground-truth cars?

A generator can lower Eq. 5 by changing its depth or its images. With ground-truth images, the true
depth should score lowest; and with the flat depth a generator starts from, the loss should not prefer
images that ignore the camera. `probe_scores` scores both questions for the official L_3D
(`rgbdgan.batch_3d_loss`) and, where asked, the camera-contrast term (`rgbdgan.camera_contrast`) on
pairs from `nvs_jax.data.car_pairs.render_car_pairs`. Depth configurations (the images are the true ones):

* ``truth``: the true depth, the background on a sphere about the orbit centre (`sphere_depth`, the
  same map from every camera, so the background is consistent between views);
* ``flat``: the initial depth of the generators (1 / (1 + 1e-4)) everywhere;
* ``background_nearer``: the true depth of the car with the background at ``nearer`` times the
  car's nearest depth (what the trained 2D generators draw).
"""

from __future__ import annotations

import numpy as np

__all__ = ["sphere_depth", "probe_depths", "probe_scores", "camera_motion"]

FLAT_DEPTH = 1.0 / (1.0 + 1e-4)


def sphere_depth(k: np.ndarray, size: int, radius: float) -> np.ndarray:
    """z-depth [size, size] of a sphere of ``radius`` (> 1) around the orbit centre, seen from inside by a
    camera at distance 1 looking at the centre. Solves |s r - (0, 0, 1)|² = radius² for the ray
    r = K⁻¹ (u, v, 1) (pixel (i, j) centred at u = j, v = i, the project's convention)."""
    if not radius > 1.0:
        raise ValueError(f"radius must be > 1 (the camera is inside the sphere), got {radius}")
    u, v = np.meshgrid(np.arange(size, dtype=np.float64), np.arange(size, dtype=np.float64))
    r = np.linalg.inv(np.asarray(k, np.float64)) @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    n2 = np.sum(r * r, axis=0)
    s = (1.0 + np.sqrt(1.0 - n2 * (1.0 - radius ** 2))) / n2
    return s.reshape(size, size).astype(np.float32)


def probe_depths(k, pairs, *, sphere: float = 2.0, nearer: float = 0.8) -> dict:
    """The depth configurations of the module docstring: name -> (d1, d2) [n, H, W] float32."""
    d1, d2 = pairs["d1"], pairs["d2"]
    size = d1.shape[1]
    sph = sphere_depth(k, size, sphere)
    car_near = min(float(d1[d1 > 0].min()), float(d2[d2 > 0].min()))
    flat = np.full_like(d1, FLAT_DEPTH)
    return {
        "truth": (np.where(d1 > 0, d1, sph), np.where(d2 > 0, d2, sph)),
        "flat": (flat, flat),
        "background_nearer": (np.where(d1 > 0, d1, nearer * car_near), np.where(d2 > 0, d2, nearer * car_near)),
    }


def probe_scores(k, pairs, d1, d2, *, depth_weight: float = 1.0, contrast_ratio: float | None = None,
                 contrast_mean: str = "all", occlusion_aware: bool = True, occlusion_tolerance: float = 0.0) -> dict:
    """Mean over the pairs of the official L_3D (``"l3d"``, with the depth term × ``depth_weight``) and,
    when ``contrast_ratio`` is given, of the camera-contrast term (``"contrast"``), for the pairs' images
    (in the GAN's [-1, 1]) with depths ``d1``, ``d2`` at the pairs' commanded cameras."""
    import jax.numpy as jnp

    from nvs_jax import rgbdgan

    args = (jnp.asarray(pairs["rgb1"]), jnp.asarray(d1), jnp.asarray(pairs["rgb2"]),
            jnp.asarray(d2), jnp.asarray(k), jnp.asarray(pairs["c2w1"]), jnp.asarray(pairs["c2w2"]))
    kw = dict(occlusion_aware=occlusion_aware, occlusion_tolerance=occlusion_tolerance)
    out = {"l3d": float(rgbdgan.batch_3d_loss(*args, depth_weight=depth_weight, **kw))}
    if contrast_ratio is not None:
        out["contrast"] = float(rgbdgan.camera_contrast(*args, ratio=contrast_ratio, mean=contrast_mean, **kw))
    return out


def camera_motion(cfg, g_params, *, key, n: int = 64, delta: float = 0.5) -> dict:
    """How much a generator's image moves with its camera against how much it moves with its latent, over
    ``n`` objects at cameras drawn from the config's prior: ``"camera"`` = mean |G(z, a + δ, e) − G(z, a, e)|
    (RGB in the GAN's [-1, 1], azimuth changed by ``delta`` radians), ``"latent"`` = mean |G(z', a, e) −
    G(z, a, e)| (another object, same camera) and their ``"ratio"``. At initialisation this is how strongly
    the camera pathway reaches the image before any training (`RGBDGANConfig.camera_gain`); the official
    embedding moves a 2D generator's image about half as much with 0.5 rad of azimuth as with a new z."""
    import jax
    import jax.numpy as jnp

    from nvs_jax import rgbdgan

    if n < 2:
        raise ValueError(f"n must be >= 2 (the latent term compares two objects), got {n}")
    k_az, k_el = jax.random.split(key)
    lo, hi = cfg.elevation_range
    az = jax.random.uniform(k_az, (n,), minval=cfg.azimuth_range[0], maxval=cfg.azimuth_range[1])
    el = jax.random.uniform(k_el, (n,), minval=lo, maxval=hi)
    z, nk = rgbdgan._latents(cfg, jnp.arange(n, dtype=jnp.int32))
    z_other, nk_other = rgbdgan._latents(cfg, jnp.arange(n, 2 * n, dtype=jnp.int32))
    gen = jax.jit(lambda z_, nk_, a, e: rgbdgan.generate(cfg, g_params, z_, a, e, nk_)[0])
    base = gen(z, nk, az, el)
    moved = gen(z, nk, az + delta, el)
    other = gen(z_other, nk_other, az, el)
    cam, lat = float(jnp.mean(jnp.abs(moved - base))), float(jnp.mean(jnp.abs(other - base)))
    return {"camera": cam, "latent": lat, "ratio": cam / max(lat, 1e-12), "n": n, "delta": delta}
