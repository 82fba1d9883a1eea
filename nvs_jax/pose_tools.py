"""Recovering the camera change between two RGBD views from the views themselves.

A camera-conditioned generator obeys its camera when two of its views of one object, rendered at
azimuths a and a + Δ, are related by exactly the rigid motion Δ: warping one into the other with its
own depth (`nvs_jax.render.warp`, RGBD-GAN Eq. 1-4) then explains the second view. `recover_azimuth`
inverts that: it finds the rotation Δ about the world's vertical axis that best explains view 2 from
view 1, by a coarse grid search followed by Levenberg-Marquardt (optimistix) on the occlusion-aware
warp residual (Gordon et al. 2019's masking, as RGBD-GAN's 3D loss uses it). Comparing the recovered
Δ with the commanded one measures how well the camera is obeyed, without any pose label. Tested on
ground-truth renders, where the answer is known.

`refine_rotation` is the per-view counterpart for a model that renders a camera (DeepVoxels from its
grid): it turns one camera about its centre until the model's render explains the observed image, by
Levenberg-Marquardt on the photometric residual; `rotation_error_deg` measures what it recovered.

Unbatched: one pair of views (or one view) per call (vmap or loop).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from nvs_jax import camera
from nvs_jax.render import warp

__all__ = ["rotate_about_z", "warp_residual", "PoseFit", "recover_azimuth", "rotation_matrix", "turn_camera",
           "rotation_error_deg", "RotationFit", "refine_rotation", "euler_rotation", "rotation_noise", "view_subset", "view_subset_indices",
           "refine_training_poses"]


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


# --------------------------------------------------------------------------------------------------
# One camera's rotation from a model's render


def rotation_matrix(v):
    """[3, 3] rotation of the rotation vector ``v`` [3] (axis · angle, radians; Rodrigues), smooth at 0."""
    v = jnp.asarray(v)
    theta2 = jnp.sum(v * v)
    small = theta2 < 1e-12
    t2 = jnp.where(small, 1.0, theta2)
    theta = jnp.sqrt(t2)
    # sin(θ)/θ and (1 - cos θ)/θ², by their Taylor series near 0 (finite gradients at v = 0)
    a = jnp.where(small, 1.0 - theta2 / 6.0, jnp.sin(theta) / theta)
    b = jnp.where(small, 0.5 - theta2 / 24.0, (1.0 - jnp.cos(theta)) / t2)
    x, y, z = v[0], v[1], v[2]
    zero = jnp.zeros_like(x)
    k = jnp.stack([jnp.stack([zero, -z, y]), jnp.stack([z, zero, -x]), jnp.stack([-y, x, zero])])
    return jnp.eye(3, dtype=v.dtype) + a * k + b * (k @ k)


def turn_camera(c2w, v):
    """``c2w`` [4, 4] turned about its own centre by the rotation vector ``v`` [3] given in camera axes:
    c2w[:3, :3] ← c2w[:3, :3] · R(v); the position is unchanged."""
    r = rotation_matrix(v).astype(c2w.dtype)
    return c2w.at[:3, :3].set(c2w[:3, :3] @ r)


def rotation_error_deg(c2w_a, c2w_b) -> np.ndarray:
    """Angle in degrees of the relative rotation between the cameras ``c2w_a`` and ``c2w_b`` ([..., 4, 4])."""
    ra = np.asarray(c2w_a, np.float64)[..., :3, :3]
    rb = np.asarray(c2w_b, np.float64)[..., :3, :3]
    rel = np.swapaxes(ra, -1, -2) @ rb
    cos = (np.trace(rel, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.rad2deg(np.arccos(np.clip(cos, -1.0, 1.0)))


class RotationFit(NamedTuple):
    """What `refine_rotation` found: the refined ``c2w`` [4, 4], the rotation vector ``v`` [3] applied,
    the mean squared residual before and after (``cost_start``, ``cost``), and LM's ``steps``."""

    c2w: np.ndarray
    v: np.ndarray
    cost_start: float
    cost: float
    steps: int


def _render_residual(y, args):
    render, params, image, c2w, border, axes = args
    v = jnp.zeros(3, y.dtype).at[jnp.asarray(axes)].set(y)
    pred = render(params, turn_camera(c2w, v))
    h, w = image.shape[:2]
    return (pred - image)[border:h - border, border:w - border].reshape(-1)


_LM_ROT = optx.LevenbergMarquardt(rtol=1e-5, atol=1e-6)


