"""SynSin (Wiles et al., CVPR 2020): view synthesis from a single image, its ablations and its voxel
baselines, as configurations of one model.

Reads like the paper's Fig. 2: the spatial feature network f embeds the input image I into features F
(ResNet blocks, Sec. 3.1), the depth regressor d predicts a depth map D (U-Net, sigmoid scaled to
[min_depth, max_depth]); F and D give a point cloud P which is moved by the relative pose T and rendered
by `nvs_jax.render.splat.splat_points` (Sec. 3.2, Eq. 1-2); the refinement network g turns the rendered
features into the image I_G (ResNet blocks with two down- and two up-sampling blocks, noise-injected
batch norm, spectral norm, tanh; Sec. 3.3). Training minimises
L = λ_GAN L_GAN + λ_l1 L_l1 + λ_c L_c (Sec. 3.4) against two multi-layer patch discriminators at two
scales with a hinge loss and discriminator feature matching.

Variants (each a `SynSinConfig`; see `VARIANTS`): ``synsin``; ``small_footprint`` (r = 0.5 px at 256²,
K = 128); ``hard_z`` (K = 1, r = 4); ``rgb`` (colours are splatted, no f); ``gt_depth`` (D is the
ground truth); ``depth_supervised`` (d is trained with L1 against ground-truth depth as well); and the
voxel baselines ``vox_ours`` and ``vox_unet`` (appendix C): f's features are lifted into a voxel grid
in the source camera frame (`nvs_jax.render.voxels.lift`), resampled onto the target camera's frustum
(`sample_frustum`), weighted by a 3D occlusion network with a softmax over depth (`composite_depth`)
and decoded by g — with ResNet blocks (``vox_ours``) or U-Nets (``vox_unet``) for f and g.

Presets: ``paper`` is the paper's recipe at 256² (Sec. 4: Adam 1e-4 for G, 1e-2 for D); ``released``
is the same network, data and schedule with the learning rates the released code's optimisers
actually use (G 5e-4, D 2e-3: its ``--lr 0.0001`` flag never reaches them, ``lr_g`` / ``lr_d``
keep their defaults); ``cpu`` (64²) and ``smoke`` shrink widths, not structure (cpu: f and d at half
the released widths, g at 3/8 so that a step keeps the time the cpu schedule is sized for; see ``_CPU``).

Where the released code (facebookresearch/synsin) is followed over the paper's text or figures:
* Feature matching: the L1 distances of every intermediate discriminator layer are summed and the
  sum is averaged over the two scales, times λ_feat = 10 (``Σ_layers λ_feat / num_D``), not averaged
  over layers.
* Noise-injected batch norm is used in f's blocks as well as g's; its projections W_g, W_b are
  spectrally normalised linear layers with an ordinary (non-zero) initialisation, so the noise acts
  from the first step; BN has no affine of its own (`nvs_jax.nets.blocks.NoiseBatchNorm`). The noise
  is drawn at test time too: `predict` has no key, so it draws from a fixed key (0) — a real draw,
  repeatable from run to run as the released evaluation's ``torch.manual_seed(0)``. The draw belongs to
  an example's position in its batch, so a different batch size gives an example other noise.
* ResNet blocks resample at the end of both branches, after the second conv (down: 3x3 stride-2
  average pool with padding 1; up: bilinear), and the shortcut has a 1x1 conv whenever the block
  resamples or changes width; f and g end with their last block (f: 64 channels, g: 3 channels, then
  tanh), no extra head. Widths are those of ``resnet_256W8UpDown64``: f 32, 32, 32, 64 × 5; g 64,
  128 (down), 256 (down), 256, 128 (up), 128 (up), 128, 3.
* d is the released 8-level U-Net (256² down to 1 × 1; widths 32, 64, 128, 256 × 5) with spectral
  norm on every conv and no batch norm on the innermost level; vox_unet's 2D U-Nets have spectral norm
  too. The cpu preset's d goes down to 1 × 1 at 64² with 6 levels.
* Discriminators: the first and the last conv plain, the others spectrally normalised and followed by
  instance norm (``norm_D = spectralinstance``); the second scale sees a 3x3 stride-2 average pool of
  the image that does not count the padding (`nvs_jax.nets.blocks.PatchDiscriminator`).

Departures, each for a stated reason:
* The content (perceptual) loss needs pretrained VGG weights, which cannot be downloaded here; with
  ``content_weights=""`` (the default) λ_c is not applied and results say so. A user with weights
  passes ``content_weights=/path/vgg19.npz`` (see `nvs_jax.nets.vgg`).
* The splat radius is given at 256² (the paper's 4 px) and scaled with the image, so a 64² model uses
  1 px: the same footprint relative to the image.
* The cpu and smoke presets start the noise projections W_g, W_b at zero (``noise_init="zero"``: the
  layers start as plain batch norm and learn how much noise to let in); the paper and released presets
  keep the released order-1 initialisation. At these short schedules and narrow widths the released
  noise swamps what the networks learn (the measurements are in ``experiments/synsin/README.md``);
  ``synsin_released_noise`` is the cpu preset with the released initialisation. Started at zero, the
  two projections are also no longer spectrally normalised (`nvs_jax.nets.blocks.NoiseBatchNorm`).
* Except the small footprint's: what that ablation tests is a footprint that leaves holes, and the
  holes depend on the radius in pixels, not relative to the image: the ground-truth-depth coverage of
  the Vis pixels that r = 0.5 px gives at 256² is matched at 64² by about the same radius in pixels
  and not by the scaled 0.125 px (``experiments/synsin/README.md``). So the smoke and cpu presets use
  ``radius_px = 0.51`` (a radius in pixels at every image size) and the paper preset keeps 0.5 px at
  256². The hard z-buffer ablation keeps K = 1 and the scaled r = 4 at
  every preset.
* The released splatter (its ``RasterizePointsXYsBlending``, the path every SynSin model renders
  through) clamps d²/r² ≥ 1e-3, so ρ ≤ 0.968 and a point never fully hides what is behind it. The
  paper's ρ has no clamp and the default follows the paper; ``synsin_clamp=True`` applies the released
  clamp (`splat_points`' ``synsin_clamp``). PyTorch3D's strict d < r there is d ≤ r here.
* L1 is measured on [0, 1] images and D sees [−1, 1] ones; the released code measures L1 on [−1, 1]
  images (a factor 2 on λ_l1).
* The discriminators' convs use SAME padding (every map exactly half the size) where pix2pixHD pads
  4x4 convs by 2 (one extra row and column per layer); flax's default initialisers replace PyTorch's
  (the released D is re-initialised Xavier-normal with gain 0.02 where it is not spectrally normalised).
* Vox w/ ours and Vox w/ UNet lift features at a quarter of the image (``voxel_scale = 4``: 64² features
  at 256², the appendix's "C × 64 × 64") at the paper preset. The cpu preset keeps 2 (32² features
  into its 16³ grid), the paper's ratio of two feature pixels per voxel. The appendix gives Vox w/ ours
  "a larger capacity" and lr 0.0004 "as opposed to 0.001 in our model"; neither is specified further
  (the widths are in a figure only; 0.001 is the released ``--lr`` flag, which no optimiser reads, and
  matches neither the paper's 1e-4 / 1e-2 nor the released 5e-4 / 2e-3), so Vox w/ ours has SynSin's
  widths and learning rates at every preset.
"""

