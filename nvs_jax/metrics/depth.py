"""Depth errors against ground truth: AbsRel, RMSE and the delta < 1.25^k accuracies, raw or after
per-image median scaling, over the pixels where the ground truth has a surface. See `nvs_jax.metrics`."""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from nvs_jax.metrics.masks import check_mask, float_dtype, masked_mean, sort_last

__all__ = ["DepthErrors", "depth_errors", "masked_median"]


class DepthErrors(NamedTuple):
    """Per-image depth errors, each ``[...]`` (a pytree, so it passes through ``jit``).

    abs_rel: mean |d − d*| / d*.   rmse: sqrt(mean (d − d*)²) in scene units.
    delta1, delta2, delta3: fraction of pixels with max(d / d*, d* / d) < 1.25, 1.25², 1.25³.
    scale: the factor applied to the prediction (1 for raw errors, median(d*) / median(d) with median
    scaling).
    """

    abs_rel: jax.Array
    rmse: jax.Array
    delta1: jax.Array
    delta2: jax.Array
    delta3: jax.Array
    scale: jax.Array


@jax.jit
def masked_median(values, mask):
    """Median of ``values`` ``[..., H, W]`` over the True pixels of ``mask`` ``[..., H, W]``.

    NumPy's convention: the mean of the two middle values for an even count. NaN for an empty mask.
    Returns ``[...]``; batched over ``...``.
    """
    values = jnp.asarray(values)
    mask = check_mask(mask, values.shape)
    flat = values.reshape(values.shape[:-2] + (-1,))
    valid = mask.reshape(flat.shape)
    srt = sort_last(jnp.where(valid, flat, jnp.inf))
    n = jnp.sum(valid, axis=-1)
    lo = jnp.clip((n - 1) // 2, 0, None)
    hi = jnp.clip(n // 2, 0, flat.shape[-1] - 1)
    a = jnp.take_along_axis(srt, lo[..., None], axis=-1)[..., 0]
    b = jnp.take_along_axis(srt, hi[..., None], axis=-1)[..., 0]
    return jnp.where(n > 0, 0.5 * (a + b), jnp.nan)


@functools.partial(jax.jit, static_argnames=("median_scaling",))
def depth_errors(pred, target, mask=None, *, median_scaling: bool = False) -> DepthErrors:
    """Depth errors of ``pred`` against the ground truth ``target``; batched over ``...``.

    Only pixels where the ground truth has a surface (``target > 0`` and finite; depth 0 means "no
    surface") and, if given, ``mask`` is True count. With ``median_scaling`` the prediction is first
    multiplied, per image, by ``median(target) / median(pred)`` over those pixels — the usual protocol
    for depth known only up to scale (a model's depth from visibility weights, or RGBD-GAN's depth at
    an arbitrary unit); a predicted median ≤ 0 makes the scale, and every error, NaN.

    A prediction ≤ 0 at a counted pixel fails every delta test (its ratio is infinite).

    Args:
      pred, target: ``[..., H, W]`` z-depth maps in scene units.
      mask: optional boolean ``[..., H, W]`` restricting the pixels further (e.g. SynSin's Vis region).
      median_scaling: apply per-image median scaling first.

    Returns:
      `DepthErrors`, each ``[...]``; NaN for an image with no counted pixel.
    """
    pred = jnp.asarray(pred)
    target = jnp.asarray(target)
    if pred.ndim < 2:
        raise ValueError(f"pred must have shape [..., H, W], got {pred.shape}")
    if target.shape != pred.shape:
        raise ValueError(f"target must have the shape of pred {pred.shape}, got {target.shape}")
    dtype = float_dtype(pred, target)
    pred = pred.astype(dtype)
    target = target.astype(dtype)
    valid = (target > 0) & jnp.isfinite(target)
    if mask is not None:
        valid = valid & check_mask(mask, pred.shape)
    if median_scaling:
        med_pred = masked_median(pred, valid)
        med_gt = masked_median(target, valid)
        scale = jnp.where(med_pred > 0, med_gt / jnp.where(med_pred > 0, med_pred, 1.0), jnp.nan)
    else:
        scale = jnp.ones(pred.shape[:-2], dtype)
    pred = pred * scale[..., None, None]
    safe_gt = jnp.where(valid, target, 1.0)
    err = jnp.where(valid, pred - target, 0.0)
    axes = (-2, -1)
    abs_rel = masked_mean(jnp.abs(err) / safe_gt, valid, axes)
    rmse = jnp.sqrt(masked_mean(jnp.square(err), valid, axes))
    deltas = []
    for k in (1, 2, 3):
        t = 1.25**k
        # max(d/d*, d*/d) < t without dividing by d, so d <= 0 simply fails.
        ok = (pred < t * safe_gt) & (safe_gt < t * pred)
        deltas.append(masked_mean(ok.astype(dtype), valid, axes))
    nan_scale = jnp.isnan(scale)
    abs_rel, rmse, *deltas = [jnp.where(nan_scale, jnp.nan, v) for v in (abs_rel, rmse, *deltas)]
    return DepthErrors(abs_rel, rmse, deltas[0], deltas[1], deltas[2], scale)
