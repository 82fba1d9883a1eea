"""Argument checks and masked reductions shared by the metrics: one validation of image pairs and
masks, a mean over a boolean mask (NaN where it is empty), a float sort on integer keys (faster on
XLA CPU), and the separable 'valid' filter with its custom VJP under SSIM's window and SWD's pyramid."""

from __future__ import annotations

import functools
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["float_dtype", "check_images", "check_mask", "sort_last", "masked_mean", "filter_valid"]


def float_dtype(*arrays) -> jnp.dtype:
    """float64 when any input is float64 (only possible with x64 enabled), float32 otherwise."""
    for a in arrays:
        if jnp.asarray(a).dtype == jnp.float64:
            return jnp.dtype(jnp.float64)
    return jnp.dtype(jnp.float32)


def check_images(pred, target, *, min_size: int = 1) -> tuple[jax.Array, jax.Array]:
    pred = jnp.asarray(pred)
    target = jnp.asarray(target)
    if pred.ndim < 3:
        raise ValueError(f"pred must have shape [..., H, W, C], got {pred.shape}")
    if target.shape != pred.shape:
        raise ValueError(f"target must have the shape of pred {pred.shape}, got {target.shape}")
    for name, a in (("pred", pred), ("target", target)):
        if not jnp.issubdtype(a.dtype, jnp.floating):
            raise ValueError(f"{name} must be a float image in [0, 1], got dtype {a.dtype}")
    h, w = pred.shape[-3:-1]
    if h < min_size or w < min_size:
        raise ValueError(f"pred must be at least {min_size}x{min_size} pixels, got H={h}, W={w}")
    dtype = float_dtype(pred, target)
    return pred.astype(dtype), target.astype(dtype)


def check_mask(mask, shape: Sequence[int], name: str = "mask") -> jax.Array:
    mask = jnp.asarray(mask)
    if mask.dtype != jnp.bool_:
        raise ValueError(f"{name} must be boolean, got dtype {mask.dtype}")
    if tuple(mask.shape) != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got {tuple(mask.shape)}")
    return mask


def sort_last(x):
    """``jnp.sort(x, axis=-1)`` for float32 / float64, done on integer keys.

    XLA's CPU sort with a float comparator is several times slower than on integers, so the IEEE bits
    are mapped to an order-preserving integer (negative values get their magnitude bits flipped),
    sorted, and mapped back; the map is its own inverse. Exact, and NaN-free inputs sort as floats do.
    """
    ints = {jnp.dtype(jnp.float32): jnp.int32, jnp.dtype(jnp.float64): jnp.int64}
    if x.dtype not in ints:
        return jnp.sort(x, axis=-1)
    it = ints[x.dtype]
    flip = jnp.asarray(np.iinfo(it).max, it)

    def monotone(b):
        return jnp.where(b < 0, b ^ flip, b)

    keys = monotone(jax.lax.bitcast_convert_type(x, it))
    keys = jax.lax.sort(keys, dimension=x.ndim - 1, is_stable=False)
    return jax.lax.bitcast_convert_type(monotone(keys), x.dtype)


def masked_mean(values, mask, axes):
    """Mean of ``values`` over ``axes`` where ``mask``; NaN where the mask is empty."""
    w = mask.astype(values.dtype)
    total = jnp.sum(values * w, axis=axes)
    count = jnp.sum(w, axis=axes)
    return jnp.where(count > 0, total / jnp.maximum(count, 1), jnp.nan)


def _correlate_valid(x, taps: tuple[float, ...], axis: int):
    n = x.shape[axis] - len(taps) + 1
    out = None
    for k, t in enumerate(taps):
        term = jax.lax.slice_in_dim(x, k, k + n, axis=axis) * jnp.asarray(t, x.dtype)
        out = term if out is None else out + term
    return out


@functools.partial(jax.custom_vjp, nondiff_argnums=(1, 2))
def filter_valid(x, taps: tuple[float, ...], axis: int):
    """Correlate ``x`` with 1D ``taps`` along ``axis``, keeping only fully covered outputs.

    A sum of shifted slices, which XLA fuses into one elementwise loop: on CPU it runs ~10x faster
    than a depthwise ``conv_general_dilated`` (measured on 40x256x256x3), float32 stays float32 on
    every backend (no TF32 passes), and any number of leading axes just works. The VJP is the
    transposed filter written the same way (correlate the zero-padded cotangent with the reversed
    taps), which compiles ~4x faster than the transpose JAX derives from the slices.
    """
    return _correlate_valid(x, taps, axis)


def _filter_valid_fwd(x, taps, axis):
    return _correlate_valid(x, taps, axis), None


def _filter_valid_bwd(taps, axis, _, g):
    widths = [(0, 0)] * g.ndim
    widths[axis] = (len(taps) - 1, len(taps) - 1)
    return (_correlate_valid(jnp.pad(g, widths), taps[::-1], axis),)


filter_valid.defvjp(_filter_valid_fwd, _filter_valid_bwd)
