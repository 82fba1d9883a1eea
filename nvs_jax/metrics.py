"""Image, depth and distribution metrics shared by every model's evaluation.

Everything here is pure ``jnp`` and batched over leading axes ``...`` (B, or B and V): images are
``[..., H, W, C]`` float arrays in [0, 1], depth maps and masks ``[..., H, W]``. The array metrics
are jitted (options static), so calling them eagerly compiles once per shape and option set; they
also trace inside a caller's ``jit`` or ``vmap``. Argument checks run on shapes only, at trace time.

* `psnr`, `ssim` — SynSin's image metrics (SynSin Sec. 4.1, "Metrics"; SSIM of Wang et al. 2004,
  Eq. 13, with the 11-tap Gaussian window, sigma 1.5, of SynSin's evaluation). By default SSIM is
  computed as SynSin's official evaluation computes it: a same-size SSIM map on zero-padded images,
  averaged over every pixel (see `ssim`). ``padding="valid"`` gives scikit-image's value instead:
  `psnr` and ``ssim(..., padding="valid")`` match ``skimage.metrics.peak_signal_noise_ratio`` and
  ``skimage.metrics.structural_similarity(gaussian_weights=True, sigma=1.5,
  use_sample_covariance=False, data_range=1, channel_axis=-1)``.
* Masked variants (``mask=``) for SynSin's Vis / InVis protocol (SynSin Sec. 4.3, Table 1): the
  target pixels visible in the input view (e.g. `nvs_jax.render.warp.visibility_mask`) and the
  rest. `image_metrics` gives Both / Vis / InVis at once. Any boolean ``[..., H, W]`` mask works;
  with the default padding every pixel the mask names counts, border pixels included, and an
  all-true mask gives the unmasked value (Both), for PSNR and SSIM alike.
* `depth_errors` — AbsRel, RMSE and the delta < 1.25^k accuracies against ground truth, raw or after
  per-image median scaling, over the pixels where the ground truth has a surface (depth > 0).
* `sliced_wasserstein_distance` — PGGAN's multi-scale SWD over Laplacian-pyramid patches (Karras et
  al. 2018, Sec. 5); it needs no pretrained network.
* `frechet_distance` / `kernel_distance` on features, and `fid` / `kid` on images with a feature
  network passed in (Heusel et al. 2017; Bińkowski et al. 2018; RGBD-GAN Table 1 reports FID). No
  network ships with nvs_jax; see `fid` for how to pass one loaded from local weights.

Undefined values are NaN, never an exception inside a trace: a masked metric over an empty mask, a
depth error on an image with no ground-truth surface. Aggregate per-example values with
``jnp.nanmean`` and report how many were defined. Identical images give PSNR = +inf.
"""

from __future__ import annotations

import functools
import math
from typing import Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "psnr",
    "ssim",
    "ssim_map",
    "gaussian_window",
    "image_metrics",
    "DepthErrors",
    "depth_errors",
    "masked_median",
    "laplacian_pyramid",
    "SWDDraws",
    "swd_draws",
    "extract_patches",
    "normalize_descriptors",
    "sliced_wasserstein",
    "sliced_wasserstein_distance",
    "frechet_distance",
    "kernel_distance",
    "kernel_distance_subsets",
    "kid_subset_indices",
    "extract_features",
    "fid",
    "kid",
]

_HIGHEST = jax.lax.Precision.HIGHEST  # no TF32 / bf16 passes for float32 matmuls on accelerators

# SSIM constants of Wang et al. 2004 (K1, K2) and the Gaussian window: sigma 1.5 and radius 5, i.e.
# 11 taps (SynSin's evaluation builds 11 taps directly; scikit-image truncates at 3.5 sigma, which gives
# radius int(3.5 * 1.5 + 0.5) = 5: the same window).
SSIM_K1 = 0.01
SSIM_K2 = 0.03
SSIM_SIGMA = 1.5
SSIM_RADIUS = 5
SSIM_PADDINGS = ("zero", "valid", "reflect")


# --------------------------------------------------------------------------------------------------
# Validation and dtype helpers


def _float_dtype(*arrays) -> jnp.dtype:
    """float64 when any input is float64 (only possible with x64 enabled), float32 otherwise."""
    for a in arrays:
        if jnp.asarray(a).dtype == jnp.float64:
            return jnp.dtype(jnp.float64)
    return jnp.dtype(jnp.float32)


def _check_images(pred, target, *, min_size: int = 1) -> tuple[jax.Array, jax.Array]:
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
    dtype = _float_dtype(pred, target)
    return pred.astype(dtype), target.astype(dtype)


def _check_mask(mask, shape: Sequence[int], name: str = "mask") -> jax.Array:
    mask = jnp.asarray(mask)
    if mask.dtype != jnp.bool_:
        raise ValueError(f"{name} must be boolean, got dtype {mask.dtype}")
    if tuple(mask.shape) != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got {tuple(mask.shape)}")
    return mask


def _sort_last(x):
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


def _masked_mean(values, mask, axes):
    """Mean of ``values`` over ``axes`` where ``mask``; NaN where the mask is empty."""
    w = mask.astype(values.dtype)
    total = jnp.sum(values * w, axis=axes)
    count = jnp.sum(w, axis=axes)
    return jnp.where(count > 0, total / jnp.maximum(count, 1), jnp.nan)


# --------------------------------------------------------------------------------------------------
# PSNR


