"""The exact K-nearest selections behind `nvs_jax.render.splat.splat_points` (``selection="scan"``,
``"sort"``, ``"peel"``): from the fragments (point x window pixel, points ranked by z) to the [H W, K]
table of each pixel's K nearest covering points, without gradients. Private: `splat_points` is the
interface; the result never depends on which one runs."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

# Points per step of the ranking scan: about SCAN_WORK / window, so that the Q x Q x window^2 tests
# per step stay the same size at every radius (8 points at r = 4) and small radii take few steps.
SCAN_WORK = 72
# Largest value a packed uint32 fragment key (pixel * N + z-rank) may take; beyond it the sort uses
# a (pixel, z-rank) key pair, which is slower.
PACKED_KEY_LIMIT = 2 ** 32 - 1


def window_size(radius: float) -> int:
    """Pixels per axis of a point's window: a closed interval of length 2 r holds at most
    ``floor(2 r) + 1`` integers, so a window of that size starting at ``ceil(u - r)`` holds every
    pixel centre with |u - j| <= r."""
    return int(math.floor(2.0 * float(radius))) + 1


def sort_pairs(key, rank, n_keys: int, n: int):
    """Sort (key, rank) pairs, key in [0, n_keys] and rank in [0, n): one packed uint32 sort when the
    pair fits in 32 bits (much faster than a key pair), else a two-key sort. -> (key, rank) sorted."""
    if (n_keys + 1) * n <= PACKED_KEY_LIMIT:
        packed = jnp.sort(key.astype(jnp.uint32) * jnp.uint32(n) + rank.astype(jnp.uint32))
        return (packed // jnp.uint32(n)).astype(jnp.int32), (packed % jnp.uint32(n)).astype(jnp.int32)
    return jax.lax.sort((key, rank), num_keys=2)


def select_sort(pixel, rank_s, hw: int, n: int, k: int):
    """K smallest (pixel, z-rank) keys per pixel by one sort of all fragments. -> [HW, K]."""
    f = pixel.shape[0]
    pix, s = sort_pairs(pixel, rank_s, hw, n)
    idx = jnp.arange(f, dtype=jnp.int32)
    first = jnp.full((hw + 1,), f, jnp.int32).at[pix].min(idx)  # where each pixel's run starts
    slot = idx - first[pix]
    keep = (pix < hw) & (slot < k)
    dest = jnp.where(keep, pix * k + slot, hw * k)
    table = jnp.full((hw * k,), n, jnp.int32).at[dest].set(s, mode="drop", unique_indices=True)
    return table.reshape(hw, k)


def select_scan(u_s, v_s, valid_s, ii, jj, covered, pixel, hw: int, n: int, k: int, radius: float):
    """Rank every fragment among the covering fragments of its pixel in z order, without a sort.

    Points (already z-sorted) go through a scan in chunks of Q. A running per-pixel count gives the
    rank contributed by earlier chunks; inside a chunk, the rank is the number of earlier points of
    the chunk whose footprint covers the pixel (Q x Q x window tests, the same test that made the
    fragments). Work is N Q window^2 vectorised tests plus N / Q sequential steps. -> [HW, K].
    """
    win = ii.shape[1]
    q = max(2, min(64, SCAN_WORK // win, n))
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


def select_peel(pixel, rank_s, hw: int, n: int, k: int):
    """K rounds of a per-pixel scatter-min over the fragments' z-ranks. -> [HW, K]."""
    cols = []
    prev = jnp.full((hw + 1,), -1, jnp.int32)
    for _ in range(k):
        cand = jnp.where(rank_s > prev[pixel], rank_s, n)
        best = jnp.full((hw + 1,), n, jnp.int32).at[pixel].min(cand)
        cols.append(best[:hw])
        prev = best
    return jnp.stack(cols, axis=-1)
