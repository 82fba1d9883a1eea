"""Bilinear and trilinear sampling with zero padding: the samplers under `warp` and `voxels`.

Both are unbatched in the sampled array (vmap them over a batch) and batched over the leading axes
of the coordinates. A sample at integer coordinates is exactly that element; the taps are floor and
floor + 1 along every axis -- never floor and ceil -- so the derivative with respect to a coordinate
is the slope towards floor + 1, non-zero also at integer positions (RGBD-GAN's warp and DeepVoxels'
lift both train through it). A tap outside the array counts as zero (``grid_sample(padding_mode=
"zeros", align_corners=True)``, ``scipy.ndimage.map_coordinates(order=1, mode="grid-constant")``):
values fade to zero over the last element, and a coordinate more than one element outside reads
exactly zero with a zero gradient.

Implementation: the array is padded by one zero on each side and every coordinate is clipped to
that padded range, so the taps are plain in-bounds gathers with no masks.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from nvs_jax.checks import check_last as _check_last
from nvs_jax.checks import float_dtype as _float_dtype

__all__ = ["bilinear_sample", "trilinear_sample"]


def _wider(a, b):
    """The wider of two float dtypes, spelled out because strict promotion has no bf16 / f32 path."""
    return a if jnp.finfo(a).bits >= jnp.finfo(b).bits else b


def _taps(coord, size: int):
    """Floor / floor + 1 tap indices into an array padded by one zero on each side, and the weight of
    the upper tap. Taps outside [0, size - 1] land on a padding zero: clipping to [-1, size] before the
    +1 shift sends both taps of a coordinate far outside to the same zero."""
    lo = jax.lax.stop_gradient(jnp.floor(coord))
    frac = coord - lo  # d frac / d coord = 1, also at integers
    i0 = (jnp.clip(lo, -1, size) + 1).astype(jnp.int32)
    i1 = (jnp.clip(lo + 1, -1, size) + 1).astype(jnp.int32)
    return i0, i1, frac


def bilinear_sample(image, uv):
    """Sample ``image`` bilinearly at pixel coordinates ``uv`` with zero padding.

    Pixel (row i, column j) has its centre at (u = j, v = i). A non-finite coordinate reads 0 with a
    zero gradient.

    Args:
      image: [H, W, C] floating point.
      uv: [..., 2] pixel coordinates (u = column, v = row), floating point.

    Returns:
      [..., C] in ``image``'s dtype (computed in the wider of ``image``'s and ``uv``'s dtypes).
    """
    shape = np.shape(image)
    if len(shape) != 3:
        raise ValueError(f"image must have shape [H, W, C], got {shape}")
    _float_dtype(image, "image")
    _check_last(uv, 2, "uv")
    _float_dtype(uv, "uv")
    image, uv = jnp.asarray(image), jnp.asarray(uv)
    dtype = _wider(image.dtype, uv.dtype)
    h, w, c = shape
    u, v = uv[..., 0].astype(dtype), uv[..., 1].astype(dtype)
    finite = jnp.isfinite(u) & jnp.isfinite(v)  # others are sent far outside: value 0, gradient 0
    u = jnp.where(finite, u, -2.0)
    v = jnp.where(finite, v, -2.0)
    flat = jnp.pad(image.astype(dtype), ((1, 1), (1, 1), (0, 0))).reshape(-1, c)
    c0, c1, fu = _taps(u, w)
    r0, r1, fv = _taps(v, h)
    fu, fv = fu[..., None], fv[..., None]
    stride = w + 2

    def tap(r, col):
        return flat.at[r * stride + col].get(mode="promise_in_bounds")

    out = ((1 - fv) * ((1 - fu) * tap(r0, c0) + fu * tap(r0, c1))
           + fv * ((1 - fu) * tap(r1, c0) + fu * tap(r1, c1)))
    return out.astype(image.dtype)


def trilinear_sample(volume, coords):
    """Sample ``volume`` [R0, R1, R2, C] at index coordinates ``coords`` [..., 3] -> [..., C].

    Voxel (i, j, k) has its centre at coordinate (i, j, k); taps outside the array count as zero, so
    values fade to zero between coordinate -1/2 (the box face) and -1 and are exactly zero beyond.
    Computed in ``volume``'s dtype.
    """
    shape = np.shape(volume)
    if len(shape) != 4:
        raise ValueError(f"volume must have shape [R0, R1, R2, C], got {shape}")
    dtype = _float_dtype(volume, "volume")
    _check_last(coords, 3, "coords")
    volume, coords = jnp.asarray(volume), jnp.asarray(coords)
    s0, s1, s2, c = shape
    flat = jnp.pad(volume, ((1, 1), (1, 1), (1, 1), (0, 0))).reshape(-1, c)
    x0, x1, fx = _taps(coords[..., 0], s0)
    y0, y1, fy = _taps(coords[..., 1], s1)
    z0, z1, fz = _taps(coords[..., 2], s2)
    fx, fy, fz = (f.astype(dtype)[..., None] for f in (fx, fy, fz))
    sx, sy = (s1 + 2) * (s2 + 2), s2 + 2

    def tap(ix, iy, iz):
        return flat.at[ix * sx + iy * sy + iz].get(mode="promise_in_bounds")

    def plane(ix):
        return ((1 - fy) * ((1 - fz) * tap(ix, y0, z0) + fz * tap(ix, y0, z1))
                + fy * ((1 - fz) * tap(ix, y1, z0) + fz * tap(ix, y1, z1)))

    return (1 - fx) * plane(x0) + fx * plane(x1)
