"""DeepVoxels' lift, frustum projection and occlusion compositing, as pure ``jnp`` functions.

The pieces of DeepVoxels' differentiable image formation (and of the voxel generators built on it:
SynSin's voxel baselines, RGBD-GAN's DeepVoxels-based generators, HoloGAN-style rigid resampling):

* `VoxelGrid` — the static description of an axis-aligned cubic grid in world coordinates.
* `lift` — 2D features of one view -> a feature volume (every voxel centre projected and sampled).
* `sample_frustum` — a feature volume -> D depth planes of the camera's frustum, sampled trilinearly;
  optionally with each ray clipped to the grid's box (`ray_grid_bounds`) and with empty voxels
  skipped through an occupancy mask (`occupied_samples`).
* `composite_depth` — per-plane logits -> visibility weights -> a feature image and a depth map
  (modes ``softmax``, ``sum`` and ``opacity``).
* `transform_volume` — rigid resampling of a volume (rotate / translate its content).
* `trilinear_sample` and `bilinear_sample` — the samplers underneath, zero padding outside the array
  (from `nvs_jax.render.sampling`, shared with `warp`).

Axis order of every volume in nvs_jax: ``volume[i, j, k, c]`` is channel c of the voxel whose centre is
``center - side/2 + (i + 1/2, j + 1/2, k + 1/2) * side / R`` along world (x, y, z); channels last.
"Index coordinates" are continuous coordinates in that order in which voxel (i, j, k) has its centre
at (i, j, k), so the grid's box spans [-1/2, R - 1/2] along each axis.

Sampling: every bilinear and trilinear tap outside the array counts as zero (``grid_sample`` with zero
padding, ``scipy.ndimage.map_coordinates(order=1, mode="grid-constant")``), so a volume's values fade
to zero across half a voxel beyond its box and anything farther out reads exactly zero. The gradient
with respect to a sampling coordinate is the slope towards floor + 1, so it is non-zero at integer
positions.

All functions are unbatched (one view, one volume): ``jax.vmap`` them over a batch. A `VoxelGrid`
carries no arrays, so it is static under ``jit`` and ``vmap`` (a hashable pytree with no leaves).
Camera conventions (OpenCV frame, c2w poses, integer pixel centres, z-depth) are `nvs_jax.camera`'s.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from nvs_jax import camera
from nvs_jax.checks import check_last as _check_last
from nvs_jax.checks import float_dtype as _float_dtype
from nvs_jax.checks import positive_int as _check_positive_int
from nvs_jax.render.sampling import bilinear_sample, trilinear_sample

__all__ = [
    "VoxelGrid",
    "COMPOSITE_MODES",
    "bilinear_sample",
    "trilinear_sample",
    "lift",
    "ray_grid_bounds",
    "occupied_samples",
    "sample_frustum",
    "composite_depth",
    "transform_volume",
]

COMPOSITE_MODES = ("softmax", "sum", "opacity")


# --------------------------------------------------------------------------------------------------
# The grid


@dataclasses.dataclass(frozen=True)
class VoxelGrid:
    """An axis-aligned cube in world coordinates, split into R³ voxels of size ``side / R``.

    Attributes:
      center: (x, y, z) of the cube's centre in world units; stored as a tuple of floats.
      side: edge length of the cube in world units (> 0).
      resolution: R, voxels along each axis (>= 1).

    Frozen and hashable: pass it as a static argument to ``jit`` (it is also registered as a pytree
    with no leaves, so passing it as an ordinary argument works too). Values are checked on creation
    and a bad one raises ``ValueError`` naming the field.
    """

    center: tuple[float, float, float]
    side: float
    resolution: int

    def __post_init__(self):
        try:
            center = np.asarray(self.center, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise ValueError(f"center must be three numbers, got {self.center!r}") from None
        if center.shape != (3,) or not np.all(np.isfinite(center)):
            raise ValueError(f"center must be three finite numbers, got {self.center!r}")
        try:
            side = float(self.side)
        except (TypeError, ValueError):
            raise ValueError(f"side must be a positive number, got {self.side!r}") from None
        if not np.isfinite(side) or side <= 0.0:
            raise ValueError(f"side must be a positive finite number, got {self.side!r}")
        res = self.resolution
        if isinstance(res, (bool, np.bool_)) or not isinstance(res, (int, np.integer)) or res < 1:
            raise ValueError(f"resolution must be a positive int, got {res!r}")
        object.__setattr__(self, "center", tuple(float(c) for c in center))
        object.__setattr__(self, "side", side)
        object.__setattr__(self, "resolution", int(res))

    @property
    def voxel_size(self) -> float:
        return self.side / self.resolution

    @property
    def lower(self) -> tuple[float, float, float]:
        """World coordinates of the cube's minimum corner."""
        return tuple(c - 0.5 * self.side for c in self.center)

    @property
    def upper(self) -> tuple[float, float, float]:
        """World coordinates of the cube's maximum corner."""
        return tuple(c + 0.5 * self.side for c in self.center)

    def centers(self, dtype=jnp.float32):
        """[R, R, R, 3] world coordinates of the voxel centres, in the volume axis order."""
        r = self.resolution
        steps = (jnp.arange(r, dtype=dtype) + 0.5) * self.voxel_size
        axes = [steps + lo for lo in self.lower]
        x, y, z = jnp.meshgrid(*axes, indexing="ij")
        return jnp.stack([x, y, z], axis=-1)

    def world_to_index(self, points):
        """World points [..., 3] -> continuous index coordinates [..., 3] (voxel (i, j, k) at (i, j, k))."""
        points = jnp.asarray(points)
        _check_last(points, 3, "points")
        lower = jnp.asarray(self.lower, dtype=points.dtype)
        return (points - _lead(lower, points.ndim)) / self.voxel_size - 0.5

    def index_to_world(self, index):
        """Inverse of `world_to_index`: index coordinates [..., 3] -> world points [..., 3]."""
        index = jnp.asarray(index)
        _check_last(index, 3, "index")
        lower = jnp.asarray(self.lower, dtype=index.dtype)
        return (index + 0.5) * self.voxel_size + _lead(lower, index.ndim)