from __future__ import annotations

import dataclasses
import os

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from nvs_jax import camera, evaluation, losses
from nvs_jax.checks import to_tuple
from nvs_jax.model_interface import KEY_IMPL, ModelSpec, TrainState, apply_gradients, register, schedule
from nvs_jax.nets import vgg
from nvs_jax.nets.blocks import MultiscaleDiscriminator, ResNetStack, UNet, resample
from nvs_jax.render import voxels
from nvs_jax.render.splat import splat_points

__all__ = ["SynSinConfig", "SynSinGenerator", "VARIANTS", "PRESETS", "INPUTS", "EVAL_NOISE_SEED", "init", "optimizers",
           "train_step", "synthesis_step", "predict", "evaluator", "variant_config", "render_points",
           "render_voxels", "feature_matching"]


@dataclasses.dataclass(frozen=True)
class SynSinRecipe:
    """SynSin's losses, discriminators and optimisers (Sec. 3.4), shared by SynSin and the Im2Im baseline
    (`nvs_jax.synsin_baselines.Im2ImConfig`), which train by the same recipe.

    l1_weight, content_weight, gan_weight, fm_weight: loss weights (λ_l1, λ_c, λ_GAN, λ_feat).
    content_weights: path of local VGG19 weights for the content loss ("" = no content loss).
    disc_features, disc_layers: the two-scale patch discriminators.
    lr_g, lr_d, b1, b2: Adam for the generator and the discriminators.
    """

    l1_weight: float = 1.0
    content_weight: float = 10.0
    gan_weight: float = 1.0
    fm_weight: float = 10.0
    content_weights: str = ""
    disc_features: int = 64
    disc_layers: int = 3
    lr_g: float = 1e-4
    lr_d: float = 1e-2
    b1: float = 0.0
    b2: float = 0.9

    def __post_init__(self):
        for name in ("disc_features", "disc_layers", "lr_g", "lr_d"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        for name in ("l1_weight", "content_weight", "gan_weight", "fm_weight"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not (0 <= self.b1 < 1 and 0 <= self.b2 < 1):
            raise ValueError(f"Adam betas must lie in [0, 1), got b1={self.b1}, b2={self.b2}")
        if self.content_weights and not os.path.isfile(self.content_weights):
            raise ValueError(f"content_weights: no such file {self.content_weights!r}")

    @property
    def uses_content_loss(self) -> bool:
        return bool(self.content_weights) and self.content_weight > 0


@dataclasses.dataclass(frozen=True)
class SynSinConfig(SynSinRecipe):
    """SynSin's hyperparameters; the defaults are the paper's recipe as the released code builds it.
    The losses, discriminators and optimisers are `SynSinRecipe`'s fields.

    renderer: ``"points"`` (SynSin) or ``"voxels"`` (the Vox baselines).
    nets: ``"resnet"`` (SynSin, Vox w/ ours) or ``"unet"`` (Vox w/ UNet) for f and g.
    f_unet_features / g_unet_features: encoder widths of f's and g's U-Nets when ``nets="unet"``.
    use_features: False is the ``rgb`` ablation: the point cloud carries the input colours.
    f_blocks / g_blocks: ((width, "id" | "down" | "up"), ...) ResNet blocks of f and g; the last block
      of f is ``feature_dim`` wide and the last of g is 3 wide (its output, before tanh).
    depth_features: widths of d's U-Net encoder (each one stride-2 level).
    depth_source: ``"predicted"`` or ``"gt"`` (the source view's ground-truth depth).
    depth_supervision: weight of an L1 loss between d's depth and the ground truth (0: none).
    min_depth, max_depth: range of d's sigmoid (the dataset's).
    radius_256: splat radius in pixels at 256² (scaled to the image size).
    radius_px: when > 0, the splat radius in pixels at every image size, in place of ``radius_256``.
    points_per_pixel, gamma, compositor: `splat_points`' K, γ and compositor.
    synsin_clamp: the released splatter's d²/r² ≥ 1e-3 clamp (off: the paper's ρ).
    noise_init: ``"released"`` (the noise projections of f's and g's batch norm start at order 1) or
      ``"zero"`` (they start at zero and are learned; the cpu and smoke presets, see the module docstring).
    voxel_*: the Vox baselines' grid (in the source camera frame), its frustum and occlusion net;
      voxel_scale: the image is voxel_scale times the lifted feature maps' size.
    """

    renderer: str = "points"
    nets: str = "resnet"
    use_features: bool = True
    feature_dim: int = 64
    f_blocks: tuple = ((32, "id"), (32, "id"), (32, "id"), (64, "id"), (64, "id"), (64, "id"), (64, "id"),
                       (64, "id"))
    g_blocks: tuple = ((64, "id"), (128, "down"), (256, "down"), (256, "id"), (128, "up"), (128, "up"),
                       (128, "id"), (3, "id"))
    depth_features: tuple = (32, 64, 128, 256, 256, 256, 256, 256)
    f_unet_features: tuple = (32, 64, 128, 256)
    g_unet_features: tuple = (32, 64, 128, 256)
    depth_source: str = "predicted"
    depth_supervision: float = 0.0
    min_depth: float = 0.1
    max_depth: float = 10.0
    radius_256: float = 4.0
    radius_px: float = 0.0
    points_per_pixel: int = 128
    gamma: float = 1.0
    compositor: str = "alpha"
    synsin_clamp: bool = False
    noise_init: str = "released"
    voxel_resolution: int = 32
    voxel_side: float = 8.0
    voxel_center_z: float = 4.1
    voxel_planes: int = 32
    voxel_scale: int = 4
    occlusion_features: tuple = (16, 32)

    def __post_init__(self):
        super().__post_init__()
        # configs read back from config.json carry lists; frozen configs must stay hashable (jit statics)
        for name in ("f_blocks", "g_blocks", "depth_features", "f_unet_features", "g_unet_features",
                     "occlusion_features"):
            object.__setattr__(self, name, to_tuple(getattr(self, name)))
        if self.renderer not in ("points", "voxels"):
            raise ValueError(f"renderer must be 'points' or 'voxels', got {self.renderer!r}")
        if self.nets not in ("resnet", "unet"):
            raise ValueError(f"nets must be 'resnet' or 'unet', got {self.nets!r}")
        if self.depth_source not in ("predicted", "gt"):
            raise ValueError(f"depth_source must be 'predicted' or 'gt', got {self.depth_source!r}")
        if not 0 < self.min_depth < self.max_depth:
            raise ValueError(f"need 0 < min_depth < max_depth, got {self.min_depth}, {self.max_depth}")
        if self.renderer == "voxels" and not self.use_features:
            raise ValueError("the voxel baselines lift features; use_features must be True")
        for name in ("radius_256", "points_per_pixel", "feature_dim", "voxel_resolution",
                     "voxel_planes", "voxel_side", "voxel_scale"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if not (self.radius_px >= 0 and np.isfinite(self.radius_px)):
            raise ValueError(f"radius_px must be finite and >= 0 (0: radius_256 scaled), got {self.radius_px}")
        if self.noise_init not in ("released", "zero"):
            raise ValueError(f"noise_init must be 'released' or 'zero', got {self.noise_init!r}")
        if self.compositor not in ("alpha", "wsum", "norm_wsum"):
            raise ValueError(f"compositor must be 'alpha', 'wsum' or 'norm_wsum', got {self.compositor!r}")
        if not (self.gamma >= 0 and np.isfinite(self.gamma)):
            raise ValueError(f"gamma must be finite and >= 0, got {self.gamma}")
        if self.voxel_scale & (self.voxel_scale - 1):
            raise ValueError(f"voxel_scale must be a power of 2, got {self.voxel_scale}")
        for name in ("f_blocks", "g_blocks"):
            blocks = getattr(self, name)
            if not blocks:
                raise ValueError(f"{name} must hold at least one block")
            for block in blocks:
                if (len(block) != 2 or not isinstance(block[0], int) or block[0] <= 0
                        or block[1] not in ("id", "down", "up")):
                    raise ValueError(f"{name} entries must be (width > 0, 'id' | 'down' | 'up'), got {block!r}")
        if self.nets == "resnet":
            if self.use_features and self.f_blocks[-1][0] != self.feature_dim:
                raise ValueError(f"f's last block is its output: f_blocks[-1] must be feature_dim = "
                                 f"{self.feature_dim} wide, got {self.f_blocks[-1]!r}")
            if self.g_blocks[-1][0] != 3:
                raise ValueError(f"g's last block is its RGB output: g_blocks[-1] must be 3 wide, got "
                                 f"{self.g_blocks[-1]!r}")
        for name in ("depth_features", "f_unet_features", "g_unet_features", "occlusion_features"):
            widths = getattr(self, name)
            if not widths or not all(isinstance(w, int) and w > 0 for w in widths):
                raise ValueError(f"{name} must be positive widths, got {widths!r}")

    def splat_radius(self, image_height: int) -> float:
        """The splat radius in pixels for images ``image_height`` high."""
        return float(self.radius_px) if self.radius_px > 0 else self.radius_256 * image_height / 256.0


# --------------------------------------------------------------------------------------------------
# The generator: f, d, splat (or voxels), g


class SynSinGenerator(nn.Module):
    """I [B, H, W, 3] in [0, 1], T = tgt_from_src [B, 4, 4], K [B, 3, 3] -> I_G, depths, coverage."""

    cfg: SynSinConfig

    def _scale_levels(self) -> int:
        return int(np.log2(self.cfg.voxel_scale)) if self.cfg.renderer == "voxels" else 0

    def _f(self, x, train):
        c = self.cfg
        n = self._scale_levels()
        if c.nets == "unet":
            f = UNet(c.f_unet_features, c.feature_dim, spectral=True, name="f")(x, train=train)
            for _ in range(n):  # down to the voxel features' resolution
                f = nn.avg_pool(f, (2, 2), strides=(2, 2))
            return f
        # Vox w/ ours: f's blocks downsample to the voxel features' resolution (appendix, Fig. 21)
        blocks = tuple(c.f_blocks) + ((c.f_blocks[-1][0], "down"),) * n
        return ResNetStack(blocks, noise=True, noise_init=self._noise_init(), name="f")(x, train=train)

    def _g(self, x, train):
        c = self.cfg
        n = self._scale_levels()
        if c.nets == "unet":
            for _ in range(n):
                x = resample(x, "up")
            return UNet(c.g_unet_features, 3, spectral=True, name="g")(x, train=train)
        blocks = ((c.g_blocks[0][0], "up"),) * n + tuple(c.g_blocks)
        return ResNetStack(blocks, noise=True, noise_init=self._noise_init(), name="g")(x, train=train)

    def _noise_init(self):
        return "dense" if self.cfg.noise_init == "released" else "zeros"

    @nn.compact
    def __call__(self, image, tgt_from_src, intrinsics, src_depth=None, *, train: bool):
        c = self.cfg
        x = image * 2.0 - 1.0
        # f: spatial features F (Sec. 3.1); the rgb ablation splats the colours instead
        feats = self._f(x, train) if c.use_features else x
        # d: depth D, sigmoid scaled to the dataset's range (Sec. 3.1)
        depth_logit = UNet(c.depth_features, 1, spectral=True, name="d")(x, train=train)[..., 0]
        depth_pred = c.min_depth + (c.max_depth - c.min_depth) * nn.sigmoid(depth_logit)
        depth = depth_pred if c.depth_source == "predicted" else src_depth
        if c.renderer == "points":
            rendered, tgt_depth, alpha = render_points(c, feats, depth, tgt_from_src, intrinsics)
        else:
            occlusion = UNet(c.occlusion_features, 1, dim=3, name="occlusion")  # 3D occlusion net (appendix C)
            rendered, tgt_depth, alpha = render_voxels(c, feats, tgt_from_src, intrinsics,
                                                       lambda fr: occlusion(fr, train=train)[..., 0])
        out = self._g(rendered, train)
        return {"image": (jnp.tanh(out) + 1.0) * 0.5, "depth": tgt_depth, "alpha": alpha,
                "src_depth": depth_pred}


def render_points(c: SynSinConfig, feats, depth, tgt_from_src, intrinsics):
    """P = unproject(D) moved by T, rendered with the soft z-buffer (Sec. 3.2, Eq. 1-2).

    feats [B, H, W, C], depth [B, H, W] (source view; 0 = no surface, no point), tgt_from_src [B, 4, 4],
    intrinsics [B, 3, 3] -> (features [B, H, W, C] for g, expected target depth [B, H, W], coverage
    alpha [B, H, W]).
    """
    b, h, w, ch = feats.shape
    pts = camera.unproject_depth(depth, intrinsics)  # [B, H, W, 3] source camera frame
    pts = camera.transform_points(tgt_from_src[:, None, None], pts)
    pts = jnp.where((depth > 0)[..., None], pts, jnp.nan)  # the splatter drops non-finite points
    radius = c.splat_radius(h)

    def one(p, f, k):
        return splat_points(p.reshape(-1, 3), f.reshape(-1, ch), k, image_size=(h, w), radius=radius,
                            points_per_pixel=c.points_per_pixel, gamma=c.gamma, compositor=c.compositor,
                            synsin_clamp=c.synsin_clamp)

    res = jax.vmap(one)(pts, feats, intrinsics)
    # the composite depth is Σ w_i T_i z_i (weights sum to the coverage alpha); divided by alpha it
    # is the expected depth of the surface seen, which is what is scored against ground truth
    covered = res.alpha > 1e-4
    depth = jnp.where(covered, res.depth / jnp.where(covered, res.alpha, 1.0), 0.0)
    return res.features, depth, res.alpha


def render_voxels(c: SynSinConfig, feats, tgt_from_src, intrinsics, occlusion):
    """Vox baselines: lift F into a grid in the source camera frame, resample it onto the target
    frustum, weight the planes with the occlusion logits and a softmax over depth.

    feats [B, h, w, C] at 1 / voxel_scale of the image; ``occlusion`` maps the target frustum
    [B, D, h, w, C] to logits [B, D, h, w] (the 3D occlusion network in the model).
    -> (features [B, h, w, C], depth [B, H, W] at full resolution, alpha = 1).
    """
    b, h, w, ch = feats.shape
    k_low = camera.scale_intrinsics(jnp.asarray(intrinsics), 1.0 / c.voxel_scale)
    grid = voxels.VoxelGrid(center=(0.0, 0.0, c.voxel_center_z), side=c.voxel_side,
                            resolution=c.voxel_resolution)
    eye = jnp.eye(4, dtype=feats.dtype)
    volume, _ = jax.vmap(lambda f, kk: voxels.lift(f, kk, eye, grid))(feats, k_low)
    src_from_tgt = camera.invert_pose(tgt_from_src)  # the target camera's pose in the source frame
    near = max(c.min_depth, c.voxel_center_z - c.voxel_side / 2)
    far = c.voxel_center_z + c.voxel_side / 2

    def frustum(vol, kk, pose):
        return voxels.sample_frustum(vol, grid, kk, pose, image_size=(h, w), num_depth=c.voxel_planes,
                                     near=near, far=far)

    fr, depths = jax.vmap(frustum)(volume, k_low, src_from_tgt)  # [B, D, h, w, C], [B, D]
    logits = occlusion(fr)
    out, depth = jax.vmap(lambda f, l, z: voxels.composite_depth(f, l, z, mode="softmax"))(fr, logits, depths)
    depth_full = jax.image.resize(depth, (b, h * c.voxel_scale, w * c.voxel_scale), "nearest")
    return out, depth_full, jnp.ones_like(depth_full)


# --------------------------------------------------------------------------------------------------
# Losses (Sec. 3.4): hinge GAN over the two discriminator scales (`nvs_jax.losses`) and feature matching


def feature_matching(real_out, fake_out):
    """Discriminator feature matching as the released code weights it: per scale, the sum over D's
    intermediate layers of the mean L1 between real and generated activations, averaged over the
    scales (the loss multiplies it by λ_feat: Σ_D Σ_layers λ_feat / num_D · L1)."""
    return losses.feature_matching(real_out, fake_out, reduction="sum_layers")


# --------------------------------------------------------------------------------------------------
# init / train_step / predict for the shared trainer


def _nets(cfg: SynSinConfig):
    return SynSinGenerator(cfg), MultiscaleDiscriminator(cfg.disc_features, cfg.disc_layers, scales=2)


def optimizers(cfg: SynSinConfig):
    """Adam for the generator (f, d, g together) and for the two discriminators (Sec. 4)."""
    return {"g": optax.adam(cfg.lr_g, b1=cfg.b1, b2=cfg.b2), "d": optax.adam(cfg.lr_d, b1=cfg.b1, b2=cfg.b2)}


# What predict sees: the input view, the relative pose and the intrinsics; the input's depth too, which
# only the ground-truth-depth variant reads. Never the target.
INPUTS = ("src_image", "tgt_from_src", "intrinsics", "src_depth")


def _gen_inputs(batch):
    return (batch["src_image"], batch["tgt_from_src"], batch["intrinsics"], batch.get("src_depth"))


def _check_batch(cfg: SynSinConfig, batch) -> None:
    h, w = batch["src_image"].shape[1:3]
    levels = len(cfg.depth_features)
    if h % (2 ** levels) or w % (2 ** levels):
        raise ValueError(f"image size {h}x{w} must be divisible by {2 ** levels} for the U-Nets "
                         f"(depth_features={cfg.depth_features})")
    if (cfg.depth_source == "gt" or cfg.depth_supervision > 0) and "src_depth" not in batch:
        raise ValueError("this SynSin variant needs ground-truth depth (src_depth) in the data")


def init(cfg: SynSinConfig, batch, *, key):
    """``({"g": generator params, "d": discriminator params}, {net: {"batch_stats": ...}})``."""
    _check_batch(cfg, batch)
    gen, disc = _nets(cfg)
    kg, kd, kn = jax.random.split(key, 3)
    # jitted: an eager init would run the whole forward pass op by op
    vg = jax.jit(lambda k, n, *a: gen.init({"params": k, "noise": n}, *a, train=False))(kg, kn, *_gen_inputs(batch))
    vd = jax.jit(lambda k, x: disc.init(k, x, train=False))(kd, batch["src_image"] * 2.0 - 1.0)  # same shape as a target
    return ({"g": vg["params"], "d": vd["params"]},
            {"g": {"batch_stats": vg.get("batch_stats", {})}, "d": {"batch_stats": vd.get("batch_stats", {})}})


# The batch norm noise of f and g is drawn at test time too (as the released code does), from this seed,
# so that evaluation is repeatable.
EVAL_NOISE_SEED = 0


def predict(cfg: SynSinConfig, state: TrainState, inputs) -> dict:
    """``{"image": [B, H, W, 3], "depth": [B, H, W]}``: I_G and the rendered depth in the target view
    (batch norm with running statistics, noise from the fixed key ``EVAL_NOISE_SEED``)."""
    gen, _ = _nets(cfg)
    out = gen.apply({"params": state.params["g"], **state.collections["g"]}, *_gen_inputs(inputs), train=False,
                    rngs={"noise": jax.random.key(EVAL_NOISE_SEED, impl=KEY_IMPL)})
    return {"image": out["image"], "depth": out["depth"]}


def evaluator(cfg: SynSinConfig) -> evaluation.Evaluator:
    """SynSin's protocol: PSNR / SSIM on Both, Vis and InVis, and the rendered depth's errors."""
    del cfg
    return evaluation.view_synthesis_evaluator(vis_masks=True)


def _split_halves(outs, b: int):
    """Per-scale, per-layer activations of D(concat[real, fake]) -> (real part, fake part)."""
    real = [[a[:b] for a in scale] for scale in outs]
    fake = [[a[b:] for a in scale] for scale in outs]
    return real, fake


def _tree_norm(tree):
    leaves = jax.tree_util.tree_leaves(tree)
    return jnp.sqrt(sum(jnp.sum(jnp.square(x)) for x in leaves)) if leaves else jnp.zeros(())


def synthesis_step(cfg, state: TrainState, batch, generate, disc, optimizers):
    """One generator and one discriminator Adam step on SynSin's losses (Sec. 3.4), for any generator:
    L_G = λ_l1 L1 (+ λ_c L_content) + λ_GAN (hinge_G + λ_feat FM, `feature_matching`) + the generator's
    own terms,
    L_D = hinge_D. Real and generated images go through the discriminators as one batch, so each
    network is traced once per loss.

    cfg: a `SynSinRecipe` (SynSin's or Im2Im's config). generate(g_params) -> (image [B, H, W, 3] in [0, 1], the
    generator's updated collections, extra loss, extra logged terms). disc: the discriminators (with
    batch stats). Returns (state, logged metrics, the generator's gradients).
    """
    real = batch["tgt_image"] * 2.0 - 1.0
    b = real.shape[0]

    def d_apply(params, stats, x):
        out, upd = disc.apply({"params": params, "batch_stats": stats}, x, train=True, mutable=["batch_stats"])
        return out, upd["batch_stats"]

    def g_loss(g_params):
        image, g_collections, extra, extra_terms = generate(g_params)
        fake = image * 2.0 - 1.0
        both, _ = d_apply(state.params["d"], state.collections["d"]["batch_stats"], jnp.concatenate([real, fake]))
        real_out, fake_out = _split_halves(both, b)
        l1 = jnp.mean(jnp.abs(image - batch["tgt_image"]))
        gan = losses.hinge_g(fake_out)
        fm = feature_matching(real_out, fake_out)
        loss = cfg.l1_weight * l1 + cfg.gan_weight * (gan + cfg.fm_weight * fm)
        terms = {"loss/l1": l1, "loss/gan_g": gan, "loss/feature_matching": fm}
        if cfg.uses_content_loss:  # weights loaded once per process; constants of the compiled step
            content = vgg.content_loss(vgg.load_vgg19(cfg.content_weights), image, batch["tgt_image"])
            loss = loss + cfg.content_weight * content
            terms["loss/content"] = content
        loss = loss + extra
        terms.update(extra_terms)
        return loss, (terms, g_collections, jax.lax.stop_gradient(fake))

    (loss_g, (terms, g_collections, fake)), g_grads = jax.value_and_grad(g_loss, has_aux=True)(state.params["g"])

    def d_loss(d_params):
        both, stats = d_apply(d_params, state.collections["d"]["batch_stats"], jnp.concatenate([real, fake]))
        return losses.hinge_d(*_split_halves(both, b)), stats

    (loss_d, d_stats), d_grads = jax.value_and_grad(d_loss, has_aux=True)(state.params["d"])
    state, norms = apply_gradients(state, {"g": g_grads, "d": d_grads}, optimizers,
                                         collections={"g": g_collections, "d": {"batch_stats": d_stats}})
    return state, {"loss": loss_g, "loss/d": loss_d, **terms, **norms}, g_grads


def train_step(cfg: SynSinConfig, state: TrainState, batch, *, key, fraction, optimizers):
    """One generator and one discriminator Adam step (Sec. 3.4, `synthesis_step`), with d's L1 against
    ground-truth depth when ``depth_supervision`` > 0."""
    del fraction  # SynSin's losses do not change over the schedule
    gen, disc = _nets(cfg)

    def generate(g_params):
        out, g_upd = gen.apply({"params": g_params, **state.collections["g"]}, *_gen_inputs(batch),
                               train=True, rngs={"noise": key}, mutable=["batch_stats"])
        extra, terms = 0.0, {}
        if cfg.depth_supervision > 0:
            gt = batch["src_depth"]
            mask = (gt > 0).astype(gt.dtype)
            dl = jnp.sum(jnp.abs(out["src_depth"] - gt) * mask) / jnp.maximum(jnp.sum(mask), 1.0)
            extra, terms = cfg.depth_supervision * dl, {"loss/depth": dl}
        return out["image"], {"batch_stats": g_upd["batch_stats"]}, extra, terms

    state, metrics, g_grads = synthesis_step(cfg, state, batch, generate, disc, optimizers)
    # per sub-network gradient norms: which of f, d, g the loss reaches
    parts = {f"grad_norm/g_{k}": _tree_norm(v) for k, v in g_grads.items() if k in ("f", "d", "g", "occlusion")}
    return state, {**metrics, **parts}


# --------------------------------------------------------------------------------------------------
# Variants and presets


VARIANTS = {
    "synsin": {},
    "small_footprint": {"radius_256": 0.5, "points_per_pixel": 128},
    "hard_z": {"radius_256": 4.0, "points_per_pixel": 1},
    "rgb": {"use_features": False},
    "gt_depth": {"depth_source": "gt"},
    "depth_supervised": {"depth_supervision": 1.0},
    "vox_ours": {"renderer": "voxels", "nets": "resnet"},
    "vox_unet": {"renderer": "voxels", "nets": "unet"},
    # the cpu preset's SynSin with the released noise initialisation (the same model at the paper preset)
    "released_noise": {"noise_init": "released"},
}

# The small footprint's radius at the small presets: 0.51 px at any size covers the share of the
# target's Vis pixels that 0.5 px covers at 256² (see the module docstring), where 0.5 px scaled with
# the image would leave nearly every pixel empty.
SMALL_FOOTPRINT_RADIUS_PX = 0.51
_VARIANT_PRESETS = {
    ("small_footprint", "smoke"): {"radius_px": SMALL_FOOTPRINT_RADIUS_PX},
    ("small_footprint", "cpu"): {"radius_px": SMALL_FOOTPRINT_RADIUS_PX},
}

# CPU sizes: the released structure (8 ResNet blocks in f and in g, two down / two up in g, a U-Net d
# down to 1 x 1, two discriminator scales) with narrower layers: f and d at half the released widths, g
# at 3/8 (24, 48, 96). The released block order convolves before it pools, so at half width g would
# make a step 1.2x slower than the time the cpu schedule is sized for; at 3/8 it keeps that time.
# K = 16: `splat.choose_points_per_pixel` on 8 room pairs at 64² (r = 1 px) finds it equal to the
# exhaustive K (max error 0; K = 8 is off by 0.056).
_CPU = dict(feature_dim=32,
            f_blocks=((16, "id"), (16, "id"), (16, "id"), (32, "id"), (32, "id"), (32, "id"), (32, "id"), (32, "id")),
            g_blocks=((24, "id"), (48, "down"), (96, "down"), (96, "id"), (48, "up"), (48, "up"), (48, "id"), (3, "id")),
            depth_features=(16, 32, 64, 128, 128, 128), f_unet_features=(16, 32, 64, 64),
            g_unet_features=(16, 32, 64, 64), points_per_pixel=16, disc_features=16, disc_layers=3,
            voxel_resolution=16, voxel_planes=16, voxel_scale=2, occlusion_features=(8, 16), lr_g=2e-4, lr_d=2e-4,
            noise_init="zero")
# Smoke: the smallest network of each kind, for tests that compile every variant in seconds.
_SMOKE = dict(feature_dim=8, f_blocks=((8, "id"),), g_blocks=((8, "down"), (3, "up")), depth_features=(8, 8),
              f_unet_features=(8, 8), g_unet_features=(8, 8),
              points_per_pixel=4, disc_features=8, disc_layers=1, voxel_resolution=8, voxel_planes=8, voxel_scale=2,
              occlusion_features=(4,), lr_g=1e-3, lr_d=1e-3, noise_init="zero")
# The released code's optimisers: ``lr_g`` / ``lr_d`` default to 5e-4 / 2e-3, and its train scripts'
# ``--lr 0.0001`` sets only a value the optimisers never read.
_RELEASED = dict(lr_g=5e-4, lr_d=2e-3)
# One GPU: the released networks at the paper's 256² (where g's two stride-2 levels leave a 64²
# bottleneck, which costs the ground-truth-depth splat nothing: experiments/synsin/README.md), with
# the released optimisers' learning rates and the noise projections started at zero, the two choices
# the cpu schedule measured to train; batch 8 and 10,000 steps on the shared "gpu" schedule.
_GPU = dict(lr_g=5e-4, lr_d=2e-3, noise_init="zero")

# preset -> (model sizes, shared schedule preset): "released" trains on the paper's schedule
PRESETS = {"smoke": (_SMOKE, "smoke"), "cpu": (_CPU, "cpu"), "paper": ({}, "paper"), "released": (_RELEASED, "paper"),
           "gpu": (_GPU, "gpu")}


def variant_config(variant: str, preset: str = "paper", **overrides) -> SynSinConfig:
    """The `SynSinConfig` of ``variant`` at ``preset`` ("smoke", "cpu", "paper", "released" or "gpu")."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown SynSin variant {variant!r}; choose from {sorted(VARIANTS)}")
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose from {sorted(PRESETS)}")
    v = dict(VARIANTS[variant])
    size = dict(PRESETS[preset][0])
    if variant == "small_footprint" or variant == "hard_z":
        size.pop("points_per_pixel", None)  # these ablations fix K themselves
    return SynSinConfig(**{**size, **v, **_VARIANT_PRESETS.get((variant, preset), {}), **overrides})


for _variant in VARIANTS:
    _name = "synsin" if _variant == "synsin" else f"synsin_{_variant}"
    register(ModelSpec(
        name=_name, family="room", other_families=("category",), config=SynSinConfig,
        presets={p: (schedule("room", sched), variant_config(_variant, p)) for p, (_, sched) in PRESETS.items()},
        init=init, optimizers=optimizers, train_step=train_step, predict=predict, inputs=INPUTS,
        evaluator=evaluator, needs_pairs=True,
        description=f"SynSin ({_variant.replace('_', ' ')}): single-image view synthesis on room pairs"), replace=True)
