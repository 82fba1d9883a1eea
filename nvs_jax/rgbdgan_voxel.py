"""RGBD-GAN's DeepVoxels-based generator (Noguchi & Harada, ICLR 2020, Sec. 3.1 "DeepVoxels", Fig. 3
right, appendix B): a style-modulated 3D feature volume seen through a camera frustum.

Reading order, as in the figure (official code: nogu-atsu/RGBD-GAN, ``deepvoxels_generator.py``,
``deepvoxel/deepvoxel.py``, ``deepvoxel/projection.py``, ``configs/deepvoxels_shapenet_car.yml``):

1. `VolumeGenerator` (official ``VoxelGenerator`` / ``SynthesisBlock3D``): a learned constant
   4³ volume (initialised to 1), then per level nearest ×2 (from 8³ on) and two 3x3x3 equalised
   convolutions, each followed by a bias, a leaky ReLU (0.2) and AdaIN with the style w; a 1x1x1
   equalised convolution to ``feature_channels`` at the end. Level 0 has one convolution only (the
   constant replaces the first). No noise: the official blocks own noise layers but the generator
   calls them with ``add_noise=False`` (``use_noise`` turns them on here; off by default).
2. `project_volume` (official ``ProjectionHelper.compute_proj_idcs`` + ``interpolate_trilinear``): the
   volume, on a cube centred at the origin, is resampled by `nvs_jax.render.voxels.sample_frustum`
   onto D depth planes of the camera's frustum at image resolution.
3. The occlusion step, ``occlusion`` =

   * ``"opacity"`` (official ``AccumulativeOcclusionNet``, ``occlusion_type: accumulative`` -- the car
     config): [depth coordinate, features] -> 1x1x1 conv (4, bias) -> leaky ReLU -> 1x1x1 conv (1,
     bias) -> minus ``opacity_threshold`` (official default 4; the car config leaves it unset) ->
     sigmoid = opacity; the official weights are the differences of clip(cumsum(σ), 0, 1), which is
     exactly `composite_depth`'s ``opacity`` mode, w_d = min(σ_d, max(0, 1 - Σ_{e<d} σ_e));
   * ``"softmax"`` (official ``OcclusionNetLight``, ``occlusion_type: deepvoxels``): two 3x3x3
     reflection-padded convolutions (4 channels, no bias) each with a normalisation and a leaky ReLU,
     then a 3x3x3 conv of [both, depth coordinate] to one logit per plane, softmax over depth;
   * ``"hologan"`` (official ``RenderNetProjection``, selected by ``rendernet_projection``): the
     HoloGAN-like projection -- the frustum's D·C channels of each pixel -> 1x1 conv (32) -> norm ->
     leaky ReLU -> 1x1 conv (32) -> norm -> leaky ReLU. No visibility weights, so no depth: the
     official returns a constant depth (see below).

   Features are Σ_d w_d F_d (the official sums; DeepVoxels proper averages).
4. Depth from the weights (official ``DeepVoxels.forward``): it computes Σ_d w_d c_d over normalised
   plane coordinates c_d = (d - D/2) / D and maps the result affinely to z (``(m + 0.5) D Δ + near``),
   which equals ``Σ_d w_d z_d + (1 - Σ_d w_d) z_mid`` with z_mid = the plane d = D/2: the weight
   left over when opacities do not reach 1 is put on the middle plane (`composite_planes`). For
   softmax Σw = 1 and this is the plain weighted mean. For ``"hologan"`` the official map is the
   constant 1 *before* that affine step, i.e. z = near + 1.5 D Δ -- beyond the far plane (1.877 in
   the paper's geometry, where the frustum ends at 1.378). That is the default
   (``hologan_depth="official"``); ``hologan_depth="middle"`` gives z_mid instead, the constant a
   "nothing composited" map would have (closer to the object, if one wants a depth error for it).
5. `StyleRenderer` (official ``StyleGenerator``, "a U-Net-like network with AdaIN", App. B): two
   4x4 stride-2 convolutions down, a 3x3 at the bottom, two nearest ×2 + 3x3 up with skips from the
   first layer and from the input features, every conv followed by a leaky ReLU and AdaIN with the
   renderer's style; a final 3x3 equalised conv with gain 0.5 gives linear RGB (no tanh), in about
   [-1, 1] like the other generators. The official renderer takes its own style w2 (a second z
   through the same mapping network); pass it as ``w_render`` (default: the same w).

Geometry (official ``Generator.__init__``): 64² images with fx = fy = 128 (= 2 W, a 28.1° field of
view), cx = cy = 32; grid R = 32, voxel Δ = 1.1 · 0.5 / 32, i.e. the cube's side is 1.1 × the
width W / fx = 0.5 of the view at the camera's distance 1 (``grid_side_for_intrinsics``): 0.55;
D = ceil(√3 R) = 56 planes at z = near + k Δ, near = √3 / 4 = 0.433, far = near + 55 Δ = 1.378.
Here the planes are ``linspace(near, far, D)`` (`sample_frustum`), the same planes for those values;
these are `VoxelSynthesis`' defaults. The model (`nvs_jax.rgbdgan.RGBDGANConfig.voxel_synthesis`)
renders the project's category data (40° field of view at distance 1) at every preset: side
1.1 · 2 tan 20° = 0.80, and [near, far] = the grid's bounding sphere, 1 ∓ (√3/2) side.

Official bugs and quirks not reproduced (each fix is deliberate):

* ``EqualizedConv3d`` scales weights by gain / sqrt(ksize² Cin) (the 2D fan-in), √3 too large for
  3x3x3 kernels; `nvs_jax.nets.style.EqualizedConv3D` uses ksize³ Cin.
* ``compute_proj_idcs`` computes the frustum row as ``tmp / W`` (true division), so row = i + j / W:
  a vertical shear of up to one pixel across the image; `sample_frustum` unprojects integer pixel
  centres.
* The official grid maps world p to voxel index p / Δ + R/2 with samples at integer indices, so its
  voxel centres sit half a voxel off the origin; here the cube is centred exactly (`VoxelGrid`).
* The official samples outside [0, R) read zero but the upper tap is clamped to R - 1 (edge values
  inside the last voxel); here every tap outside the array is zero (the project's sampler).
* The official depth coordinate uses ``arange(-D // 2, D // 2) / D``, which for odd D is off by half
  a plane in the depth formula; here the depth is composited from the plane depths themselves and the
  coordinate fed to the occlusion nets is (d - D // 2) / D (the official values for even D).
* The official normalisation in the softmax and HoloGAN occlusion nets is Chainer BatchNorm on one
  frustum at a time (the code loops over the batch), i.e. per-example statistics while training and
  running averages at test time. Here it is always per-example (instance) normalisation with a
  learned scale and shift (`_AffineNorm`), so train and test agree and examples never mix.
* The official camera matrices (``get_camera_matries``) have determinant -1 (camera z = -world z with
  x and y kept, a mirror); here poses are proper OpenCV camera-to-world transforms
  (`nvs_jax.camera.spherical_pose_jax`).

Everything is batched over B; the frustum sampling is `sample_frustum` under ``jax.vmap``. 3D
convolutions go through `nvs_jax.nets.conv3d` (depth-sliced 2D convolutions on CPU).
"""