@functools.partial(jax.jit, static_argnames=("data_range",))
def psnr(pred, target, mask=None, *, data_range: float = 1.0):
    """Peak signal-to-noise ratio in dB, ``10 log10(data_range² / MSE)``; batched over ``...``.

    Args:
      pred, target: ``[..., H, W, C]`` float images in [0, data_range].
      mask: optional boolean ``[..., H, W]``. Without it the MSE is the mean over all H·W·C values
        (``skimage.metrics.peak_signal_noise_ratio``). With it the MSE is the mean squared error over
        the masked pixels and all their channels, ``Σ_p m_p Σ_c (x - y)² / (C Σ_p m_p)``: the PSNR of
        the masked pixels alone, so an all-true mask gives the unmasked PSNR.
      data_range: the peak value (1 for images in [0, 1]).

    Returns:
      ``[...]`` PSNR per image. +inf where the images agree exactly (on the mask; the gradient is not
      finite there), NaN where the mask is empty. The gradient is zero at every pixel outside the mask.
    """
    pred, target = _check_images(pred, target)
    sq = jnp.square(pred - target)
    if mask is None:
        mse = jnp.mean(sq, axis=(-3, -2, -1))
    else:
        mask = _check_mask(mask, pred.shape[:-1])
        mse = _masked_mean(jnp.mean(sq, axis=-1), mask, (-2, -1))
    return 10.0 * jnp.log10(data_range**2 / mse)


# --------------------------------------------------------------------------------------------------
# SSIM


def gaussian_window(sigma: float = SSIM_SIGMA, radius: int = SSIM_RADIUS) -> np.ndarray:
    """The normalised 1D Gaussian taps ``[2·radius + 1]`` (float64), as ``scipy.ndimage`` builds them."""
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    w = np.exp(-0.5 * (x / sigma) ** 2)
    return w / w.sum()


def _correlate_valid(x, taps: tuple[float, ...], axis: int):
    n = x.shape[axis] - len(taps) + 1
    out = None
    for k, t in enumerate(taps):
        term = jax.lax.slice_in_dim(x, k, k + n, axis=axis) * jnp.asarray(t, x.dtype)
        out = term if out is None else out + term
    return out


@functools.partial(jax.custom_vjp, nondiff_argnums=(1, 2))
def _filter_valid(x, taps: tuple[float, ...], axis: int):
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


_filter_valid.defvjp(_filter_valid_fwd, _filter_valid_bwd)


def _gaussian_blur(x, taps: np.ndarray, *, padding: str):
    """Separable Gaussian over the (H, W) axes -3, -2 of ``[..., H, W, C]``.

    ``"valid"`` returns the fully covered region ``[..., H - 2r, W - 2r, C]``. ``"reflect"`` and
    ``"zero"`` pad by ``r`` first and return ``[..., H, W, C]``: ``"reflect"`` with scipy's
    ``mode='reflect'`` (half-sample symmetric, numpy's ``'symmetric'``), as scikit-image's full SSIM
    map does; ``"zero"`` with zeros, as a zero-padded ``conv2d`` does.
    """
    if padding != "valid":
        r = (taps.size - 1) // 2
        widths = [(0, 0)] * (x.ndim - 3) + [(r, r), (r, r), (0, 0)]
        x = jnp.pad(x, widths, mode="symmetric" if padding == "reflect" else "constant")
    taps = tuple(float(t) for t in taps)
    return _filter_valid(_filter_valid(x, taps, -3), taps, -2)


def _window_mass(size: int, taps: np.ndarray) -> np.ndarray:
    """``[size]`` float64: the sum of the taps that land inside ``[0, size)`` at each output position
    of a centred 1D window; exactly 1 where the whole window lies inside."""
    r = (taps.size - 1) // 2
    mass = np.ones(size)
    for i in range(size):
        lo, hi = max(0, r - i), min(taps.size, size - i + r)
        if lo > 0 or hi < taps.size:
            mass[i] = taps[lo:hi].sum()
    return mass


def _check_padding(padding: str, allowed: Sequence[str] = SSIM_PADDINGS) -> None:
    if padding not in allowed:
        raise ValueError(f"padding must be one of {tuple(allowed)}, got {padding!r}")


