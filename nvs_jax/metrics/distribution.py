"""Distribution distances between sets of images: PGGAN's multi-scale sliced Wasserstein distance over
Laplacian-pyramid patches (Karras et al. 2018, Sec. 5), and FID / KID on the features of a feature
network the caller passes in (Heusel et al. 2017; Bińkowski et al. 2018). See `nvs_jax.metrics`."""

from __future__ import annotations

import functools
import math
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from nvs_jax.metrics.masks import filter_valid, float_dtype, sort_last

__all__ = ["laplacian_pyramid", "SWDDraws", "swd_draws", "extract_patches", "normalize_descriptors", "sliced_wasserstein", "sliced_wasserstein_distance", "frechet_distance", "kernel_distance", "kernel_distance_subsets", "kid_subset_indices", "extract_features", "fid", "kid"]

_HIGHEST = jax.lax.Precision.HIGHEST  # no TF32 / bf16 passes for float32 matmuls on accelerators

# --------------------------------------------------------------------------------------------------
# Sliced Wasserstein distance over Laplacian-pyramid patches (PGGAN, Karras et al. 2018, Sec. 5)

_BINOMIAL5 = np.array([1.0, 4.0, 6.0, 4.0, 1.0]) / 16.0


def _blur5(x, taps: np.ndarray):
    """Separable 5-tap filter over axes -3, -2 of ``[..., H, W, C]`` with numpy ``'reflect'`` padding
    (mirror about the edge pixel, as OpenCV's pyrDown / pyrUp default)."""
    widths = [(0, 0)] * (x.ndim - 3) + [(2, 2), (2, 2), (0, 0)]
    x = jnp.pad(x, widths, mode="reflect")
    taps = tuple(float(t) for t in taps)
    return filter_valid(filter_valid(x, taps, -3), taps, -2)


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
    pa = sort_last(jnp.matmul(directions, desc_a.T, precision=_HIGHEST))  # [P, M]
    pb = sort_last(jnp.matmul(directions, desc_b.T, precision=_HIGHEST))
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
    dtype = float_dtype(images_a, images_b)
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
    dtype = float_dtype(fa, fb)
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
