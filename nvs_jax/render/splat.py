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
   each pixel keeps its K smallest keys. Three exact ways, chosen by ``selection``: ``"scan"``
   ranks fragments with a running per-pixel count over z-ordered chunks of points (no sort; the
   CPU default up to K = 32), ``"sort"`` sorts all fragment keys once (the default on
   accelerators), ``"peel"`` takes K rounds of a per-pixel scatter-min (cheapest for small K).
   K = 1 and gamma = 0 are one scatter-min.
4. *Composite* (differentiable). The kept [H*W, K] slot table is used to gather the points again,
   recompute u, v, d, rho through a ``jax.custom_vjp`` influence kernel, and composite with a
   running product (a scan of multiplications: exact gradients where 1 - w = 0).

``selection="tiles"`` replaces 2-4 by a tiled pass in the manner of tile-based rasterisers: (point,
tile) pairs sorted once by (tile, z-rank), each tile's z-ordered candidate list composited densely
against the tile's pixels in fixed-size work items (an overflowing tile takes several items, combined
exactly, so no point is ever dropped), and the features gathered once per candidate and tile rather
than once per covered pixel. Work items run in blocks, and the blocks past the last item a cloud
fills are skipped by a `lax.cond`; a hand-written VJP keeps each tile's output, its running
transmittance and their adjoints in the loop carry, so nothing of size items x C is ever stored.
Its cost hardly depends on K, so it is the CPU default for K > 32.

Optionally, ``transmittance_tol`` stops alpha compositing once the transmittance before a point
falls below the tolerance, and `choose_points_per_pixel` picks the smallest K whose image matches
the exhaustive K within a stated tolerance.
"""

from __future__ import annotations

import functools
import math
from typing import Iterable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from nvs_jax import camera

__all__ = [
    "SplatResult",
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
# Points per step of the ranking scan: about _SCAN_WORK / window, so that the Q x Q x window^2 tests
# per step stay the same size at every radius (8 points at r = 4) and small radii take few steps.
_SCAN_WORK = 72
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
# Largest value a packed uint32 fragment key (pixel * N + z-rank) may take; beyond it the sort uses
# a (pixel, z-rank) key pair, which is slower.
_PACKED_KEY_LIMIT = 2 ** 32 - 1


class SplatResult(NamedTuple):
    """Output of `splat_points` (unbatched; a leading batch axis appears under ``jax.vmap``).

    features: [H, W, C] composited features, 0 where no point covers the pixel.
    depth:    [H, W] z composited with the same weights as the features, 0 where uncovered.
    alpha:    [H, W] coverage 1 - prod_k (1 - w_k), 0 where uncovered.
    """

    features: jax.Array
    depth: jax.Array
    alpha: jax.Array


def window_size(radius: float) -> int:
    """Pixels per axis of a point's window: a closed interval of length 2 r holds at most
    ``floor(2 r) + 1`` integers, so a window of that size starting at ``ceil(u - r)`` holds every
    pixel centre with |u - j| <= r."""
    return int(math.floor(2.0 * float(radius))) + 1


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
                  compositor, near, transmittance_tol, selection, tile_size, tile_capacity, tile_block):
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
    if selection not in _SELECTIONS:
        raise ValueError(f"selection must be one of {_SELECTIONS}, got {selection!r}")
    for name, x in (("tile_size", tile_size), ("tile_capacity", tile_capacity), ("tile_block", tile_block)):
        if isinstance(x, bool) or int(x) != x or x < 1:
            raise ValueError(f"{name} must be a positive integer, got {x!r}")
    if selection == "tiles" and transmittance_tol is not None:
        raise ValueError("transmittance_tol needs the per-pixel slot table: use it with selection "
                         "'scan', 'sort' or 'peel', not 'tiles'")
    return (h, w), radius, int(points_per_pixel), gamma, falloff, near, transmittance_tol


# --------------------------------------------------------------------------------------------------
# The op


def splat_points(points, features, intrinsics, *, image_size: Sequence[int], radius: float = 4.0,
                 points_per_pixel: int = 8, gamma: float = 1.0, falloff: float | None = None,
                 compositor: str = "alpha", near: float = 1e-2, synsin_clamp: bool = False,
                 transmittance_tol: float | None = None, selection: str = "auto", tile_size: int = 4,
                 tile_capacity: int = 32, tile_block: int = 512) -> SplatResult:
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
      selection: how the K nearest are found: ``"scan"``, ``"sort"``, ``"peel"`` (K scatter-min
        rounds), ``"tiles"`` (selection and compositing tile by tile, no [H W, K] slot table; the
        fastest for large K on CPU; not with ``transmittance_tol``) or ``"auto"`` (peel for K <= 2;
        on CPU tiles for K > 32, else scan; sort elsewhere). The result does not depend
        on it.
      tile_size, tile_capacity: ``"tiles"`` only: tiles of tile_size^2 pixels, processed in work
        items of tile_capacity candidate points (a tile with more gets several items: nothing is
        dropped). They change the speed, never the result.
      tile_block: ``"tiles"`` only: work items per block; blocks past the last item a cloud fills are
        skipped (forward and backward). Speed only, never the result.

    Returns:
      SplatResult(features [H, W, C], depth [H, W], alpha [H, W]); uncovered pixels are all zero.
      Depth and alpha are float32 (float64 for float64 points).

    Gradients flow to ``features`` and to ``points`` through u, v and z; which points are kept and
    their order carry no gradient. Options are static under ``jit``; shapes are checked eagerly and
    bad ones raise ``ValueError`` naming the argument.
    """
    image_size, radius, k, gamma, falloff, near, tol = _check_inputs(
        points, features, intrinsics, image_size, radius, points_per_pixel, gamma, falloff, compositor,
        near, transmittance_tol, selection, tile_size, tile_capacity, tile_block)
    return _splat(points, features, intrinsics, image_size=image_size, radius=radius, points_per_pixel=k,
                  gamma=gamma, falloff=falloff, compositor=compositor, near=near,
                  synsin_clamp=bool(synsin_clamp), transmittance_tol=tol, selection=selection,
                  tile_size=int(tile_size), tile_capacity=int(tile_capacity), tile_block=int(tile_block))