from __future__ import annotations

import math
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from nvs_jax import camera
from nvs_jax.nets import style
from nvs_jax.render import voxels

__all__ = [
    "OCCLUSION_MODES",
    "HOLOGAN_DEPTHS",
    "grid_side_for_intrinsics",
    "bounding_range",
    "plane_depths",
    "middle_depth",
    "hologan_constant_depth",
    "depth_coordinates",
    "composite_planes",
    "project_volume",
    "VolumeGenerator",
    "OpacityOcclusion",
    "SoftmaxOcclusion",
    "HoloGANProjection",
    "StyleRenderer",
    "VoxelSynthesis",
]

OCCLUSION_MODES = ("opacity", "softmax", "hologan")
HOLOGAN_DEPTHS = ("official", "middle")

NORM_EPS = 2e-5  # Chainer BatchNormalization's default eps (the official occlusion nets' norm)


# --------------------------------------------------------------------------------------------------
# Geometry


def grid_side_for_intrinsics(intrinsics, image_size: Sequence[int], *, distance: float = 1.0,
                             margin: float = 1.1) -> float:
    """Side of the cube that holds the view of a camera at ``distance``: margin × distance × max(W / fx,
    H / fy) (the view's width at that distance). The official 64² camera (fx = 128) gives
    1.1 × 0.5 = 0.55. NumPy, concrete intrinsics [3, 3]."""
    h, w = camera.check_image_size(image_size)
    k = np.asarray(intrinsics, np.float64)
    camera.check_intrinsics(k)
    return float(margin * distance * max(w / k[0, 0], h / k[1, 1]))