jax.tree_util.register_static(VoxelGrid)


# --------------------------------------------------------------------------------------------------
# Validation


def _lead(x, ndim: int):
    """Reshape a [k] vector to [1, ..., 1, k] with ``ndim`` axes (rank promotion is explicit here)."""
    return jnp.reshape(x, (1,) * (ndim - 1) + x.shape[-1:])


def _check_grid(grid) -> None:
    if not isinstance(grid, VoxelGrid):
        raise ValueError(f"grid must be a VoxelGrid, got {type(grid).__name__}")


def _check_volume(volume, grid: VoxelGrid, name: str = "volume") -> None:
    shape = np.shape(volume)
    r = grid.resolution
    if len(shape) != 4 or shape[:3] != (r, r, r):
        raise ValueError(f"{name} must have shape [R, R, R, C] with R = {r} (the grid's resolution), got {shape}")


def _geometry_dtype(dtype):
    """Coordinates are computed in at least float32 even for bfloat16 / float16 values."""
    return jnp.float64 if dtype == jnp.float64 else jnp.float32


def _check_near_far(near, far) -> None:
    if isinstance(near, jax.core.Tracer) or isinstance(far, jax.core.Tracer):
        return
    n, f = float(near), float(far)
    if not (np.isfinite(n) and np.isfinite(f) and 0.0 < n < f):
        raise ValueError(f"near and far must satisfy 0 < near < far (finite), got near={near}, far={far}")


# --------------------------------------------------------------------------------------------------
# Lift: image features -> volume


def lift(features, intrinsics, c2w, grid: VoxelGrid, *, near: float = 1e-2):
    """DeepVoxels' lifting: sample a 2D feature map at the projection of every voxel centre.

    Every voxel centre is moved into the camera frame (``inv(c2w)``), projected with ``intrinsics``
    and the feature map is sampled bilinearly there. There is no depth test: all voxels along a ray
    receive the same feature (DeepVoxels integrates many views to resolve depth). A voxel is hit when
    its centre lies in front of the camera (z > near) and projects inside the image,
    0 <= u <= W - 1 and 0 <= v <= H - 1; voxels not hit get zeros and no gradient.

    Args:
      features: [H, W, C] feature map of one view; ``intrinsics`` are in its pixels.
      intrinsics: [3, 3].
      c2w: [4, 4] camera-to-world pose (OpenCV camera axes).
      grid: the `VoxelGrid` (static).
      near: smallest camera z that counts as in front.

    Returns:
      volume: [R, R, R, C] in the volume axis order (see the module docstring).
      hit: [R, R, R] bool.

    Unbatched: ``jax.vmap`` over views.
    """
    features = jnp.asarray(features)
    if features.ndim != 3:
        raise ValueError(f"features must have shape [H, W, C], got {features.shape}")
    dtype = _float_dtype(features, "features")
    camera.check_intrinsics(intrinsics)
    camera.check_pose(c2w, "c2w")
    _check_grid(grid)
    h, w, c = features.shape
    r = grid.resolution
    geom = _geometry_dtype(dtype)
    centers = grid.centers(geom).reshape(-1, 3)
    w2c = camera.invert_pose(jnp.asarray(c2w, dtype=geom))
    points = camera.transform_points(w2c, centers)  # [R³, 3] camera frame
    front = points[:, 2] > near
    # Voxels behind the camera are projected from a harmless stand-in point, so that neither the
    # value nor the gradient of the masked-out branch can become inf or NaN.
    unit_z = jnp.zeros_like(points).at[:, 2].set(1.0)
    safe_points = jnp.where(front[:, None], points, unit_z)
    uv, _ = camera.project(safe_points, jnp.asarray(intrinsics, dtype=geom))
    u, v = uv[:, 0], uv[:, 1]
    hit = front & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    uv = jnp.where(hit[:, None], uv, jnp.zeros_like(uv))
    sampled = bilinear_sample(features, uv)
    volume = jnp.where(hit[:, None], sampled, jnp.zeros_like(sampled))
    return volume.reshape(r, r, r, c), hit.reshape(r, r, r)