@functools.partial(jax.jit, static_argnames=("padding", "data_range"))
def ssim_map(pred, target, *, padding: str = "zero", data_range: float = 1.0):
    """Per-pixel, per-channel SSIM (Wang et al. 2004 Eq. 13) with the 11-tap Gaussian window.

    Local statistics are Gaussian-weighted means, second moments and the cross moment, with the
    variances and covariance in population form (E[x²] − E[x]², scikit-image's
    ``use_sample_covariance=False``); C1 = (0.01 L)², C2 = (0.03 L)², L = data_range.

    Args:
      pred, target: ``[..., H, W, C]`` float images (H, W ≥ 11 unless ``padding="zero"``).
      padding: how windows that reach outside the image are handled.

        * ``"zero"`` — ``[..., H, W, C]``, SynSin's evaluation: every weighted sum is taken over the
          zero-padded images, so the taps outside the image see zeros and are not renormalised
          (near the border the local mean is shrunk towards 0 and both images share the step to 0).
          Any size works, even one smaller than the window.
        * ``"valid"`` — ``[..., H - 10, W - 10, C]``: only the pixels whose window lies inside the
          image, the region scikit-image averages.
        * ``"reflect"`` — ``[..., H, W, C]`` on reflect-padded images, equal to scikit-image's
          ``full=True`` map.

    Batched over ``...``.
    """
    _check_padding(padding)
    taps = gaussian_window(SSIM_SIGMA, SSIM_RADIUS)
    pred, target = _check_images(pred, target, min_size=1 if padding == "zero" else taps.size)
    # Variances and the covariance are invariant to a constant shift of either image; removing each
    # image's mean first keeps E[x²] − E[x]² from cancelling catastrophically in float32.
    cx = jax.lax.stop_gradient(jnp.mean(pred, axis=(-3, -2), keepdims=True))
    cy = jax.lax.stop_gradient(jnp.mean(target, axis=(-3, -2), keepdims=True))
    x = pred - cx
    y = target - cy
    stacked = jnp.stack([x, y, x * x, y * y, x * y], axis=0)
    mx, my, mxx, myy, mxy = _gaussian_blur(stacked, taps, padding=padding)
    vx = mxx - mx * mx
    vy = myy - my * my
    vxy = mxy - mx * my
    ux = mx + cx
    uy = my + cy
    if padding == "zero":
        # Zero padding pads the original images with 0, which is -c for the shifted ones; the shift
        # is undone exactly through the window mass W inside the image (Σ of the taps that land
        # inside): with x = x' + c, E_W[x] = E_W[x'] + cW and
        #   E_W[x²] − E_W[x]² = (E_W[x'²] − E_W[x']²) + (1 − W)(2c E_W[x'] + c²W),
        #   E_W[xy] − E_W[x] E_W[y] = (E_W[x'y'] − E_W[x'] E_W[y'])
        #                             + (1 − W)(c_y E_W[x'] + c_x E_W[y'] + c_x c_y W).
        # 1 − W is exactly 0 wherever the window lies inside, so the interior is the "valid" map.
        h, w = pred.shape[-3:-1]
        mass = np.outer(_window_mass(h, taps), _window_mass(w, taps))[:, :, None]
        lead = (1,) * (pred.ndim - 3)
        m = jnp.asarray(mass.reshape(lead + mass.shape), pred.dtype)
        outside = jnp.asarray((1.0 - mass).reshape(lead + mass.shape), pred.dtype)
        ux = mx + cx * m
        uy = my + cy * m
        vx = vx + outside * (2.0 * cx * mx + cx * cx * m)
        vy = vy + outside * (2.0 * cy * my + cy * cy * m)
        vxy = vxy + outside * (cy * mx + cx * my + cx * cy * m)
    c1 = (SSIM_K1 * data_range) ** 2
    c2 = (SSIM_K2 * data_range) ** 2
    num = (2.0 * ux * uy + c1) * (2.0 * vxy + c2)
    den = (ux * ux + uy * uy + c1) * (vx + vy + c2)
    return num / den


def _crop_mask(mask):
    r = SSIM_RADIUS
    return mask[..., r : mask.shape[-2] - r, r : mask.shape[-1] - r]


def _mean_ssim(s, mask, padding: str):
    """Mean of the channel-averaged map ``s`` ``[..., H', W']`` over all pixels or over ``mask``."""
    if mask is None:
        return jnp.mean(s, axis=(-2, -1))
    if padding == "valid":
        mask = _crop_mask(mask)
    return _masked_mean(s, mask, (-2, -1))


@functools.partial(jax.jit, static_argnames=("padding", "data_range"))
def ssim(pred, target, mask=None, *, padding: str = "zero", data_range: float = 1.0):
    """Mean structural similarity, SynSin's setting (11-tap Gaussian, sigma 1.5); batched over ``...``.

    ``padding="zero"`` (default) is SynSin's official evaluation (``evaluation/metrics.py``, which
    calls the pytorch-ssim port in ``models/losses/ssim.py``). There the 2D window is the outer
    product of 11 normalised Gaussian taps with sigma 1.5; the local means and the second and cross
    moments are per-channel (depthwise) convolutions with 5 pixels of zero padding, so the SSIM map
    has the image's size, and taps outside the image see zeros, without renormalisation; variance
    and covariance are E[x²] − μ² and E[xy] − μ_x μ_y; C1 = 0.01², C2 = 0.03² (images in [0, 1]).
    Without a mask the score is the mean of that map over pixels and channels. With a mask the map
    is averaged over channels, summed over the masked pixels and divided by their count — every pixel
    the mask names counts, border pixels included. This function computes exactly that (`ssim_map`
    with ``padding="zero"``), so an all-true mask gives the unmasked value, as for `psnr`. One
    departure: the official code divides by max(count, 1), so an empty mask scores 0 and enters the
    average; here it is NaN, to be left out and counted.

    Zero padding raises the SSIM of border pixels (both images share the step to 0 there, which the
    structure term rewards), and the border's share grows as the image shrinks: 29 % of the pixels lie
    within 5 px of the edge at 64², 7.7 % at 256². A mask that concentrates at the border (InVis, for
    a camera that moves sideways) is affected most.

    A masked pixel's SSIM depends on ``pred`` and ``target`` within 5 px (Chebyshev) of it, masked or
    not: the mask chooses where the map is averaged, not which pixels the windows see. SSIM is a
    statistic of a neighbourhood, and this is the mean of the per-pixel index over the region.

    ``padding="valid"`` is scikit-image's value: the mean over the pixels whose window lies inside the
    image, exactly ``skimage.metrics.structural_similarity(gaussian_weights=True, sigma=1.5,
    use_sample_covariance=False, data_range=1, channel_axis=-1)``, which leaves out a 5-pixel border;
    with a mask, the masked pixels in that region (NaN where none is). The two agree on the interior
    and differ by the border's share: values are comparable with SynSin's published ones only with
    ``"zero"``, with scikit-image's (and papers that use it) only with ``"valid"``.

    Args:
      pred, target: ``[..., H, W, C]`` float images in [0, data_range] (H, W ≥ 11 for ``"valid"``).
      mask: optional boolean ``[..., H, W]``.
      padding: ``"zero"`` or ``"valid"``.

    Returns:
      ``[...]`` SSIM per image; 1 for identical images; NaN where the mask is empty.
    """
    _check_padding(padding, ("zero", "valid"))
    pred, target = _check_images(pred, target, min_size=1 if padding == "zero" else 2 * SSIM_RADIUS + 1)
    if mask is not None:
        mask = _check_mask(mask, pred.shape[:-1])
    s = jnp.mean(ssim_map(pred, target, padding=padding, data_range=data_range), axis=-1)
    return _mean_ssim(s, mask, padding)