_STATIC = ("image_size", "radius", "points_per_pixel", "gamma", "falloff", "compositor", "near",
           "synsin_clamp", "transmittance_tol", "selection", "tile_size", "tile_capacity", "tile_block")


@functools.partial(jax.jit, static_argnames=_STATIC)
def _splat(points, features, intrinsics, *, image_size, radius, points_per_pixel, gamma, falloff,
           compositor, near, synsin_clamp, transmittance_tol, selection, tile_size, tile_capacity, tile_block):
    h, w = image_size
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
        out_f, out_z, coverage = _composite_tiles(
            u_s, v_s, valid_s, order, pts_pad, feat_pad, kmat, image_size=image_size, k=k, radius=radius,
            falloff=falloff, gamma=gamma, compositor=compositor, clamp=synsin_clamp, tile=tile_size,
            capacity=tile_capacity, block=tile_block)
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
        table = _select_peel(pixel, rank_s, hw, n, k)
    elif selection == "sort":
        table = _select_sort(pixel, rank_s, hw, n, k)
    else:
        table = _select_scan(u_s, v_s, valid_s, ii, jj, covered, pixel, hw, n, k, radius)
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


def _sort_pairs(key, rank, n_keys: int, n: int):
    """Sort (key, rank) pairs, key in [0, n_keys] and rank in [0, n): one packed uint32 sort when the
    pair fits in 32 bits (much faster than a key pair), else a two-key sort. -> (key, rank) sorted."""
    if (n_keys + 1) * n <= _PACKED_KEY_LIMIT:
        packed = jnp.sort(key.astype(jnp.uint32) * jnp.uint32(n) + rank.astype(jnp.uint32))
        return (packed // jnp.uint32(n)).astype(jnp.int32), (packed % jnp.uint32(n)).astype(jnp.int32)
    return jax.lax.sort((key, rank), num_keys=2)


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


def _select_sort(pixel, rank_s, hw: int, n: int, k: int):
    """K smallest (pixel, z-rank) keys per pixel by one sort of all fragments. -> [HW, K]."""
    f = pixel.shape[0]
    pix, s = _sort_pairs(pixel, rank_s, hw, n)
    idx = jnp.arange(f, dtype=jnp.int32)
    first = jnp.full((hw + 1,), f, jnp.int32).at[pix].min(idx)  # where each pixel's run starts
    slot = idx - first[pix]
    keep = (pix < hw) & (slot < k)
    dest = jnp.where(keep, pix * k + slot, hw * k)
    table = jnp.full((hw * k,), n, jnp.int32).at[dest].set(s, mode="drop", unique_indices=True)
    return table.reshape(hw, k)


def _select_scan(u_s, v_s, valid_s, ii, jj, covered, pixel, hw: int, n: int, k: int, radius: float):
    """Rank every fragment among the covering fragments of its pixel in z order, without a sort.

    Points (already z-sorted) go through a scan in chunks of Q. A running per-pixel count gives the
    rank contributed by earlier chunks; inside a chunk, the rank is the number of earlier points of
    the chunk whose footprint covers the pixel (Q x Q x window tests, the same test that made the
    fragments). Work is N Q window^2 vectorised tests plus N / Q sequential steps. -> [HW, K].
    """
    win = ii.shape[1]
    q = max(2, min(64, _SCAN_WORK // win, n))
    g = -(-n // q)
    pad = g * q - n
    geo = u_s.dtype

    def chunks(x, fill):
        x = jnp.concatenate([x, jnp.full((pad,) + x.shape[1:], fill, x.dtype)]) if pad else x
        return x.reshape((g, q) + x.shape[1:])

    rows = ii[:, :, 0].astype(geo)  # [N, win] window rows and columns of each point
    cols = jj[:, 0, :].astype(geo)
    xs = (chunks(u_s, 0.0), chunks(v_s, 0.0), chunks(valid_s, False), chunks(rows, 0.0), chunks(cols, 0.0),
          chunks(covered, False), chunks(pixel.reshape(n, win, win), hw))
    later = (jnp.arange(q)[:, None] >= jnp.arange(q)[None, :])[:, :, None, None]  # [Q(m), Q(n), 1, 1]

    def step(count, x):
        u, v, val, rows, cols, cov, pix = x
        du = u[:, None, None] - cols[None]  # [Q(m), Q(n), win]
        dv = v[:, None, None] - rows[None]
        hit = (dv[:, :, :, None] * dv[:, :, :, None] + du[:, :, None, :] * du[:, :, None, :] <= radius * radius)
        hit = hit & (val[:, None, None, None] & later)
        # Update first, then read: reading the old count and then updating it would make XLA copy
        # the [HW] carry every step. rank = (count after the chunk) - (points m >= n covering p).
        count = count.at[pix].add(cov.astype(jnp.int32))
        rank = count[pix] - jnp.sum(hit, axis=0, dtype=jnp.int32)
        return count, rank

    _, rank = jax.lax.scan(step, jnp.zeros((hw + 1,), jnp.int32), xs)
    rank = rank.reshape(-1)[: n * win * win]
    s = jnp.broadcast_to(jnp.arange(n, dtype=jnp.int32)[:, None, None], covered.shape).reshape(-1)
    keep = (pixel < hw) & (rank < k)
    dest = jnp.where(keep, pixel * k + rank, hw * k)
    table = jnp.full((hw * k,), n, jnp.int32).at[dest].set(s, mode="drop", unique_indices=True)
    return table.reshape(hw, k)


def _select_peel(pixel, rank_s, hw: int, n: int, k: int):
    """K rounds of a per-pixel scatter-min over the fragments' z-ranks. -> [HW, K]."""
    cols = []
    prev = jnp.full((hw + 1,), -1, jnp.int32)
    for _ in range(k):
        cand = jnp.where(rank_s > prev[pixel], rank_s, n)
        best = jnp.full((hw + 1,), n, jnp.int32).at[pixel].min(cand)
        cols.append(best[:hw])
        prev = best
    return jnp.stack(cols, axis=-1)


# --------------------------------------------------------------------------------------------------
# Tiled composite: no per-pixel slot table


def _segmented_exclusive_product(x, start):
    """Exclusive running product of x [W, Q] along W within segments that begin where start [W] is
    True. Multiplications only (exact gradients where a factor is 0)."""

    def combine(a, b):
        fa, va = a
        fb, vb = b
        return fa | fb, jnp.where(fb[:, None], vb, va * vb)

    _, incl = jax.lax.associative_scan(combine, (start, x))
    prev = jnp.concatenate([jnp.ones_like(incl[:1]), incl[:-1]], axis=0)
    return jnp.where(start[:, None], jnp.ones_like(x), prev)


def _composite_tiles(u_s, v_s, valid_s, order, pts_pad, feat_pad, kmat, *, image_size, k, radius, falloff,
                     gamma, compositor, clamp, tile, capacity, block):
    """Selection and compositing at once, tile by tile, with no [H W, K] slot table.

    The image is cut into ``tile`` x ``tile`` pixel tiles. Every (point, tile) pair whose footprint
    can reach a pixel centre of the tile is listed; one sort of packed (tile, z-rank) keys groups the
    lists by tile in z order. A tile's list is cut into work items of ``capacity`` candidates (a tile
    with more candidates gets several consecutive items, so nothing is ever dropped; the number of
    items is bounded statically by tiles + pairs / capacity). Items run in blocks of ``block``; the
    used items are a prefix, and the blocks past it are skipped by a `lax.cond` (a cloud fills far
    fewer pairs than the bound of m^2 tiles per point). Each item is processed densely: a scan over
    its candidates, front to back, keeps the running per-pixel count (the K-nearest rule, started
    from the counts of the tile's earlier items) and the running transmittance, and emits each
    candidate's compositing weight; the features are one batched product per item
    [tile^2, capacity] x [capacity, C], which reads each candidate's feature row once per tile
    instead of once per covered pixel. Items of a tile combine exactly because alpha compositing is
    associative: out = sum_c (prod_{c' < c} T_c') out_c (see `_tile_composite`).

    Returns features [H, W, C], depth [H, W], coverage [H, W].
    """
    h, w = image_size
    n = u_s.shape[0]
    geo = u_s.dtype
    t = tile
    nty, ntx = -(-h // t), -(-w // t)
    nt = nty * ntx
    q = t * t

    # (point, tile) pairs: the tiles overlapped by the point's pixel window, clipped to the image, and
    # whose pixel-centre rectangle is within the radius of the point.
    x_lo = jnp.maximum(jnp.ceil(u_s - radius), 0.0).astype(jnp.int32)
    x_hi = jnp.minimum(jnp.floor(u_s + radius), w - 1.0).astype(jnp.int32)
    y_lo = jnp.maximum(jnp.ceil(v_s - radius), 0.0).astype(jnp.int32)
    y_hi = jnp.minimum(jnp.floor(v_s + radius), h - 1.0).astype(jnp.int32)
    ok = valid_s & (x_lo <= x_hi) & (y_lo <= y_hi)
    win = window_size(radius)
    m = (win - 1 + t - 1) // t + 1  # most tiles a window of `win` pixels spans per axis
    off = jnp.arange(m, dtype=jnp.int32)
    tx = (x_lo // t)[:, None, None] + off[None, None, :]  # [N, 1, m]
    ty = (y_lo // t)[:, None, None] + off[None, :, None]  # [N, m, 1]
    ex = jnp.maximum(jnp.maximum((tx * t).astype(geo) - u_s[:, None, None],
                                 u_s[:, None, None] - jnp.minimum(tx * t + t - 1, w - 1).astype(geo)), 0.0)
    ey = jnp.maximum(jnp.maximum((ty * t).astype(geo) - v_s[:, None, None],
                                 v_s[:, None, None] - jnp.minimum(ty * t + t - 1, h - 1).astype(geo)), 0.0)
    pair_ok = (ok[:, None, None] & (tx <= (x_hi // t)[:, None, None]) & (ty <= (y_hi // t)[:, None, None])
               & (ex * ex + ey * ey <= radius * radius))
    tile_id = jnp.where(pair_ok, ty * ntx + tx, nt).reshape(-1)
    rank = jnp.broadcast_to(jnp.arange(n, dtype=jnp.int32)[:, None, None], pair_ok.shape).reshape(-1)
    n_pairs = tile_id.shape[0]
    tile_sorted, rank_sorted = _sort_pairs(tile_id, rank, nt, n)

    # Work items: ceil(count / capacity) consecutive items per tile; a static bound on their number.
    first = jnp.searchsorted(tile_sorted, jnp.arange(nt + 1, dtype=jnp.int32), side="left").astype(jnp.int32)
    count = first[1:] - first[:-1]  # [nt]
    chunks = (count + capacity - 1) // capacity
    ends = jnp.cumsum(chunks)
    n_items = nt + -(-n_pairs // capacity)
    ib = min(block, n_items)  # items run in nb blocks of ib (see _tile_composite)
    nb = -(-n_items // ib)
    n_items = nb * ib
    item = jnp.arange(n_items, dtype=jnp.int32)
    item_tile = jnp.searchsorted(ends, item, side="right").astype(jnp.int32)  # nt = unused item
    used = item_tile < nt
    item_tile_c = jnp.minimum(item_tile, nt - 1)
    chunk = item - (ends[item_tile_c] - chunks[item_tile_c])
    start = used & (chunk == 0)
    pos = first[item_tile_c][:, None] + chunk[:, None] * capacity + jnp.arange(capacity, dtype=jnp.int32)[None]
    in_list = used[:, None] & (pos < first[item_tile_c + 1][:, None])
    cand = jnp.where(in_list, rank_sorted[jnp.minimum(pos, n_pairs - 1)], n)  # [I, P] z-rank, n = none
    order_pad = jnp.concatenate([order, jnp.full((1,), n, jnp.int32)])
    src = jax.lax.stop_gradient(order_pad[cand])  # original point index, n = the padding row

    # Pixel centres of each item's tile.
    a = jnp.arange(q, dtype=jnp.int32)
    pix_i = (item_tile_c // ntx)[:, None] * t + (a // t)[None]  # [I, Q]
    pix_j = (item_tile_c % ntx)[:, None] * t + (a % t)[None]
    in_img = used[:, None] & (pix_i < h) & (pix_j < w)
    fi, fj = pix_i.astype(geo), pix_j.astype(geo)

    # Candidate geometry, differentiable through the points.
    uv, z = camera.project(pts_pad[src], kmat)  # [I, P, 2], [I, P]
    u, v = uv[..., 0], uv[..., 1]

    def blocked(x):  # [I, ...] -> [nb, ib, ...]
        return x.reshape((nb, ib) + x.shape[1:])

    # Items are handed to tiles in order, so the used ones are a prefix (ends[-1] of them): blocks
    # past it are skipped, in the forward and in the backward pass.
    block_used = jnp.arange(nb, dtype=jnp.int32) * ib < ends[-1]
    pix_b = (blocked(fi), blocked(fj), blocked(in_img))

    # The counts of a tile's earlier items start each item's K-nearest rule (no gradient).
    if k < n:
        def count(fi_b, fj_b, img_b, list_b, u_b, v_b):
            cov = (u_b[:, None, :] - fj_b[:, :, None]) ** 2 + (v_b[:, None, :] - fi_b[:, :, None]) ** 2 <= radius * radius
            return jnp.sum(cov & list_b[:, None, :] & img_b[:, :, None], axis=-1, dtype=jnp.int32)  # [ib, Q]

        def body(_, x):
            return None, jax.lax.cond(x[0], count, lambda *a: jnp.zeros((ib, q), jnp.int32), *x[1:])

        us, vs = jax.lax.stop_gradient(u), jax.lax.stop_gradient(v)
        cnt = jax.lax.scan(body, None, (block_used,) + pix_b + (blocked(in_list), blocked(us), blocked(vs)))[1]
        cnt = cnt.reshape(n_items, q)
        csum = jnp.cumsum(cnt, axis=0) - cnt
        base = csum[jnp.maximum(item - chunk, 0)]  # the tile's first item
        count0 = jnp.where(used[:, None], csum - base, 0)
    else:
        count0 = jnp.zeros((n_items, q), jnp.int32)

    # A tile's items in one block form a segment: where it starts and ends inside the block.
    tile_of = jnp.where(used, item_tile, nt)
    pos_in_block = item % ib
    seg_start = start | (pos_in_block == 0)
    nxt = jnp.concatenate([tile_of[1:], jnp.full((1,), -1, jnp.int32)])
    seg_last = (tile_of != nxt) | (pos_in_block == ib - 1)
    plan = (block_used, pix_b, tuple(blocked(x) for x in (src, in_list, count0, tile_of, seg_start, seg_last)))
    cfg = (nt, k, radius, falloff, gamma, clamp, compositor)
    out_t, z_t, trans_t, ws = _tile_composite(blocked(u), blocked(v), blocked(z), feat_pad, plan, cfg)
    cov_t = 1.0 - trans_t  # a tile no point reaches keeps transmittance 1
    if compositor == "norm_wsum":
        norm = jnp.maximum(ws, _NORM_EPS)
        out_t = out_t / norm[:, :, None]
        z_t = z_t / norm

    def to_image(x):  # [nt, Q, ...] -> [H, W, ...]
        x = x.reshape((nty, ntx, t, t) + x.shape[2:])
        x = jnp.moveaxis(x, 2, 1).reshape((nty * t, ntx * t) + x.shape[4:])
        return x[:h, :w]

    return to_image(out_t), to_image(z_t), to_image(cov_t)


def _item_geometry(u_b, v_b, z_b, list_b, count0_b, fi, fj, img, *, k, radius, falloff, gamma, clamp, compositor):
    """Front-to-back pass over the candidates of a block of work items (no features).

    u_b, v_b, z_b, list_b: [ib, P] candidate projections, depths and presence; count0_b [ib, Q] the
    covering candidates of the tile's earlier items (the K-nearest rule); fi, fj, img: [ib, Q] the
    item's pixel centres and whether they are in the image. A checkpointed scan over P keeps the
    running count and transmittance. Returns contrib [P, ib, Q] (the weight of candidate p in pixel
    q, Eq. 2), the item's transmittance [ib, Q], its depth sum_p contrib z and its weight sum_p
    contrib (norm_wsum only; 0 otherwise).
    """

    @functools.partial(jax.checkpoint, prevent_cse=False)
    def step(carry, x):
        cnt, trans, zacc, wacc = carry
        u_p, v_p, z_p, e_p = x  # [ib] each
        du, dv = u_p[:, None] - fj, v_p[:, None] - fi
        dus, dvs = jax.lax.stop_gradient(du), jax.lax.stop_gradient(dv)
        cov = (dus * dus + dvs * dvs <= radius * radius) & e_p[:, None] & img
        wgt = _weights(du, dv, cov & (cnt < k), radius, falloff, clamp, gamma)
        contrib = wgt * trans if compositor == "alpha" else wgt
        wacc = wacc + contrib if compositor == "norm_wsum" else wacc  # only norm_wsum divides by it
        carry = (cnt + cov.astype(jnp.int32), trans * (1.0 - wgt), zacc + contrib * z_p[:, None], wacc)
        return carry, contrib

    zero = jnp.zeros(count0_b.shape, u_b.dtype)
    init = (count0_b, jnp.ones_like(zero), zero, zero)
    xs = tuple(jnp.moveaxis(x, 1, 0) for x in (u_b, v_b, z_b, list_b))
    (_, trans, zacc, wacc), contrib = jax.lax.scan(step, init, xs)
    return contrib, trans, zacc, wacc


def _reverse_affine_scan(c, m):
    """x_j = c_j + m_j x_{j+1} along axis 0 (x past the end is 0): an associative scan of affine maps,
    multiplications and additions only."""

    def combine(later, earlier):  # with reverse=True the first argument is the later element
        c_l, m_l = later
        c_e, m_e = earlier
        return c_e + m_e * c_l, m_e * m_l

    return jax.lax.associative_scan(combine, (c, m), reverse=True)[0]


def _geometry(cfg):
    """`_item_geometry` with the static options of a `_tile_composite` cfg."""
    _, k, radius, falloff, gamma, clamp, compositor = cfg
    return functools.partial(_item_geometry, k=k, radius=radius, falloff=falloff, gamma=gamma, clamp=clamp,
                             compositor=compositor)


@functools.partial(jax.custom_vjp, nondiff_argnums=(5,))
def _tile_composite(u, v, z, feat_pad, plan, cfg):
    """Composite every tile from its work items, block by block.

    u, v, z: [nb, ib, P] candidate geometry (differentiable); feat_pad: [N + 1, C] features (row N
    = empty); plan: (block_used [nb], (fi, fj, img) [nb, ib, Q], (src, in_list [nb, ib, P],
    count0 [nb, ib, Q], tile [nb, ib], seg_start, seg_last [nb, ib])), static cfg.

    Blocks run in order under a `lax.cond` that skips the unused ones. In each block the candidate
    features are gathered, composited by one batched product [Q, P] x [P, C] per item, scaled by the
    transmittance of the tile's earlier items (carried from block to block per tile, and a segmented
    product inside the block) and added into the tile's output, which lives in the loop carry: no
    per-item [I, Q, C] or [I, P, C] array is ever stored. The backward runs the blocks in reverse
    with the adjoint of each tile's running transmittance in the carry (below).

    Returns per tile [nt, Q, ...]: features, depth, transmittance (1 - coverage) and weight sum.
    """
    return _tile_composite_fwd(u, v, z, feat_pad, plan, cfg)[0]


def _tile_composite_fwd(u, v, z, feat_pad, plan, cfg):
    nt, *_, compositor = cfg
    geom = _geometry(cfg)
    ib, q = plan[1][0].shape[1:]
    geo = u.dtype
    alpha = compositor == "alpha"

    # Under vmap, one image after another (everything it uses is an argument): the conds stay real.
    @jax.custom_batching.sequential_vmap
    def run_blocks(feat_pad, xs):
        def work(carry, x):
            out, zs, ws, run = carry
            u_b, v_b, z_b, (fi, fj, img), src_b, list_b, count0_b, tile_b, start_b, last_b = x
            contrib, trans, zacc, wacc = geom(u_b, v_b, z_b, list_b, count0_b, fi, fj, img)
            out_b = jnp.einsum("piq,ipc->iqc", contrib, feat_pad[src_b])
            prev = run[tile_b] * _segmented_exclusive_product(trans, start_b)  # the tile's earlier items
            if alpha:
                out_b, zacc = out_b * prev[:, :, None], zacc * prev
            out = out.at[tile_b].add(out_b, indices_are_sorted=True)
            zs = zs.at[tile_b].add(zacc, indices_are_sorted=True)
            ws = ws.at[tile_b].add(wacc, indices_are_sorted=True)
            run = run.at[jnp.where(last_b, tile_b, nt + 1)].set(prev * trans, mode="drop")
            return (out, zs, ws, run), prev

        def skip(carry, x):
            return carry, jnp.ones((ib, q), geo)

        def body(carry, x):
            return jax.lax.cond(x[0], work, skip, carry, x[1:])

        zero = jnp.zeros((nt + 1, q), geo)
        init = (jnp.zeros((nt + 1, q, feat_pad.shape[1]), feat_pad.dtype), zero, zero, jnp.ones_like(zero))
        return jax.lax.scan(body, init, xs)

    block_used, pix_b, (src, in_list, count0, tile, seg_start, seg_last) = plan
    (out, zs, ws, run), prev = run_blocks(
        feat_pad, (block_used, u, v, z, pix_b, src, in_list, count0, tile, seg_start, seg_last))
    return (out[:nt], zs[:nt], run[:nt], ws[:nt]), (u, v, z, feat_pad, plan, prev)


def _tile_composite_bwd(cfg, res, g):
    # Per tile, with P_j the transmittance before item j (P_{j+1} = P_j tau_j) and D the product
    # g_out . features: d P_j = sum_p contrib D + g_z zacc_j (alpha), and the adjoint a_j of P_j
    # obeys a_j = d P_j + tau_j a_{j+1}, a_{last+1} = g_trans, so d tau_j = a_{j+1} P_j. Blocks
    # run in reverse; inside a block the recurrence is an associative scan of affine maps, and the
    # adjoint at the tile's first item in the block is carried to the blocks before it.
    nt, *_, compositor = cfg
    geom = _geometry(cfg)
    alpha = compositor == "alpha"

    @jax.custom_batching.sequential_vmap
    def run_blocks(feat_pad, g, xs):
        g_out, g_z, g_trans, g_w = (jnp.concatenate([x, jnp.zeros_like(x[:1])]) for x in g)  # row nt: no tile

        def work(carry, x):
            d_feat, adj = carry
            u_b, v_b, z_b, (fi, fj, img), src_b, list_b, count0_b, tile_b, start_b, last_b, prev_b = x
            (contrib, trans, zacc, _), vjp = jax.vjp(
                lambda u_, v_, z_: geom(u_, v_, z_, list_b, count0_b, fi, fj, img), u_b, v_b, z_b)
            g_out_b, g_z_b = g_out[tile_b], g_z[tile_b]
            d = jnp.einsum("iqc,ipc->piq", g_out_b, feat_pad[src_b])  # [P, ib, Q]
            if alpha:
                d_prev = jnp.sum(contrib * d, axis=0) + g_z_b * zacc
                g_out_b, g_z_b, d = g_out_b * prev_b[:, :, None], g_z_b * prev_b, d * prev_b[None]
            else:
                d_prev = jnp.zeros_like(trans)
            after = jnp.where(last_b[:, None], adj[tile_b], 0.0)  # a_{j+1} from later blocks
            a = _reverse_affine_scan(d_prev + trans * after, jnp.where(last_b[:, None], 0.0, trans))
            a_next = jnp.where(last_b[:, None], after, jnp.concatenate([a[1:], jnp.zeros_like(a[:1])]))
            adj = adj.at[jnp.where(start_b, tile_b, nt + 1)].set(a, mode="drop")
            d_u, d_v, d_z = vjp((d, a_next * prev_b, g_z_b, g_w[tile_b]))
            d_feat = d_feat.at[src_b].add(jnp.einsum("piq,iqc->ipc", contrib, g_out_b))
            return (d_feat, adj), (d_u, d_v, d_z)

        def skip(carry, x):
            zero = jnp.zeros_like(x[0])
            return carry, (zero, zero, zero)

        def body(carry, x):
            return jax.lax.cond(x[0], work, skip, carry, x[1:])

        return jax.lax.scan(body, (jnp.zeros_like(feat_pad), g_trans), xs, reverse=True)

    u, v, z, feat_pad, plan, prev = res
    block_used, pix_b, (src, in_list, count0, tile, seg_start, seg_last) = plan
    (d_feat, _), (d_u, d_v, d_z) = run_blocks(
        feat_pad, tuple(g), (block_used, u, v, z, pix_b, src, in_list, count0, tile, seg_start, seg_last, prev))
    return d_u, d_v, d_z, d_feat, None


_tile_composite.defvjp(_tile_composite_fwd, _tile_composite_bwd)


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