# --------------------------------------------------------------------------------------------------
# Frustum sampling: volume -> depth planes


def _rays(grid: VoxelGrid, intrinsics, c2w, image_size, dtype):
    """Rays of every pixel centre in index coordinates: the point at camera depth z is a + z b.

    Returns a [3] (the camera centre) and b [H, W, 3] (index units per unit of z-depth).
    """
    h, w = image_size
    k = jnp.asarray(intrinsics, dtype=dtype)
    pose = jnp.asarray(c2w, dtype=dtype)
    pixels = camera.pixel_grid((h, w), dtype=dtype)
    dirs = camera.unproject(pixels, jnp.ones((h, w), dtype=dtype), k)  # camera frame, z = 1
    dirs = jnp.einsum("ij,hwj->hwi", pose[:3, :3], dirs)
    a = grid.world_to_index(pose[:3, 3])
    b = dirs / grid.voxel_size
    return a, b


def _clip_rays(a, b, resolution: int, near, far):
    """Per-ray [z_near, z_far] of the segment of [near, far] inside the grid's support.

    The support of a zero-padded trilinear volume is the open box (-1, R) in index coordinates (the
    grid's box grown by half a voxel), so clipping to it drops only samples that read exactly zero.
    Slab method; an axis along which the ray does not move either never or always lies in the slab.
    The bounds carry no gradient: they choose where to sample, like fixed depth planes do.
    """
    a = jax.lax.stop_gradient(a)
    b = jax.lax.stop_gradient(b)
    a = jnp.broadcast_to(_lead(a, b.ndim), b.shape)
    lo, hi = -1.0, float(resolution)
    still = jnp.abs(b) < 1e-12
    b_safe = jnp.where(still, jnp.ones_like(b), b)
    t_lo = (lo - a) / b_safe
    t_hi = (hi - a) / b_safe
    inside = (a > lo) & (a < hi)
    inf = jnp.full_like(b, jnp.inf)
    t_min = jnp.where(still, jnp.where(inside, -inf, inf), jnp.minimum(t_lo, t_hi))
    t_max = jnp.where(still, jnp.where(inside, inf, -inf), jnp.maximum(t_lo, t_hi))
    z_near = jnp.maximum(jnp.max(t_min, axis=-1), near)
    z_far = jnp.minimum(jnp.min(t_max, axis=-1), far)
    hit = z_near < z_far
    z_near = jnp.where(hit, z_near, jnp.full_like(z_near, near))
    z_far = jnp.where(hit, z_far, jnp.full_like(z_far, far))
    return z_near, z_far, hit


def ray_grid_bounds(grid: VoxelGrid, intrinsics, c2w, *, image_size: Sequence[int], near, far):
    """Clip each pixel's ray [near, far] (camera z) to where the grid can be non-zero.

    The region is the grid's box grown by half a voxel: a zero-padded trilinear sample is exactly
    zero beyond it, so a frustum sample placed outside it is spent on a zero.

    Returns:
      z_near, z_far: [H, W] camera-z bounds; [near, far] for rays that miss.
      hit: [H, W] bool, whether the ray's [near, far] segment meets that region.

    Unbatched; no gradient flows through the bounds.
    """
    _check_grid(grid)
    camera.check_intrinsics(intrinsics)
    camera.check_pose(c2w, "c2w")
    image_size = camera.check_image_size(image_size)
    _check_near_far(near, far)
    dtype = jnp.result_type(float)
    a, b = _rays(grid, intrinsics, c2w, image_size, dtype)
    return _clip_rays(a, b, grid.resolution, near, far)