@functools.partial(jax.jit, static_argnames=("padding", "data_range"))
def image_metrics(pred, target, vis_mask=None, *, padding: str = "zero",
                  data_range: float = 1.0) -> dict[str, jax.Array]:
    """SynSin's table of image metrics: PSNR and SSIM on Both / Vis / InVis; batched over ``...``.

    Args:
      pred, target: ``[..., H, W, C]`` float images in [0, data_range] (H, W ≥ 11 for ``"valid"``).
      vis_mask: optional boolean ``[..., H, W]``, True on the target pixels visible in the input view
        (SynSin: the input's ground-truth depth z-buffer-splatted into the target and dilated 3×3);
        InVis is its complement.
      padding: SSIM's border handling, see `ssim`. With ``"zero"`` (SynSin's evaluation) Vis and InVis
        partition the pixels that Both averages, for SSIM as for PSNR.

    Returns:
      ``{"psnr", "ssim"}`` (Both), plus ``"psnr_vis", "psnr_invis", "ssim_vis", "ssim_invis"`` when a
      mask is given; each ``[...]``, with the NaN / inf conventions of `psnr` and `ssim`. The SSIM map
      is computed once.
    """
    _check_padding(padding, ("zero", "valid"))
    pred, target = _check_images(pred, target, min_size=1 if padding == "zero" else 2 * SSIM_RADIUS + 1)
    out = {"psnr": psnr(pred, target, data_range=data_range)}
    s = jnp.mean(ssim_map(pred, target, padding=padding, data_range=data_range), axis=-1)
    out["ssim"] = _mean_ssim(s, None, padding)
    if vis_mask is not None:
        vis_mask = _check_mask(vis_mask, pred.shape[:-1], "vis_mask")
        for name, m in (("vis", vis_mask), ("invis", ~vis_mask)):
            out[f"psnr_{name}"] = psnr(pred, target, m, data_range=data_range)
            out[f"ssim_{name}"] = _mean_ssim(s, m, padding)
    return out


# --------------------------------------------------------------------------------------------------
# Depth errors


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
    mask = _check_mask(mask, values.shape)
    flat = values.reshape(values.shape[:-2] + (-1,))
    valid = mask.reshape(flat.shape)
    srt = _sort_last(jnp.where(valid, flat, jnp.inf))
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
    dtype = _float_dtype(pred, target)
    pred = pred.astype(dtype)
    target = target.astype(dtype)
    valid = (target > 0) & jnp.isfinite(target)
    if mask is not None:
        valid = valid & _check_mask(mask, pred.shape)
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
    abs_rel = _masked_mean(jnp.abs(err) / safe_gt, valid, axes)
    rmse = jnp.sqrt(_masked_mean(jnp.square(err), valid, axes))
    deltas = []
    for k in (1, 2, 3):
        t = 1.25**k
        # max(d/d*, d*/d) < t without dividing by d, so d <= 0 simply fails.
        ok = (pred < t * safe_gt) & (safe_gt < t * pred)
        deltas.append(_masked_mean(ok.astype(dtype), valid, axes))
    nan_scale = jnp.isnan(scale)
    abs_rel, rmse, *deltas = [jnp.where(nan_scale, jnp.nan, v) for v in (abs_rel, rmse, *deltas)]
    return DepthErrors(abs_rel, rmse, deltas[0], deltas[1], deltas[2], scale)


# --------------------------------------------------------------------------------------------------
# Sliced Wasserstein distance over Laplacian-pyramid patches (PGGAN, Karras et al. 2018, Sec. 5)

_BINOMIAL5 = np.array([1.0, 4.0, 6.0, 4.0, 1.0]) / 16.0


def _blur5(x, taps: np.ndarray):
    """Separable 5-tap filter over axes -3, -2 of ``[..., H, W, C]`` with numpy ``'reflect'`` padding
    (mirror about the edge pixel, as OpenCV's pyrDown / pyrUp default)."""
    widths = [(0, 0)] * (x.ndim - 3) + [(2, 2), (2, 2), (0, 0)]
    x = jnp.pad(x, widths, mode="reflect")
    taps = tuple(float(t) for t in taps)
    return _filter_valid(_filter_valid(x, taps, -3), taps, -2)


def _pyr_down(x):
    return _blur5(x, _BINOMIAL5)[..., ::2, ::2, :]


