"""RGBD warping, depth projection and RGBD-GAN's 3D consistency loss (RGBD-GAN Eq. 1-6).

An RGBD image seen from one camera predicts what a second camera sees: every pixel of the target
view is lifted with its own depth, moved into the source camera by the rigid transform of RGBD-GAN
Eq. 3 (``d p = K R p_world + K t``), projected, and the source image is sampled there ("warp"). The
same transform gives the depth a surface point has in the other camera ("projection", Eq. 4). The
3D loss (Eq. 5) compares an image with the other image warped into it, and the projected depth with
the other depth map warped into it, in both directions; Eq. 6 keeps generated depth above a floor.
SynSin's Vis/InVis evaluation masks come from the same geometry, splatted forward with a z-buffer.

Conventions are those of `nvs_jax.camera`: OpenCV camera frame, integer pixel centres, z-depth with
0 meaning "no surface", ``src_from_tgt`` maps target-frame points into the source frame.

Every function here is pure ``jnp``. The image functions are unbatched (one view; ``jax.vmap`` them
over a batch) unless their docstring says "batched over leading axes".

Numerics. Pixels without a surface (depth 0, negative or non-finite) and points that land at or
behind a camera's near plane are replaced by a harmless placeholder point *before* any division, so
the geometry never puts a NaN or Inf into values or gradients; such pixels are reported in the
validity mask and carry exactly zero gradient. The sampling coordinate of a warp is formed as the pixel centre plus the
reprojection displacement, which is exactly zero when the two cameras coincide: an identity
transform reproduces the image bit for bit and the consistency loss of two identical RGBD images
under identical poses is exactly 0, not a rounding residue. The displacement's gradient is that of
the plain reprojection.
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from nvs_jax import camera
from nvs_jax.checks import check_ndim as _check_ndim
from nvs_jax.render.sampling import _wider, bilinear_sample

__all__ = [
    "bilinear_sample",
    "backward_warp",
    "project_depth",
    "ConsistencyTerms",
    "rgbd_consistency_terms",
    "rgbd_consistency_loss",
    "depth_floor_penalty",
    "splat_depth_zbuffer",
    "dilate_mask",
    "visibility_mask",
]


# --------------------------------------------------------------------------------------------------
# Validation (shapes always; values only where `nvs_jax.camera` checks them on concrete arrays)


def _check_transform(t, name: str) -> None:
    camera.check_pose(t, name)


def _check_near(near) -> None:
    if not isinstance(near, jax.core.Tracer) and not float(near) > 0.0:
        raise ValueError(f"near must be > 0, got {near}")


# --------------------------------------------------------------------------------------------------
# Reprojection core


class _Reprojection(NamedTuple):
    uv: jax.Array  # [H, W, 2] where each target pixel lands in the other camera
    z: jax.Array  # [H, W] its depth in the other camera
    ok: jax.Array  # [H, W] bool: has a surface, finite, in front of the other camera's near plane


def _reproject(depth, k_tgt, k_src, src_from_tgt, self_from_tgt, near) -> _Reprojection:
    """Move every pixel of ``depth`` [H, W] (target view) into the source camera.

    ``self_from_tgt`` is the transform that would map the target frame to itself computed the same
    way as ``src_from_tgt`` (``None``: the exact identity). The coordinate is returned as
    pixel centre + (uv_src - uv_self) with the self term under stop_gradient: equal to the direct
    projection up to rounding, with its gradient, and exactly the pixel centre when the two
    transforms are equal.
    """
    h, w = depth.shape
    dtype = depth.dtype
    has_surface = jnp.isfinite(depth) & (depth > 0)
    # The placeholder depth 1 keeps every later step finite; those pixels are masked out below.
    d = jnp.where(has_surface, depth, 1.0)
    pts = camera.unproject_depth(d, k_tgt)  # [H, W, 3]
    p_src = camera.transform_points(src_from_tgt, pts)
    p_self = pts if self_from_tgt is None else camera.transform_points(self_from_tgt, pts)
    z = p_src[..., 2]
    ok = has_surface & jnp.all(jnp.isfinite(p_src), axis=-1) & (z > near)
    # Replace every point we will not use by one on the optical axis before dividing by z.
    axis_point = jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0], dtype), pts.shape)
    p_src = jnp.where(ok[..., None], p_src, axis_point)
    uv_src, z_src = camera.project(p_src, k_src)
    # The displacement form needs a self point that `camera.project` divides without clamping; a
    # self depth below ~1e-10 (an extreme depth map) falls back to the direct projection.
    self_ok = ok & jnp.all(jnp.isfinite(p_self), axis=-1) & (p_self[..., 2] > 1e-10)
    p_self = jnp.where(self_ok[..., None], p_self, axis_point)
    uv_self, z_self = camera.project(p_self, k_tgt)
    grid = camera.pixel_grid((h, w), dtype)
    uv = jnp.where(self_ok[..., None], grid + (uv_src - jax.lax.stop_gradient(uv_self)), uv_src)
    if self_from_tgt is None:
        z = z_src  # the self depth is d exactly, so the direct value is already exact
    else:
        # d and z_self are equal up to rounding, so both sit under stop_gradient: the derivative is
        # that of z_src alone.
        z = jnp.where(self_ok, jax.lax.stop_gradient(d - z_self) + z_src, z_src)
    return _Reprojection(uv, z, ok)


def _inside(uv, h: int, w: int):
    u, v = uv[..., 0], uv[..., 1]
    return (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)


# --------------------------------------------------------------------------------------------------
# Warp and projection


def backward_warp(src, depth_tgt, intrinsics, src_from_tgt, *, near: float = 1e-2, src_intrinsics=None):
    """The source image as the target camera sees it: RGBD-GAN's "warp" (Eq. 1 with Eq. 3).

    Unbatched (vmap it over a batch). Each target pixel (j, i) is unprojected with its depth
    ``depth_tgt[i, j]``, moved into the source frame by ``src_from_tgt``, projected with the source
    intrinsics and ``src`` is sampled there with `bilinear_sample` -- the semantics of kornia's
    ``warp_frame_depth`` -- plus a validity mask: the pixel has a surface (depth > 0 and finite), the
    point lies in front of the source camera (z > near) and projects inside the source image
    (0 <= u <= W_src - 1, 0 <= v <= H_src - 1). ``warped`` is 0 where not valid, and so are its
    gradients. Gradients flow to ``src``, ``depth_tgt`` and ``src_from_tgt``.

    Args:
      src: [H_src, W_src, C] source image (any size; its own intrinsics via ``src_intrinsics``).
      depth_tgt: [H, W] z-depth of the target view, 0 = no surface.
      intrinsics: [3, 3] target intrinsics (also the source's unless ``src_intrinsics`` is given).
      src_from_tgt: [4, 4] rigid transform, target camera frame -> source camera frame.
      near: points with source z <= near are invalid.
      src_intrinsics: optional [3, 3] intrinsics of the source camera.

    Returns:
      warped: [H, W, C] in ``src``'s dtype.
      valid: [H, W] bool.
    """
    h_s, w_s, _ = _check_ndim(src, 3, "src", "H, W, C")
    _check_ndim(depth_tgt, 2, "depth_tgt", "H, W")
    camera.check_intrinsics(intrinsics, "intrinsics")
    if src_intrinsics is not None:
        camera.check_intrinsics(src_intrinsics, "src_intrinsics")
    _check_transform(src_from_tgt, "src_from_tgt")
    _check_near(near)
    depth_tgt = jnp.asarray(depth_tgt)
    k_tgt = jnp.asarray(intrinsics, depth_tgt.dtype)
    k_src = k_tgt if src_intrinsics is None else jnp.asarray(src_intrinsics, depth_tgt.dtype)
    rep = _reproject(depth_tgt, k_tgt, k_src, jnp.asarray(src_from_tgt, depth_tgt.dtype), None, near)
    valid = rep.ok & _inside(rep.uv, h_s, w_s)
    warped = bilinear_sample(src, rep.uv)
    return jnp.where(valid[..., None], warped, 0.0).astype(warped.dtype), valid


def project_depth(depth, intrinsics, tgt_from_src):
    """RGBD-GAN's "projection" (Eq. 4 with Eq. 3): the depth each source pixel has in the target camera.

    Unbatched (vmap it over a batch). Pixel (j, i) of ``depth`` is unprojected, moved by
    ``tgt_from_src`` and its z-coordinate in the target frame is returned *at the source pixel* (no
    resampling), so it can be compared with the target depth map warped into the source view. Pixels
    without a surface (depth <= 0 or non-finite) give 0; points behind the target camera keep their
    (negative) z, which every consumer masks.

    Args:
      depth: [H, W] source z-depth, 0 = no surface.
      intrinsics: [3, 3].
      tgt_from_src: [4, 4] rigid transform, source camera frame -> target camera frame.

    Returns:
      [H, W] target-frame z-depth of every source pixel.
    """
    _check_ndim(depth, 2, "depth", "H, W")
    camera.check_intrinsics(intrinsics, "intrinsics")
    _check_transform(tgt_from_src, "tgt_from_src")
    depth = jnp.asarray(depth)
    has_surface = jnp.isfinite(depth) & (depth > 0)
    d = jnp.where(has_surface, depth, 1.0)
    pts = camera.unproject_depth(d, jnp.asarray(intrinsics, depth.dtype))
    z = camera.transform_points(jnp.asarray(tgt_from_src, depth.dtype), pts)[..., 2]
    return jnp.where(has_surface, z, 0.0)


# --------------------------------------------------------------------------------------------------
# RGBD-GAN's 3D loss (Eq. 5) and depth floor (Eq. 6)


class ConsistencyTerms(NamedTuple):
    """The parts of `rgbd_consistency_loss`, per direction: index 0 is view 1 (view 2 warped into it),
    index 1 is view 2. ``rgb`` and ``depth`` are [2] means over the masked pixels (``normalize="valid"``)
    or over all pixels with the others counted as 0 (``normalize="all"``); ``mask`` is [2, H, W]."""

    rgb: jax.Array
    depth: jax.Array
    mask: jax.Array
    count: jax.Array  # [2] number of masked-in pixels
    loss: jax.Array  # scalar: sum over directions of rgb + depth_weight * depth


def _direction(rgb_a, depth_a, rgb_b, depth_b, k, c2w_a, c2w_b, near, occlusion_aware, occlusion_tolerance,
               normalize):
    """Eq. 5 for the pixels of view a, with view b warped into it. Returns (rgb, depth, mask, count)."""
    h, w, c = rgb_a.shape
    w2c_a = camera.invert_pose(c2w_a)
    w2c_b = camera.invert_pose(c2w_b)
    # b_from_a and the self transform a_from_a are built by the same arithmetic, so identical poses
    # give identical transforms and an exactly zero displacement.
    rep = _reproject(depth_a, k, k, w2c_b @ c2w_a, w2c_a @ c2w_a, near)
    mask = rep.ok & _inside(rep.uv, h, w)
    dt = _wider(rgb_b.dtype, depth_b.dtype)  # bf16 colour must not round the depth
    both = jnp.concatenate([rgb_b.astype(dt), depth_b[..., None].astype(dt)], axis=-1)
    sampled = bilinear_sample(both, rep.uv)  # one gather for colour and depth
    warped_rgb, warped_depth = sampled[..., :c].astype(rgb_a.dtype), sampled[..., c].astype(depth_a.dtype)
    # Gordon et al. 2019: keep only pixels whose projected depth is not behind the surface view b sees
    # there; the mask is a selection and carries no gradient. A jnp switch rather than a Python branch,
    # so that a training schedule can turn it on (RGBD-GAN does, after a warm-up) without recompiling.
    visible = jax.lax.stop_gradient(rep.z <= warped_depth * (1.0 + occlusion_tolerance))
    mask = mask & (visible | jnp.logical_not(occlusion_aware))
    count = jnp.sum(mask.astype(depth_a.dtype))
    denom = jnp.maximum(count, 1.0)
    # Masked pixels are zeroed *before* the absolute value so that their gradient is exactly 0.
    diff_rgb = jnp.where(mask[..., None], rgb_a - warped_rgb, 0.0)
    diff_depth = jnp.where(mask, rep.z - warped_depth, 0.0)
    l_rgb = jnp.sum(jnp.abs(diff_rgb).astype(depth_a.dtype)) / (denom * c)
    l_depth = jnp.sum(jnp.abs(diff_depth)) / denom
    if normalize == "all":  # the valid pixels' mean scaled by their share: the mean over all H W pixels
        share = count / (h * w)
        l_rgb, l_depth = l_rgb * share, l_depth * share
    return l_rgb, l_depth, mask, count


NORMALIZE = ("valid", "all")
GRADIENT = ("rgbd", "rgb", "depth")


def rgbd_consistency_terms(rgb1, depth1, rgb2, depth2, intrinsics, c2w1, c2w2, *, occlusion_aware: bool = True,
                           depth_weight: float = 1.0, near: float = 1e-2, occlusion_tolerance: float = 1e-2,
                           normalize: str = "valid", gradient: str = "rgbd") -> ConsistencyTerms:
    """`rgbd_consistency_loss` with its parts (per-direction colour and depth terms, masks, counts).

    Unbatched (vmap it over a batch); see `rgbd_consistency_loss` for the arguments.
    """
    h, w, c = _check_ndim(rgb1, 3, "rgb1", "H, W, C")
    if _check_ndim(rgb2, 3, "rgb2", "H, W, C") != (h, w, c):
        raise ValueError(f"rgb2 must have the shape of rgb1 {(h, w, c)}, got {np.shape(rgb2)}")
    for name, d in (("depth1", depth1), ("depth2", depth2)):
        if _check_ndim(d, 2, name, "H, W") != (h, w):
            raise ValueError(f"{name} must have shape {(h, w)} to match rgb1, got {np.shape(d)}")
    camera.check_intrinsics(intrinsics, "intrinsics")
    camera.check_pose(c2w1, "c2w1")
    camera.check_pose(c2w2, "c2w2")
    _check_near(near)
    if not isinstance(occlusion_tolerance, jax.core.Tracer) and not float(occlusion_tolerance) >= 0.0:
        raise ValueError(f"occlusion_tolerance must be >= 0, got {occlusion_tolerance}")
    if normalize not in NORMALIZE:
        raise ValueError(f"normalize must be one of {NORMALIZE}, got {normalize!r}")
    if gradient not in GRADIENT:
        raise ValueError(f"gradient must be one of {GRADIENT}, got {gradient!r}")
    depth1 = jnp.asarray(depth1)
    depth2 = jnp.asarray(depth2, depth1.dtype)
    rgb1 = jnp.asarray(rgb1)
    rgb2 = jnp.asarray(rgb2, rgb1.dtype)
    k = jnp.asarray(intrinsics, depth1.dtype)
    c2w1 = jnp.asarray(c2w1, depth1.dtype)
    c2w2 = jnp.asarray(c2w2, depth1.dtype)
    if gradient == "depth":  # the colours are held fixed: the loss moves the depths only
        rgb1, rgb2 = jax.lax.stop_gradient(rgb1), jax.lax.stop_gradient(rgb2)
    elif gradient == "rgb":
        depth1, depth2 = jax.lax.stop_gradient(depth1), jax.lax.stop_gradient(depth2)
    # Both directions in one vmapped pass: half the program to compile, the same arithmetic per view.
    one = lambda ra, da, rb, db, ca, cb: _direction(ra, da, rb, db, k, ca, cb, near, occlusion_aware,  # noqa: E731
                                                    occlusion_tolerance, normalize)
    rgb, dep, mask, count = jax.vmap(one)(jnp.stack([rgb1, rgb2]), jnp.stack([depth1, depth2]),
                                          jnp.stack([rgb2, rgb1]), jnp.stack([depth2, depth1]),
                                          jnp.stack([c2w1, c2w2]), jnp.stack([c2w2, c2w1]))
    loss = jnp.sum(rgb) + jnp.asarray(depth_weight, depth1.dtype) * jnp.sum(dep)
    return ConsistencyTerms(rgb, dep, mask, count, loss)


def rgbd_consistency_loss(rgb1, depth1, rgb2, depth2, intrinsics, c2w1, c2w2, *, occlusion_aware: bool = True,
                          depth_weight: float = 1.0, near: float = 1e-2, occlusion_tolerance: float = 1e-2,
                          normalize: str = "valid", gradient: str = "rgbd"):
    """RGBD-GAN's 3D consistency loss (Eq. 5) in both directions.

    Unbatched (vmap it over a batch and average). For the pixels of view 1, view 2 is warped into
    view 1 with view 1's depth (`backward_warp`); the loss is the L1 distance between ``rgb1`` and the
    warped ``rgb2`` (mean over channels) plus ``depth_weight`` times the L1 distance between view 1's
    depth projected into camera 2 (`project_depth`) and ``depth2`` warped into view 1, each averaged
    over the valid pixels (same validity as `backward_warp`). The same terms with the views swapped --
    the inverse transformation the paper omits from Eq. 5 "for simplification" -- are added.

    Departures from the text of Eq. 5, on purpose: it writes squared L1 norms; nvs_jax uses the plain
    L1 norm averaged over valid pixels (the contract of this op), which keeps the loss scale independent of the
    image size and of how many pixels are valid. ``normalize="all"`` averages over all H W pixels instead,
    the invalid ones counted as 0, as the official code (``LossFuncRotate``) does: the loss then shrinks
    with the valid share, and RGBD-GAN's λ_3D keeps its official scale.

    With ``occlusion_aware`` (Gordon et al. 2019, as RGBD-GAN uses it) a pixel is kept only where its
    projected depth is not behind the warped depth of the other view,
    ``projected <= warped * (1 + occlusion_tolerance)``; the tolerance absorbs the bilinear
    interpolation error of the warped depth on slanted surfaces. A direction with no valid pixel
    contributes 0. The loss is exactly 0 for identical RGBD images under identical poses.

    Args:
      rgb1, rgb2: [H, W, C] images of views 1 and 2.
      depth1, depth2: [H, W] z-depths, 0 = no surface.
      intrinsics: [3, 3], shared by both views.
      c2w1, c2w2: [4, 4] OpenCV camera-to-world poses.
      occlusion_aware: mask pixels that move behind the other view's surface; a Python or a traced
        bool (switching it under ``jit`` does not recompile).
      depth_weight: weight of the depth term.
      near: points at or in front of the other camera's near plane are invalid.
      occlusion_tolerance: relative depth margin of the occlusion test (0 is the official strict test).
      normalize: ``"valid"`` (means over the valid pixels) or ``"all"`` (means over all pixels).
      gradient: which inputs the loss passes gradient to: ``"rgbd"`` (both), ``"depth"`` (the colours
        are held fixed) or ``"rgb"`` (the depths are held fixed, the warp included).

    Returns:
      scalar loss in ``depth1``'s dtype.
    """
    return rgbd_consistency_terms(rgb1, depth1, rgb2, depth2, intrinsics, c2w1, c2w2,
                                  occlusion_aware=occlusion_aware, depth_weight=depth_weight, near=near,
                                  occlusion_tolerance=occlusion_tolerance, normalize=normalize,
                                  gradient=gradient).loss


def depth_floor_penalty(depth, d_min, *, reduce: str = "sum"):
    """RGBD-GAN Eq. 6: ``L_depth = sum_{x,y} max(0, d_min - d(x, y))^2``.

    Batched over leading axes: ``depth`` is [..., H, W]; the penalty is summed over H and W as in
    Eq. 6 (``reduce="sum"``) or averaged over them as the official code does (``reduce="mean"``,
    ``F.mean(F.relu(d_min - d) ** 2)``), and averaged over the leading axes (the expectation over
    generated images). Its gradient is
    ``-2 (d_min - d)`` below the floor and exactly 0 at and above it. Note that depth 0 (the "no
    surface" value of datasets) is penalised like any other depth below the floor: Eq. 6 applies to
    generated depth, which is always positive.

    Args:
      depth: [..., H, W].
      d_min: scalar floor (RGBD-GAN: 0.6 for cars, 1.0 for faces).
      reduce: ``"sum"`` (Eq. 6) or ``"mean"`` (the official code) over H and W.

    Returns:
      scalar.
    """
    if np.ndim(depth) < 2:
        raise ValueError(f"depth must have shape [..., H, W], got {np.shape(depth)}")
    _check_ndim(depth, np.ndim(depth), "depth", "..., H, W")
    if np.ndim(d_min) != 0:
        raise ValueError(f"d_min must be a scalar, got shape {np.shape(d_min)}")
    if reduce not in ("sum", "mean"):
        raise ValueError(f"reduce must be 'sum' or 'mean', got {reduce!r}")
    depth = jnp.asarray(depth)
    below = jnp.maximum(jnp.asarray(d_min, depth.dtype) - depth, 0.0)
    if reduce == "mean":
        return jnp.mean(jnp.square(below))
    per_image = jnp.sum(jnp.square(below), axis=(-2, -1))
    return jnp.mean(per_image)


# --------------------------------------------------------------------------------------------------
# Forward z-buffer splat and SynSin's Vis / InVis masks


def splat_depth_zbuffer(depth_src, intrinsics, tgt_from_src, image_size: Sequence[int], *, near: float = 1e-2,
                        tgt_intrinsics=None):
    """Hard z-buffer splat of a source depth map into a target view.

    Unbatched (vmap it over a batch). Every source pixel with a surface is unprojected, moved by
    ``tgt_from_src`` and, if in front of the target camera (z > near), projected; it lands on the
    nearest target pixel (round half up: pixel j covers j - 1/2 <= u < j + 1/2). Each target pixel
    keeps the smallest target-frame z that lands on it (``.at[].min``, a z-buffer with one point per
    pixel footprint, no soft splatting). Not differentiable in any useful sense: use it for
    evaluation masks and depth checks.

    Args:
      depth_src: [H_src, W_src] source z-depth, 0 = no surface.
      intrinsics: [3, 3] source intrinsics (also the target's unless ``tgt_intrinsics`` is given).
      tgt_from_src: [4, 4] rigid transform, source camera frame -> target camera frame.
      image_size: (H, W) of the target view, static.
      near: target-frame z at or below which points are dropped.
      tgt_intrinsics: optional [3, 3] intrinsics of the target camera.

    Returns:
      [H, W] target z-depth of the nearest landing point, 0 where nothing lands.
    """
    _check_ndim(depth_src, 2, "depth_src", "H, W")
    camera.check_intrinsics(intrinsics, "intrinsics")
    if tgt_intrinsics is not None:
        camera.check_intrinsics(tgt_intrinsics, "tgt_intrinsics")
    _check_transform(tgt_from_src, "tgt_from_src")
    _check_near(near)
    h, w = camera.check_image_size(image_size)
    depth_src = jnp.asarray(depth_src)
    dtype = depth_src.dtype
    k_src = jnp.asarray(intrinsics, dtype)
    k_tgt = k_src if tgt_intrinsics is None else jnp.asarray(tgt_intrinsics, dtype)
    rep = _reproject(depth_src, k_src, k_tgt, jnp.asarray(tgt_from_src, dtype), None, near)
    # Clamp before rounding so the int conversion is defined; clamped points fall outside anyway.
    u = jnp.clip(rep.uv[..., 0], -1.0, float(w))
    v = jnp.clip(rep.uv[..., 1], -1.0, float(h))
    j = jnp.floor(u + 0.5).astype(jnp.int32)
    i = jnp.floor(v + 0.5).astype(jnp.int32)
    lands = rep.ok & (i >= 0) & (i < h) & (j >= 0) & (j < w)
    idx = jnp.where(lands, i * w + j, h * w).reshape(-1)  # h * w: a discard bucket
    z = jnp.where(lands, rep.z, jnp.inf).reshape(-1)
    zbuf = jnp.full((h * w + 1,), jnp.inf, dtype).at[idx].min(z)[: h * w].reshape(h, w)
    return jax.lax.stop_gradient(jnp.where(jnp.isfinite(zbuf), zbuf, 0.0))


def dilate_mask(mask, radius: int = 1):
    """Binary dilation of ``mask`` [..., H, W] with a (2 radius + 1)^2 square; batched over leading axes.

    Pixels outside the image count as False. ``radius = 1`` is the 3x3 dilation of SynSin's masks.
    """
    shape = np.shape(mask)
    if len(shape) < 2:
        raise ValueError(f"mask must have shape [..., H, W], got {shape}")
    if int(radius) != radius or radius < 0:
        raise ValueError(f"radius must be a non-negative integer, got {radius}")
    radius = int(radius)
    mask = jnp.asarray(mask, bool)
    h, w = shape[-2:]
    pad = [(0, 0)] * (len(shape) - 2) + [(radius, radius), (radius, radius)]
    padded = jnp.pad(mask, pad)
    out = jnp.zeros_like(mask)
    for di in range(2 * radius + 1):
        for dj in range(2 * radius + 1):
            out = out | padded[..., di:di + h, dj:dj + w]
    return out


def visibility_mask(depth_src, intrinsics, tgt_from_src, image_size: Sequence[int], *, near: float = 1e-2,
                    radius: int = 1, tgt_intrinsics=None):
    """SynSin's Vis mask: the pixels of a target view that the source view sees.

    Unbatched (vmap it over a batch). The source depth is splatted into the target view with a hard
    z-buffer (`splat_depth_zbuffer`), and the covered pixels are dilated by a 3x3 square
    (``radius = 1``) to close the gaps between splatted pixels, as SynSin's evaluation does; the
    complement is the InVis region.

    Args:
      depth_src: [H_src, W_src] source z-depth (ground truth), 0 = no surface.
      intrinsics: [3, 3] source intrinsics (also the target's unless ``tgt_intrinsics`` is given).
      tgt_from_src: [4, 4] rigid transform, source camera frame -> target camera frame.
      image_size: (H, W) of the target view, static.
      near, radius, tgt_intrinsics: see `splat_depth_zbuffer` and `dilate_mask`.

    Returns:
      [H, W] bool, True where the source view sees the target pixel.
    """
    zbuf = splat_depth_zbuffer(depth_src, intrinsics, tgt_from_src, image_size, near=near,
                               tgt_intrinsics=tgt_intrinsics)
    return dilate_mask(zbuf > 0, radius)