def _frustum_coords(grid, intrinsics, c2w, image_size, num_depth, near, far, clip_to_grid, dtype):
    """Index coordinates [D, H, W, 3] of the frustum samples and their depths [D] or [D, H, W]."""
    a, b = _rays(grid, intrinsics, c2w, image_size, dtype)
    if clip_to_grid:
        z_near, z_far, _ = _clip_rays(a, b, grid.resolution, near, far)
        t = jnp.linspace(0.0, 1.0, num_depth, dtype=dtype)[:, None, None]
        depths = z_near[None] + t * (z_far - z_near)[None]  # [D, H, W]
        coords = _lead(a, 4) + depths[..., None] * b[None]
    else:
        depths = jnp.linspace(near, far, num_depth, dtype=dtype)  # [D]
        coords = _lead(a, 4) + depths[:, None, None, None] * b[None]
    return coords, depths


def _check_occupancy(occupancy, grid: VoxelGrid):
    shape = np.shape(occupancy)
    r = grid.resolution
    if shape != (r, r, r):
        raise ValueError(f"occupancy must have shape [R, R, R] with R = {r}, got {shape}")
    occupancy = jnp.asarray(occupancy)
    if occupancy.dtype != jnp.bool_:
        raise ValueError(f"occupancy must be a bool array, got dtype {occupancy.dtype}")
    return occupancy


def _sample_touches(occupancy, coords):
    """[...] bool: whether any of the 8 trilinear taps of each coordinate [..., 3] is occupied."""
    r = occupancy.shape[0]
    padded = jnp.pad(occupancy, 1)  # [R + 2]³, voxel i at i + 1
    # cell[c] = any occupied voxel among padded[c : c + 2]³: the 8 taps of a coordinate whose floor
    # is c - 1. One more False layer on each side takes every floor outside [-1, R - 1].
    cell = jnp.zeros((r + 1,) * 3, dtype=bool)
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                cell = cell | padded[dx:dx + r + 1, dy:dy + r + 1, dz:dz + r + 1]
    cell = jnp.pad(cell, 1)  # [R + 3]³, floor f at f + 2
    idx = (jnp.clip(jnp.floor(coords), -2, r) + 2).astype(jnp.int32)
    return cell[idx[..., 0], idx[..., 1], idx[..., 2]]


def occupied_samples(occupancy, grid: VoxelGrid, intrinsics, c2w, *, image_size: Sequence[int],
                     num_depth: int, near, far, clip_to_grid: bool = False):
    """[D, H, W] bool: the frustum samples of `sample_frustum` that read an occupied voxel.

    ``occupancy`` is [R, R, R] bool on ``grid``; the other arguments are `sample_frustum`'s. A sample
    counts when any of its 8 trilinear taps is occupied. Unbatched. Count them
    (``int(occupied_samples(...).sum())``) to choose ``max_samples`` for `sample_frustum`.
    """
    _check_grid(grid)
    occupancy = _check_occupancy(occupancy, grid)
    camera.check_intrinsics(intrinsics)
    camera.check_pose(c2w, "c2w")
    image_size = camera.check_image_size(image_size)
    num_depth = _check_positive_int(num_depth, "num_depth")
    _check_near_far(near, far)
    coords, _ = _frustum_coords(grid, intrinsics, c2w, image_size, num_depth, near, far, clip_to_grid,
                                jnp.result_type(float))
    return _sample_touches(occupancy, coords)