def _pyr_up(x, shape_hw: tuple[int, int]):
    h, w = shape_hw
    up = jnp.zeros(x.shape[:-3] + (h, w, x.shape[-1]), x.dtype)
    up = up.at[..., ::2, ::2, :].set(x)
    return _blur5(up, 2.0 * _BINOMIAL5)  # ×4 in 2D restores the mean lost to the inserted zeros


def _num_levels(h: int, w: int, min_resolution: int) -> int:
    n = 1
    while min(h, w) // 2 >= min_resolution:
        h, w = (h + 1) // 2, (w + 1) // 2
        n += 1
    return n


@functools.partial(jax.jit, static_argnames=("num_levels",))
def laplacian_pyramid(images, num_levels: int) -> list[jax.Array]:
    """Laplacian pyramid of ``[..., H, W, C]`` images, finest level first; batched over ``...``.

    Gaussian levels G_0 = images, G_{l+1} = (binomial [1 4 6 4 1]/16 blur of G_l)[::2, ::2]
    (reflect padding, size ceil(H/2)); Laplacian levels L_l = G_l − up(G_{l+1}) where ``up`` inserts
    zeros and blurs with 4× the binomial kernel; the last level is the coarsest Gaussian level, so
    the pyramid sums back to the image exactly.
    """
    images = jnp.asarray(images)
    if images.ndim < 3:
        raise ValueError(f"images must have shape [..., H, W, C], got {images.shape}")
    if num_levels < 1:
        raise ValueError(f"num_levels must be >= 1, got {num_levels}")
    gauss = [images]
    for _ in range(num_levels - 1):
        gauss.append(_pyr_down(gauss[-1]))
    lap = [g - _pyr_up(gn, g.shape[-3:-1]) for g, gn in zip(gauss[:-1], gauss[1:])]
    return lap + [gauss[-1]]


class SWDDraws(NamedTuple):
    """The random draws of one `sliced_wasserstein_distance` call.

    positions_a, positions_b: int32 ``[L, N, P, 2]`` top-left (row, col) patch corners per level.
    directions: ``[L, R, num_projections, patch_size² · C]`` unit vectors, R repeats per level.
    """

    positions_a: jax.Array
    positions_b: jax.Array
    directions: jax.Array


@functools.partial(
    jax.jit,
    static_argnames=("num_images", "patches_per_image", "level_sizes", "patch_size", "num_projections",
                     "num_repeats", "channels", "dtype"),
)
def swd_draws(key, *, num_images: int, patches_per_image: int, level_sizes, patch_size: int,
              num_projections: int, num_repeats: int, channels: int, dtype=jnp.float32) -> SWDDraws:
    """All random numbers of `sliced_wasserstein_distance`, from one draw of ``key``.

    ``u = jax.random.uniform(key, [S], minval=nextafter(−1, 0), maxval=1)`` is split, in order, into
    the corners of set a, of set b and the directions. A corner at a level of size (h, w) is
    ``floor((u + 1) / 2 · (h − patch_size + 1))`` (uniform over the valid corners); a direction is a
    normalised vector of ``sqrt(2) erfinv(u)`` (standard normal), i.e. uniform on the sphere. One
    random-number kernel instead of one per level and set keeps compilation short.

    ``level_sizes``: a tuple of L ``(h, w)`` pyramid level sizes. Returns `SWDDraws`.
    """
    level_sizes = tuple((int(h), int(w)) for h, w in level_sizes)
    for h, w in level_sizes:
        if patch_size > min(h, w):
            raise ValueError(f"patch_size {patch_size} exceeds the pyramid level size {(h, w)}")
    num_levels = len(level_sizes)
    pos_shape = (num_levels, num_images, patches_per_image, 2)
    dir_shape = (num_levels, num_repeats, num_projections, patch_size * patch_size * channels)
    n_pos, n_dir = math.prod(pos_shape), math.prod(dir_shape)
    lo = float(np.nextafter(np.array(-1.0, np.dtype(dtype)), np.array(0.0, np.dtype(dtype))))
    u = jax.random.uniform(key, (2 * n_pos + n_dir,), dtype, minval=lo, maxval=1.0)
    span = jnp.asarray([[h - patch_size + 1, w - patch_size + 1] for h, w in level_sizes], jnp.int32)
    span = span[:, None, None, :]

    def corners(v):
        pos = jnp.floor(0.5 * (v.reshape(pos_shape) + 1.0) * span.astype(dtype)).astype(jnp.int32)
        return jnp.minimum(pos, span - 1)

    g = math.sqrt(2.0) * jax.scipy.special.erfinv(u[2 * n_pos :]).reshape(dir_shape)
    dirs = g / jnp.linalg.norm(g, axis=-1, keepdims=True)
    return SWDDraws(corners(u[:n_pos]), corners(u[n_pos : 2 * n_pos]), dirs)


@functools.partial(jax.jit, static_argnames=("patch_size",))
def extract_patches(images, positions, patch_size: int):
    """Descriptors ``[N·P, patch_size² · C]`` from ``images`` ``[N, H, W, C]`` at ``positions``
    ``[N, P, 2]`` (top-left row, col); each descriptor is the patch flattened in (row, col, channel)
    order. Unbatched over sets: N is the image axis of one set."""
    c = images.shape[-1]

    def one_image(img, pos):
        def one_patch(p):
            return jax.lax.dynamic_slice(img, (p[0], p[1], 0), (patch_size, patch_size, c)).reshape(-1)

        return jax.vmap(one_patch)(pos)

    desc = jax.vmap(one_image)(images, positions)
    return desc.reshape(-1, desc.shape[-1])


