"""Image metrics: PSNR and SSIM (SynSin Sec. 4.1; SSIM of Wang et al. 2004, Eq. 13, with the 11-tap
Gaussian window, sigma 1.5, of SynSin's evaluation), whole-image or over a mask (SynSin's Vis / InVis
protocol), and `image_metrics` for Both / Vis / InVis at once. See `nvs_jax.metrics`."""

from __future__ import annotations

import functools
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from nvs_jax.metrics.masks import check_images, check_mask, filter_valid, masked_mean

__all__ = ["psnr", "ssim", "ssim_map", "gaussian_window", "image_metrics"]

# SSIM constants of Wang et al. 2004 (K1, K2) and the Gaussian window: sigma 1.5 and radius 5, i.e.
# 11 taps (SynSin's evaluation builds 11 taps directly; scikit-image truncates at 3.5 sigma, which gives
# radius int(3.5 * 1.5 + 0.5) = 5: the same window).
SSIM_K1 = 0.01
SSIM_K2 = 0.03
SSIM_SIGMA = 1.5
SSIM_RADIUS = 5
SSIM_PADDINGS = ("zero", "valid", "reflect")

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
    pred, target = check_images(pred, target)
    sq = jnp.square(pred - target)
    if mask is None:
        mse = jnp.mean(sq, axis=(-3, -2, -1))
    else:
        mask = check_mask(mask, pred.shape[:-1])
        mse = masked_mean(jnp.mean(sq, axis=-1), mask, (-2, -1))
    return 10.0 * jnp.log10(data_range**2 / mse)


# --------------------------------------------------------------------------------------------------
# SSIM


def gaussian_window(sigma: float = SSIM_SIGMA, radius: int = SSIM_RADIUS) -> np.ndarray:
    """The normalised 1D Gaussian taps ``[2·radius + 1]`` (float64), as ``scipy.ndimage`` builds them."""
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    w = np.exp(-0.5 * (x / sigma) ** 2)
    return w / w.sum()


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
    return filter_valid(filter_valid(x, taps, -3), taps, -2)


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
    pred, target = check_images(pred, target, min_size=1 if padding == "zero" else taps.size)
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
    return masked_mean(s, mask, (-2, -1))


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
    pred, target = check_images(pred, target, min_size=1 if padding == "zero" else 2 * SSIM_RADIUS + 1)
    if mask is not None:
        mask = check_mask(mask, pred.shape[:-1])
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
    pred, target = check_images(pred, target, min_size=1 if padding == "zero" else 2 * SSIM_RADIUS + 1)
    out = {"psnr": psnr(pred, target, data_range=data_range)}
    s = jnp.mean(ssim_map(pred, target, padding=padding, data_range=data_range), axis=-1)
    out["ssim"] = _mean_ssim(s, None, padding)
    if vis_mask is not None:
        vis_mask = check_mask(vis_mask, pred.shape[:-1], "vis_mask")
        for name, m in (("vis", vis_mask), ("invis", ~vis_mask)):
            out[f"psnr_{name}"] = psnr(pred, target, m, data_range=data_range)
            out[f"ssim_{name}"] = _mean_ssim(s, m, padding)
    return out
