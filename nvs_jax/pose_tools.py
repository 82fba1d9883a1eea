"""Recovering the camera change between two RGBD views from the views themselves.

A camera-conditioned generator obeys its camera when two of its views of one object, rendered at
azimuths a and a + Δ, are related by exactly the rigid motion Δ: warping one into the other with its
own depth (`nvs_jax.render.warp`, RGBD-GAN Eq. 1-4) then explains the second view. `recover_azimuth`
inverts that: it finds the rotation Δ about the world's vertical axis that best explains view 2 from
view 1, by a coarse grid search followed by Levenberg-Marquardt (optimistix) on the occlusion-aware
warp residual (Gordon et al. 2019's masking, as RGBD-GAN's 3D loss uses it). Comparing the recovered
Δ with the commanded one measures how well the camera is obeyed, without any pose label. Tested on
ground-truth renders, where the answer is known.

Unbatched: one pair of views per call (vmap or loop over pairs).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from nvs_jax import camera
from nvs_jax.render import warp

__all__ = ["rotate_about_z", "warp_residual", "PoseFit", "recover_azimuth"]


def rotate_about_z(c2w, delta):
    """``c2w`` [4, 4] moved around the world z axis (through the origin) by ``delta`` radians: the camera
    at azimuth a + delta with the same elevation, distance and look-at point (`camera.spherical_pose_jax`'s
    azimuth runs from +x towards +y, i.e. a positive rotation about +z)."""
    c, s = jnp.cos(delta), jnp.sin(delta)
    zero, one = jnp.zeros_like(c), jnp.ones_like(c)
    rz = jnp.stack([jnp.stack([c, -s, zero, zero]), jnp.stack([s, c, zero, zero]),
                    jnp.stack([zero, zero, one, zero]), jnp.stack([zero, zero, zero, one])])
    return rz.astype(c2w.dtype) @ c2w


def _direction(rgb_a, depth_a, rgb_b, depth_b, k, b_from_a, depth_weight, tol, invalid):
    both = jnp.concatenate([rgb_b, depth_b[..., None]], axis=-1)
    sampled, valid = warp.backward_warp(both, depth_a, k, b_from_a)
    proj = warp.project_depth(depth_a, k, b_from_a)
    keep = valid & jax.lax.stop_gradient(proj <= sampled[..., -1] * (1.0 + tol)) & (sampled[..., -1] > 0)
    fg = depth_a > 0
    res_rgb = jnp.where(keep[..., None], rgb_a - sampled[..., :-1], 0.0)
    res_depth = jnp.where(keep, depth_weight * (proj - sampled[..., -1]), 0.0)
    # A surface pixel that finds no partner in the other view costs a constant: otherwise a camera that
    # sends everything out of the image would explain the pair perfectly.
    res_lost = jnp.where(fg & ~keep, invalid, 0.0)
    return jnp.concatenate([res_rgb.reshape(-1), res_depth.reshape(-1), res_lost.reshape(-1)])


def warp_residual(delta, rgb1, depth1, rgb2, depth2, intrinsics, c2w1, *, depth_weight: float = 1.0,
                  occlusion_tolerance: float = 0.02, invalid: float = 0.5):
    """Per-pixel residuals [2 · H W (C + 2)] of explaining each view by the other under camera 2 =
    `rotate_about_z` (c2w1, delta): colour and ``depth_weight`` × depth differences on the pixels kept by
    the occlusion-aware warp (in both directions), and ``invalid`` for every surface pixel (depth > 0)
    that is not kept. rgb [H, W, C], depth [H, W] (0 = no surface), intrinsics [3, 3], c2w1 [4, 4]."""
    c2w2 = rotate_about_z(c2w1, delta)
    w2c1, w2c2 = camera.invert_pose(c2w1), camera.invert_pose(c2w2)
    k = jnp.asarray(intrinsics, rgb1.dtype)
    r12 = _direction(rgb1, depth1, rgb2, depth2, k, w2c2 @ c2w1, depth_weight, occlusion_tolerance, invalid)
    r21 = _direction(rgb2, depth2, rgb1, depth1, k, w2c1 @ c2w2, depth_weight, occlusion_tolerance, invalid)
    return jnp.concatenate([r12, r21])


class PoseFit(NamedTuple):
    """What `recover_azimuth` found: ``delta`` (radians), the ``coarse`` grid optimum, the final mean
    squared residual ``cost``, and LM's ``steps``."""

    delta: float
    coarse: float
    cost: float
    steps: int


def _residual(y, args):
    *views, weights = args
    return warp_residual(y[0], *views, depth_weight=weights[0], occlusion_tolerance=weights[1], invalid=weights[2])


@jax.jit
def _grid_costs(grid, args):
    return jax.vmap(lambda d: jnp.mean(jnp.square(_residual(d[None], args))))(grid)


# Module-level so that optimistix's compiled solve is reused by every call with the same shapes.
_LM = optx.LevenbergMarquardt(rtol=1e-6, atol=1e-6)


def recover_azimuth(rgb1, depth1, rgb2, depth2, intrinsics, c2w1, *, search=(-1.0, 1.0), num: int = 41,
                    depth_weight: float = 1.0, occlusion_tolerance: float = 0.02, invalid: float = 0.5,
                    max_steps: int = 50) -> PoseFit:
    """The azimuth change Δ (radians, about world +z) from view 1 at ``c2w1`` to view 2.

    A grid of ``num`` values over ``search`` picks the start (the residual is not convex in Δ: a
    symmetric object explains itself at several angles), then Levenberg-Marquardt refines it on
    `warp_residual` (optimistix, rtol = atol = 1e-6). Colours in any fixed range; depths z-depth with
    0 = no surface.
    """
    rgb1, rgb2 = jnp.asarray(rgb1, jnp.float32), jnp.asarray(rgb2, jnp.float32)
    depth1, depth2 = jnp.asarray(depth1, jnp.float32), jnp.asarray(depth2, jnp.float32)
    k, c2w1 = jnp.asarray(intrinsics, jnp.float32), jnp.asarray(c2w1, jnp.float32)
    weights = jnp.asarray([depth_weight, occlusion_tolerance, invalid], jnp.float32)
    args = (rgb1, depth1, rgb2, depth2, k, c2w1, weights)
    grid = jnp.linspace(search[0], search[1], num, dtype=jnp.float32)
    costs = _grid_costs(grid, args)
    start = grid[int(jnp.argmin(costs))]
    sol = optx.least_squares(_residual, _LM, start[None], args=args, max_steps=max_steps, throw=False)
    delta = float(sol.value[0])
    cost = float(jnp.mean(jnp.square(_residual(sol.value, args))))
    # LM may wander to a worse basin when the mask changes under it: keep the better of start and end.
    coarse_cost = float(jnp.min(costs))
    if not np.isfinite(cost) or cost > coarse_cost:
        delta, cost = float(start), coarse_cost
    return PoseFit(delta, float(start), cost, int(sol.stats["num_steps"]))