@functools.partial(jax.jit, static_argnames=("channels",))
def normalize_descriptors(desc, channels: int, stats=None):
    """Zero mean and unit standard deviation per colour channel over all descriptors and patch
    positions (PGGAN Sec. 5). ``desc``: ``[M, S · C]`` in (…, channel) order. ``stats`` (a
    ``(mean [C], std [C])`` pair) normalises with given statistics instead of those of ``desc``; a
    channel with zero spread is left unscaled."""
    d = desc.reshape(desc.shape[0], -1, channels)
    if stats is None:
        mean = jnp.mean(d, axis=(0, 1))
        std = jnp.std(d, axis=(0, 1))
    else:
        mean, std = stats
    std = jnp.where(std > 0, std, 1.0)
    return ((d - mean[None, None, :]) / std[None, None, :]).reshape(desc.shape)


@jax.jit
def sliced_wasserstein(desc_a, desc_b, directions):
    """Sliced 1-Wasserstein distance between two equal-size point sets along given directions.

    For each unit direction θ the 1D distance between the projected sets is the mean absolute
    difference of the sorted projections (the exact W1 between two empirical measures of M points);
    the result is its mean over the directions.

    Args:
      desc_a, desc_b: ``[M, F]``. directions: ``[P, F]`` unit vectors.
    Returns: scalar.
    """
    if desc_a.shape != desc_b.shape:
        raise ValueError(f"desc_b must have the shape of desc_a {desc_a.shape}, got {desc_b.shape}")
    pa = _sort_last(jnp.matmul(directions, desc_a.T, precision=_HIGHEST))  # [P, M]
    pb = _sort_last(jnp.matmul(directions, desc_b.T, precision=_HIGHEST))
    return jnp.mean(jnp.abs(pa - pb))


