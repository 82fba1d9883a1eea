"""Image, depth and distribution metrics shared by every model's evaluation, one module per kind:
`image` (PSNR, SSIM, masked variants), `depth` (depth errors), `distribution` (SWD, FID, KID) and
`masks` (the argument checks and masked reductions they share). Everything is re-exported here.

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

from nvs_jax.metrics.depth import *  # noqa: F401,F403
from nvs_jax.metrics.distribution import *  # noqa: F401,F403
from nvs_jax.metrics.image import *  # noqa: F401,F403
from nvs_jax.metrics.image import SSIM_K1, SSIM_K2, SSIM_PADDINGS, SSIM_RADIUS, SSIM_SIGMA  # noqa: F401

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