def sample_frustum(volume, grid: VoxelGrid, intrinsics, c2w, *, image_size: Sequence[int], num_depth: int,
                   near, far, clip_to_grid: bool = False, occupancy=None, max_samples: int | None = None):
    """DeepVoxels' projection layer: resample a volume onto D depth planes of a camera's frustum.

    Planes sit at camera depths ``depths = linspace(near, far, D)``; every pixel centre is unprojected
    to every plane, moved to the world with ``c2w`` and the volume is sampled trilinearly there (taps
    outside the volume count as zero). DeepVoxels places D = 2R planes at z = near + k · voxel size.

    Skipping what the scene does not need (both exact against the exhaustive result where stated):

    * ``clip_to_grid=True``: each ray's [near, far] is first clipped to the grid's support
      (`ray_grid_bounds`) and its D samples are spread over that segment instead, so none is spent
      outside the grid; ``depths`` then differ per ray. Samples the exhaustive frustum places outside
      the support are exactly zero, so nothing is lost there, and a ray whose [near, far] lies inside
      the support gets exactly the exhaustive samples. Rays that miss keep [near, far] and read zeros.
    * ``occupancy`` [R, R, R] bool: samples none of whose 8 taps is occupied are not read and are zero
      (exact when the volume is zero on unoccupied voxels). Alone this only masks; with
      ``max_samples`` = S the occupied samples are first gathered into a static buffer of S, so the
      trilinear reads and their gradient scale with S instead of D·H·W. If more than S samples are
      occupied, the ones beyond the first S in (plane, row, column) order — the farthest planes —
      read zero; `occupied_samples` counts them.

    Args:
      volume: [R, R, R, C] in the volume axis order.
      grid: the `VoxelGrid` (static).
      intrinsics: [3, 3] for an image of ``image_size``.
      c2w: [4, 4] camera-to-world pose.
      image_size: (H, W), static.
      num_depth: D, static.
      near, far: camera-z range, 0 < near < far.

    Returns:
      frustum: [D, H, W, C].
      depths: [D] plane depths, or [D, H, W] per-ray depths with ``clip_to_grid``.

    Unbatched: ``jax.vmap`` over volumes and/or cameras.
    """
    _check_grid(grid)
    volume = jnp.asarray(volume)
    _check_volume(volume, grid)
    dtype = _float_dtype(volume, "volume")
    camera.check_intrinsics(intrinsics)
    camera.check_pose(c2w, "c2w")
    h, w = camera.check_image_size(image_size)
    num_depth = _check_positive_int(num_depth, "num_depth")
    _check_near_far(near, far)
    if max_samples is not None:
        if occupancy is None:
            raise ValueError("max_samples needs an occupancy mask (occupancy=None was given)")
        max_samples = _check_positive_int(max_samples, "max_samples")
    coords, depths = _frustum_coords(grid, intrinsics, c2w, (h, w), num_depth, near, far, clip_to_grid,
                                     _geometry_dtype(dtype))
    if occupancy is None:
        return trilinear_sample(volume, coords), depths
    occupancy = _check_occupancy(occupancy, grid)
    touches = _sample_touches(occupancy, coords)  # [D, H, W]
    c = volume.shape[-1]
    if max_samples is None:
        frustum = trilinear_sample(volume, coords)
        return jnp.where(touches[..., None], frustum, jnp.zeros_like(frustum)), depths
    total = num_depth * h * w
    (index,) = jnp.nonzero(touches.reshape(-1), size=max_samples, fill_value=total)
    picked = coords.reshape(-1, 3).at[index].get(mode="fill", fill_value=0.0)
    values = trilinear_sample(volume, picked)  # [S, C]
    frustum = jnp.zeros((total, c), dtype=dtype).at[index].set(values, mode="drop")
    return frustum.reshape(num_depth, h, w, c), depths


# --------------------------------------------------------------------------------------------------
# Occlusion: depth planes -> image


def _weights(logits, mode: str):
    if mode == "softmax":
        # DeepVoxels' occlusion module: softmax over depth (jax.nn.softmax subtracts the max, so huge
        # logits neither overflow nor produce NaN).
        return jax.nn.softmax(logits, axis=0)
    if mode == "sum":
        # HoloGAN-like: every plane counts, no visibility reasoning.
        return jnp.ones_like(logits)
    # RGBD-GAN appendix B: sigmoid opacities accumulated front to back; once the running sum reaches
    # 1 the remaining planes are cut: w_d = min(σ_d, max(0, 1 - Σ_{e<d} σ_e)), so Σ_d w_d <= 1.
    sigma = jax.nn.sigmoid(logits)
    before = jnp.concatenate([jnp.zeros_like(sigma[:1]), jnp.cumsum(sigma, axis=0)[:-1]], axis=0)
    return jnp.minimum(sigma, jnp.maximum(1.0 - before, 0.0))


