"""DeepVoxels (Sitzmann et al. 2019): a persistent 3D feature grid fitted to many posed views of one scene.

Image formation, top to bottom (supplement Sec. 4, Fig. 6, "Precise architectures"):

1. 2D feature net: stride-2 DownBlocks from the image (in [-0.5, 0.5]) to the lifting resolution
   (512² -> 64² in the paper: three of them), then a U-Net down to 1×1 with C output channels.
2. `render.voxels.lift` of the source view's features into the grid (no depth test).
3. Integration GRU into the persistent grid: reset and update gates of one channel each (a scalar per
   voxel), every input carries 3 coordinate channels, 3³ convs, channel dropout 0.2 on the new
   observation; h̃ = relu(W_new [x, coords] + W_old (r · [h, coords])), h' = (1 − u) h + u h̃.
   The grid is a non-optimised state (``collections["grid"]["volume"]``): zeros at the start, updated
   every training step, checkpointed with the run; the old state enters without gradient.
4. 3D inpainting U-Net (2 levels) over [grid, coords].
5. `render.voxels.sample_frustum` onto D = 2R planes at z = near + k · voxel (k = 0 … D − 1).
6. Occlusion net: [frustum, depth coordinate] -> 3³ conv to 4 channels -> 3D U-Net -> 3³ conv of
   [prep, U-Net, depth coordinate] to one logit per sample -> `composite_depth(mode="softmax")`. The
   official code collapses the frustum by the *mean* over depth of w · F, so the features are divided by
   D here too. Depth is the visibility-weighted plane depth.
7. Rendering net: a U-Net at the frustum resolution, then upsampling blocks to the image size, a 3×3
   conv to RGB and 0.5 · tanh (an image in [-0.5, 0.5]).

Training (per step, batch 1 as in the official code): a target view, a source drawn uniformly among
the target's 4 nearest training views by cosine of the view direction (the target excluded), and a
second target drawn uniformly among the other training views. The source is lifted and integrated;
both targets are rendered from the updated grid. Loss: 200 · L1 (with a border left out: 5 px at
512², scaled with the image, at least 1 px) + 1 · sigmoid PatchGAN loss (ndf 28, 3 layers, batch norm,
dropout 0.5); Adam 4e-4 for the generator and the discriminator.

``predict`` renders from a target pose and the stored grid alone (no source view): inputs are
``tgt_c2w`` and ``intrinsics``.

Departures from the official code (vsitzmann/deepvoxels), each on purpose:

* Lifting indexes voxels by ``render.voxels``' convention, so no ``lin_ind / (R*R)`` integer division
  (which current PyTorch evaluates as a true division, silently scattering into wrong voxels).
* The discriminator's gradient is taken from the same state as the generator's: the official loop
  steps D before G's backward pass runs through it, so G's GAN gradient comes from a half-updated D.
* Metric depth uses the plane spacing of the D planes actually sampled, not the factor ceil(√3 · R)
  the official code applies instead of D.
* Voxel centres sit at ``center − side/2 + (i + ½) · side/R`` (the project's `VoxelGrid`); the
  official indexing puts them at ``center − side/2 + i · side/R``, half a voxel lower on every axis.
* The GRU pads by edge replication (as the official ReplicationPad3d); the other nets pad by
  reflection (supplement Fig. 6), falling back to edge replication where a map is too small to reflect.
* The U-Nets' innermost level (1×1 in the 2D nets) has no batch norm (as pix2pix's innermost block):
  at batch 1 its batch variance is 0 and its running variance useless. ``predict`` normalises each view
  with its own batch statistics by default (``test_norm="batch"``, pix2pix's test-time protocol); the
  running averages (``"running"``) scored far below the training loss at batch 1.
* The no-occlusion variant (official ``--no_occlusion_net``) concatenates the D planes into channels
  and collapses them with three 3×3 convs, as the official code does; it predicts no depth.

Every 3D convolution uses `nvs_jax.nets.conv3d` (depth-sliced 2D convs on CPU). Poses and intrinsics are
wrapped in ``stop_gradient`` before lifting and frustum sampling: their sampling coordinates are fixed,
and the trilinear sampler's coordinate gradient would cost ~20× its forward pass. Pose refinement,
which needs the render's gradient in the pose, asks for it (``predict(..., pose_gradient=True)``).
"""

from __future__ import annotations

import dataclasses
import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from nvs_jax import camera, evaluation, losses, pose_tools
from nvs_jax.model_interface import ModelSpec, TrainState, apply_gradients, register, schedule
from nvs_jax.nets.conv3d import Conv3D, ConvTranspose3D
from nvs_jax.render import voxels

__all__ = ["DeepVoxelsConfig", "DeepVoxelsNet", "PatchGAN", "IntegrationGRU", "nearest_views", "neighbour_batch",
           "border_pixels", "plane_depths", "collapse", "integrate", "INPUTS", "DEEPVOXELS", "DEEPVOXELS_NO_OCCLUSION",
           "variant_config"]


def _log2(n: int) -> int | None:
    k = int(round(math.log2(n))) if n > 0 else -1
    return k if k >= 0 and 2 ** k == n else None