def sliced_wasserstein_distance(
    images_a,
    images_b,
    *,
    key,
    patches_per_image: int = 128,
    patch_size: int = 7,
    num_projections: int = 128,
    num_repeats: int = 4,
    min_resolution: int = 16,
    num_levels: int | None = None,
    normalize: str = "separate",
):
    """PGGAN's multi-scale sliced Wasserstein distance between two image sets (no network needed).

    Karras et al. 2018 ("Progressive growing of GANs"), Sec. 5: build a Laplacian pyramid of every
    image (`laplacian_pyramid`, from full resolution down to ``min_resolution``; PGGAN: 16²), draw
    ``patches_per_image`` random ``patch_size``² neighbourhoods per image and level (PGGAN: 128 of
    7×7), normalise each level's descriptors per colour channel, and average the sliced Wasserstein
    distance over ``num_repeats`` draws of ``num_projections`` random directions (the defaults, 4 ×
    128, give PGGAN's 512 projections). Low values mean the local structure at that scale is
    distributed alike; PGGAN reports the values × 10³, over 16384 images per set.

    ``normalize="separate"`` (PGGAN) normalises each set with its own statistics, so the distance
    ignores a global change of per-channel mean or contrast of a level; ``"joint"`` uses the pooled
    statistics of both sets, so such a change counts.

    Randomness: every patch corner and direction comes from `swd_draws` ``(key, ...)``, so a call is
    reproducible from ``key`` and its draws can be inspected. The two sets get independent patch
    corners, so identical sets score near zero, not exactly zero: the remainder is sampling noise and
    shrinks as ``patches_per_image`` grows.

    Args:
      images_a, images_b: ``[N, H, W, C]`` float image sets of the same shape (equal N keeps every
        1D distance an exact sorted matching; subsample the larger set first).
      key: a ``jax.random`` key.

    Returns:
      ``[L]`` distance per pyramid level, finest first; ``.mean()`` is PGGAN's "avg".
      Memory per level is about ``N · patches_per_image · num_projections`` floats per set.
    """
    images_a = jnp.asarray(images_a)
    images_b = jnp.asarray(images_b)
    if images_a.ndim != 4:
        raise ValueError(f"images_a must have shape [N, H, W, C], got {images_a.shape}")
    if images_b.shape != images_a.shape:
        raise ValueError(f"images_b must have the shape of images_a {images_a.shape}, got {images_b.shape}")
    if normalize not in ("separate", "joint"):
        raise ValueError(f"normalize must be 'separate' or 'joint', got {normalize!r}")
    dtype = _float_dtype(images_a, images_b)
    images_a = images_a.astype(dtype)
    images_b = images_b.astype(dtype)
    n, h, w, c = images_a.shape
    if num_levels is None:
        num_levels = _num_levels(h, w, min_resolution)
    sizes = [(h, w)]
    for _ in range(num_levels - 1):
        sizes.append(((sizes[-1][0] + 1) // 2, (sizes[-1][1] + 1) // 2))
    # The draws are a separate jitted call, so their compilation is shared by every call (and every
    # normalisation mode) with the same sizes.
    draws = swd_draws(
        key, num_images=n, patches_per_image=patches_per_image, level_sizes=tuple(sizes), patch_size=patch_size,
        num_projections=num_projections, num_repeats=num_repeats, channels=c, dtype=dtype,
    )
    return _swd_from_draws(images_a, images_b, draws, num_levels=num_levels, patch_size=patch_size,
                           normalize=normalize)


@functools.partial(jax.jit, static_argnames=("num_levels", "patch_size", "normalize"))
def _swd_from_draws(images_a, images_b, draws: SWDDraws, *, num_levels: int, patch_size: int, normalize: str):
    c = images_a.shape[-1]
    pyr_a = laplacian_pyramid(images_a, num_levels)
    pyr_b = laplacian_pyramid(images_b, num_levels)
    pos_a, pos_b, dirs = draws
    out = []
    for level, (la, lb) in enumerate(zip(pyr_a, pyr_b)):
        da = extract_patches(la, pos_a[level], patch_size)
        db = extract_patches(lb, pos_b[level], patch_size)
        if normalize == "separate":
            da, db = normalize_descriptors(da, c), normalize_descriptors(db, c)
        else:
            pooled = jnp.concatenate([da, db], axis=0).reshape(-1, c)
            stats = (jnp.mean(pooled, axis=0), jnp.std(pooled, axis=0))
            da, db = normalize_descriptors(da, c, stats), normalize_descriptors(db, c, stats)
        # lax.map keeps one repeat's projections in memory at a time.
        per_repeat = jax.lax.map(lambda d, da=da, db=db: sliced_wasserstein(da, db, d), dirs[level])
        out.append(jnp.mean(per_repeat))
    return jnp.stack(out)


# --------------------------------------------------------------------------------------------------
# FID and KID with a caller-supplied feature network


def _check_features(features_a, features_b):
    fa = jnp.asarray(features_a)
    fb = jnp.asarray(features_b)
    if fa.ndim != 2:
        raise ValueError(f"features_a must have shape [N, F], got {fa.shape}")
    if fb.ndim != 2 or fb.shape[1] != fa.shape[1]:
        raise ValueError(f"features_b must have shape [M, {fa.shape[1]}], got {fb.shape}")
    if fa.shape[0] < 2 or fb.shape[0] < 2:
        raise ValueError(f"need at least 2 samples per set, got {fa.shape[0]} and {fb.shape[0]}")
    dtype = _float_dtype(fa, fb)
    return fa.astype(dtype), fb.astype(dtype)


def _sqrt_psd(m):
    lam, u = jnp.linalg.eigh(m)
    return jnp.matmul(u * jnp.sqrt(jnp.maximum(lam, 0.0))[None, :], u.T, precision=_HIGHEST)


@jax.jit
def frechet_distance(features_a, features_b):
    """Fréchet distance between Gaussians fitted to two feature sets (Heusel et al. 2017, "FID").

    ``|μ_a − μ_b|² + Tr(Σ_a + Σ_b − 2 (Σ_a Σ_b)^{1/2})`` with unbiased (N − 1) covariances. The trace
    of the matrix square root is computed as ``Σ sqrt(eig(Σ_a^{1/2} Σ_b Σ_a^{1/2}))`` — the same
    eigenvalues as Σ_a Σ_b, but of a symmetric PSD matrix, so no complex arithmetic. For published-
    style FIDs (2048 features) compute under ``jax.enable_x64(True)`` with float64 features.

    Args: features_a ``[N, F]``, features_b ``[M, F]``. Returns: scalar.
    """
    fa, fb = _check_features(features_a, features_b)
    mu_a, mu_b = jnp.mean(fa, axis=0), jnp.mean(fb, axis=0)
    xa, xb = fa - mu_a[None, :], fb - mu_b[None, :]
    cov_a = jnp.matmul(xa.T, xa, precision=_HIGHEST) / (fa.shape[0] - 1)
    cov_b = jnp.matmul(xb.T, xb, precision=_HIGHEST) / (fb.shape[0] - 1)
    sa = _sqrt_psd(cov_a)
    inner = jnp.matmul(jnp.matmul(sa, cov_b, precision=_HIGHEST), sa, precision=_HIGHEST)
    inner = 0.5 * (inner + inner.T)
    tr_sqrt = jnp.sum(jnp.sqrt(jnp.maximum(jnp.linalg.eigvalsh(inner), 0.0)))
    return jnp.sum(jnp.square(mu_a - mu_b)) + jnp.trace(cov_a) + jnp.trace(cov_b) - 2.0 * tr_sqrt


def _poly_kernel(x, y):
    return (jnp.matmul(x, y.T, precision=_HIGHEST) / x.shape[-1] + 1.0) ** 3


@jax.jit
def _mmd2_full(x, y):
    return _mmd2_unbiased(x, y)


def _mmd2_unbiased(x, y):
    m, n = x.shape[0], y.shape[0]
    kxx, kyy, kxy = _poly_kernel(x, x), _poly_kernel(y, y), _poly_kernel(x, y)
    sxx = (jnp.sum(kxx) - jnp.trace(kxx)) / (m * (m - 1))
    syy = (jnp.sum(kyy) - jnp.trace(kyy)) / (n * (n - 1))
    return sxx + syy - 2.0 * jnp.mean(kxy)


@functools.partial(jax.jit, static_argnames=("num_a", "num_b", "num_subsets", "subset_size"))
def kid_subset_indices(key, *, num_a: int, num_b: int, num_subsets: int, subset_size: int):
    """Rows of each random subset, drawn without replacement: ``(idx_a, idx_b)``, int32
    ``[num_subsets, subset_size]`` each. From one draw ``u = jax.random.uniform(key, [S, N + M])``:
    ``idx_a = argsort(u[:, :N])[:, :subset_size]``, ``idx_b = argsort(u[:, N:])[:, :subset_size]``."""
    u = jax.random.uniform(key, (num_subsets, num_a + num_b))
    idx_a = jnp.argsort(u[:, :num_a], axis=-1)[:, :subset_size]
    idx_b = jnp.argsort(u[:, num_a:], axis=-1)[:, :subset_size]
    return idx_a.astype(jnp.int32), idx_b.astype(jnp.int32)


def kernel_distance_subsets(features_a, features_b, *, key, num_subsets: int = 100, subset_size: int = 1000):
    """Unbiased MMD² of `kernel_distance` on ``num_subsets`` random subsets (rows from
    `kid_subset_indices`): ``[num_subsets]``. A ``subset_size`` above the smaller set's size is
    lowered to it, as the common KID implementations do."""
    fa, fb = _check_features(features_a, features_b)
    if subset_size < 2 or num_subsets < 1:
        raise ValueError(f"subset_size must be >= 2 and num_subsets >= 1, got {subset_size} and {num_subsets}")
    idx = kid_subset_indices(key, num_a=fa.shape[0], num_b=fb.shape[0], num_subsets=num_subsets,
                             subset_size=min(subset_size, fa.shape[0], fb.shape[0]))
    return _mmd2_subsets(fa, fb, idx)


@jax.jit
def _mmd2_subsets(fa, fb, idx):
    return jax.lax.map(lambda ij: _mmd2_unbiased(fa[ij[0]], fb[ij[1]]), idx)


def kernel_distance(features_a, features_b, *, key=None, num_subsets: int = 100, subset_size: int | None = 1000):
    """Kernel distance (Bińkowski et al. 2018, "KID"): unbiased MMD² with the cubic polynomial kernel
    ``k(x, y) = (x·y / F + 1)³``.

    With ``key`` and ``subset_size``: the mean of `kernel_distance_subsets` (the usual protocol, 100
    subsets of 1000, or of the smaller set's size). With ``subset_size=None``: the exact unbiased
    estimate on the full sets, no key. Bińkowski et al. report the mean and the standard deviation
    over subsets; `kernel_distance_subsets` gives the per-subset values for the latter.

    Args: features_a ``[N, F]``, features_b ``[M, F]``. Returns: scalar (may be slightly negative).
    """
    fa, fb = _check_features(features_a, features_b)
    if subset_size is None:
        return _mmd2_full(fa, fb)
    if key is None:
        raise ValueError("key is required when subset_size is given (pass subset_size=None for the full sets)")
    return jnp.mean(kernel_distance_subsets(fa, fb, key=key, num_subsets=num_subsets, subset_size=subset_size))


def extract_features(images, feature_fn: Callable, *, batch_size: int = 64):
    """``feature_fn`` applied to ``images`` ``[N, H, W, C]`` in batches; returns ``[N, F]``.

    The last batch may be smaller; jit ``feature_fn`` yourself (it then compiles at most twice).
    """
    images = jnp.asarray(images)
    if images.ndim != 4:
        raise ValueError(f"images must have shape [N, H, W, C], got {images.shape}")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    feats = []
    for start in range(0, images.shape[0], batch_size):
        batch = images[start : start + batch_size]
        f = jnp.asarray(feature_fn(batch))
        if f.ndim != 2 or f.shape[0] != batch.shape[0]:
            raise ValueError(
                f"feature_fn must map [B, H, W, C] images to [B, F] features, got {f.shape} for {batch.shape}"
            )
        feats.append(f)
    return jnp.concatenate(feats, axis=0)


def fid(images_a, images_b, feature_fn: Callable, *, batch_size: int = 64):
    """FID between two image sets ``[N, H, W, C]`` / ``[M, H, W, C]`` under a given feature network.

    nvs_jax ships no network and downloads none, so ``feature_fn`` is any
    callable mapping a batch of images ``[B, H, W, C]`` in [0, 1] to features ``[B, F]`` (resizing and
    input normalisation are its job). To use local weights, load them and close over them, e.g. for a
    flax module whose parameters were saved with ``flax.serialization``::

        import flax.serialization
        with open("/path/to/inception_v3.msgpack", "rb") as f:
            params = flax.serialization.msgpack_restore(f.read())
        net = InceptionV3()                      # your flax port, pool3 output [B, 2048]
        feature_fn = jax.jit(lambda x: net.apply({"params": params}, x))
        score = fid(real, fake, feature_fn)

    A TorchScript file works too (``feature_fn`` may return NumPy)::

        net = torch.jit.load("/path/to/inception.pt").eval()

        def feature_fn(x):                       # [B, H, W, 3] -> [B, F]
            with torch.no_grad():
                return net(torch.from_numpy(np.array(x)).permute(0, 3, 1, 2)).numpy()

    Scores are comparable only between runs with the same network, image size and sample count.
    """
    return frechet_distance(
        extract_features(images_a, feature_fn, batch_size=batch_size),
        extract_features(images_b, feature_fn, batch_size=batch_size),
    )


def kid(images_a, images_b, feature_fn: Callable, *, key=None, num_subsets: int = 100,
        subset_size: int | None = 1000, batch_size: int = 64):
    """KID between two image sets under a given feature network; see `fid` for ``feature_fn`` and
    `kernel_distance` for the subset protocol."""
    return kernel_distance(
        extract_features(images_a, feature_fn, batch_size=batch_size),
        extract_features(images_b, feature_fn, batch_size=batch_size),
        key=key,
        num_subsets=num_subsets,
        subset_size=subset_size,
    )