def refine_rotation(render, params, image, c2w, *, border: int = 0, max_steps: int = 20,
                    axes=(0, 1, 2)) -> RotationFit:
    """Refine the rotation of camera ``c2w`` [4, 4] so that ``render(params, c2w) -> [H, W, C]`` explains
    ``image`` [H, W, C]: Levenberg-Marquardt (optimistix) over a rotation vector in camera axes, starting
    at zero, on the per-pixel residual with ``border`` pixels left out at each edge. The camera's position
    is not changed (DeepVoxels' pose-noise ablation perturbs rotations only). ``axes``: the components of
    the rotation vector that are free (0 = about the camera's x axis, 1 = y, 2 = the optical axis, i.e.
    roll); ``(0, 1)`` refines the viewing direction and keeps the roll. ``render`` must be a pure jax
    function, differentiable in the pose; ``params`` any pytree it needs. The better of the start and the
    end is returned (LM may stop in a worse place when the residual is far from quadratic)."""
    image = jnp.asarray(image, jnp.float32)
    c2w = jnp.asarray(c2w, jnp.float32)
    if image.ndim != 3:
        raise ValueError(f"image must be [H, W, C], got shape {image.shape}")
    if c2w.shape != (4, 4):
        raise ValueError(f"c2w must be [4, 4], got shape {c2w.shape}")
    if border < 0 or 2 * border >= min(image.shape[:2]):
        raise ValueError(f"border must be in [0, {min(image.shape[:2]) // 2}), got {border}")
    axes = tuple(int(a) for a in axes)
    if not axes or len(set(axes)) != len(axes) or not set(axes) <= {0, 1, 2}:
        raise ValueError(f"axes must be distinct entries of (0, 1, 2), got {axes}")
    args = (render, params, image, c2w, border, axes)
    y0 = jnp.zeros(len(axes), jnp.float32)
    start = float(jnp.mean(jnp.square(_render_residual(y0, args))))
    sol = optx.least_squares(_render_residual, _LM_ROT, y0, args=args, max_steps=max_steps, throw=False)
    y = sol.value
    cost = float(jnp.mean(jnp.square(_render_residual(y, args))))
    if not np.isfinite(cost) or cost > start:
        y, cost = y0, start
    v = jnp.zeros(3, jnp.float32).at[jnp.asarray(axes)].set(y)
    return RotationFit(np.asarray(turn_camera(c2w, v)), np.asarray(v), start, cost, int(sol.stats["num_steps"]))


# --- DeepVoxels' pose-noise and view ablations: the training data a row sees, and its refinement


def euler_rotation(angles) -> np.ndarray:
    """[N, 3, 3] rotations R_z(a) R_y(b) R_x(c) of ``angles`` [N, 3] = (a, b, c) in radians."""
    a, b, c = np.moveaxis(np.asarray(angles, np.float64), -1, 0)
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    one, zero = np.ones_like(a), np.zeros_like(a)
    rz = np.stack([ca, -sa, zero, sa, ca, zero, zero, zero, one], -1).reshape(-1, 3, 3)
    ry = np.stack([cb, zero, sb, zero, one, zero, -sb, zero, cb], -1).reshape(-1, 3, 3)
    rx = np.stack([one, zero, zero, zero, cc, -sc, zero, sc, cc], -1).reshape(-1, 3, 3)
    return rz @ ry @ rx


def rotation_noise(ds, degrees: float, seed: int = 0):
    """``ds`` with each camera rotated about its own centre by Euler angles uniform in ±``degrees``
    (c2w[:3, :3] ← c2w[:3, :3] · R_noise; positions unchanged): DeepVoxels' pose-noise ablation. The
    draw depends on ``seed`` and the number of views only, so every training seed sees the same poses."""
    import dataclasses

    if degrees <= 0:
        return ds
    rng = np.random.default_rng([seed, 7])
    noise = euler_rotation(np.deg2rad(rng.uniform(-degrees, degrees, (len(ds.c2w), 3))))
    c2w = np.asarray(ds.c2w, np.float64).copy()
    c2w[:, :3, :3] = c2w[:, :3, :3] @ noise
    return dataclasses.replace(ds, c2w=c2w.astype(np.float32), meta={**ds.meta, "rotation_noise_deg": degrees})


def view_subset_indices(views: int, fraction: float) -> np.ndarray:
    """The indices `view_subset` keeps of ``views`` training views: round(fraction · views) of them, evenly
    spaced in view order (all of them for a fraction >= 1)."""
    if fraction >= 1.0:
        return np.arange(views)
    return np.unique(np.round(np.linspace(0, views - 1, max(1, int(round(fraction * views))))).astype(np.int64))


def view_subset(ds, fraction: float):
    """round(fraction · V) of the V training views of ``ds``, evenly spaced in the data's (random) view
    order: DeepVoxels' number-of-views ablation."""
    import dataclasses

    if fraction >= 1.0:
        return ds
    idx = view_subset_indices(len(ds.images), fraction)
    return dataclasses.replace(ds, images=ds.images[idx], depths=None if ds.depths is None else ds.depths[idx],
                               intrinsics=ds.intrinsics[idx], c2w=ds.c2w[idx], scene=ds.scene[idx],
                               meta={**ds.meta, "views_kept": [int(i) for i in idx]})


def refine_training_poses(render, params, ds, path, truth_c2w, *, axes=(0, 1, 2), border: int = 0):
    """Each training view's rotation refined against a model's own render of it (`refine_rotation`:
    ``render(params, c2w [4, 4]) -> [H, W, C]``), saved to ``path`` (``.npz``, atomic) and read back when
    it exists, so that a resumed run refines once. Returns (``ds`` with the refined poses, the rotation
    errors in degrees against ``truth_c2w`` [V, 4, 4] before and after)."""
    import dataclasses
    import io
    from pathlib import Path

    from nvs_jax.io import atomic_write_bytes

    path = Path(path)
    if path.is_file():
        c2w = np.load(path)["c2w"]
    else:
        c2w = np.stack([refine_rotation(render, params, ds.images[i], ds.c2w[i], border=border, axes=axes).c2w
                        for i in range(len(ds.images))]).astype(np.float32)
        buf = io.BytesIO()
        np.savez(buf, c2w=c2w)
        atomic_write_bytes(path, buf.getvalue())
    before = rotation_error_deg(ds.c2w, truth_c2w)
    after = rotation_error_deg(c2w, truth_c2w)
    return dataclasses.replace(ds, c2w=c2w, meta={**ds.meta, "poses_refined": True}), before, after