@dataclasses.dataclass(frozen=True)
class DeepVoxelsConfig:
    """DeepVoxels hyperparameters (defaults: the official code at 512², supplement Sec. 4).

    image_size: image side the model renders (the trainer resizes the data to it: `TrainConfig.image_size`
      is this field).
    feature_size: side of the lifting and frustum feature maps (64); image_size / feature_size is a power of 2.
    grid_resolution: R (32).            grid_features: C, channels of the grid (64).
    grid_side: edge of the cubic grid around ``grid_center`` in scene units (the object family's
      objects fit the unit sphere; 2.2 leaves a margin).
    num_depth: D frustum planes (0 = 2R, the official choice), spaced one voxel apart from near.
    nf0: width of the outer layers of the 2D nets (64).     max_features: cap of the 2D nets' widths (8 · nf0).
    occlusion_features: width of the occlusion net (4).     occlusion_levels: cap on its U-Net's depth.
    use_occlusion: False is the official ``--no_occlusion_net``.
    l1_weight, gan_weight: 200 and 1.      disc_features, disc_layers: PatchGAN ndf 28, 3 layers.
    lr_g, lr_d: Adam learning rates (4e-4 both).
    num_neighbours: the source is uniform among this many nearest views (4).
    test_norm: "batch" (each view normalised by its own batch statistics at test time, as pix2pix) or
      "running" (the running averages).
    conv3d_impl: `nvs_jax.nets.conv3d` implementation ("auto": depth-sliced 2D convs on CPU, XLA's
      3D conv elsewhere; "xla" compiles faster, which the tiny smoke nets prefer).
    near_plane: depth of the first frustum plane (0: where the grid's circumscribed sphere begins, per
      camera; the official code reads it from ``intrinsics.txt``).
    gru_candidate: the integration GRU's candidate nonlinearity: "relu" (official; unbounded, so the
      persistent grid can run away: measured, the no-occlusion variant's grid norm went from 3 to 6e6
      between steps 250 and 450 on one cpu run, and with the official blocks one of 18 ``sparse.py``
      grids became non-finite at step 305) or "tanh" (the textbook ConvGRU's, bounded; the cpu preset's,
      chosen by a rule fixed before it ran: on val it is not separated below ReLU, ``blocks.py``).
    blocks: "official" (the default and the cpu preset's: the official blocks, `UNet`'s ``official``:
      in-layers, prep and post convs, BN + ReLU out-layers where the official U-Nets are not linear, a
      prep conv in each feature downsampling block, a post conv in each rendering upsampling block and
      its nf0 -> nf0/2 -> 3 head; kept because they beat the compact nets on val,
      ``experiments/deepvoxels/blocks.py``) or "compact" (the smoke preset's, and that of the tables
      trained before the switch: one conv per U-Net level, a one-conv rendering tail).
    occlusion_widths: "constant" (every level of the occlusion U-Net ``occlusion_features`` wide) or
      "official" (doubling from it, capped at 4×: 4 -> 8 -> 16 at the official width).
    grid_from_data: when the training data is in the official layout (its ``intrinsics.txt`` gives a grid
      barycenter, a near plane and a scale), `configure` takes grid_center = barycenter, grid_side =
      scale (the official voxel size is scale / R) and near_plane from it.
    pose_refine: beyond the paper, refine the training rotations jointly with the model: a rotation
      vector per training view (``params["pose"]`` [V, 3], camera axes, zeros at the start) turns its
      camera about its own centre, c2w[:3, :3] · R(v) (`pose_tools.turn_camera`), wherever the view is
      a target (the render's gradient reaches v) or a source (lifted at the turned pose, no gradient).
      The poses have their own Adam (``pose_lr``); their gradient is zero before the training fraction
      ``pose_start``. ``num_views`` (V) is set by `configure` from the training data.
    """

    image_size: int = 512
    feature_size: int = 64
    grid_resolution: int = 32
    grid_features: int = 64
    grid_side: float = 2.2
    grid_center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    num_depth: int = 0
    nf0: int = 64
    max_features: int = 512
    occlusion_features: int = 4
    occlusion_levels: int = 6
    use_occlusion: bool = True
    gru_dropout: float = 0.2
    render_dropout: float = 0.1
    disc_dropout: float = 0.5
    l1_weight: float = 200.0
    gan_weight: float = 1.0
    disc_features: int = 28
    disc_layers: int = 3
    lr_g: float = 4e-4
    lr_d: float = 4e-4
    num_neighbours: int = 4
    conv3d_impl: str = "auto"
    test_norm: str = "batch"
    near_plane: float = 0.0
    grid_from_data: bool = True
    gru_candidate: str = "relu"
    blocks: str = "official"
    occlusion_widths: str = "constant"
    pose_refine: bool = False
    pose_lr: float = 1e-3
    pose_start: float = 0.0
    num_views: int = 0

    def __post_init__(self):
        for name in ("image_size", "feature_size", "grid_resolution", "grid_features", "nf0", "max_features",
                     "occlusion_features", "occlusion_levels", "disc_features", "disc_layers", "num_neighbours"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive int, got {v!r}")
        if _log2(self.feature_size) is None or _log2(self.image_size) is None:
            raise ValueError(f"image_size and feature_size must be powers of 2, got {self.image_size}, {self.feature_size}")
        if self.feature_size > self.image_size:
            raise ValueError(f"feature_size ({self.feature_size}) must be <= image_size ({self.image_size})")
        if self.test_norm not in ("batch", "running"):
            raise ValueError(f"test_norm must be 'batch' or 'running', got {self.test_norm!r}")
        if self.conv3d_impl not in ("auto", "xla", "sliced"):
            raise ValueError(f"conv3d_impl must be 'auto', 'xla' or 'sliced', got {self.conv3d_impl!r}")
        if self.grid_resolution % 4:
            raise ValueError(f"grid_resolution must be divisible by 4 (two inpainting levels), got {self.grid_resolution}")
        if self.num_depth < 0 or (self.num_depth and self.num_depth % 2):
            raise ValueError(f"num_depth must be 0 (= 2R) or a positive even int, got {self.num_depth}")
        if self.blocks not in ("compact", "official"):
            raise ValueError(f"blocks must be 'compact' or 'official', got {self.blocks!r}")
        if self.occlusion_widths not in ("constant", "official"):
            raise ValueError(f"occlusion_widths must be 'constant' or 'official', got {self.occlusion_widths!r}")
        if self.gru_candidate not in ("relu", "tanh"):
            raise ValueError(f"gru_candidate must be 'relu' or 'tanh', got {self.gru_candidate!r}")
        if not (np.isfinite(self.near_plane) and self.near_plane >= 0):
            raise ValueError(f"near_plane must be >= 0 (0: per camera), got {self.near_plane}")
        if not (np.isfinite(self.grid_side) and self.grid_side > 0):
            raise ValueError(f"grid_side must be positive, got {self.grid_side}")
        if len(tuple(self.grid_center)) != 3:
            raise ValueError(f"grid_center must be three numbers, got {self.grid_center!r}")
        for name in ("gru_dropout", "render_dropout", "disc_dropout"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"{name} must lie in [0, 1), got {getattr(self, name)}")
        for name in ("l1_weight", "gan_weight"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("lr_g", "lr_d", "pose_lr"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if not 0.0 <= self.pose_start < 1.0:
            raise ValueError(f"pose_start must lie in [0, 1), got {self.pose_start}")
        if isinstance(self.num_views, bool) or not isinstance(self.num_views, int) or self.num_views < 0:
            raise ValueError(f"num_views must be an int >= 0 (configure sets it from the data), got {self.num_views!r}")

    @property
    def depth_planes(self) -> int:
        return self.num_depth or 2 * self.grid_resolution

    @property
    def grid(self) -> voxels.VoxelGrid:
        return voxels.VoxelGrid(tuple(self.grid_center), self.grid_side, self.grid_resolution)


def border_pixels(image_size: int) -> int:
    """Pixels left out at each edge in the loss and the metrics: DeepVoxels' 5 px at 512², scaled, >= 1."""
    return max(1, int(round(5 * image_size / 512)))


# --------------------------------------------------------------------------------------------------
# Layers


def _pad(x, k: int, s: int, spatial: int, mode: str):
    """Pad the ``spatial`` axes before the channel axis so a VALID conv of kernel k, stride s halves
    (s = 2) or keeps (s = 1) the size, as the official Conv2dSame / Conv3dSame."""
    total = k - s
    lo, hi = total // 2, total - total // 2
    if mode == "reflect" and any(n <= max(lo, hi) for n in x.shape[-1 - spatial:-1]):
        mode = "edge"  # a 1×1 or 2×2 map cannot be reflected by 2
    pads = [(0, 0)] * (x.ndim - spatial - 1) + [(lo, hi)] * spatial + [(0, 0)]
    return jnp.pad(x, pads, mode=mode)


class PadConv(nn.Module):
    """A 2D (``dim=2``) or 3D conv with reflection (or edge) padding; 3D convs run as `Conv3D`."""

    features: int
    kernel: int = 3
    stride: int = 1
    dim: int = 2
    mode: str = "reflect"
    use_bias: bool = True
    impl: str = "auto"

    @nn.compact
    def __call__(self, x):
        x = _pad(x, self.kernel, self.stride, self.dim, self.mode)
        if self.dim == 2:
            return nn.Conv(self.features, (self.kernel,) * 2, strides=self.stride, padding="VALID",
                           use_bias=self.use_bias)(x)
        return Conv3D(self.features, self.kernel, strides=self.stride, padding="VALID", use_bias=self.use_bias,
                      impl=self.impl)(x)


# The ``train`` flag of every module here is True (training: batch statistics, dropout on), False
# (running averages, no dropout) or TEST_BATCH_STATS: batch statistics without dropout, what `predict`
# uses by default (``test_norm="batch"``, one view at a time). pix2pix normalises with the test batch's
# own statistics (Isola et al., Sec. 3.3); with batch 1 the running variances of the small inner maps are
# far from any single view's, and the running-average model scores far below its training loss.
TEST_BATCH_STATS = "test_batch_stats"


def _bn(x, train):
    # PyTorch's BatchNorm momentum 0.1 is flax's 0.9.
    return nn.BatchNorm(use_running_average=train is False, momentum=0.9)(x)


def _deterministic(train) -> bool:
    return train is not True


class UNet(nn.Module):
    """The pix2pix-style U-Net of the supplement's Fig. 6 in 2D or 3D: ``len(features)`` stride-2 4^dim
    conv levels (LeakyReLU 0.2; BN after all but the first and the innermost), up by bilinear x2 + 3×3 conv (2D) or
    a 4³ stride-2 transposed conv (3D), BN, ReLU, optional dropout, skips concatenated; a final 3^dim
    conv of [up, input] to ``out_features`` (linear).

    ``official``: the blocks of the official ``Unet`` / ``Unet3d`` (pytorch_prototyping): a full-resolution
    3^dim in-layer (BN, LeakyReLU) first, whose output the skips and the final conv see in place of the
    input; BN on every level but the innermost (whose down and up convs have none, as its centre block);
    in 2D a 3×3 prep conv (BN, LeakyReLU) before each down conv and a 3×3 post conv (BN, ReLU, dropout)
    after each up conv. ``out_linear`` False ends in BN + ReLU (the official ``outermost_linear=False``).
    Kept ours in both: bilinear upsampling in 2D (official: 4×4 transposed convs), and level i's down conv
    giving ``features[i]`` channels (the official doubles once more below its in-layer)."""

    features: tuple[int, ...]
    out_features: int
    dim: int = 2
    dropout: float = 0.0
    impl: str = "auto"
    official: bool = False
    out_linear: bool = True

    @nn.compact
    def __call__(self, x, *, train):
        def drop(h):
            return nn.Dropout(self.dropout, deterministic=_deterministic(train))(h) if self.dropout else h

        skips, last = [], len(self.features) - 1
        if self.official:
            x = nn.leaky_relu(_bn(PadConv(self.features[0], 3, 1, self.dim, use_bias=False, impl=self.impl)(x),
                                  train), 0.2)
        h = x
        for i, f in enumerate(self.features):
            if self.official:
                norm = i < last
                if self.dim == 2:
                    h = PadConv(h.shape[-1], 3, 1, 2, use_bias=not norm)(h)
                    h = nn.leaky_relu(_bn(h, train) if norm else h, 0.2)
            else:
                # No norm on the outermost level (pix2pix) nor on the innermost, which reaches 1×1 in the 2D
                # nets: at batch 1 its batch variance is 0, so the running variance that evaluation uses
                # would be ~0 too and blow the bottleneck up by 1/sqrt(eps).
                norm = 0 < i < last
            h = PadConv(f, 4, 2, self.dim, use_bias=not norm if self.official else i in (0, last), impl=self.impl)(h)
            h = nn.leaky_relu(_bn(h, train) if norm else h, 0.2)
            skips.append(h)
        skips.pop()
        for j, f in enumerate(reversed((self.features[0],) + tuple(self.features[:-1]))):
            norm = not (self.official and j == 0)  # the official centre block's up conv has no norm
            if self.dim == 2:
                b, hh, ww, c = h.shape
                h = jax.image.resize(h, (b, 2 * hh, 2 * ww, c), "bilinear")
                h = PadConv(f, 3, 1, 2, use_bias=not norm)(h)
            else:
                h = ConvTranspose3D(f, use_bias=not norm, impl=self.impl)(h)
            h = drop(nn.relu(_bn(h, train) if norm else h))
            if self.official and self.dim == 2:
                h = drop(nn.relu(_bn(PadConv(f, 3, 1, 2, use_bias=False)(h), train)))
            if skips:
                h = jnp.concatenate([h, skips.pop()], axis=-1)
        out = PadConv(self.out_features, 3, 1, self.dim, use_bias=self.out_linear, impl=self.impl)(
            jnp.concatenate([h, x], axis=-1))
        return out if self.out_linear else drop(nn.relu(_bn(out, train)))


def _widths(first: int, levels: int, cap: int) -> tuple[int, ...]:
    return tuple(min(first * 2 ** i, cap) for i in range(levels))


class FeatureNet(nn.Module):
    """Image [B, H, W, 3] in [-0.5, 0.5] -> features [B, s, s, C]: DownBlocks to s = feature_size, then a
    U-Net to 1×1 (supplement Fig. 6, "feature extraction")."""

    cfg: DeepVoxelsConfig

    @nn.compact
    def __call__(self, x, *, train):
        c = self.cfg
        official = c.blocks == "official"
        n_down = _log2(c.image_size // c.feature_size)
        f = c.nf0
        for i in range(n_down):
            f = min(c.nf0 * 2 ** i, c.max_features)
            if official:  # the official DownBlock's prep conv (to the block's width in the first block)
                x = nn.leaky_relu(_bn(PadConv(f if i == 0 else x.shape[-1], 3, 1, use_bias=False)(x), train), 0.2)
            x = nn.leaky_relu(_bn(PadConv(f, 4, 2, use_bias=False)(x), train), 0.2)
        return UNet(_widths(f, _log2(c.feature_size), c.max_features), c.grid_features, official=official,
                    out_linear=not official)(x, train=train)


class RenderingNet(nn.Module):
    """Features [B, s, s, C'] -> image [B, H, W, 3] in [-0.5, 0.5]: a U-Net at s (dropout 0.1), upsampling
    blocks (bilinear x2, 3×3 conv, BN, ReLU) to H, a 3×3 conv and 0.5 · tanh (supplement Fig. 6)."""

    cfg: DeepVoxelsConfig

    @nn.compact
    def __call__(self, x, *, train):
        c = self.cfg
        official = c.blocks == "official"
        n_up = _log2(c.image_size // c.feature_size)
        width = min(c.nf0 * 2 ** n_up, c.max_features)
        h = UNet(_widths(width, _log2(c.feature_size), c.max_features), 4 * c.nf0 if n_up else c.nf0,
                 dropout=c.render_dropout, official=official, out_linear=not (official and n_up))(x, train=train)
        drop = lambda y: nn.Dropout(c.render_dropout, deterministic=_deterministic(train))(y)  # noqa: E731
        for _ in range(n_up):
            h = nn.relu(h) if _ == 0 and not official else h
            b, hh, ww, ch = h.shape
            h = jax.image.resize(h, (b, 2 * hh, 2 * ww, ch), "bilinear")
            h = nn.relu(_bn(PadConv(c.nf0, 3, 1, use_bias=False)(h), train))
            if official:  # the official UpBlock: dropout, a post conv, BN, ReLU, dropout
                h = drop(nn.relu(_bn(PadConv(c.nf0, 3, 1, use_bias=False)(drop(h)), train)))
        if official and n_up:  # the official head: nf0 -> nf0 / 2 (BN, ReLU) -> 3
            h = nn.relu(_bn(PadConv(max(c.nf0 // 2, 1), 3, 1, use_bias=False)(h), train))
        return 0.5 * jnp.tanh(PadConv(3, 3, 1)(h))


def coord_volume(resolution: int, dtype=jnp.float32):
    """[R, R, R, 3] voxel coordinates in [-1/2, 1/2) (the official coord-conv volume, index / R − 1/2)."""
    r = jnp.arange(resolution, dtype=dtype) / resolution - 0.5
    return jnp.stack(jnp.meshgrid(r, r, r, indexing="ij"), axis=-1)


class IntegrationGRU(nn.Module):
    """The integration net (Sec. 3 of the paper; official ``IntegrationNet``): a convolutional GRU with
    one-channel (per-voxel scalar) reset and update gates. Volumes [B, R, R, R, C]; the old state enters
    without gradient. Returns ``(new state, update gate [B, R, R, R, 1])``."""

    features: int
    dropout: float = 0.2
    impl: str = "auto"
    candidate: str = "relu"

    @nn.compact
    def __call__(self, observation, old, *, train):
        old = jax.lax.stop_gradient(old)  # the persistent grid is a buffer: no gradient into its history
        coords = jnp.broadcast_to(coord_volume(old.shape[1], old.dtype), old.shape[:-1] + (3,))
        x = jnp.concatenate([observation, coords], axis=-1)
        h = jnp.concatenate([old, coords], axis=-1)
        xh = jnp.concatenate([x, h], axis=-1)
        conv = lambda f, name: PadConv(f, 3, 1, 3, mode="edge", impl=self.impl, name=name)  # noqa: E731
        reset = nn.sigmoid(conv(1, "reset")(xh))
        update = nn.sigmoid(conv(1, "update")(xh))
        new = conv(self.features, "new")(x)
        # Dropout2d of the official code: whole channels of the new observation, shared over the volume.
        new = nn.Dropout(self.dropout, broadcast_dims=(1, 2, 3), deterministic=_deterministic(train))(new)
        pre = new + conv(self.features, "old")(reset * h)
        # The official candidate is a ReLU, unbounded: the grid it writes feeds the next candidate, so a
        # recurrent weight with gain > 1 grows the persistent grid geometrically ("tanh" bounds it).
        candidate = nn.relu(pre) if self.candidate == "relu" else jnp.tanh(pre)
        return (1.0 - update) * old + update * candidate, update


class OcclusionNet(nn.Module):
    """Frustum [B, D, s, s, C] -> visibility logits [B, D, s, s] (official ``OcclusionNet``)."""

    cfg: DeepVoxelsConfig

    @nn.compact
    def __call__(self, frustum, *, train):
        c = self.cfg
        b, d, s = frustum.shape[:3]
        z = (jnp.arange(d, dtype=frustum.dtype) - d // 2) / d  # the official depth coordinate channel
        z = jnp.broadcast_to(z[None, :, None, None, None], frustum.shape[:-1] + (1,))
        prep = nn.relu(_bn(PadConv(c.occlusion_features, 3, 1, 3, use_bias=False, impl=c.conv3d_impl)(
            jnp.concatenate([frustum, z], axis=-1)), train))
        levels = min(_log2(d) if _log2(d) is not None else 1, _log2(s), c.occlusion_levels)
        widths = (c.occlusion_features,) * levels if c.occlusion_widths == "constant" else \
            tuple(min(c.occlusion_features * 2 ** (i + 1), 4 * c.occlusion_features) for i in range(levels))
        official = c.blocks == "official"
        feats = UNet(widths, c.occlusion_features, dim=3, impl=c.conv3d_impl, official=official,
                     out_linear=not official)(prep, train=train)
        return PadConv(1, 3, 1, 3, impl=c.conv3d_impl)(jnp.concatenate([prep, feats, z], axis=-1))[..., 0]


class DepthCollapse(nn.Module):
    """The no-occlusion variant's collapse (official ``depth_collapse_net``): the D planes as channels,
    three 3×3 conv + BN + ReLU down to nf0 channels."""

    cfg: DeepVoxelsConfig

    @nn.compact
    def __call__(self, frustum, *, train):
        c = self.cfg
        b, d, s, _, ch = frustum.shape
        x = jnp.moveaxis(frustum, 1, 3).reshape(b, s, s, d * ch)
        for f in (max(c.nf0 * c.grid_resolution // 2, 1), max(c.nf0 * c.grid_resolution // 8, 1), c.nf0):
            x = nn.relu(_bn(PadConv(f, 3, 1, use_bias=False)(x), train))
        return x


def plane_depths(cfg: DeepVoxelsConfig, c2w):
    """[D] camera depths of the frustum planes of a camera ``c2w`` [4, 4]: z = near + k · voxel, with near
    where the grid's circumscribed sphere begins (at least one voxel in front of the camera)."""
    grid = cfg.grid
    dist = jnp.linalg.norm(c2w[:3, 3] - jnp.asarray(grid.center, c2w.dtype))
    near = jnp.maximum(dist - 0.5 * math.sqrt(3.0) * grid.side, grid.voxel_size)
    if cfg.near_plane > 0:
        near = jnp.asarray(cfg.near_plane, c2w.dtype)
    return near + jnp.arange(cfg.depth_planes, dtype=c2w.dtype) * grid.voxel_size


def collapse(frustum, logits, depths):
    """Occlusion-weighted collapse of one frustum [D, s, s, C] with logits [D, s, s] and plane depths [D]:
    ``(features [s, s, C], depth [s, s])``. Softmax over depth (`composite_depth`), then the official
    mean over depth (features / D)."""
    feats, depth = voxels.composite_depth(frustum, logits, depths, mode="softmax")
    return feats / frustum.shape[0], depth


class DeepVoxelsNet(nn.Module):
    """The generator: integrate a source view into the grid; render target views from a grid."""

    cfg: DeepVoxelsConfig

    def setup(self):
        c = self.cfg
        self.features = FeatureNet(c)
        self.gru = IntegrationGRU(c.grid_features, c.gru_dropout, c.conv3d_impl, c.gru_candidate)
        self.inpaint = UNet((c.grid_features, 2 * c.grid_features), c.grid_features, dim=3, impl=c.conv3d_impl,
                            official=c.blocks == "official", out_linear=c.blocks != "official")
        self.occlusion = OcclusionNet(c) if c.use_occlusion else None
        self.collapse_net = None if c.use_occlusion else DepthCollapse(c)
        self.render_net = RenderingNet(c)

    def integrate(self, image, intrinsics, c2w, old, *, train):
        """image [H, W, 3] in [0, 1], intrinsics [3, 3] (image pixels), c2w [4, 4], old [R, R, R, C]
        -> (new grid [R, R, R, C], update gate [R, R, R])."""
        c = self.cfg
        feats = self.features(image[None] - 0.5, train=train)[0]
        k = camera.scale_intrinsics(jax.lax.stop_gradient(intrinsics), c.feature_size / c.image_size)
        lifted, _ = voxels.lift(feats, k, jax.lax.stop_gradient(c2w), c.grid)
        new, update = self.gru(lifted[None], old[None], train=train)
        return new[0], update[0, ..., 0]

    def render(self, grid, intrinsics, c2w, *, train, pose_gradient=False):
        """grid [R, R, R, C], intrinsics [B, 3, 3], c2w [B, 4, 4] -> {"image" [B, H, W, 3] in [0, 1],
        "depth" [B, H, W] (with the occlusion net)}. ``pose_gradient``: let the gradient reach ``c2w``
        through the frustum's sampling coordinates (pose refinement needs it; training does not)."""
        c = self.cfg
        s = c.feature_size
        coords = coord_volume(c.grid_resolution, grid.dtype)
        inpainted = self.inpaint(jnp.concatenate([grid, coords], axis=-1)[None], train=train)[0]
        k = camera.scale_intrinsics(jax.lax.stop_gradient(intrinsics), s / c.image_size)
        c2w = c2w if pose_gradient else jax.lax.stop_gradient(c2w)
        depths = jax.vmap(lambda p: plane_depths(c, p))(c2w)

        def frustum(kk, pose, z):
            return voxels.sample_frustum(inpainted, c.grid, kk, pose, image_size=(s, s), num_depth=c.depth_planes,
                                         near=z[0], far=z[-1])[0]

        fr = jax.vmap(frustum)(k, c2w, depths)  # [B, D, s, s, C]
        out = {}
        if c.use_occlusion:
            logits = self.occlusion(fr, train=train)
            feats, depth = jax.vmap(collapse)(fr, logits, depths)
            b = depth.shape[0]
            out["depth"] = jax.image.resize(depth, (b, c.image_size, c.image_size), "bilinear")
        else:
            feats = self.collapse_net(fr, train=train)
        out["image"] = self.render_net(feats, train=train) + 0.5
        return out

    def __call__(self, image, intrinsics, c2w, old, tgt_intrinsics, tgt_c2w, *, train, pose_gradient=False):
        new, update = self.integrate(image, intrinsics, c2w, old, train=train)
        return self.render(new, tgt_intrinsics, tgt_c2w, train=train, pose_gradient=pose_gradient), new, update


class PatchGAN(nn.Module):
    """pix2pix's PatchGAN as DeepVoxels configures it: 4×4 convs, ``layers`` stride-2 levels from ``features``
    (28) channels, BN and dropout 0.5 after every level but the first, LeakyReLU 0.2, a logit per patch.
    Images [B, H, W, 3] in [-0.5, 0.5] -> logits [B, h, w, 1]."""

    features: int = 28
    layers: int = 3
    dropout: float = 0.5

    @nn.compact
    def __call__(self, x, *, train):
        f = self.features
        for i in range(self.layers):
            x = PadConv(min(f * 2 ** i, 8 * f), 4, 2, use_bias=i == 0)(x)
            if i > 0:
                x = _bn(x, train)
                x = nn.Dropout(self.dropout, deterministic=_deterministic(train))(x)
            x = nn.leaky_relu(x, 0.2)
        x = nn.leaky_relu(_bn(PadConv(min(f * 2 ** self.layers, 8 * f), 3, 1, use_bias=False)(x), train), 0.2)
        return PadConv(1, 3, 1)(x)


# --------------------------------------------------------------------------------------------------
# Batches: a target, a source among its nearest views, a second target


def nearest_views(c2w, k: int, *, queries=None, exclude_self: bool = True) -> np.ndarray:
    """[Q, k'] indices of the views of ``c2w`` [V, 4, 4] whose view direction (camera z axis) has the highest
    cosine with each query's ([Q, 4, 4], default: the same views), best first; with ``exclude_self`` a
    query never picks its own index. k' = min(k, available views), at least 1 (a lone view picks itself)."""
    c2w = np.asarray(c2w, np.float64)
    q = c2w if queries is None else np.asarray(queries, np.float64)
    a = c2w[:, :3, 2] / np.linalg.norm(c2w[:, :3, 2], axis=-1, keepdims=True)
    b = q[:, :3, 2] / np.linalg.norm(q[:, :3, 2], axis=-1, keepdims=True)
    cos = b @ a.T  # [Q, V]
    v = c2w.shape[0]
    if exclude_self and queries is None and v > 1:
        np.fill_diagonal(cos, -np.inf)
        avail = v - 1
    else:
        avail = v
    kk = max(1, min(k, avail))
    # stable sort on -cos: ties resolve to the lower index
    return np.argsort(-cos, axis=1, kind="stable")[:, :kk]


def neighbour_batch(cfg, ds, indices, *, rng, source_ds=None, pick: str = "uniform") -> dict[str, np.ndarray]:
    """The DeepVoxels batch of target views ``indices`` [B] of ``ds``.

    Keys: ``tgt_image``, ``tgt_c2w``, ``intrinsics`` (the target's), ``tgt_depth`` (when the data has depth),
    ``src_image``, ``src_c2w``, ``src_intrinsics`` — a view of ``source_ds`` (default ``ds``, the target
    excluded) uniform among the target's ``cfg.num_neighbours`` nearest by cosine of the view direction
    (``pick="nearest"``: the nearest one) — and ``tgt2_image``, ``tgt2_c2w``, ``tgt2_intrinsics``, a second
    target of ``ds`` drawn uniformly among the other views; ``index`` [B]; with ``cfg.pose_refine`` also
    ``src_index`` and ``tgt2_index`` [B] (the views whose rotations the step refines)."""
    idx = np.asarray(indices, np.int64)
    same = source_ds is None
    src_ds = ds if same else source_ds
    nn_idx = nearest_views(src_ds.c2w, cfg.num_neighbours, queries=None if same else ds.c2w[idx],
                           exclude_self=same)
    if same:
        nn_idx = nn_idx[idx]
    if pick == "nearest":
        src = nn_idx[:, 0]
    elif pick == "uniform":
        src = nn_idx[np.arange(len(idx)), rng.integers(nn_idx.shape[1], size=len(idx))]
    else:
        raise ValueError(f"pick must be 'uniform' or 'nearest', got {pick!r}")
    v = len(ds.images)
    second = (idx + 1 + rng.integers(max(v - 1, 1), size=len(idx))) % v if v > 1 else idx
    out = {"tgt_image": ds.images[idx], "tgt_c2w": ds.c2w[idx], "intrinsics": ds.intrinsics[idx],
           "src_image": src_ds.images[src], "src_c2w": src_ds.c2w[src], "src_intrinsics": src_ds.intrinsics[src],
           "tgt2_image": ds.images[second], "tgt2_c2w": ds.c2w[second], "tgt2_intrinsics": ds.intrinsics[second],
           "index": idx.astype(np.int32)}
    if getattr(cfg, "pose_refine", False):
        out["src_index"], out["tgt2_index"] = src.astype(np.int32), second.astype(np.int32)
    if ds.depths is not None:
        out["tgt_depth"] = ds.depths[idx]
    return out


def configure(cfg: DeepVoxelsConfig, ds) -> DeepVoxelsConfig:
    """``cfg`` with the grid the training data states: an official-layout dataset's ``intrinsics.txt``
    gives the grid barycenter (its centre), the scale (its side: the official voxel size is scale / R)
    and the near plane (the first frustum plane); with ``grid_from_data`` False, or other data, ``cfg``
    unchanged; with ``pose_refine``, ``num_views`` = the number of training views. `nvs_jax.train.fit`
    applies it before training, so the run's config.json holds the grid."""
    meta = getattr(ds, "meta", {}) or {}
    if cfg.pose_refine:  # one rotation per training view
        cfg = dataclasses.replace(cfg, num_views=len(ds.c2w))
    if not cfg.grid_from_data or "grid_barycenter" not in meta:
        return cfg
    return dataclasses.replace(cfg, grid_center=tuple(float(x) for x in meta["grid_barycenter"]),
                               grid_side=float(meta["scale"]), near_plane=float(meta["near_plane"]))


def batch(cfg: DeepVoxelsConfig, ds, indices, *, rng):
    """`neighbour_batch` of ``ds`` (sources and second targets from the same split)."""
    return neighbour_batch(cfg, ds, indices, rng=rng)


# --------------------------------------------------------------------------------------------------
# The model's functions


INPUTS = ("tgt_c2w", "intrinsics")


def _nets(cfg: DeepVoxelsConfig):
    return DeepVoxelsNet(cfg), PatchGAN(cfg.disc_features, cfg.disc_layers, cfg.disc_dropout)


def optimizers(cfg: DeepVoxelsConfig):
    """Adam 4e-4 for the generator and for the discriminator (official defaults); with ``pose_refine``,
    Adam ``pose_lr`` for the training rotations."""
    opts = {"g": optax.adam(cfg.lr_g), "d": optax.adam(cfg.lr_d)}
    if cfg.pose_refine:
        opts["pose"] = optax.adam(cfg.pose_lr)
    return opts


def _check_batch(cfg: DeepVoxelsConfig, batch) -> None:
    h, w = batch["tgt_image"].shape[1:3]
    if (h, w) != (cfg.image_size, cfg.image_size):
        raise ValueError(f"images are {h}x{w}, but the DeepVoxels config renders {cfg.image_size}² "
                         f"(set image_size=; the trainer resizes the data to it)")


def init(cfg: DeepVoxelsConfig, batch, *, key):
    """``({"g", "d"} params, {"g", "d": batch stats, "grid": {"volume": zeros [R, R, R, C]}})``; with
    ``pose_refine`` also ``params["pose"]``: zeros [V, 3]."""
    _check_batch(cfg, batch)
    if cfg.pose_refine and cfg.num_views < 1:
        raise ValueError("pose_refine needs num_views, the number of training views (configure sets it from the "
                         "training data)")
    gen, disc = _nets(cfg)
    kg, kd = jax.random.split(key)
    r, c = cfg.grid_resolution, cfg.grid_features
    grid = jnp.zeros((r, r, r, c), jnp.float32)

    def g_init(k):
        return gen.init({"params": k}, batch["src_image"][0], batch["src_intrinsics"][0], batch["src_c2w"][0], grid,
                        batch["intrinsics"], batch["tgt_c2w"], train=False)

    vg = jax.jit(g_init)(kg)
    vd = jax.jit(lambda k, x: disc.init(k, x, train=False))(kd, batch["tgt_image"] - 0.5)
    pose = {"pose": jnp.zeros((cfg.num_views, 3), jnp.float32)} if cfg.pose_refine else {}
    return ({"g": vg["params"], "d": vd["params"], **pose},
            {"g": {"batch_stats": vg["batch_stats"]}, "d": {"batch_stats": vd["batch_stats"]},
             "grid": {"volume": grid}})


def integrate(cfg: DeepVoxelsConfig, params, batch_stats, image, intrinsics, c2w, old, *, train=False, key=None):
    """The integration step alone (for tests and tools): ``(new grid, update gate)``."""
    gen, _ = _nets(cfg)
    rngs = {"dropout": key} if key is not None else {}
    out = gen.apply({"params": params, "batch_stats": batch_stats}, image, intrinsics, c2w, old, train=train,
                    rngs=rngs, method=DeepVoxelsNet.integrate, mutable=["batch_stats"] if train else False)
    return out[0] if train else out


def predict(cfg: DeepVoxelsConfig, state: TrainState, inputs, *, pose_gradient: bool = False) -> dict:
    """Render the target cameras from the stored grid alone: ``{"image" [B, H, W, 3], "depth" [B, H, W]}``
    (no depth without the occlusion net). ``pose_gradient=True`` differentiates the render in
    ``inputs["tgt_c2w"]`` (pose refinement); by default the poses carry no gradient (module docstring)."""
    gen, _ = _nets(cfg)
    variables = {"params": state.params["g"], **state.collections["g"]}
    grid = state.collections["grid"]["volume"]
    if cfg.test_norm == "running":
        return gen.apply(variables, grid, inputs["intrinsics"], inputs["tgt_c2w"], train=False,
                         pose_gradient=pose_gradient, method=DeepVoxelsNet.render)

    def one(k, c2w):  # one view at a time, so a view's prediction does not depend on its batch
        out, _ = gen.apply(variables, grid, k[None], c2w[None], train=TEST_BATCH_STATS, method=DeepVoxelsNet.render,
                           pose_gradient=pose_gradient, mutable=["batch_stats"])
        return jax.tree.map(lambda x: x[0], out)

    return jax.vmap(one)(inputs["intrinsics"], inputs["tgt_c2w"])


def evaluator(cfg: DeepVoxelsConfig) -> evaluation.Evaluator:
    """PSNR / SSIM with the border left out; depth AbsRel etc. where depth is predicted."""
    return evaluation.view_synthesis_evaluator(vis_masks=False, border=border_pixels(cfg.image_size))


def crop(x, border: int):
    """[B, H, W, ...] without ``border`` pixels at each edge."""
    return x[:, border:x.shape[1] - border, border:x.shape[2] - border]


def train_step(cfg: DeepVoxelsConfig, state: TrainState, batch, *, key, fraction, optimizers):
    """Integrate the source into the grid, render both targets, one Adam step for G and one for D, both
    from the same state (the official loop stepped D before G's backward through it). With
    ``pose_refine`` the training rotations of the three views step with G, on G's loss (their
    gradient is zero before the fraction ``pose_start``)."""
    if batch["tgt_image"].shape[0] != 1:
        raise ValueError(f"DeepVoxels trains with batch size 1 (one persistent grid), got {batch['tgt_image'].shape[0]}")
    gen, disc = _nets(cfg)
    k_g, k_d = jax.random.split(key)
    real = jnp.concatenate([batch["tgt_image"], batch["tgt2_image"]])  # [2, H, W, 3]
    tgt_k = jnp.concatenate([batch["intrinsics"], batch["tgt2_intrinsics"]])
    tgt_c2w = jnp.concatenate([batch["tgt_c2w"], batch["tgt2_c2w"]])
    src_c2w = batch["src_c2w"][0]
    refine = cfg.pose_refine
    border = border_pixels(cfg.image_size)
    old = state.collections["grid"]["volume"]

    def d_apply(params, stats, x, k):
        out, upd = disc.apply({"params": params, "batch_stats": stats}, x - 0.5, train=True, rngs={"dropout": k},
                              mutable=["batch_stats"])
        return out, upd["batch_stats"]

    def g_loss(g_params, pose):
        tgt, src = tgt_c2w, src_c2w
        if refine:
            tgt_idx = jnp.concatenate([batch["index"], batch["tgt2_index"]])
            tgt = jax.vmap(pose_tools.turn_camera)(tgt_c2w, pose[tgt_idx])
            src = jax.lax.stop_gradient(pose_tools.turn_camera(src_c2w, pose[batch["src_index"][0]]))
        (out, new, update), g_upd = gen.apply(
            {"params": g_params, **state.collections["g"]}, batch["src_image"][0], batch["src_intrinsics"][0],
            src, old, tgt_k, tgt, train=True, pose_gradient=refine, rngs={"dropout": k_g}, mutable=["batch_stats"])
        fake = out["image"]
        l1 = jnp.mean(jnp.abs(crop(fake, border) - crop(real, border)))
        logits, _ = d_apply(state.params["d"], state.collections["d"]["batch_stats"], fake, k_d)
        gan = losses.bce_g(logits)
        loss = cfg.l1_weight * l1 + cfg.gan_weight * gan
        aux = {"terms": {"loss/l1": l1, "loss/gan_g": gan}, "stats": g_upd["batch_stats"],
               "fake": jax.lax.stop_gradient(fake), "grid": jax.lax.stop_gradient(new),
               "update": jnp.mean(update)}
        return loss, aux

    grads = {}
    if refine:
        (loss_g, aux), (grads["g"], pose_grads) = jax.value_and_grad(g_loss, argnums=(0, 1), has_aux=True)(
            state.params["g"], state.params["pose"])
        grads["pose"] = pose_grads * (fraction >= cfg.pose_start).astype(pose_grads.dtype)
    else:
        (loss_g, aux), grads["g"] = jax.value_and_grad(g_loss, has_aux=True)(state.params["g"], None)

    def d_loss(d_params):
        both, stats = d_apply(d_params, state.collections["d"]["batch_stats"],
                              jnp.concatenate([real, aux["fake"]]), k_d)
        return losses.bce_d(both[:2], both[2:]), stats

    (loss_d, d_stats), grads["d"] = jax.value_and_grad(d_loss, has_aux=True)(state.params["d"])
    state, norms = apply_gradients(state, grads, optimizers, collections={
        "g": {"batch_stats": aux["stats"]}, "d": {"batch_stats": d_stats}, "grid": {"volume": aux["grid"]}})
    logs = {"loss": loss_g, "loss/d": loss_d, **aux["terms"], **norms, "update_gate": aux["update"],
            "grid_norm": jnp.sqrt(jnp.mean(jnp.square(aux["grid"])))}
    if refine:  # how far the rotations have turned, mean over the views (degrees)
        logs["pose/turn_deg"] = jnp.rad2deg(jnp.mean(jnp.linalg.norm(state.params["pose"], axis=-1)))
    return state, logs


# --------------------------------------------------------------------------------------------------
# Presets and registration

# CPU: 64² images, 16² features, R 16, C 16, D 32, narrow 2D nets with the official blocks (on val at 10
# views the compact one-conv nets scored 1.13 dB lower: experiments/deepvoxels/blocks.py) and the tanh GRU
# candidate (the official ReLU let a 10-view grid run away to non-finite values; on val tanh is not separated
# from it, +0.0876 [-0.871, +1.05] dB, the rule blocks.py fixed before it ran). With 32²
# features a step took 1.1-1.3 s (and 4 min to compile) on the shared 2-core machine, too slow for a
# 2,000-step run within ~15 min (experiments/bench_deepvoxels/ measures the step).
_CPU = dict(image_size=64, feature_size=16, grid_resolution=16, grid_features=16, nf0=8, max_features=32,
            occlusion_levels=2, disc_features=16, gru_candidate="tanh")
# Smoke: the smallest network of each kind (16² images), for tests that compile in seconds.
_SMOKE = dict(image_size=16, feature_size=8, grid_resolution=8, grid_features=4, nf0=4, max_features=8,
              occlusion_features=2, occlusion_levels=2, disc_features=4, disc_layers=2, lr_g=1e-3, lr_d=1e-3,
              conv3d_impl="xla", blocks="compact")


def variant_config(variant: str = "deepvoxels", preset: str = "paper", **overrides) -> DeepVoxelsConfig:
    """The `DeepVoxelsConfig` of ``variant`` ("deepvoxels" or "no_occlusion") at ``preset`` size."""
    sizes = {"smoke": _SMOKE, "cpu": _CPU, "paper": {}}
    if preset not in sizes:
        raise ValueError(f"unknown preset {preset!r}; choose from {sorted(sizes)}")
    if variant not in ("deepvoxels", "no_occlusion"):
        raise ValueError(f"unknown DeepVoxels variant {variant!r}")
    return DeepVoxelsConfig(**{**sizes[preset], "use_occlusion": variant == "deepvoxels", **overrides})


def _register(name: str, variant: str, description: str):
    return register(ModelSpec(
        name=name, family="object", config=DeepVoxelsConfig,
        presets={p: (schedule("object", p), variant_config(variant, p)) for p in ("smoke", "cpu", "paper")},
        init=init, optimizers=optimizers, train_step=train_step, predict=predict, inputs=INPUTS, batch=batch,
        evaluator=evaluator, configure=configure, description=description), replace=True)


DEEPVOXELS = _register("deepvoxels", "deepvoxels", "DeepVoxels: persistent 3D feature grid with occlusion net, per scene")
DEEPVOXELS_NO_OCCLUSION = _register("deepvoxels_no_occlusion", "no_occlusion",
                                    "DeepVoxels without the occlusion net (planes collapsed by 2D convs)")
