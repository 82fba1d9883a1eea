"""RGBD-GAN (Noguchi & Harada, ICLR 2020): unconditional, camera-conditioned RGBD generation.

A generator G(z, c) renders an RGB image and a depth map of the object z seen from camera c; a
discriminator sees the RGB only (Sec. 2.2.3). Besides the GAN loss, G is trained so that two RGBD
views of one z at two cameras agree when one is warped into the other (the 3D consistency loss,
Eq. 5), and so that depth stays above a floor (Eq. 6). Nothing tells G what depth is: the depth
emerges because only a consistent RGBD pair satisfies Eq. 5 across camera changes.

Reading order, as in Fig. 3 of the paper:

1. the camera prior (`nvs_jax.rgbdgan_camera.sample_camera_pair`): azimuth over the full circle for cars,
   elevation ±17.5°, distance 1, looking at the origin (Sec. 3.1 / 3.2); pairs share z;
2. the generators: `PGGANGenerator` (Sec. 3.1, "PGGAN": [z, 10 θ] -> 4x4, nearest ×2 + convs per
   level) and `StyleSynthesis` + `StyleMapping` (Sec. 3.1, "StyleGAN": a mapping net, AdaIN, the
   camera entering only the 4² and 8² styles through an MLP on [w, 16 θ]); both end in `RGBDHead`
   (linear RGB, depth = 1 / (softplus(h) + 1e-4), initialised to 1);
3. the discriminator (`nvs_jax.nets.style.ResNetDiscriminator`, on RGB only, no normalisation);
4. the losses in `train_step`: non-saturating GAN (Sec. 2.2.3), R1 on reals, and after a warm-up
   L_G += λ_3D (L_3D + λ_d mean(relu(d_min - d)²)) (Eq. 5, 6, 7), both from the shared ops
   `nvs_jax.render.warp.rgbd_consistency_loss` and `depth_floor_penalty`.

Where the paper and the official code (nogu-atsu/RGBD-GAN, Chainer) differ, the code is the recipe:

* Eq. 5 writes squared norms; the code uses the L1 norm (``LossFuncRotate``, ``norm="l1"``), with
  the depth term weighted by λ_geo (``lambda_geometric``: 1 for PGGAN, 2 for StyleGAN) and both
  directions of the warp summed. The code averages over *all* pixels with the invalid ones (out of
  the image, or occluded once occlusion-aware) counted as 0, so the loss shrinks with the valid
  share; the model calls the shared op with ``normalize="all"``, which does the same (its default
  mean runs over the valid pixels only), so that λ_3D keeps the official scale.
* Eq. 6 sums over pixels; the code takes the mean over pixels and batch (``F.mean(F.relu(d_min -
  d) ** 2)``), as here (``depth_floor_penalty(..., reduce="mean")``).
* The 3D loss and the depth floor start at iteration 2,000 (``start_rotation``), the occlusion
  masking at 2,000 too (``start_occlusion_aware``), out of 300k at 128²; here both switch on at the
  training fraction ``warmup`` (0.1 on the cpu preset: 300 of 3,000 steps, long enough for G to draw
  a car-like blob before its depth is asked to be consistent).
* R1: 1.0 × the batch mean of ‖∇D(x)‖² (no ½), `nvs_jax.losses.r1_penalty`.
* Optimisers: Adam β = (0, 0.999); G 1e-3, D 3e-3; the mapping network and the camera MLP 1e-5;
  the official code clips every gradient norm at 5 (here ``optax.clip_by_global_norm(5)`` per
  network).
* Camera code θ: the official code feeds [cos, sin] of its three rotation angles and the three
  translations (9 numbers, five of them constant for cars); here θ = (cos el, sin el, cos az,
  sin az) -- the same information without the constants.
* The StyleGAN car config sets ``focal_loss_gamma: 1`` (G's loss softplus(-y) σ(-y)); this module
  uses the plain non-saturating loss for both generators.

Official bugs not reproduced: the warp sampler (``common/loss_functions.py``) swaps its coordinates so
that ``u`` is the row (y / z), then sets ``u1 = u0 * not_getting_out``, so both row taps read row u0:
sampling truncates rows and passes exactly zero gradient to the vertical coordinate --
`nvs_jax.render.warp` samples correctly; the
DeepVoxels generator's frustum row index is a true division (``tmp / W``); the
``lambda_loss_rotatec`` typo that fixes λ_3D at 0.3 for the DeepVoxels generator; ``EqualizedConv3d``
scaling its weights with ksize² Cin (`nvs_jax.nets.style.EqualizedConv` uses the 3D fan-in). The
DeepVoxels updater's typo also means it never switches occlusion-aware masking on; here the DeepVoxels
generator is masked after the warm-up like the others, with λ_3D = 0.3 (the value the typo fixes, the
one its config states) and λ_geo = 3. Its official recipe also turns the 3D loss on from the first
step, keeps no EMA generator and uses the focal generator loss (γ = 2); here it trains like the other
generators (warm-up, EMA, plain non-saturating loss).

The DeepVoxels-based generator (Sec. 3.1, App. B; `nvs_jax.rgbdgan_voxel.VoxelSynthesis`): a style-
modulated 3D generator of a feature volume, sampled in the camera's frustum, an occlusion step
(``occlusion``: ``"opacity"``, the official car setting; ``"softmax"``; ``"hologan"``, the HoloGAN-like
learned projection of the frustum channels with a constant depth) and a 2D AdaIN renderer. The camera
enters only through the frustum. Its z is read as two halves: the volume's style from the first, the
renderer's from the second (the official code draws a second z for the renderer); both views of a pair
share both. Its intrinsics are static (``fov_deg``, checked against the data at init).

Other choices: the StyleGAN-like generator injects per-pixel noise, drawn per example from a key that
both views of a pair share, so the 3D loss compares the same object -- a departure: the official car
generator injects none (``add_noise = False``); predict draws z and noise from ``fold_in(key(0), seed)``, so one seed is one object at
every camera. Images are in [-1, 1] inside the model (the data's [0, 1] is mapped on entry), and
predict maps back to [0, 1].
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from nvs_jax import camera, evaluation, losses, metrics, rgbdgan_camera
from nvs_jax.model_interface import ModelSpec, apply_gradients, register, schedule
from nvs_jax.nets import style
from nvs_jax.render import warp

__all__ = ["RGBDGANConfig", "PGGANGenerator", "StyleMapping", "StyleSynthesis", "RGBDHead", "camera_code",
           "angles_from_c2w", "generate", "sample_cameras", "fake_pairs", "batch_3d_loss", "camera_contrast",
           "batch", "init",
           "optimizers", "train_step", "predict", "evaluator", "variant_config", "VARIANTS", "INPUTS"]

DEPTH_BIAS = math.log(math.e - 1.0)  # softplus⁻¹(1): with a zero weight the depth head starts at 1 / (1 + 1e-4)
DEPTH_EPS = 1e-4
INPUTS = ("tgt_c2w", "seed")


@dataclasses.dataclass(frozen=True)
class RGBDGANConfig:
    """Hyperparameters of RGBD-GAN (defaults: the paper's 128² car recipe from the official configs).

    generator: ``"pggan"`` or ``"stylegan"``. widths: G's channels at 4², 8², ... (one per level, the
    last level is ``image_size``). d_widths: D's from-RGB width then one width per residual block (the
    last block must leave 4² for the conv head). use_3d: train with the 3D loss and the depth floor.
    lambda_geo: weight of the depth term inside L_3D (0 = the generator's default: 1 PGGAN, 2 StyleGAN).
    conditional: the camera enters G (False: the unconditional RGB GAN of the paper's baseline rows — the
    camera code is zero for every sample, so G cannot depend on it; needs ``use_3d=False``).
    occlusion_aware: after the warm-up L_3D masks pixels occluded in the other view (the official
    switch; False keeps every projected pixel, an ablation). lambda_depth 0 drops the depth floor.
    occlusion_tolerance: the relative depth margin of that mask; 0 is the official strict test, which
    masks every pixel of an inward-curved depth and so lets a camera-ignoring generator reach L_3D = 0
    (``experiments/rgbdgan/README.md``, the loss landscape); a margin such as 0.01 closes that hole.
    The default is the official 0.
    lambda_contrast: weight (inside λ_3D) of the camera-contrast term `camera_contrast` -- beyond the paper,
    0 (off) in every paper variant; contrast_ratio: how much better than "nothing moved" the warp must
    explain a pair's colours before the term is satisfied. rgb_grad_3d: False stops L_3D's gradient to
    the RGB channels (the depth keeps it) -- beyond the paper; the contrast term keeps its RGB gradient.
    camera_gain: a factor on the camera code where it enters G (PGGAN: 10 θ, StyleGAN's camera MLP: 16 θ,
      the official scales); 1 is the official embedding, a larger one makes the image move more with the
      camera at initialisation (`nvs_jax.rgbdgan_probe.camera_motion`) -- beyond the paper.
    camera_levels: how many of the StyleGAN synthesis levels, from 4², take their style from the camera
      MLP's w_cam (official 2: 4² and 8²); more is beyond the paper.
    lambda_opacity: weight of `opacity_prior` on the DeepVoxels-based generator's per-sample opacities
      (``occlusion="opacity"`` only), from step 0 and outside λ_3D -- beyond the paper: it pushes each
      sample to empty or opaque, so that the composited depth is a surface rather than the weighted mean
      through a cloud (`experiments/rgbdgan/voxel_depth.py` finds the official generator's a cloud).
    """

    generator: str = "stylegan"
    use_3d: bool = True
    image_size: int = 128
    z_dim: int = 256
    widths: Sequence[int] = (256, 256, 256, 256, 128, 64)
    d_widths: Sequence[int] = (64, 128, 256, 256, 256, 256)
    mapping_layers: int = 8
    mapping_width: int = 256
    lr_g: float = 1e-3
    lr_d: float = 3e-3
    lr_mapping: float = 1e-5
    beta1: float = 0.0
    beta2: float = 0.999
    clip_norm: float = 5.0
    r1_weight: float = 1.0
    lambda_3d: float = 2.0
    lambda_geo: float = 0.0
    lambda_depth: float = 10.0
    depth_min: float = 0.6
    warmup: float = 2000 / 300000
    occlusion_tolerance: float = 0.0
    lambda_contrast: float = 0.0
    contrast_ratio: float = 0.5
    rgb_grad_3d: bool = True
    camera_gain: float = 1.0
    camera_levels: int = 2
    lambda_opacity: float = 0.0
    azimuth_range: tuple = (-math.pi, math.pi)
    elevation_range: tuple = rgbdgan_camera.RGBD_GAN_ELEVATION_RANGE
    camera_radius: float = 1.0
    ema_decay: float = 0.999
    eval_swd_patches: int = 64
    conditional: bool = True
    occlusion_aware: bool = True
    # the DeepVoxels-based generator (generator="deepvoxels"; `nvs_jax.rgbdgan_voxel`)
    occlusion: str = "opacity"
    voxel_widths: Sequence[int] = (64, 64, 32, 32)
    voxel_features: int = 32
    voxel_planes: int = 56
    render_widths: Sequence[int] = (512, 1024, 1024, 512, 256)
    fov_deg: float = 40.0

    def __post_init__(self):
        object.__setattr__(self, "widths", tuple(int(w) for w in self.widths))
        object.__setattr__(self, "d_widths", tuple(int(w) for w in self.d_widths))
        object.__setattr__(self, "voxel_widths", tuple(int(w) for w in self.voxel_widths))
        object.__setattr__(self, "render_widths", tuple(int(w) for w in self.render_widths))
        object.__setattr__(self, "azimuth_range", tuple(float(a) for a in self.azimuth_range))
        object.__setattr__(self, "elevation_range", tuple(float(a) for a in self.elevation_range))
        if not self.conditional and self.use_3d:
            raise ValueError("conditional=False (an unconditional GAN) needs use_3d=False: the 3D loss warps "
                             "between two commanded cameras")
        if self.generator not in ("pggan", "stylegan", "deepvoxels"):
            raise ValueError(f"generator must be 'pggan', 'stylegan' or 'deepvoxels', got {self.generator!r}")
        if self.generator == "deepvoxels":
            if self.z_dim % 2:
                raise ValueError(f"the deepvoxels generator reads z as two halves: z_dim must be even, got {self.z_dim}")
            if self.occlusion not in ("opacity", "softmax", "hologan"):
                raise ValueError(f"occlusion must be 'opacity', 'softmax' or 'hologan', got {self.occlusion!r}")
            if not 0 < self.fov_deg < 180:
                raise ValueError(f"fov_deg must be in (0, 180), got {self.fov_deg}")
        if self.image_size < 4 or self.image_size & (self.image_size - 1):
            raise ValueError(f"image_size must be a power of two >= 4, got {self.image_size}")
        levels = int(round(math.log2(self.image_size))) - 1
        if self.generator != "deepvoxels" and (len(self.widths) != levels or min(self.widths) < 1):
            raise ValueError(f"widths must give {levels} positive channel counts for 4² .. {self.image_size}², "
                             f"got {self.widths}")
        if len(self.d_widths) < 1 or 4 * 2 ** (len(self.d_widths) - 1) != self.image_size:
            raise ValueError(f"d_widths must hold 1 + log2(image_size / 4) widths (the conv head needs a 4x4 map), "
                             f"got {len(self.d_widths)} for image_size {self.image_size}")
        if self.generator == "stylegan" and not 0 <= self.camera_levels <= len(self.widths):
            raise ValueError(f"camera_levels must be in [0, {len(self.widths)}] (the synthesis levels), "
                             f"got {self.camera_levels}")
        for name in ("z_dim", "mapping_layers", "mapping_width", "eval_swd_patches"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("lr_g", "lr_d", "lr_mapping", "clip_norm", "camera_radius", "camera_gain"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("r1_weight", "lambda_3d", "lambda_geo", "lambda_depth", "depth_min", "occlusion_tolerance",
                     "lambda_contrast", "lambda_opacity"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.lambda_opacity and (self.generator != "deepvoxels" or self.occlusion != "opacity"):
            raise ValueError("lambda_opacity > 0 acts on per-sample opacities: it needs generator='deepvoxels' "
                             f"and occlusion='opacity', got {self.generator!r} / {self.occlusion!r}")
        if self.lambda_contrast and not self.use_3d:
            raise ValueError("lambda_contrast > 0 is a term of the 3D loss: it needs use_3d=True")
        if not 0.0 < self.contrast_ratio < 1.0:
            raise ValueError(f"contrast_ratio must be in (0, 1), got {self.contrast_ratio}")
        for name in ("beta1", "beta2", "ema_decay", "warmup"):
            if not 0.0 <= getattr(self, name) < 1.0 + (name == "warmup"):
                raise ValueError(f"{name} must be in [0, 1), got {getattr(self, name)}")
        # The camera sampler's own checks (ranges in radians, elevation within ±90°).
        rgbdgan_camera.sample_camera_pair(jax.random.key(0), 1, azimuth_range=self.azimuth_range,
                                  elevation_range=self.elevation_range)

    @property
    def geo_weight(self) -> float:
        """λ_geo of L_3D: the configured value, or the official default of the generator."""
        return self.lambda_geo or {"pggan": 1.0, "stylegan": 2.0, "deepvoxels": 3.0}[self.generator]

    def voxel_synthesis(self):
        """The `nvs_jax.rgbdgan_voxel.VoxelSynthesis` of this config (generator="deepvoxels")."""
        from nvs_jax import rgbdgan_voxel as rv

        side = rv.grid_side_for_intrinsics(self.intrinsics(), (self.image_size, self.image_size))
        near, far = rv.bounding_range(side)
        return rv.VoxelSynthesis(volume_widths=self.voxel_widths, feature_channels=self.voxel_features,
                                 num_depth=self.voxel_planes, render_widths=self.render_widths,
                                 occlusion=self.occlusion, image_size=self.image_size, grid_side=side, near=near,
                                 far=far, hologan_width=min(32, self.voxel_features * 2))

    def intrinsics(self) -> np.ndarray:
        """[3, 3] pinhole intrinsics of ``fov_deg`` at ``image_size`` (integer pixel centres)."""
        s = self.image_size
        f = 0.5 * s / math.tan(math.radians(self.fov_deg) / 2.0)
        return np.array([[f, 0.0, (s - 1) / 2.0], [0.0, f, (s - 1) / 2.0], [0.0, 0.0, 1.0]], np.float32)


# --------------------------------------------------------------------------------------------------
# Camera code


def camera_code(azimuth, elevation):
    """θ [B, 4] = (cos el, sin el, cos az, sin az) from [B] angles in radians (see the module docstring)."""
    return jnp.stack([jnp.cos(elevation), jnp.sin(elevation), jnp.cos(azimuth), jnp.sin(azimuth)], axis=-1)


def angles_from_c2w(c2w):
    """(azimuth [...], elevation [...]) of OpenCV cameras ``c2w`` [..., 4, 4] looking at the origin of the
    z-up world: the inverse of `nvs_jax.camera.spherical_pose_jax` (the camera centre's direction)."""
    p = c2w[..., :3, 3]
    r = jnp.sqrt(jnp.sum(jnp.square(p), axis=-1))
    return jnp.arctan2(p[..., 1], p[..., 0]), jnp.arcsin(jnp.clip(p[..., 2] / jnp.maximum(r, 1e-12), -1.0, 1.0))


# --------------------------------------------------------------------------------------------------
# Generators (Sec. 3.1, Fig. 3)


def _upsample2(x):
    """Nearest-neighbour ×2 of x [B, H, W, C] (the official generators' ``F.unpooling_2d``)."""
    return jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)


def _lrelu(x):
    return jax.nn.leaky_relu(x, 0.2)


class RGBDHead(nn.Module):
    """Features [B, H, W, C] -> (rgb [B, H, W, 3] linear, depth [B, H, W] > 0).

    RGB is an equalised 1x1 convolution with gain 1 (official ``toRGB``). Depth is
    ``1 / (softplus(h) + 1e-4)`` of a 1x1 convolution whose weight starts at 0 and bias at
    softplus⁻¹(1), so every generated depth starts at ~1 -- the camera's distance to the origin,
    i.e. a surface through the look-at point (official ``EqualizedConv2d`` for the depth channel).
    """

    @nn.compact
    def __call__(self, h):
        rgb = style.EqualizedConv(3, (1, 1), gain=1.0, name="to_rgb")(h)
        c = h.shape[-1]
        kernel = self.param("depth_kernel", nn.initializers.zeros, (c, 1), jnp.float32)
        bias = self.param("depth_bias", nn.initializers.constant(DEPTH_BIAS), (1,), jnp.float32)
        # Equalised like the other layers (run-time scale), so Adam moves it at the same speed.
        logit = jnp.matmul(h, kernel * style.he_constant(c, 1.0))[..., 0] + bias[0]
        return rgb, 1.0 / (jax.nn.softplus(logit) + DEPTH_EPS)


class PGGANGenerator(nn.Module):
    """RGBD-GAN's PGGAN-like generator (Sec. 3.1): z [B, Z], θ [B, 4] -> (rgb, depth).

    [z, 10 θ] -> equalised dense to 4x4 x widths[0] -> 3x3 conv; then per level nearest ×2 and two 3x3
    convolutions; each layer a leaky ReLU (0.2) and unit-L2 normalisation of the feature vectors
    (official ``DCGANBlock``). The camera enters only at the input. No progressive growing: the
    networks are trained at their final resolution (the cpu preset's 32² needs no fade-in).
    Departure: the 3x3 conv at 4² (``conv4``) after the dense layer is not in the official generator,
    which goes from the dense 4x4 map straight to the first up-sampling; it is kept so that the
    committed records stay the model's (removing it changes every PGGAN result).
    """

    widths: Sequence[int]
    camera_gain: float = 1.0  # `RGBDGANConfig.camera_gain`

    @nn.compact
    def __call__(self, z, theta):
        b = z.shape[0]
        h = jnp.concatenate([style.pixel_norm(z), 10.0 * self.camera_gain * theta], axis=-1)
        c0 = self.widths[0]
        h = style.EqualizedDense(16 * c0, name="dense")(h).reshape(b, 4, 4, c0)
        h = style.l2_normalize(_lrelu(h))
        h = style.l2_normalize(_lrelu(style.EqualizedConv(c0, (3, 3), name="conv4")(h)))
        for i, c in enumerate(self.widths[1:]):
            h = _upsample2(h)
            h = style.l2_normalize(_lrelu(style.EqualizedConv(c, (3, 3), name=f"conv{i}a")(h)))
            h = style.l2_normalize(_lrelu(style.EqualizedConv(c, (3, 3), name=f"conv{i}b")(h)))
        return RGBDHead(name="head")(h)


class StyleMapping(nn.Module):
    """The StyleGAN-like generator's MLPs (trained at 1e-5): z [B, Z], θ [B, 4] -> (w, w_cam), both [B, W].

    w = the mapping network of z; w_cam = an MLP on [w, 16 θ] (two equalised layers), the style of
    the 4² and 8² blocks -- the only place the camera enters (Sec. 3.1).
    """

    width: int
    num_layers: int
    camera_gain: float = 1.0  # `RGBDGANConfig.camera_gain`

    @nn.compact
    def __call__(self, z, theta):
        w = style.MappingNetwork(self.width, self.num_layers, name="mapping")(z)
        h = jnp.concatenate([w, 16.0 * self.camera_gain * theta], axis=-1)
        h = _lrelu(style.EqualizedDense(self.width, name="camera0")(h))
        w_cam = _lrelu(style.EqualizedDense(self.width, name="camera1")(h))
        return w, w_cam


class StyleSynthesis(nn.Module):
    """The StyleGAN-like synthesis network: (w, w_cam, noise keys [B]) -> (rgb, depth).

    A learned 4x4 constant, then per level (nearest ×2 from 8² on) two 3x3 equalised convolutions,
    each followed by noise, a leaky ReLU and AdaIN; the styles of the first ``camera_levels`` levels
    (official 2: 4² and 8²) come from w_cam, the finer ones from w. The noise of example b at layer l is drawn from
    ``fold_in(noise_keys[b], l)``, so it depends on that example's key alone.
    """

    widths: Sequence[int]
    camera_levels: int = 2  # `RGBDGANConfig.camera_levels`

    @nn.compact
    def __call__(self, w, w_cam, noise_keys):
        b = w.shape[0]
        c0 = self.widths[0]
        const = self.param("const", nn.initializers.ones, (1, 4, 4, c0), jnp.float32)
        h = jnp.broadcast_to(const, (b, 4, 4, c0))
        layer = 0
        for i, c in enumerate(self.widths):
            s = w_cam if i < self.camera_levels else w
            if i > 0:
                h = _upsample2(h)
            for j in range(2):
                if not (i == 0 and j == 0):
                    h = style.EqualizedConv(c, (3, 3), name=f"conv{i}_{j}")(h)
                shape = h.shape[1:3] + (1,)
                noise = jax.vmap(lambda k, l=layer, sh=shape: jax.random.normal(jax.random.fold_in(k, l), sh))(
                    noise_keys)
                h = style.NoiseInjection(name=f"noise{i}_{j}")(h, noise=noise)
                h = style.AdaIN(name=f"style{i}_{j}")(_lrelu(h), s)
                layer += 1
        return RGBDHead(name="head")(h)


def _networks(cfg: RGBDGANConfig):
    d = style.ResNetDiscriminator(widths=cfg.d_widths, head="conv")
    if cfg.generator == "pggan":
        return {"gen": PGGANGenerator(cfg.widths, cfg.camera_gain)}, d
    if cfg.generator == "deepvoxels":
        return {"gen": cfg.voxel_synthesis(), "map": style.MappingNetwork(cfg.mapping_width, cfg.mapping_layers)}, d
    return {"gen": StyleSynthesis(cfg.widths, cfg.camera_levels), "map": StyleMapping(cfg.mapping_width, cfg.mapping_layers,
                                                                   cfg.camera_gain)}, d


def generate(cfg: RGBDGANConfig, g_params, z, azimuth, elevation, noise_keys, *, return_logits: bool = False):
    """G(z, c): z [B, Z], angles [B] radians, noise_keys [B] typed keys -> (rgb [B, H, W, 3] in ~[-1, 1],
    depth [B, H, W]). ``g_params`` is ``{"gen": ..., "map": ...}`` (no "map" for PGGAN).
    ``return_logits`` (the DeepVoxels-based generator, opacity or softmax occlusion): also return its
    occlusion logits [B, D, H, W]."""
    nets, _ = _networks(cfg)
    if return_logits and (cfg.generator != "deepvoxels" or cfg.occlusion == "hologan"):
        raise ValueError("return_logits needs the DeepVoxels-based generator with occlusion 'opacity' or 'softmax'")
    if cfg.generator == "deepvoxels":
        z1, z2 = jnp.split(z, 2, axis=-1)
        w, w2 = (nets["map"].apply({"params": g_params["map"]}, zz) for zz in (z1, z2))
        c2w = camera.spherical_pose_jax(azimuth, elevation, cfg.camera_radius)
        if not cfg.conditional:
            c2w = jnp.broadcast_to(camera.spherical_pose_jax(jnp.zeros(()), jnp.zeros(()), cfg.camera_radius), c2w.shape)
        out = nets["gen"].apply({"params": g_params["gen"]}, w, c2w, jnp.asarray(cfg.intrinsics()), w_render=w2,
                                return_aux=return_logits)
        return (out[0], out[1], out[2]["logits"]) if return_logits else out
    theta = camera_code(azimuth, elevation)
    if not cfg.conditional:  # the unconditional baseline: the same (zero) code for every camera
        theta = jnp.zeros_like(theta)
    if cfg.generator == "pggan":
        return nets["gen"].apply({"params": g_params["gen"]}, z, theta)
    w, w_cam = nets["map"].apply({"params": g_params["map"]}, z, theta)
    return nets["gen"].apply({"params": g_params["gen"]}, w, w_cam, noise_keys)


def _discriminate(cfg, d_params, rgb):
    _, d = _networks(cfg)
    return d.apply({"params": d_params}, rgb)[..., 0]


# --------------------------------------------------------------------------------------------------
# Losses (Eq. 5, 6 through `nvs_jax.render.warp`) and, beyond the paper, the camera-contrast term


def batch_3d_loss(rgb1, depth1, rgb2, depth2, intrinsics, c2w1, c2w2, *, occlusion_aware, depth_weight,
                  occlusion_tolerance: float = 0.0, gradient: str = "rgbd"):
    """L_3D of a batch of pairs as the official code normalises it: Eq. 5 per pair over all pixels (invalid
    ones count as 0; `warp.rgbd_consistency_loss` with ``normalize="all"``), averaged over the pairs.
    rgb [B, H, W, C], depth [B, H, W], c2w [B, 4, 4], intrinsics [3, 3] -> scalar."""
    one = functools.partial(warp.rgbd_consistency_loss, occlusion_aware=occlusion_aware, depth_weight=depth_weight,
                            occlusion_tolerance=occlusion_tolerance, normalize="all", gradient=gradient)
    return jnp.mean(jax.vmap(one, in_axes=(0, 0, 0, 0, None, 0, 0))(rgb1, depth1, rgb2, depth2, intrinsics,
                                                                    c2w1, c2w2))


def opacity_prior(logits):
    """Beyond the paper: the mean over samples of Neural Volumes' beta prior (Lombardi et al. 2019; there
    on the ray's accumulated opacity, here on each sample) on the opacity σ = sigmoid(logits),
    log(0.1 + σ) + log(1.1 − σ), shifted by its value at σ ∈ {0, 1} so that it is 0 there and
    log(0.36 / 0.11) ≈ 1.19 at σ = ½. logits [...] -> scalar ≥ 0 (up to rounding)."""
    sigma = jax.nn.sigmoid(logits)
    return jnp.mean(jnp.log(0.1 + sigma) + jnp.log(1.1 - sigma)) - math.log(0.11)


def camera_contrast(rgb1, depth1, rgb2, depth2, intrinsics, c2w1, c2w2, *, ratio, occlusion_aware,
                    occlusion_tolerance: float = 0.0, mean: str = "all"):
    """The camera-contrast term (beyond the paper): per pair, relu(L_warp - ratio · L_still), averaged over
    the pairs. rgb [B, H, W, C], depth [B, H, W], c2w [B, 4, 4], intrinsics [3, 3] -> scalar.

    L_warp is the colour part of Eq. 5 (both directions) and L_still the same two directions under the
    explanation "nothing moved", |rgb1 - rgb2| at the same pixel. Why: at a flat initial depth Eq. 5 is
    lowest for a pair that ignores the camera (rgb1 = rgb2 makes L_warp small and nothing pushes back:
    `experiments/rgbdgan/README.md`, the probe); this term is zero only once the generated depth's warp
    explains the pair at least 1 / ratio times better than no motion, which a camera-ignoring pair
    (L_still = 0) never does. ``mean="all"``: L_warp is the official all-pixel mean (invalid pixels count
    as 0) and L_still the mean over every pixel -- a generator can then lower L_warp by making pixels
    invalid; ``"valid"``: both are means over the pixels valid in each direction.
    """
    if mean not in ("all", "valid"):
        raise ValueError(f"mean must be 'all' or 'valid', got {mean!r}")
    h, w, c = rgb1.shape[1:]

    def one(r1, d1, r2, d2, a, b):
        t = warp.rgbd_consistency_terms(r1, d1, r2, d2, intrinsics, a, b, occlusion_aware=occlusion_aware,
                                        occlusion_tolerance=occlusion_tolerance)
        still = jnp.sum(jnp.abs(r1 - r2), axis=-1)  # [H, W], the same pixel in both views
        if mean == "all":
            return jax.nn.relu(jnp.sum(t.rgb * t.count / (h * w)) - ratio * 2.0 * jnp.sum(still) / (h * w * c))
        l_still = jnp.sum(t.mask * still[None], axis=(1, 2)) / (jnp.maximum(t.count, 1) * c)
        return jax.nn.relu(jnp.sum(t.rgb) - ratio * jnp.sum(l_still))

    return jnp.mean(jax.vmap(one)(rgb1, depth1, rgb2, depth2, c2w1, c2w2))


# --------------------------------------------------------------------------------------------------
# The trainer's interface


def sample_cameras(cfg, key, pairs: int) -> rgbdgan_camera.CameraPair:
    """G's camera pairs (Sec. 2.2.2, App. A): the first camera from the prior (azimuth ``cfg.azimuth_range``,
    elevation ``cfg.elevation_range``), the second within 0.5 rad azimuth and half the elevation range's
    half-width, towards the centre (official ``CameraParamPrior``; `rgbdgan_camera.sample_camera_pair`)."""
    return rgbdgan_camera.sample_camera_pair(key, pairs, azimuth_range=cfg.azimuth_range,
                                     elevation_range=cfg.elevation_range)


def fake_pairs(cfg, key, half: int):
    """What one step's generator renders: (cameras, azimuth [2 half], elevation [2 half], z [2 half, Z],
    noise keys [2 half]) from the step key -- ``half`` pairs, the first views then the second views, both
    views of a pair sharing z and noise."""
    k_cam, k_z, k_noise = jax.random.split(key, 3)
    cams = sample_cameras(cfg, k_cam, half)
    az = jnp.concatenate([cams.azimuth1, cams.azimuth2])
    el = jnp.concatenate([cams.elevation1, cams.elevation2])
    z = jax.random.normal(k_z, (half, cfg.z_dim))
    nk = jax.random.split(k_noise, half)
    return cams, az, el, jnp.concatenate([z, z]), jnp.concatenate([nk, nk])


def batch(cfg, ds, indices, *, rng):
    """Real images only for training (plus the intrinsics the 3D loss warps with, and an item ``seed``);
    evaluation splits add ``tgt_c2w`` -- the data's cameras, so evaluation generates at the split's
    camera distribution. Training poses and depth are never put in a training batch."""
    del cfg, rng
    if ds.pairs is not None:  # items would be pairs, not images: a silent subset of the frames
        raise ValueError(f"RGBD-GAN draws single images, but this split has {len(ds.pairs)} (source, target) pairs "
                         f"of its {len(ds.images)} frames (a category dataset generated with --views > 1); train the "
                         "GAN on data generated with --views 1")
    idx = np.asarray(indices, np.int64)
    out = {"image": ds.images[idx], "intrinsics": ds.intrinsics[idx], "seed": idx.astype(np.int32)}
    if ds.meta.get("split", "train") != "train":
        out["tgt_c2w"] = ds.c2w[idx]
    return out


def _latents(cfg, seed):
    """(z [B, Z], noise keys [B]) of item seeds [B]: one seed is one object (``fold_in(key(0), seed)``)."""
    keys = jax.vmap(lambda s: jax.random.fold_in(jax.random.key(0), s))(seed)
    z = jax.vmap(lambda k: jax.random.normal(jax.random.fold_in(k, 0), (cfg.z_dim,)))(keys)
    noise_keys = jax.vmap(lambda k: jax.random.fold_in(k, 1))(keys)
    return z, noise_keys


def check_intrinsics(cfg, k) -> None:
    """The DeepVoxels-based generator renders with the static intrinsics of ``fov_deg`` at ``image_size``
    (its frustum is built once); data ``k`` [3, 3] with other intrinsics is refused, naming fov_deg."""
    k = np.asarray(k, np.float64)
    if not np.allclose(k, cfg.intrinsics(), rtol=1e-3, atol=1e-3):
        raise ValueError(f"the deepvoxels generator renders with fov_deg={cfg.fov_deg} (intrinsics "
                         f"{cfg.intrinsics().tolist()}), the data's are {k.tolist()}: set fov_deg to the data's")


def configure(cfg, ds):
    """What the training data states about the model (`nvs_jax.train.fit` calls this on the host data,
    before tracing ``init``): the DeepVoxels-based generator's intrinsics are checked against the data's
    (`check_intrinsics`); nothing is changed."""
    if cfg.generator == "deepvoxels" and len(ds) > 0:
        check_intrinsics(cfg, ds.intrinsics[0])
    return cfg


def init(cfg, batch, *, key):
    b, h, w = batch["image"].shape[:3]
    if (h, w) != (cfg.image_size, cfg.image_size):
        raise ValueError(f"RGBD-GAN with image_size {cfg.image_size} got {h}x{w} images: set image_size= to "
                         f"the data's (the trainer resizes the data to it)")
    nets, d = _networks(cfg)
    kg, km, kd = jax.random.split(key, 3)
    z, nk = _latents(cfg, jnp.zeros((1,), jnp.int32))
    theta = jnp.zeros((1, 4), jnp.float32)
    g = {}
    if cfg.generator == "deepvoxels":
        k = batch.get("intrinsics")
        if k is not None and not isinstance(k, jax.core.Tracer):  # traced (the trainer): `configure` checked
            check_intrinsics(cfg, k[0])
        z1 = z[:, : cfg.z_dim // 2]
        g["map"] = nets["map"].init(km, z1)["params"]
        wv = nets["map"].apply({"params": g["map"]}, z1)
        c2w = camera.spherical_pose_jax(jnp.zeros((1,)), jnp.zeros((1,)), cfg.camera_radius)
        g["gen"] = nets["gen"].init(kg, wv, c2w, jnp.asarray(cfg.intrinsics()), w_render=wv)["params"]
    elif cfg.generator == "pggan":
        g["gen"] = nets["gen"].init(kg, z, theta)["params"]
    else:
        g["map"] = nets["map"].init(km, z, theta)["params"]
        wv, wc = nets["map"].apply({"params": g["map"]}, z, theta)
        g["gen"] = nets["gen"].init(kg, wv, wc, nk)["params"]
    d_params = d.init(kd, jnp.zeros((1, h, w, 3), jnp.float32))["params"]
    params = {**g, "dis": d_params, "gen_ema": jax.tree.map(jnp.copy, g)}
    return params, {}


def optimizers(cfg):
    def adam(lr):
        return optax.chain(optax.clip_by_global_norm(cfg.clip_norm), optax.adam(lr, b1=cfg.beta1, b2=cfg.beta2))

    opts = {"gen": adam(cfg.lr_g), "dis": adam(cfg.lr_d)}
    if cfg.generator in ("stylegan", "deepvoxels"):
        opts["map"] = adam(cfg.lr_mapping)
    return opts


def train_step(cfg, state, batch, *, key, fraction, optimizers):
    """One simultaneous G / D update (as the official updater: D's loss uses the fakes of the G that
    was just differentiated, before its update).

    Logged: ``loss/g_3d`` and ``loss/g_depth_floor`` are the raw terms (Eq. 5 and the floor), measured
    from step 0 so that a curve shows what the generator does before it is asked to be consistent;
    they enter ``loss/g`` (× λ_3D) only while ``warmup_on`` is 1."""
    real = 2.0 * batch["image"] - 1.0
    b = real.shape[0]
    if b % 2:
        raise ValueError(f"RGBD-GAN needs an even batch (pairs share z), got {b}")
    half = b // 2
    cams, az, el, z, nk = fake_pairs(cfg, key, half)
    c2w1, c2w2 = cams.poses(cfg.camera_radius)
    k = batch["intrinsics"][0]
    on = (fraction >= cfg.warmup)
    g_names = [n for n in ("gen", "map") if n in state.params]
    g_params = {n: state.params[n] for n in g_names}
    d_params = state.params["dis"]

    def g_loss(gp):
        if cfg.lambda_opacity:
            rgb, depth, logits = generate(cfg, gp, z, az, el, nk, return_logits=True)
        else:
            rgb, depth = generate(cfg, gp, z, az, el, nk)
        adv = losses.nonsaturating_g(_discriminate(cfg, d_params, rgb))
        terms = {"adv": adv}
        loss = adv
        if cfg.lambda_opacity:  # beyond the paper, from step 0: samples empty or opaque
            terms["opacity"] = opacity_prior(logits)
            loss = loss + cfg.lambda_opacity * terms["opacity"]
        if cfg.use_3d:
            l3d = batch_3d_loss(rgb[:half], depth[:half], rgb[half:], depth[half:], k, c2w1, c2w2,
                                occlusion_aware=on if cfg.occlusion_aware else False, depth_weight=cfg.geo_weight,
                                occlusion_tolerance=cfg.occlusion_tolerance,
                                gradient="rgbd" if cfg.rgb_grad_3d else "depth")
            floor = warp.depth_floor_penalty(depth, cfg.depth_min, reduce="mean")  # Eq. 6, the official mean
            l3d_total = l3d + cfg.lambda_depth * floor
            terms.update({"3d": l3d, "depth_floor": floor})
            if cfg.lambda_contrast:
                contrast = camera_contrast(rgb[:half], depth[:half], rgb[half:], depth[half:], k, c2w1, c2w2,
                                           ratio=cfg.contrast_ratio,
                                           occlusion_aware=on if cfg.occlusion_aware else False,
                                           occlusion_tolerance=cfg.occlusion_tolerance)
                l3d_total = l3d_total + cfg.lambda_contrast * contrast
                terms["contrast"] = contrast
            loss = loss + on.astype(jnp.float32) * cfg.lambda_3d * l3d_total
        return loss, (terms, rgb, depth)

    (lg, (terms, fake_rgb, fake_depth)), g_grads = jax.value_and_grad(g_loss, has_aux=True)(g_params)
    fake_rgb = jax.lax.stop_gradient(fake_rgb)

    def d_loss(dp):
        adv = losses.nonsaturating_d(_discriminate(cfg, dp, real), _discriminate(cfg, dp, fake_rgb))
        r1 = losses.r1_penalty(lambda x: _discriminate(cfg, dp, x), real, weight=cfg.r1_weight)
        return adv + r1, (adv, r1)

    (ld, (d_adv, r1)), d_grads = jax.value_and_grad(d_loss, has_aux=True)(d_params)
    state, norms = apply_gradients(state, {**g_grads, "dis": d_grads}, optimizers)
    ema = jax.tree.map(lambda e, p: cfg.ema_decay * e + (1.0 - cfg.ema_decay) * p, state.params["gen_ema"],
                       {n: state.params[n] for n in g_names})
    state = state.replace(params={**state.params, "gen_ema": ema})
    out = {"loss": lg + ld, "loss/g": lg, "loss/d": ld, "loss/d_adv": d_adv, "loss/r1": r1,
           **{f"loss/g_{n}": v for n, v in terms.items()}, "warmup_on": on.astype(jnp.float32),
           "depth_mean": jnp.mean(fake_depth), **norms}
    return state, out


def predict(cfg, state, inputs):
    """The EMA generator at cameras ``tgt_c2w`` [B, 4, 4] (azimuth and elevation read from the camera
    centre; distance and roll are ignored: G only knows the two angles) for objects ``seed`` [B].
    Without ``tgt_c2w`` (training-split batches) the cameras are drawn from the prior by seed."""
    seed = inputs["seed"].astype(jnp.int32)
    z, nk = _latents(cfg, seed)
    if "tgt_c2w" in inputs:
        az, el = angles_from_c2w(inputs["tgt_c2w"].astype(jnp.float32))
    else:
        cam = jax.vmap(lambda s: rgbdgan_camera.sample_camera_pair(jax.random.fold_in(jax.random.key(1), s), 1,
                                                           azimuth_range=cfg.azimuth_range,
                                                           elevation_range=cfg.elevation_range))(seed)
        az, el = cam.azimuth1[:, 0], cam.elevation1[:, 0]
    rgb, depth = generate(cfg, state.params["gen_ema"], z, az, el, nk)
    return {"image": jnp.clip(0.5 * (rgb + 1.0), 0.0, 1.0), "depth": depth}


def evaluator(cfg):
    """SWD (PGGAN's multi-scale sliced Wasserstein distance, × 10³, levels averaged) between the images
    generated at the split's cameras and the split's real images, accumulated over the split ("min",
    primary); also the generated depth's mean and spread (no direction: there is no target for an
    unconditional sample's depth)."""

    def per_batch(batch, pred):
        return {"fake": pred["image"], "real": batch["image"], "depth": pred["depth"]}

    def init():
        return {"fake": [], "real": [], "depth": []}

    def update(acc, outputs, batch):
        return {k: acc[k] + [np.asarray(outputs[k])] for k in acc}

    def result(acc):
        fake, real = np.concatenate(acc["fake"]), np.concatenate(acc["real"])
        depth = np.concatenate(acc["depth"])
        swd = metrics.sliced_wasserstein_distance(fake, real, key=jax.random.key(0),
                                                  patches_per_image=cfg.eval_swd_patches)
        swd = np.asarray(swd, np.float64) * 1e3
        summary = {"swd": float(swd.mean()), "depth_mean": float(depth.mean()),
                   "depth_std_per_image": float(depth.reshape(len(depth), -1).std(axis=1).mean())}
        for i, v in enumerate(swd):
            summary[f"swd_level{i}"] = float(v)
        return summary, {}

    return evaluation.Evaluator(directions={"swd": "min"}, primary="swd", per_batch=per_batch, init=init,
                                update=update, result=result)


# --------------------------------------------------------------------------------------------------
# Variants and presets

VARIANTS = {
    "pggan": dict(generator="pggan", use_3d=True),
    "pggan_no3d": dict(generator="pggan", use_3d=False),
    "stylegan": dict(generator="stylegan", use_3d=True),
    "stylegan_no3d": dict(generator="stylegan", use_3d=False),
    # the paper's baseline rows: unconditional RGB GANs (no camera input, no 3D loss)
    "pggan_uncond": dict(generator="pggan", use_3d=False, conditional=False),
    "stylegan_uncond": dict(generator="stylegan", use_3d=False, conditional=False),
    # ablations of the 3D loss on StyleGAN
    "stylegan_no_floor": dict(generator="stylegan", use_3d=True, lambda_depth=0.0),
    "stylegan_no_occlusion": dict(generator="stylegan", use_3d=True, occlusion_aware=False),
    # beyond the paper: the camera-contrast term (`camera_contrast`) on top of the 3D loss
    # (images shaped by the GAN and the contrast term, depth by L_3D: L_3D's RGB gradient stopped)
    "stylegan_contrast": dict(generator="stylegan", use_3d=True, lambda_contrast=5.0, rgb_grad_3d=False),
    "pggan_contrast": dict(generator="pggan", use_3d=True, lambda_contrast=5.0, rgb_grad_3d=False),
    # the DeepVoxels-based generator (Table 1's "DeepVoxels" rows, "HoloGAN-like"): λ_3D 0.3, λ_geo 3
    "deepvoxels": dict(generator="deepvoxels", use_3d=True, occlusion="opacity", lambda_3d=0.3),
    "deepvoxels_no3d": dict(generator="deepvoxels", use_3d=False, occlusion="opacity"),
    "deepvoxels_softmax": dict(generator="deepvoxels", use_3d=True, occlusion="softmax", lambda_3d=0.3),
    # beyond the paper: the same, each sample's opacity pushed to 0 or 1 (`opacity_prior`); λ 10 puts the
    # prior's gradient near the adversarial term's at the official cpu run's step-3,000 generator (seed 0,
    # `experiments/rgbdgan/opacity_weight.py`: global norms 0.147 per unit λ against 1.77, ratio 12.1)
    "deepvoxels_binary": dict(generator="deepvoxels", use_3d=True, occlusion="opacity", lambda_3d=0.3,
                              lambda_opacity=10.0),
    "hologan": dict(generator="deepvoxels", use_3d=False, occlusion="hologan"),
}
# Sizes of the DeepVoxels-based generator per preset (`nvs_jax.rgbdgan_voxel`: the official widths at
# paper size; a 16³ × 16 volume, D = 28 at cpu size).
_VOXEL = {
    "paper": dict(image_size=64, z_dim=512, mapping_width=256, voxel_widths=(64, 64, 32, 32), voxel_features=32,
                  voxel_planes=56, render_widths=(512, 1024, 1024, 512, 256), d_widths=(64, 128, 256, 256, 256)),
    "cpu": dict(z_dim=128, mapping_width=64, voxel_widths=(32, 32, 16), voxel_features=16, voxel_planes=28,
                render_widths=(64, 128, 128, 64, 32)),
    "smoke": dict(z_dim=16, mapping_width=8, voxel_widths=(8, 8), voxel_features=8, voxel_planes=14,
                  render_widths=(8, 8, 8, 8, 8)),
}

# CPU: 32², the paper's structure with narrow layers and a 4-layer mapping network.
_CPU = dict(image_size=32, z_dim=64, widths=(64, 64, 32, 16), d_widths=(16, 32, 64, 64), mapping_layers=4,
            mapping_width=64, warmup=0.1)
# Smoke: 16², widths 8, for tests that compile every variant in seconds.
_SMOKE = dict(image_size=16, z_dim=8, widths=(8, 8, 8), d_widths=(8, 8, 8), mapping_layers=2, mapping_width=8,
              warmup=0.5, eval_swd_patches=16)


def variant_config(variant: str, preset: str = "paper", **overrides) -> RGBDGANConfig:
    """The `RGBDGANConfig` of ``variant`` at ``preset`` size ("smoke", "cpu" or "paper")."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown RGBD-GAN variant {variant!r}; choose from {sorted(VARIANTS)}")
    sizes = {"smoke": _SMOKE, "cpu": _CPU, "paper": {}}
    if preset not in sizes:
        raise ValueError(f"unknown preset {preset!r}; choose from {sorted(sizes)}")
    voxel = _VOXEL[preset] if VARIANTS[variant]["generator"] == "deepvoxels" else {}
    return RGBDGANConfig(**{**sizes[preset], **voxel, **VARIANTS[variant], **overrides})


def _schedule(variant: str, preset: str) -> dict:
    """The category schedule; the DeepVoxels-based generator's paper run is at batch 10 (its official config;
    its 64² is the image_size of its config)."""
    sched = dict(schedule("category", preset))
    if preset == "paper" and VARIANTS[variant]["generator"] == "deepvoxels":
        sched.update(batch_size=10)
    return sched


for _variant in VARIANTS:
    _kind = "unconditional RGB" if not VARIANTS[_variant].get("conditional", True) else "camera-conditioned RGBD"
    register(ModelSpec(
        name=f"rgbdgan_{_variant}", family="category", config=RGBDGANConfig,
        presets={p: (_schedule(_variant, p), variant_config(_variant, p)) for p in ("smoke", "cpu", "paper")},
        init=init, optimizers=optimizers, train_step=train_step, predict=predict, inputs=INPUTS, batch=batch,
        evaluator=evaluator, configure=configure,
        description=f"RGBD-GAN ({_variant.replace('_', ' ')}): {_kind} generation of one category"),
        replace=True)
