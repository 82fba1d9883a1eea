"""Soft point splatting: SynSin's differentiable point-cloud renderer (SynSin Sec. 3.2, Eq. 1-2).

A point p_i seen by the camera lands at (u_i, v_i) and depth z_i. It covers every pixel centre
(j, i) within ``radius`` pixels and influences it by (SynSin's N(p_i, l_xy) and Eq. 1)

    rho = max(0, 1 - d / M),  d = sqrt((u - j)^2 + (v - i)^2) <= r,   M = falloff (default r).

Each pixel keeps its K nearest covering points by z, front to back, and composites them with
w = rho^gamma (Eq. 2 for the ``alpha`` compositor):

    alpha      F = sum_k w_k F_k prod_{l<k} (1 - w_l)
    wsum       F = sum_k w_k F_k
    norm_wsum  F = sum_k w_k F_k / max(sum_k w_k, 1e-4)

gamma = 0 is the hard z-buffer (only the nearest covering point, weight 1). Depth is composited with
the same weights and ``alpha`` = 1 - prod_k (1 - w_k) is the coverage.

How it runs, with static shapes under ``jit`` / ``vmap`` / ``grad``:

1. *Cull.* Points with a non-finite coordinate, z <= near, or a footprint that misses the image are
   dropped; they never enter a pixel's list and carry zero gradient.
2. *Fragments.* Every point is paired with the pixels of its ``floor(2 r) + 1`` square window (the
   most pixel centres a disk of radius r can contain per axis), so the work follows the radius.
3. *Select* (no gradient). Points are ranked by z once; a fragment's key is (pixel, z-rank) and
   each pixel keeps its K smallest keys. Three exact ways, chosen by `SplatOptions`' ``selection``:
   ``"scan"`` ranks fragments with a running per-pixel count over z-ordered chunks of points (no
   sort; the CPU default up to K = 32), ``"sort"`` sorts all fragment keys once (the default on
   accelerators), ``"peel"`` takes K rounds of a per-pixel scatter-min (cheapest for small K).
   K = 1 and gamma = 0 are one scatter-min.
4. *Composite* (differentiable). The kept [H*W, K] slot table is used to gather the points again,
   recompute u, v, d, rho through a ``jax.custom_vjp`` influence kernel, and composite with a
   running product (a scan of multiplications: exact gradients where 1 - w = 0).

``SplatOptions(selection="tiles")`` replaces 2-4 by a tiled pass in the manner of tile-based
rasterisers: (point, tile) pairs sorted once by (tile, z-rank), each tile's z-ordered candidate list
composited densely against the tile's pixels in fixed-size work items (an overflowing tile takes
several items, combined exactly, so no point is ever dropped), and the features gathered once per
candidate and tile rather than once per covered pixel. Work items run in blocks, and the blocks past
the last item a cloud fills are skipped by a `lax.cond`; a hand-written VJP keeps each tile's output,
its running transmittance and their adjoints in the loop carry, so nothing of size items x C is ever
stored. Its cost hardly depends on K, so it is the CPU default for K > 32.

This module holds the op, its checks, the influence kernel with its ``jax.custom_vjp`` and the
differentiable composite; the selections live in the private `nvs_jax.render._splat_select` (scan,
sort, peel) and `nvs_jax.render._splat_tiles` (the tiled pass, which is handed the kernel).

Optionally, ``transmittance_tol`` stops alpha compositing once the transmittance before a point
falls below the tolerance, and `choose_points_per_pixel` picks the smallest K whose image matches
the exhaustive K within a stated tolerance.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Iterable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from nvs_jax import camera
from nvs_jax.render._splat_select import select_peel, select_scan, select_sort, window_size
from nvs_jax.render._splat_tiles import composite_tiles

__all__ = [
    "SplatResult",
    "SplatOptions",
    "COMPOSITORS",
    "SYNSIN_CLAMP",
    "splat_points",
    "window_size",
    "choose_points_per_pixel",
]

COMPOSITORS = ("alpha", "wsum", "norm_wsum")
SYNSIN_CLAMP = 1e-3  # SynSin's released code clamps d^2 / r^2 from below by this value
_NORM_EPS = 1e-4
_SELECTIONS = ("auto", "scan", "sort", "peel", "tiles")
# "auto" peels for K up to this many rounds: each round is one scatter-min over all fragments,
# and on a CPU the ranking scan beats peeling from K = 4 on (see experiments/bench_splat).
_PEEL_MAX_K = 2
# From this K on, "auto" on CPU takes the tiled path: the slot table's H W K feature rows cost more
# than the tiles' dense per-tile products, whose cost hardly depends on K (experiments/bench_splat,
# 256^2, 65,536 points, r = 4, idle 2 cores, forward+backward: at K = 64 1.4x (C = 16) and 1.75x
# (C = 64) faster than the ranking scan, at K = 128 2.4x and 3.5x; at K = 32 a tie (0.8x, 1.1x);
# at K <= 16 1.5-2.6x slower).
_TILES_MIN_K = 33
# Below this many gathered floats (H W K C) the composite is one gather + einsum; above, a scan over
# the K slot columns that never holds the [HW, K, C] gather.
_GATHER_SCAN_MIN = 2 ** 14


class SplatResult(NamedTuple):
    """Output of `splat_points` (unbatched; a leading batch axis appears under ``jax.vmap``).

    features: [H, W, C] composited features, 0 where no point covers the pixel.
    depth:    [H, W] z composited with the same weights as the features, 0 where uncovered.
    alpha:    [H, W] coverage 1 - prod_k (1 - w_k), 0 where uncovered.
    """

    features: jax.Array
    depth: jax.Array
    alpha: jax.Array


@dataclasses.dataclass(frozen=True)
class SplatOptions:
    """How `splat_points` computes its result: these fields change the speed, never the result.

    selection: how the K nearest covering points of a pixel are found: ``"scan"`` (a running
      per-pixel count over z-ordered chunks of points), ``"sort"`` (one sort of all fragment keys),
      ``"peel"`` (K scatter-min rounds), ``"tiles"`` (selection and compositing tile by tile, no
      [H W, K] slot table; the fastest for large K on CPU; not with ``transmittance_tol``) or
      ``"auto"`` (peel for K <= 2; on CPU tiles for K > 32, else scan; sort elsewhere).
    tile_size, tile_capacity: ``"tiles"`` only: tiles of tile_size^2 pixels, processed in work
      items of tile_capacity candidate points (a tile with more gets several items: nothing is
      dropped).
    tile_block: ``"tiles"`` only: work items per block; blocks past the last item a cloud fills are
      skipped (forward and backward).

    Frozen and hashable: `splat_points` passes it to ``jit`` as a static argument. Bad values raise
    ``ValueError`` naming the field.
    """

    selection: str = "auto"
    tile_size: int = 4
    tile_capacity: int = 32
    tile_block: int = 512

    def __post_init__(self):
        if self.selection not in _SELECTIONS:
            raise ValueError(f"SplatOptions.selection must be one of {_SELECTIONS}, got {self.selection!r}")
        for name in ("tile_size", "tile_capacity", "tile_block"):
            x = getattr(self, name)
            if isinstance(x, bool) or not isinstance(x, (int, np.integer)) or x < 1:
                raise ValueError(f"SplatOptions.{name} must be a positive integer, got {x!r}")
            object.__setattr__(self, name, int(x))  # stored as a Python int (a NumPy one is accepted)


# --------------------------------------------------------------------------------------------------
# Influence kernel (SynSin's N(p_i, l_xy), Eq. 1) with its subderivative


def _clamped_distance(du, dv, radius: float, clamp: bool):
    d2 = du * du + dv * dv
    if clamp:
        d2 = jnp.maximum(d2, SYNSIN_CLAMP * radius * radius)
    return d2


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4))
def _influence(du, dv, radius: float, falloff: float, clamp: bool):
    """rho = max(0, 1 - d / M) for offsets (du, dv) = (u - j, v - i) of an occupied slot.

    Coverage (d <= r) is decided by the selection; here only the value and its subderivative.
    """
    d = jnp.sqrt(_clamped_distance(du, dv, radius, clamp))
    return jnp.maximum(1.0 - d / falloff, 0.0).astype(du.dtype)


def _influence_fwd(du, dv, radius, falloff, clamp):
    return _influence(du, dv, radius, falloff, clamp), (du, dv)


def _influence_bwd(radius, falloff, clamp, res, g):
    # d rho / d d = -1/M inside the footprint (d <= min(r, M)), 0 outside; d d / d(du, dv) =
    # (du, dv) / d with the subgradient 0 at d = 0, and 0 where SynSin's clamp is active.
    du, dv = res
    d2_raw = du * du + dv * dv
    d = jnp.sqrt(_clamped_distance(du, dv, radius, clamp))
    active = (d2_raw > 0) & (d <= min(radius, falloff))
    if clamp:
        active = active & (d2_raw > SYNSIN_CLAMP * radius * radius)
    safe_d = jnp.where(active, d, jnp.ones_like(d))
    scale = jnp.where(active, -g / (falloff * safe_d), jnp.zeros_like(g))
    return (scale * du).astype(du.dtype), (scale * dv).astype(dv.dtype)


_influence.defvjp(_influence_fwd, _influence_bwd)


# --------------------------------------------------------------------------------------------------
# Validation


def _check_inputs(points, features, intrinsics, image_size, radius, points_per_pixel, gamma, falloff,
                  compositor, near, transmittance_tol, options):
    p_shape, f_shape = np.shape(points), np.shape(features)
    if len(p_shape) != 2 or p_shape[1] != 3:
        raise ValueError(f"points must have shape [N, 3] (unbatched; vmap for a batch), got {p_shape}")
    if len(f_shape) != 2:
        raise ValueError(f"features must have shape [N, C] (unbatched; vmap for a batch), got {f_shape}")
    if f_shape[0] != p_shape[0]:
        raise ValueError(f"features must have one row per point: points {p_shape}, features {f_shape}")
    if np.shape(intrinsics) != (3, 3):
        raise ValueError(f"intrinsics must have shape [3, 3], got {np.shape(intrinsics)}")
    camera.check_intrinsics(intrinsics)
    for name, x in (("points", points), ("features", features)):
        if not jnp.issubdtype(jnp.result_type(x), jnp.floating):
            raise ValueError(f"{name} must be floating point, got {jnp.result_type(x)}")
    h, w = camera.check_image_size(image_size)
    radius = float(radius)
    if not (math.isfinite(radius) and radius > 0):
        raise ValueError(f"radius must be a positive number of pixels, got {radius}")
    falloff = radius if falloff is None else float(falloff)
    if not (math.isfinite(falloff) and falloff > 0):
        raise ValueError(f"falloff must be positive, got {falloff}")
    if isinstance(points_per_pixel, bool) or int(points_per_pixel) != points_per_pixel or points_per_pixel < 1:
        raise ValueError(f"points_per_pixel must be a positive integer, got {points_per_pixel!r}")
    gamma = float(gamma)
    if not (math.isfinite(gamma) and gamma >= 0):
        raise ValueError(f"gamma must be >= 0, got {gamma}")
    if compositor not in COMPOSITORS:
        raise ValueError(f"compositor must be one of {COMPOSITORS}, got {compositor!r}")
    near = float(near)
    if not (math.isfinite(near) and near >= 0):
        raise ValueError(f"near must be finite and >= 0, got {near}")
    if transmittance_tol is not None:
        transmittance_tol = float(transmittance_tol)
        if not (0.0 <= transmittance_tol < 1.0):
            raise ValueError(f"transmittance_tol must be in [0, 1), got {transmittance_tol}")
    if options is None:
        options = SplatOptions()
    if not isinstance(options, SplatOptions):
        raise ValueError(f"options must be a SplatOptions (or None for the defaults), got {type(options).__name__}")
    if options.selection == "tiles" and transmittance_tol is not None:
        raise ValueError("transmittance_tol needs the per-pixel slot table: use it with SplatOptions.selection "
                         "'scan', 'sort' or 'peel', not 'tiles'")
    return (h, w), radius, int(points_per_pixel), gamma, falloff, near, transmittance_tol, options


# --------------------------------------------------------------------------------------------------
# The op


def splat_points(points, features, intrinsics, *, image_size: Sequence[int], radius: float = 4.0,
                 points_per_pixel: int = 8, gamma: float = 1.0, falloff: float | None = None,
                 compositor: str = "alpha", near: float = 1e-2, synsin_clamp: bool = False,
                 transmittance_tol: float | None = None,
                 options: SplatOptions | None = SplatOptions()) -> SplatResult:
    """Render a camera-frame point cloud of features (SynSin Eq. 1-2). Unbatched: vmap for a batch.

    Args:
      points: [N, 3] camera-frame (OpenCV) coordinates; non-finite rows are dropped.
      features: [N, C] per-point features (any float dtype; the output has the same dtype).
      intrinsics: [3, 3] pixel intrinsics, integer pixel centres.
      image_size: (H, W), static.
      radius: footprint radius r in pixels; a point covers a pixel centre at d <= r.
      points_per_pixel: K, the number of nearest covering points kept per pixel.
      gamma: w = rho^gamma; 0 is the hard z-buffer (nearest covering point, weight 1).
      falloff: M in rho = max(0, 1 - d / M); default ``radius``.
      compositor: ``"alpha"`` (Eq. 2), ``"wsum"`` or ``"norm_wsum"``.
      near: points with z <= near are dropped.
      synsin_clamp: clamp d^2 / r^2 >= 1e-3 as SynSin's released code does (so rho <= 0.968 for
        M = r), with zero gradient where the clamp is active. Off by default: the paper's rho has
        no clamp.
      transmittance_tol: alpha compositing only: a point whose transmittance prod_{l<k} (1 - w_l)
        is below this value contributes nothing (and neither do the points behind it).
      options: a `SplatOptions`, how the K nearest are found and tiled (``None``: the defaults).
        They change the speed, never the result.

    Returns:
      SplatResult(features [H, W, C], depth [H, W], alpha [H, W]); uncovered pixels are all zero.
      Depth and alpha are float32 (float64 for float64 points).

    Gradients flow to ``features`` and to ``points`` through u, v and z; which points are kept and
    their order carry no gradient. Options are static under ``jit``; shapes are checked eagerly and
    bad ones raise ``ValueError`` naming the argument.
    """
    image_size, radius, k, gamma, falloff, near, tol, options = _check_inputs(
        points, features, intrinsics, image_size, radius, points_per_pixel, gamma, falloff, compositor,
        near, transmittance_tol, options)
    return _splat(points, features, intrinsics, image_size=image_size, radius=radius, points_per_pixel=k,
                  gamma=gamma, falloff=falloff, compositor=compositor, near=near,
                  synsin_clamp=bool(synsin_clamp), transmittance_tol=tol, options=options)


_STATIC = ("image_size", "radius", "points_per_pixel", "gamma", "falloff", "compositor", "near",
           "synsin_clamp", "transmittance_tol", "options")


@functools.partial(jax.jit, static_argnames=_STATIC)
def _splat(points, features, intrinsics, *, image_size, radius, points_per_pixel, gamma, falloff,
           compositor, near, synsin_clamp, transmittance_tol, options):
    h, w = image_size
    selection = options.selection
    n, c = features.shape
    geo_dtype = jnp.promote_types(points.dtype, jnp.float32)
    if n == 0:
        return SplatResult(jnp.zeros((h, w, c), features.dtype), jnp.zeros((h, w), geo_dtype),
                           jnp.zeros((h, w), geo_dtype))
    pts = points.astype(geo_dtype)
    kmat = jnp.asarray(intrinsics).astype(geo_dtype)
    hard = gamma == 0.0
    k = 1 if hard else min(points_per_pixel, n)

    # 1. Cull (no gradient: decides membership only).
    finite = jnp.all(jnp.isfinite(pts), axis=-1)
    behind = jnp.array([0.0, 0.0, -1.0], geo_dtype)
    pts_finite = jnp.where(finite[:, None], pts, behind[None, :])
    uv0, z0 = camera.project(jax.lax.stop_gradient(pts_finite), kmat)
    u0, v0 = uv0[:, 0], uv0[:, 1]
    ex = jnp.maximum(jnp.maximum(-u0, u0 - (w - 1)), 0.0)
    ey = jnp.maximum(jnp.maximum(-v0, v0 - (h - 1)), 0.0)
    meets = (ex <= radius) & (ey <= radius) & (ex * ex + ey * ey <= radius * radius)
    valid = finite & (z0 > near) & meets

    # Rank by z (ties by index); culled points go last.
    inf = jnp.array(jnp.inf, geo_dtype)
    order = jnp.argsort(jnp.where(valid, z0, inf), stable=True).astype(jnp.int32)  # [N] sorted -> orig

    u_s = jnp.where(valid[order], u0[order], 0.0)
    v_s = jnp.where(valid[order], v0[order], 0.0)
    valid_s = valid[order]

    if selection == "auto" and jax.default_backend() == "cpu" and k >= _TILES_MIN_K and transmittance_tol is None:
        selection = "tiles"
    # Points and features gathered by the composite; row n is an empty slot. Culled rows are replaced
    # (so they get zero gradient).
    dummy = jnp.array([[0.0, 0.0, 1.0]], geo_dtype)
    pts_pad = jnp.concatenate([jnp.where(valid[:, None], pts, dummy), dummy], axis=0)
    feat_pad = jnp.concatenate([features, jnp.zeros((1, c), features.dtype)], axis=0).astype(geo_dtype)

    if selection == "tiles":  # selection and compositing at once, with no slot table
        out_f, out_z, coverage = composite_tiles(
            u_s, v_s, valid_s, order, pts_pad, feat_pad, kmat, image_size=image_size, k=k, radius=radius,
            falloff=falloff, gamma=gamma, compositor=compositor, clamp=synsin_clamp, tile=options.tile_size,
            capacity=options.tile_capacity, block=options.tile_block, weights=_weights, norm_eps=_NORM_EPS)
        return SplatResult(out_f.astype(features.dtype), out_z, coverage)

    # 2. Fragments: sorted point s x window pixel.
    win = window_size(radius)
    j0 = jnp.ceil(u_s - radius).astype(jnp.int32)
    i0 = jnp.ceil(v_s - radius).astype(jnp.int32)
    offs = jnp.arange(win, dtype=jnp.int32)
    jj = j0[:, None, None] + offs[None, None, :]  # [N, 1, win]
    ii = i0[:, None, None] + offs[None, :, None]  # [N, win, 1]
    du = u_s[:, None, None] - jj.astype(geo_dtype)
    dv = v_s[:, None, None] - ii.astype(geo_dtype)
    covered = (du * du + dv * dv <= radius * radius) & valid_s[:, None, None]
    covered = covered & (jj >= 0) & (jj < w) & (ii >= 0) & (ii < h)
    hw = h * w
    pixel = jnp.where(covered, ii * w + jj, hw).reshape(-1)  # [F], hw = no pixel
    rank_s = jnp.broadcast_to(jnp.arange(n, dtype=jnp.int32)[:, None, None], covered.shape).reshape(-1)

    # 3. Select the K nearest per pixel -> table [HW, K] of sorted indices (n = empty).
    if selection == "auto":  # GPUs sort fast (radix sort) but pay per sequential step; CPUs the reverse
        selection = "peel" if k <= _PEEL_MAX_K else ("scan" if jax.default_backend() == "cpu" else "sort")
    if selection == "peel":
        table = select_peel(pixel, rank_s, hw, n, k)
    elif selection == "sort":
        table = select_sort(pixel, rank_s, hw, n, k)
    else:
        table = select_scan(u_s, v_s, valid_s, ii, jj, covered, pixel, hw, n, k, radius)
    table = jax.lax.stop_gradient(table)
    occupied = table < n
    order_pad = jnp.concatenate([order, jnp.full((1,), n, jnp.int32)])
    src = order_pad[table]  # [HW, K] original point index, n = empty

    # 4. Differentiable recompute on the kept slots.
    uv, z = camera.project(pts_pad[src], kmat)  # [HW, K, 2], [HW, K]
    pix_i = jnp.arange(hw, dtype=jnp.int32) // w
    pix_j = jnp.arange(hw, dtype=jnp.int32) % w
    wgt = _weights(uv[..., 0] - pix_j[:, None].astype(geo_dtype), uv[..., 1] - pix_i[:, None].astype(geo_dtype),
                   occupied, radius, falloff, synsin_clamp, gamma)

    trans, remaining = _transmittance(1.0 - wgt)
    coverage = 1.0 - remaining
    if compositor == "alpha":
        contrib = wgt * trans
        if transmittance_tol is not None:
            keep = jax.lax.stop_gradient(trans) >= transmittance_tol
            contrib = jnp.where(keep, contrib, jnp.zeros_like(contrib))
            coverage = jnp.sum(contrib, axis=-1)
    elif compositor == "wsum":
        contrib = wgt
    else:
        contrib = wgt / jnp.maximum(jnp.sum(wgt, axis=-1, keepdims=True), _NORM_EPS)

    out_f = _gather_composite(contrib, src, feat_pad)
    out_z = jnp.sum(contrib * jnp.where(occupied, z, jnp.zeros_like(z)), axis=-1)
    return SplatResult(out_f.reshape(h, w, c).astype(features.dtype), out_z.reshape(h, w),
                       coverage.reshape(h, w))


def _weights(du, dv, keep, radius, falloff, clamp, gamma):
    """Compositing weights w = rho^gamma where ``keep``, else 0 (gamma = 0: w = 1 where kept)."""
    if gamma == 0.0:
        return keep.astype(du.dtype)
    rho = _influence(du, dv, radius, falloff, clamp)
    rho = jnp.where(keep, rho, jnp.zeros_like(rho))
    if gamma == 1.0:
        return rho
    pos = rho > 0  # rho^gamma with a zero (not infinite) derivative at rho = 0 for gamma < 1
    return jnp.where(pos, jnp.where(pos, rho, jnp.ones_like(rho)) ** gamma, jnp.zeros_like(rho))


def _gather_composite(contrib, src, feat_pad):
    """sum_k contrib[p, k] feat_pad[src[p, k]] -> [HW, C], one slot column at a time.

    A single gather of [HW, K, C] rows would hold H W K C floats (2 GiB in SynSin's configuration);
    the scan holds [HW, C], and its rematerialised step recomputes the gather in the backward pass
    instead of storing it.
    """
    if contrib.shape[1] == 1:
        return contrib[:, :1] * feat_pad[src[:, 0]]
    if contrib.size * feat_pad.shape[1] < _GATHER_SCAN_MIN:  # small: one gather is cheaper to build
        return jnp.einsum("pk,pkc->pc", contrib, feat_pad[src])

    @functools.partial(jax.checkpoint, prevent_cse=False)
    def step(acc, x):
        c_k, s_k = x
        return acc + c_k[:, None] * feat_pad[s_k], None

    init = jnp.zeros((contrib.shape[0], feat_pad.shape[1]), feat_pad.dtype)
    out, _ = jax.lax.scan(step, init, (contrib.T, src.T))
    return out


def _transmittance(one_minus):
    """Exclusive running product along K: trans [HW, K] = prod_{l<k} (1 - w_l), and the full product
    [HW]. A scan of multiplications, so reverse mode stays exact where 1 - w = 0 (no division, no
    log), and its graph does not grow with K."""

    def step(carry, x):
        return carry * x, carry

    last, trans = jax.lax.scan(step, jnp.ones_like(one_minus[:, 0]), jnp.moveaxis(one_minus, -1, 0))
    return jnp.moveaxis(trans, 0, -1), last


# --------------------------------------------------------------------------------------------------
# Choosing K


def choose_points_per_pixel(scenes: Iterable, intrinsics, *, image_size: Sequence[int],
                            candidates: Sequence[int] = (1, 2, 4, 8, 16, 32, 64, 128),
                            exhaustive: int | None = None, tol: float = 1e-3, metric: str = "max",
                            **splat_kwargs) -> tuple[int, dict[int, float]]:
    """Smallest K among ``candidates`` whose render differs from the exhaustive K by < ``tol``.

    Args:
      scenes: an iterable of (points [N, 3], features [N, C]) for one scene or a whole dataset; the
        error of a K is its worst case over all of them.
      intrinsics: [3, 3] (shared) intrinsics.
      image_size: (H, W).
      candidates: the K values to try, any order.
      exhaustive: the reference K (default: N of the largest scene, which no pixel can exceed).
      tol: the error bound on the features and the coverage.
      metric: ``"max"`` (max |difference| over pixels and channels) or ``"mean"``.
      **splat_kwargs: the other `splat_points` options (radius, gamma, compositor, ...).

    Returns:
      (K, errors) with errors[K] the worst error of each candidate. If none is within ``tol`` the
      exhaustive K is returned.
    """
    if metric not in ("max", "mean"):
        raise ValueError(f"metric must be 'max' or 'mean', got {metric!r}")
    scenes = [(jnp.asarray(p), jnp.asarray(f)) for p, f in scenes]
    if not scenes:
        raise ValueError("scenes must hold at least one (points, features) pair")
    k_ref = int(exhaustive) if exhaustive is not None else max(1, max(int(p.shape[0]) for p, _ in scenes))
    reduce = jnp.max if metric == "max" else jnp.mean
    refs = [splat_points(p, f, intrinsics, image_size=image_size, points_per_pixel=k_ref, **splat_kwargs)
            for p, f in scenes]
    errors: dict[int, float] = {}
    for cand in sorted(set(int(c) for c in candidates)):
        worst = 0.0
        for (p, f), ref in zip(scenes, refs):
            out = splat_points(p, f, intrinsics, image_size=image_size, points_per_pixel=cand, **splat_kwargs)
            err_f = reduce(jnp.abs(out.features.astype(jnp.float32) - ref.features.astype(jnp.float32)))
            err_a = reduce(jnp.abs(out.alpha - ref.alpha))
            worst = max(worst, float(err_f), float(err_a))
        errors[cand] = worst
    ok = [cand for cand, e in errors.items() if e < tol]
    return (min(ok) if ok else k_ref), errors