def bounding_range(side: float, *, distance: float = 1.0) -> tuple[float, float]:
    """(near, far) = distance ∓ (√3/2) side: the camera-z span of the cube's bounding sphere seen from a
    camera at ``distance`` from its centre (every view direction sees the whole cube)."""
    r = 0.5 * math.sqrt(3.0) * side
    if not distance - r > 0:
        raise ValueError(f"a cube of side {side} does not fit in front of a camera at distance {distance}")
    return distance - r, distance + r


def plane_depths(num_depth: int, near: float, far: float) -> np.ndarray:
    """[D] float32 camera depths of the frustum planes, ``linspace(near, far, D)`` (`sample_frustum`)."""
    return np.linspace(near, far, num_depth, dtype=np.float64).astype(np.float32)


def middle_depth(num_depth: int, near: float, far: float) -> float:
    """z of plane D // 2, where the official depth puts the weight that is left over (1 - Σw)."""
    return float(plane_depths(num_depth, near, far)[num_depth // 2])


def hologan_constant_depth(num_depth: int, near: float, far: float, mode: str = "official") -> float:
    """The HoloGAN-like generator's constant depth: ``"official"`` near + 1.5 D step (the official
    constant map 1 through its affine depth map, step = the plane spacing), or ``"middle"``."""
    if mode not in HOLOGAN_DEPTHS:
        raise ValueError(f"hologan_depth must be one of {HOLOGAN_DEPTHS}, got {mode!r}")
    if mode == "middle":
        return middle_depth(num_depth, near, far)
    step = (far - near) / max(num_depth - 1, 1)
    return float(near + 1.5 * num_depth * step)


def depth_coordinates(num_depth: int) -> np.ndarray:
    """[D] float32 normalised plane coordinates (d - D // 2) / D fed to the occlusion nets (official
    ``depth_coords`` for even D): -1/2 at the nearest plane, 0 at the middle one."""
    return ((np.arange(num_depth) - num_depth // 2) / num_depth).astype(np.float32)


def composite_planes(frustum, logits, depths, middle, *, mode: str):
    """Collapse a batch of frustums with the occlusion logits; depth with the leftover on the middle plane.

    Args:
      frustum: [B, D, H, W, C].
      logits: [B, D, H, W] (softmax logits, or opacity logits: sigmoid gives the opacity).
      depths: [D] plane depths.
      middle: z_mid, a Python float.
      mode: ``"softmax"`` or ``"opacity"`` (`nvs_jax.render.voxels.composite_depth`'s modes).

    Returns:
      features [B, H, W, C] = Σ_d w_d F_d, and depth [B, H, W] = Σ_d w_d z_d + (1 - Σ_d w_d) z_mid.
      Σ_d w_d is 1 for softmax and min(1, Σ_d σ_d) for opacity (the clipped running sum telescopes);
      `composite_depth`'s depth is Σ w z / Σ w, so Σ w z = Σ w × that depth.
    """
    if mode not in ("softmax", "opacity"):
        raise ValueError(f"mode must be 'softmax' or 'opacity', got {mode!r}")
    features, depth_n = jax.vmap(lambda f, l: voxels.composite_depth(f, l, depths, mode=mode))(frustum, logits)
    if mode == "softmax":
        return features, depth_n
    total = jnp.minimum(jnp.sum(jax.nn.sigmoid(logits.astype(depth_n.dtype)), axis=1), 1.0)
    return features, total * depth_n + (1.0 - total) * jnp.asarray(middle, depth_n.dtype)


def project_volume(volume, c2w, intrinsics, grid: voxels.VoxelGrid, *, image_size: Sequence[int], num_depth: int,
                   near: float, far: float):
    """Resample volumes [B, R, R, R, C] on ``grid`` onto each camera's D frustum planes.

    c2w [B, 4, 4] (OpenCV camera-to-world), intrinsics [3, 3] or [B, 3, 3] for ``image_size``.
    Returns (frustum [B, D, H, W, C], depths [D]); `sample_frustum` under ``vmap``.
    """
    intrinsics = jnp.asarray(intrinsics, volume.dtype)
    k_axis = 0 if intrinsics.ndim == 3 else None
    sample = lambda v, p, k: voxels.sample_frustum(v, grid, k, p, image_size=image_size, num_depth=num_depth,
                                                   near=near, far=far)[0]
    frustum = jax.vmap(sample, in_axes=(0, 0, k_axis))(volume, jnp.asarray(c2w, volume.dtype), intrinsics)
    return frustum, jnp.asarray(plane_depths(num_depth, near, far), volume.dtype)


# --------------------------------------------------------------------------------------------------
# Networks


def _lrelu(x):
    return jax.nn.leaky_relu(x, 0.2)


def _upsample(x, axes):
    for a in axes:
        x = jnp.repeat(x, 2, axis=a)
    return x


class _Bias(nn.Module):
    """A learned per-channel bias, initialised to 0 (the official ``L.Bias`` after bias-free convs)."""

    @nn.compact
    def __call__(self, x):
        b = self.param("bias", nn.initializers.zeros, (x.shape[-1],), jnp.float32)
        return x + jnp.reshape(b.astype(x.dtype), (1,) * (x.ndim - 1) + (-1,))


class _AffineNorm(nn.Module):
    """Per-example normalisation over the spatial axes of [B, *S, C] with a learned scale (1) and shift (0):
    the official BatchNorm applied to one example at a time (see the module docstring)."""

    @nn.compact
    def __call__(self, x):
        c = x.shape[-1]
        scale = self.param("scale", nn.initializers.ones, (c,), jnp.float32).astype(x.dtype)
        shift = self.param("shift", nn.initializers.zeros, (c,), jnp.float32).astype(x.dtype)
        shape = (1,) * (x.ndim - 1) + (c,)
        return style.instance_norm(x, eps=NORM_EPS) * scale.reshape(shape) + shift.reshape(shape)


class VolumeGenerator(nn.Module):
    """The 3D generator: style w [B, W] -> feature volume [B, R, R, R, feature_channels], R = 4·2^(L-1).

    ``widths`` [L]: channels per level (official, ch = 256: (64, 64, 32, 32) at 4³ .. 32³). The 4³
    constant ``const`` [4, 4, 4, widths[0]] starts at 1. Noise (``use_noise``) of example b at layer l
    is drawn from ``fold_in(noise_keys[b], l)``.
    """

    widths: Sequence[int]
    feature_channels: int
    use_noise: bool = False

    @nn.compact
    def __call__(self, w, noise_keys=None):
        b = w.shape[0]
        c0 = self.widths[0]
        const = self.param("const", nn.initializers.ones, (1, 4, 4, 4, c0), jnp.float32)
        h = jnp.broadcast_to(const.astype(w.dtype), (b, 4, 4, 4, c0))
        layer = 0
        for i, c in enumerate(self.widths):
            if i > 0:
                h = _upsample(h, (1, 2, 3))
            for j in range(2):
                if not (i == 0 and j == 0):
                    h = style.EqualizedConv3D(c, use_bias=False, name=f"conv{i}_{j}")(h)
                if self.use_noise:
                    noise = jax.vmap(lambda k, l=layer, sh=h.shape[1:4] + (1,): jax.random.normal(
                        jax.random.fold_in(k, l), sh, h.dtype))(noise_keys)
                    h = style.NoiseInjection(name=f"noise{i}_{j}")(h, noise=noise)
                h = _lrelu(_Bias(name=f"bias{i}_{j}")(h))
                h = style.AdaIN(name=f"style{i}_{j}")(h, w)
                layer += 1
        return style.EqualizedConv3D(self.feature_channels, (1, 1, 1), name="to_features")(h)


def _reflect_conv3(features, use_bias, name):
    """3x3x3 equalised conv after reflection padding of 1 (official ``Conv3dSame``)."""

    def apply(x):
        x = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (1, 1), (0, 0)), mode="reflect")
        return style.EqualizedConv3D(features, padding="VALID", use_bias=use_bias, name=name)(x)

    return apply


def _with_depth_channel(frustum):
    b, d, h, w, _ = frustum.shape
    coord = jnp.asarray(depth_coordinates(d), frustum.dtype).reshape(1, d, 1, 1, 1)
    return jnp.concatenate([jnp.broadcast_to(coord, (b, d, h, w, 1)), frustum], axis=-1)


class OpacityOcclusion(nn.Module):
    """Appendix B's occlusion net: frustum [B, D, H, W, C] -> opacity logits [B, D, H, W] (sigmoid of the
    logit is the opacity; the logit already includes ``- threshold``)."""

    width: int = 4
    threshold: float = 4.0

    @nn.compact
    def __call__(self, frustum):
        x = _with_depth_channel(frustum)
        h = _lrelu(style.EqualizedConv3D(self.width, (1, 1, 1), name="conv0")(x))
        return style.EqualizedConv3D(1, (1, 1, 1), name="conv1")(h)[..., 0] - self.threshold


class SoftmaxOcclusion(nn.Module):
    """DeepVoxels' (light) occlusion net: frustum [B, D, H, W, C] -> softmax logits [B, D, H, W]."""

    width: int = 4

    @nn.compact
    def __call__(self, frustum):
        x = _with_depth_channel(frustum)
        prep = _lrelu(_AffineNorm(name="norm0")(_reflect_conv3(self.width, False, "conv0")(x)))
        feats = _lrelu(_AffineNorm(name="norm1")(_reflect_conv3(self.width, False, "conv1")(prep)))
        h = jnp.concatenate([prep, feats, x[..., :1]], axis=-1)
        return _reflect_conv3(1, True, "logit")(h)[..., 0]


class HoloGANProjection(nn.Module):
    """The HoloGAN-like projection: frustum [B, D, H, W, C] -> features [B, H, W, width] by two 1x1
    convolutions over each pixel's D·C channels (channel-major, as the official reshape)."""

    width: int = 32

    @nn.compact
    def __call__(self, frustum):
        b, d, h, w, c = frustum.shape
        x = jnp.transpose(frustum, (0, 2, 3, 4, 1)).reshape(b, h, w, c * d)
        x = _lrelu(_AffineNorm(name="norm0")(style.EqualizedConv(self.width, (1, 1), name="conv0")(x)))
        return _lrelu(_AffineNorm(name="norm1")(style.EqualizedConv(self.width, (1, 1), name="conv1")(x)))


class StyleRenderer(nn.Module):
    """The 2D renderer: features [B, H, W, C], style [B, W] -> linear RGB [B, H, W, 3] (H, W divisible by 4).

    ``widths`` = (down1, down2, bottom, up1, up2); official (ch = 256): (512, 1024, 1024, 512, 256).
    """

    widths: Sequence[int]

    @nn.compact
    def __call__(self, x, w):
        c = tuple(self.widths)
        down = dict(kernel_size=(4, 4), strides=2, padding=((1, 1), (1, 1)))
        h1 = style.AdaIN(name="style0")(_lrelu(style.EqualizedConv(c[0], **down, name="down0")(x)), w)
        h2 = style.AdaIN(name="style1")(_lrelu(style.EqualizedConv(c[1], **down, name="down1")(h1)), w)
        h3 = style.AdaIN(name="style2")(_lrelu(style.EqualizedConv(c[2], name="bottom")(h2)), w)
        h3 = _lrelu(style.EqualizedConv(c[3], name="up0")(_upsample(h3, (1, 2))))
        h3 = jnp.concatenate([style.AdaIN(name="style3")(h3, w), h1], axis=-1)
        h3 = _lrelu(style.EqualizedConv(c[4], name="up1")(_upsample(h3, (1, 2))))
        h3 = jnp.concatenate([style.AdaIN(name="style4")(h3, w), x], axis=-1)
        return style.EqualizedConv(3, gain=0.5, name="to_rgb")(h3)


class VoxelSynthesis(nn.Module):
    """The DeepVoxels-based generator: (w, camera) -> (rgb [B, H, W, 3] linear ~[-1, 1], depth [B, H, W] > 0).

    Fields: ``volume_widths`` (the 3D generator's channels per level; R = 4·2^(L-1)),
    ``feature_channels`` (C of the volume), ``num_depth`` (D), ``render_widths`` (5, `StyleRenderer`),
    ``occlusion`` (one of ``OCCLUSION_MODES``), ``image_size`` (square, divisible by 4),
    ``grid_side`` (the cube centred at the origin), ``near`` / ``far`` (the frustum's plane range),
    ``occlusion_width`` (4), ``opacity_threshold`` (4), ``hologan_width`` (32), ``hologan_depth``,
    ``use_noise``. Defaults: the official 64² generator and geometry (see the module docstring); the
    model sets its preset's sizes and the grid of its field of view
    (`nvs_jax.rgbdgan.RGBDGANConfig.voxel_synthesis`).

    Parameters: ``volume`` (`VolumeGenerator`), ``occlusion`` (the occlusion net of the mode) and
    ``renderer`` (`StyleRenderer`); all trained by the generator's optimiser.
    """

    volume_widths: Sequence[int] = (64, 64, 32, 32)
    feature_channels: int = 32
    num_depth: int = 56
    render_widths: Sequence[int] = (512, 1024, 1024, 512, 256)
    occlusion: str = "opacity"
    image_size: int = 64
    grid_side: float = 0.55
    near: float = math.sqrt(3.0) / 4.0
    far: float = math.sqrt(3.0) / 4.0 + 55 * 0.55 / 32
    occlusion_width: int = 4
    opacity_threshold: float = 4.0
    hologan_width: int = 32
    hologan_depth: str = "official"
    use_noise: bool = False

    @property
    def resolution(self) -> int:
        return 4 * 2 ** (len(self.volume_widths) - 1)

    @property
    def grid(self) -> voxels.VoxelGrid:
        return voxels.VoxelGrid((0.0, 0.0, 0.0), self.grid_side, self.resolution)

    def _check(self, w, c2w, intrinsics):
        if self.occlusion not in OCCLUSION_MODES:
            raise ValueError(f"occlusion must be one of {OCCLUSION_MODES}, got {self.occlusion!r}")
        if self.hologan_depth not in HOLOGAN_DEPTHS:
            raise ValueError(f"hologan_depth must be one of {HOLOGAN_DEPTHS}, got {self.hologan_depth!r}")
        if self.image_size < 4 or self.image_size % 4:
            raise ValueError(f"image_size must be a positive multiple of 4 (two stride-2 levels), "
                             f"got {self.image_size}")
        if len(self.volume_widths) < 1 or len(tuple(self.render_widths)) != 5:
            raise ValueError(f"volume_widths needs >= 1 level and render_widths 5 widths, got {self.volume_widths} "
                             f"and {self.render_widths}")
        if not 0 < self.near < self.far:
            raise ValueError(f"need 0 < near < far, got near={self.near}, far={self.far}")
        if np.ndim(w) != 2:
            raise ValueError(f"w must have shape [B, W], got {np.shape(w)}")
        b = np.shape(w)[0]
        if np.shape(c2w) != (b, 4, 4):
            raise ValueError(f"c2w must have shape [B, 4, 4] = {(b, 4, 4)}, got {np.shape(c2w)}")
        if np.shape(intrinsics) not in ((3, 3), (b, 3, 3)):
            raise ValueError(f"intrinsics must have shape [3, 3] or [B, 3, 3] with B = {b}, got {np.shape(intrinsics)}")

    @nn.compact
    def __call__(self, w, c2w, intrinsics, noise_keys=None, *, w_render=None, volume=None, occlusion_logits=None,
                 return_aux: bool = False):
        """Render B views.

        Args:
          w: [B, W] style of the volume (and of the renderer unless ``w_render``).
          c2w: [B, 4, 4] OpenCV camera-to-world poses (cameras at distance ~1 looking at the origin).
          intrinsics: [3, 3] or [B, 3, 3] for ``image_size``² images.
          noise_keys: [B] typed keys, needed only with ``use_noise``.
          w_render: [B, W] the renderer's style (official: a second z through the same mapping).
          volume: [B, R, R, R, C] replaces the generated volume (probing, tests); the 3D generator still runs.
          occlusion_logits: [B, D, H, W] replace the occlusion net's logits ("opacity" / "softmax").
          return_aux: also return a dict with ``volume``, ``frustum``, ``features`` (the composited
            image features before the renderer), ``plane_depths`` [D] and, except for "hologan", ``logits``.

        Returns:
          (rgb [B, H, W, 3], depth [B, H, W]) or (rgb, depth, aux).
        """
        self._check(w, c2w, intrinsics)
        if self.use_noise and noise_keys is None:
            raise ValueError("use_noise=True needs noise_keys [B]")
        b = w.shape[0]
        s = self.image_size
        generated = VolumeGenerator(self.volume_widths, self.feature_channels, self.use_noise, name="volume")(
            w, noise_keys)
        if volume is None:
            volume = generated
        elif np.shape(volume) != generated.shape:
            raise ValueError(f"volume must have shape {generated.shape}, got {np.shape(volume)}")
        frustum, depths = project_volume(volume, c2w, intrinsics, self.grid, image_size=(s, s),
                                         num_depth=self.num_depth, near=self.near, far=self.far)
        aux = {"volume": volume, "frustum": frustum, "plane_depths": depths}
        if self.occlusion == "hologan":
            if occlusion_logits is not None:
                raise ValueError("occlusion_logits do not apply to occlusion='hologan' (no visibility weights)")
            features = HoloGANProjection(self.hologan_width, name="occlusion")(frustum)
            z = hologan_constant_depth(self.num_depth, self.near, self.far, self.hologan_depth)
            depth = jnp.full((b, s, s), z, frustum.dtype)
        else:
            if self.occlusion == "opacity":
                logits = OpacityOcclusion(self.occlusion_width, self.opacity_threshold, name="occlusion")(frustum)
            else:
                logits = SoftmaxOcclusion(self.occlusion_width, name="occlusion")(frustum)
            if occlusion_logits is not None:
                if np.shape(occlusion_logits) != logits.shape:
                    raise ValueError(f"occlusion_logits must have shape {logits.shape}, "
                                     f"got {np.shape(occlusion_logits)}")
                logits = jnp.asarray(occlusion_logits, logits.dtype)
            features, depth = composite_planes(frustum, logits, depths,
                                               middle_depth(self.num_depth, self.near, self.far), mode=self.occlusion)
            aux["logits"] = logits
        aux["features"] = features
        rgb = StyleRenderer(self.render_widths, name="renderer")(features, w if w_render is None else w_render)
        if return_aux:
            return rgb, depth, aux
        return rgb, depth