def composite_depth(frustum, logits, depths, *, mode: str):
    """Collapse D depth planes into a feature image and a depth map with visibility weights w_d.

    ``features = Σ_d w_d F_d`` and ``depth = Σ_d w_d z_d / Σ_d w_d`` (0 where Σ_d w_d is zero, or
    below sqrt of the dtype's smallest normal, where the ratio would lose its gradient to overflow).
    The modes choose w from ``logits``:

    * ``softmax`` — DeepVoxels: w = softmax of the logits over D.
    * ``sum`` — HoloGAN-like: w_d = 1 (``features`` is the plain sum; the logits are ignored).
    * ``opacity`` — RGBD-GAN appendix B (Fig. 8): σ_d = sigmoid(logit_d) is an opacity accumulated
      front to back, w_d = min(σ_d, max(0, 1 - Σ_{e<d} σ_e)), so Σ_d w_d <= 1.

    DeepVoxels' code averages over depth rather than summing: a constant factor a model may apply.
    Depth is a convex combination of the ``depths``, so it lies within [near, far].

    Args:
      frustum: [D, H, W, C] (any spatial axes [D, ..., C] work).
      logits: [D, H, W]; plane 0 is the nearest.
      depths: [D] plane depths, or [D, H, W] per-ray depths (from ``clip_to_grid``).
      mode: one of ``COMPOSITE_MODES``.

    Returns:
      features: [H, W, C].
      depth: [H, W].

    Unbatched: ``jax.vmap`` over a batch.
    """
    if mode not in COMPOSITE_MODES:
        raise ValueError(f"mode must be one of {COMPOSITE_MODES}, got {mode!r}")
    frustum = jnp.asarray(frustum)
    if frustum.ndim < 2:
        raise ValueError(f"frustum must have shape [D, H, W, C], got {frustum.shape}")
    dtype = _float_dtype(frustum, "frustum")
    logits = jnp.asarray(logits)
    if logits.shape != frustum.shape[:-1]:
        raise ValueError(f"logits must have shape {frustum.shape[:-1]} to match frustum {frustum.shape}, "
                         f"got {logits.shape}")
    _float_dtype(logits, "logits")
    depths = jnp.asarray(depths)
    n = frustum.shape[0]
    if depths.shape == (n,):
        depths = jnp.broadcast_to(depths.reshape((n,) + (1,) * (logits.ndim - 1)), logits.shape)
    elif depths.shape != logits.shape:
        raise ValueError(f"depths must have shape [{n}] or {logits.shape}, got {depths.shape}")
    logits = logits.astype(dtype)
    depths = depths.astype(dtype)
    w = _weights(logits, mode)
    features = jnp.sum(w[..., None] * frustum, axis=0)
    total = jnp.sum(w, axis=0)
    ok = total > float(np.sqrt(jnp.finfo(dtype).tiny))
    depth = jnp.sum(w * depths, axis=0) / jnp.where(ok, total, jnp.ones_like(total))
    return features, jnp.where(ok, depth, jnp.zeros_like(depth))


# --------------------------------------------------------------------------------------------------
# Rigid resampling


def transform_volume(volume, grid: VoxelGrid, new_from_old, *, out_grid: VoxelGrid | None = None):
    """Move a volume's content rigidly: ``out(p) = volume(old_from_new · p)``, sampled trilinearly.

    ``new_from_old`` [4, 4] maps world points of the old content to where they end up; the result is
    sampled at the voxel centres of ``out_grid`` (default: ``grid``) with zero padding, so content
    moved out of the box is lost and space moved in is zero. HoloGAN-style generators rotate their
    latent volume this way; for a rotation R about the grid's centre c pass
    ``[[R, c - R c], [0, 1]]``.

    Args:
      volume: [R, R, R, C] on ``grid``.
      grid, out_grid: `VoxelGrid`s (static).
      new_from_old: [4, 4] rigid transform.

    Returns:
      [R', R', R', C] on ``out_grid``.

    Unbatched: ``jax.vmap`` over volumes and/or transforms.
    """
    _check_grid(grid)
    out_grid = grid if out_grid is None else out_grid
    if not isinstance(out_grid, VoxelGrid):
        raise ValueError(f"out_grid must be a VoxelGrid or None, got {type(out_grid).__name__}")
    volume = jnp.asarray(volume)
    _check_volume(volume, grid)
    dtype = _float_dtype(volume, "volume")
    camera.check_pose(new_from_old, "new_from_old")
    geom = _geometry_dtype(dtype)
    old_from_new = camera.invert_pose(jnp.asarray(new_from_old, dtype=geom))
    r = out_grid.resolution
    points = camera.transform_points(old_from_new, out_grid.centers(geom).reshape(-1, 3))
    values = trilinear_sample(volume, grid.world_to_index(points))
    return values.reshape(r, r, r, volume.shape[-1])
