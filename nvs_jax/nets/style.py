"""Parts of RGBD-GAN's StyleGAN-like and PGGAN-like generators and of its discriminator (flax linen).

RGBD-GAN (Sec. 3.1, Fig. 3) conditions PGGAN (Karras et al. 2018) and StyleGAN (Karras et al. 2019)
generators on the camera and trains them against a ResNet discriminator on RGB only (Sec. 2.2.3,
App. C). This module holds the pieces those networks are built from, checked against the official
Chainer code (nogu-atsu/RGBD-GAN: ``common/networks/component/pggan.py``, ``net.py``,
``deepvoxels_generator.py``); each docstring says what it follows:

* `EqualizedDense`, `EqualizedConv`, `EqualizedConv3D` -- PGGAN's equalised learning rate (Sec. 4.1):
  weights stored as N(0, 1) and scaled at run time by the He constant gain / sqrt(fan_in).
* `pixel_norm` -- PGGAN's pixelwise feature normalisation (Sec. 4.2); `l2_normalize` -- the plain
  unit-L2 normalisation the official PGGAN-like blocks actually call.
* `MappingNetwork` -- StyleGAN's z -> w MLP.
* `instance_norm`, `adain`, `AdaIN` -- adaptive instance normalisation from a style vector, for 2D
  ``[B, H, W, C]`` and 3D ``[B, D, H, W, C]`` features.
* `NoiseInjection` -- StyleGAN's per-pixel noise with a learned per-channel weight.
* `DiscriminatorBlock`, `ResNetDiscriminator` -- the norm-free ResNet discriminator.
* `conv` -- the N-d convolution underneath; 3D convolutions go through `nvs_jax.nets.conv3d`, which
  runs them as depth-sliced 2D convolutions on CPU, where XLA's 3D convolution is slow.

Conventions: channels last; images ``[B, H, W, C]``, volumes ``[B, D, H, W, C]``; parameters are
stored in ``param_dtype`` (float32) and cast to the input's dtype, so bf16 activations stay bf16 and
nothing relies on implicit dtype promotion. Randomness enters only through the ``noise`` RNG stream.
Progressive growing (PGGAN's fade-in between resolutions) is the generator's and discriminator's
schedule, not a layer, and is left to the model that stacks these blocks.
"""

from __future__ import annotations

import math
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from nvs_jax.nets import conv3d

__all__ = [
    "he_constant",
    "conv",
    "EqualizedDense",
    "EqualizedConv",
    "EqualizedConv3D",
    "pixel_norm",
    "l2_normalize",
    "MappingNetwork",
    "instance_norm",
    "adain",
    "AdaIN",
    "NoiseInjection",
    "DiscriminatorBlock",
    "ResNetDiscriminator",
]

SQRT2 = math.sqrt(2.0)  # He et al.'s gain for (leaky) ReLU layers, PGGAN's default

_CONV_SPECS = {1: ("NWC", "WIO", "NWC"), 2: ("NHWC", "HWIO", "NHWC"), 3: ("NDHWC", "DHWIO", "NDHWC")}


def _check_float(x, name: str) -> None:
    if not jnp.issubdtype(x.dtype, jnp.floating):
        raise ValueError(f"{name} must be a floating-point array, got dtype {x.dtype}")


def _lead(v, ndim: int):
    """Reshape a [..., C] vector to broadcast against an ``ndim``-axis array (explicit rank promotion)."""
    return jnp.reshape(v, (1,) * (ndim - v.ndim) + v.shape)


def _activation(name: str):
    if name == "leaky_relu":
        # Chainer's F.leaky_relu default slope, used by every layer of the official networks.
        return lambda x: jax.nn.leaky_relu(x, 0.2)
    if name == "relu":
        return jax.nn.relu
    raise ValueError(f"activation must be 'leaky_relu' or 'relu', got {name!r}")


def he_constant(fan_in: int, gain: float = SQRT2) -> float:
    """The run-time weight scale of an equalised layer, ``gain / sqrt(fan_in)`` (PGGAN Sec. 4.1)."""
    if fan_in < 1:
        raise ValueError(f"fan_in must be >= 1, got {fan_in}")
    return float(gain) / math.sqrt(fan_in)


# --------------------------------------------------------------------------------------------------
# Convolution (N-d, channels last)


def _tuple(v, n: int, name: str) -> tuple[int, ...]:
    t = (int(v),) * n if np.ndim(v) == 0 else tuple(int(a) for a in v)
    if len(t) != n or min(t) < 1:
        raise ValueError(f"{name} must be a positive int or {n} positive ints, got {v!r}")
    return t


def conv(x, kernel, *, strides=1, padding="SAME", impl: str = "auto"):
    """N-d convolution (N = 1, 2, 3), channels last, equal to ``lax.conv_general_dilated``.

    Args:
      x: [B, *S, Cin] with N spatial axes S.
      kernel: [*K, Cin, Cout].
      strides: an int or N ints.
      padding: ``"SAME"``, ``"VALID"`` or N (lo, hi) pairs.
      impl: for 3D only, `nvs_jax.nets.conv3d`'s choice: ``"xla"`` (XLA's 3D convolution),
        ``"sliced"`` (2D convolutions over depth slices) or ``"auto"`` -- sliced on CPU, where XLA's
        3D convolution is several times slower, xla elsewhere. They agree to float rounding.

    Returns:
      [B, *S', Cout].
    """
    n = kernel.ndim - 2
    if n not in _CONV_SPECS or x.ndim != n + 2:
        raise ValueError(f"x [B, *S, C] and kernel [*K, Cin, Cout] must have 1-3 matching spatial axes, "
                         f"got x {x.shape} and kernel {kernel.shape}")
    if x.shape[-1] != kernel.shape[-2]:
        raise ValueError(f"x has {x.shape[-1]} channels but the kernel expects {kernel.shape[-2]}")
    strides = _tuple(strides, n, "strides")
    if n == 3:
        return conv3d.conv3d(x, kernel, stride=strides, padding=padding, impl=impl)
    return jax.lax.conv_general_dilated(x, kernel, strides, padding, dimension_numbers=_CONV_SPECS[n])


# --------------------------------------------------------------------------------------------------
# Equalised learning rate (PGGAN Sec. 4.1)


class EqualizedDense(nn.Module):
    """Dense layer with an equalised learning rate: ``y = x @ (c W) + m b``, ``c = m gain / sqrt(fan_in)``.

    The stored weight W is drawn from N(0, 1 / m²) and scaled by c at every call, so every layer
    learns at the same speed under Adam whatever its fan-in (PGGAN Sec. 4.1); m is
    ``lr_multiplier`` (StyleGAN's mapping network uses 0.01), which scales the effective learning
    rate of W and b by m while leaving the effective initial weights at N(0, gain² / fan_in).

    Follows the official ``EqualizedLinear`` (N(0, 1 / m) weights, input scaled by c, ``gain`` √2
    by default and 1 for the layers that feed a logit or a style). One departure: the official
    layer does not scale its bias by m; here the bias is stored as ``bias_init / m`` and used as
    ``m b`` (as in StyleGAN), so it learns at the same rate as the weight. RGBD-GAN never sets
    m != 1 -- it gives the mapping network its own Adam learning rate (1e-5, App. C) -- so for its
    recipe the two agree.

    Input [..., fan_in] -> output [..., features], in the input's dtype.
    """

    features: int
    use_bias: bool = True
    gain: float = SQRT2
    lr_multiplier: float = 1.0
    bias_init: float = 0.0
    param_dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        x = jnp.asarray(x)
        _check_float(x, "x")
        if x.ndim < 1:
            raise ValueError(f"x must have shape [..., fan_in], got {x.shape}")
        fan_in = x.shape[-1]
        m = float(self.lr_multiplier)
        kernel = self.param("kernel", nn.initializers.normal(1.0 / m), (fan_in, self.features), self.param_dtype)
        scale = he_constant(fan_in, self.gain) * m
        y = jnp.matmul(x, (kernel * scale).astype(x.dtype))
        if self.use_bias:
            bias = self.param("bias", nn.initializers.constant(self.bias_init / m), (self.features,), self.param_dtype)
            y = y + _lead((bias * m).astype(x.dtype), y.ndim)
        return y


class EqualizedConv(nn.Module):
    """N-d convolution (1D, 2D or 3D by ``len(kernel_size)``) with an equalised learning rate.

    ``y = conv(x, c W) + m b`` with ``c = m gain / sqrt(fan_in)`` and ``fan_in = prod(kernel_size) Cin``
    -- kh kw Cin for 2D, kd kh kw Cin for 3D -- and W stored as N(0, 1 / m²) (see `EqualizedDense`).
    Follows the official ``EqualizedConv2d``. Its ``EqualizedConv3d`` computes the scale with
    ksize² Cin, the 2D fan-in, so its 3D weights are sqrt(ksize) times too large (√3 for 3x3x3
    kernels); that is a bug and is not reproduced here.

    Input [B, *S, Cin] with ``len(kernel_size)`` spatial axes -> [B, *S', features]. ``impl`` chooses
    the 3D implementation (see `conv`).
    """

    features: int
    kernel_size: Sequence[int] = (3, 3)
    strides: int | Sequence[int] = 1
    padding: str | Sequence[tuple[int, int]] = "SAME"
    use_bias: bool = True
    gain: float = SQRT2
    lr_multiplier: float = 1.0
    bias_init: float = 0.0
    impl: str = "auto"
    param_dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        x = jnp.asarray(x)
        _check_float(x, "x")
        k = tuple(int(a) for a in self.kernel_size)
        if x.ndim != len(k) + 2:
            raise ValueError(f"a {len(k)}D convolution needs x of shape [B, {len(k)} spatial axes, C], got {x.shape}")
        cin = x.shape[-1]
        m = float(self.lr_multiplier)
        kernel = self.param("kernel", nn.initializers.normal(1.0 / m), k + (cin, self.features), self.param_dtype)
        scale = he_constant(math.prod(k) * cin, self.gain) * m
        y = conv(x, (kernel * scale).astype(x.dtype), strides=self.strides, padding=self.padding, impl=self.impl)
        if self.use_bias:
            bias = self.param("bias", nn.initializers.constant(self.bias_init / m), (self.features,), self.param_dtype)
            y = y + _lead((bias * m).astype(x.dtype), y.ndim)
        return y


class EqualizedConv3D(EqualizedConv):
    """`EqualizedConv` over volumes [B, D, H, W, C], 3x3x3 by default; fan_in = kd kh kw Cin."""

    kernel_size: Sequence[int] = (3, 3, 3)


# --------------------------------------------------------------------------------------------------
# Normalisations


def pixel_norm(x, *, axis: int = -1, eps: float = 1e-8):
    """PGGAN's pixelwise feature vector normalisation (Sec. 4.2): ``x / sqrt(mean_c x_c² + eps)``.

    Every feature vector along ``axis`` (channels by default) gets unit mean square, i.e. L2 norm
    sqrt(C). Batched over all other axes. The official code applies it to z at the input of the
    mapping network (``feature_vector_normalization``, eps 1e-8).
    """
    x = jnp.asarray(x)
    _check_float(x, "x")
    ms = jnp.mean(jnp.square(x), axis=axis, keepdims=True)
    return x * jax.lax.rsqrt(ms + eps)


def l2_normalize(x, *, axis: int = -1, eps: float = 1e-5):
    """Unit L2 normalisation ``x / (||x||_2 + eps)`` along ``axis``: Chainer's ``F.normalize``.

    The official PGGAN-like generator blocks (``DCGANBlock``) normalise their features with this
    rather than with `pixel_norm` (PGGAN's choice): the result has norm 1, not sqrt(C), so the two
    differ by the constant factor sqrt(C) (and by where eps enters).
    """
    x = jnp.asarray(x)
    _check_float(x, "x")
    norm = jnp.sqrt(jnp.sum(jnp.square(x), axis=axis, keepdims=True))
    return x / (norm + eps)


class MappingNetwork(nn.Module):
    """StyleGAN's mapping network f: z [B, Z] -> w [B, features].

    ``pixel_norm(z)``, then ``num_layers`` equalised dense layers, each followed by a leaky ReLU with
    slope 0.2 (the last one too). Follows the official ``MappingNetwork``: 8 layers of width ``ch``
    (256 in RGBD-GAN's configs, 512 in StyleGAN), gain √2. ``lr_multiplier`` is StyleGAN's
    (0.01 there); RGBD-GAN keeps it at 1 and instead trains the mapping network with its own Adam
    learning rate of 1e-5 (App. C), which is the default here. A deterministic function of z and
    the parameters.
    """

    features: int = 512
    num_layers: int = 8
    lr_multiplier: float = 1.0
    normalize_input: bool = True
    param_dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, z):
        z = jnp.asarray(z)
        if z.ndim != 2:
            raise ValueError(f"z must have shape [B, Z], got {z.shape}")
        h = pixel_norm(z) if self.normalize_input else z
        for i in range(self.num_layers):
            h = EqualizedDense(self.features, lr_multiplier=self.lr_multiplier, param_dtype=self.param_dtype,
                               name=f"dense{i}")(h)
            h = jax.nn.leaky_relu(h, 0.2)
        return h


def instance_norm(x, *, eps: float = 1e-5):
    """Normalise each channel of each example over its spatial axes: x [B, *S, C] -> [B, *S, C].

    Mean and (biased) variance over S, ``(x - mean) / sqrt(var + eps)``; the statistics are
    computed in float32 for lower-precision inputs.
    """
    x = jnp.asarray(x)
    _check_float(x, "x")
    if x.ndim < 3:
        raise ValueError(f"x must have shape [B, *spatial, C] with at least one spatial axis, got {x.shape}")
    axes = tuple(range(1, x.ndim - 1))
    xf = x.astype(jnp.promote_types(x.dtype, jnp.float32))
    mean = jnp.mean(xf, axis=axes, keepdims=True)
    var = jnp.mean(jnp.square(xf - mean), axis=axes, keepdims=True)
    return ((xf - mean) * jax.lax.rsqrt(var + eps)).astype(x.dtype)


def adain(x, scale, bias, *, eps: float = 1e-5):
    """Adaptive instance normalisation (Huang & Belongie 2017): ``instance_norm(x) * scale + bias``.

    Args:
      x: [B, *S, C] features, 2D ([B, H, W, C]) or 3D ([B, D, H, W, C]).
      scale, bias: [B, C] per-example, per-channel style.
      eps: variance epsilon of the instance normalisation.

    Returns:
      [B, *S, C]; each channel's spatial mean is ``bias`` and its standard deviation
      ``|scale| sqrt(var / (var + eps))``, var being that channel's variance in x.
    """
    x = jnp.asarray(x)
    b, c = x.shape[0], x.shape[-1]
    for name, v in (("scale", scale), ("bias", bias)):
        if np.shape(v) != (b, c):
            raise ValueError(f"{name} must have shape [B, C] = {(b, c)} to match x {x.shape}, got {np.shape(v)}")
    shape = (b,) + (1,) * (x.ndim - 2) + (c,)
    scale = jnp.reshape(jnp.asarray(scale).astype(x.dtype), shape)
    bias = jnp.reshape(jnp.asarray(bias).astype(x.dtype), shape)
    return instance_norm(x, eps=eps) * scale + bias


class AdaIN(nn.Module):
    """StyleGAN's style modulation: `adain` with scale and bias computed from a style vector w.

    Follows the official ``StyleBlock``: two `EqualizedDense` layers with gain 1 map w [B, W] to a
    per-channel scale (bias initialised to 1, so the layer starts near plain instance norm) and
    bias (initialised to 0); instance normalisation with eps 1e-5. Works for 2D features
    [B, H, W, C] and for the 3D features of the DeepVoxels-based generator [B, D, H, W, C].
    """

    eps: float = 1e-5
    param_dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x, w):
        x, w = jnp.asarray(x), jnp.asarray(w)
        if w.ndim != 2 or w.shape[0] != x.shape[0]:
            raise ValueError(f"w must have shape [B, W] with B = {x.shape[0]} to match x {x.shape}, got {w.shape}")
        c = x.shape[-1]
        scale = EqualizedDense(c, gain=1.0, bias_init=1.0, param_dtype=self.param_dtype, name="scale")(w)
        bias = EqualizedDense(c, gain=1.0, bias_init=0.0, param_dtype=self.param_dtype, name="bias")(w)
        return adain(x, scale, bias, eps=self.eps)


class NoiseInjection(nn.Module):
    """StyleGAN's noise input: ``x + weight * noise``, one N(0, 1) map per example shared by all channels.

    ``weight`` [C] is learned and initialised to 0 (official ``NoiseBlock``: a per-channel scale of a
    single-channel noise image). The noise is drawn from the ``noise`` RNG stream, so pass
    ``rngs={"noise": key}`` to ``apply``; or give it explicitly as ``noise`` [B, *S, 1] (to hold it
    fixed, e.g. when inverting the generator). With ``add_noise=False`` the input is returned
    unchanged (the official PGGAN-like generator always runs that way).

    x: [B, *S, C] -> [B, *S, C].
    """

    param_dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x, *, noise=None, add_noise: bool = True):
        x = jnp.asarray(x)
        _check_float(x, "x")
        c = x.shape[-1]
        weight = self.param("weight", nn.initializers.zeros, (c,), self.param_dtype)
        if not add_noise:
            return x
        if noise is None:
            noise = jax.random.normal(self.make_rng("noise"), x.shape[:-1] + (1,), x.dtype)
        elif np.shape(noise) != x.shape[:-1] + (1,):
            raise ValueError(f"noise must have shape {x.shape[:-1] + (1,)} to match x {x.shape}, got {np.shape(noise)}")
        return x + jnp.asarray(noise, x.dtype) * _lead(weight.astype(x.dtype), x.ndim)


# --------------------------------------------------------------------------------------------------
# Discriminator


class DiscriminatorBlock(nn.Module):
    """One residual block of the official RGBD-GAN discriminator (``DiscriminatorBlock``, ``res=True``).

    ``h = act(conv3x3(x)); h = act(conv3x3(h) + conv3x3_shortcut(x)); h = avg_pool_2x2(h)``, all
    convolutions equalised, no normalisation. The official shortcut is a learned 3x3 convolution
    (not 1x1) and the activation follows the sum; both followed here.

    x: [B, H, W, Cin] -> [B, H/2, W/2, features] (or [B, H, W, features] with ``downsample=False``).
    """

    features: int
    activation: str = "leaky_relu"
    downsample: bool = True

    @nn.compact
    def __call__(self, x):
        act = _activation(self.activation)
        h = act(EqualizedConv(self.features, (3, 3), name="conv0")(x))
        h = EqualizedConv(self.features, (3, 3), name="conv1")(h)
        h = act(h + EqualizedConv(self.features, (3, 3), name="shortcut")(x))
        if self.downsample:
            h = _avg_pool2(h)
        return h


def _avg_pool2(x):
    """2x2 average pooling with stride 2 of x [B, H, W, C] (H and W even)."""
    b, h, w, c = x.shape
    if h % 2 or w % 2:
        raise ValueError(f"average-pool downsampling needs even H and W, got {(h, w)}")
    return jnp.mean(x.reshape(b, h // 2, 2, w // 2, 2, c), axis=(2, 4))


class ResNetDiscriminator(nn.Module):
    """RGBD-GAN's norm-free ResNet discriminator (App. C), on RGB images [B, H, W, 3] -> logits [B, out].

    Layout (official ``Discriminator`` with ``res=True``, ``sn=False``, at full resolution): a 1x1
    equalised "from RGB" convolution to ``widths[0]`` channels and the activation; one
    `DiscriminatorBlock` per further width, each halving the resolution; a head; an equalised
    linear layer with gain 1 to ``out_features`` logits. No layer looks across the batch (no batch
    norm, no minibatch-stddev: the official discriminator has neither), so each example's logit
    depends on that example alone -- which R1 (Mescheder et al. 2018) and per-example gradient
    penalties need.

    Heads: ``"conv"`` (official ``DiscriminatorBlockBase``): a 3x3 convolution and a 4x4 "VALID"
    convolution with activations, so the last block must leave a 4x4 map; ``"sum"`` / ``"mean"``:
    global sum / mean over the spatial axes (any input size).

    The official widths at 128² with ``ch`` = 256 (its configs) are
    ``(64, 128, 256, 256, 256, 256)``, the default: 128 -> 4 in five blocks. Progressive growing
    (the official discriminator's fade-in from lower resolutions) is left to the model.
    """

    widths: Sequence[int] = (64, 128, 256, 256, 256, 256)
    activation: str = "leaky_relu"
    head: str = "conv"
    out_features: int = 1

    @nn.compact
    def __call__(self, x):
        x = jnp.asarray(x)
        _check_float(x, "x")
        if x.ndim != 4:
            raise ValueError(f"x must have shape [B, H, W, C], got {x.shape}")
        if self.head not in ("conv", "sum", "mean"):
            raise ValueError(f"head must be 'conv', 'sum' or 'mean', got {self.head!r}")
        if len(self.widths) < 1:
            raise ValueError("widths must name at least the from-RGB width")
        act = _activation(self.activation)
        h = act(EqualizedConv(self.widths[0], (1, 1), name="from_rgb")(x))
        for i, f in enumerate(self.widths[1:]):
            h = DiscriminatorBlock(f, self.activation, name=f"block{i}")(h)
        if self.head == "conv":
            if h.shape[1:3] != (4, 4):
                side = 4 * 2 ** (len(self.widths) - 1)
                raise ValueError(f"head='conv' needs a 4x4 map after the blocks, got {h.shape[1:3]} from input "
                                 f"{x.shape[1:3]}: these widths fit {side}x{side} images; or use head='sum' / 'mean'")
            f = self.widths[-1]
            h = act(EqualizedConv(f, (3, 3), name="head_conv0")(h))
            h = act(EqualizedConv(f, (4, 4), padding="VALID", name="head_conv1")(h))  # [B, 1, 1, f]
            h = h.reshape(h.shape[0], -1)
        elif self.head == "sum":
            h = jnp.sum(h, axis=(1, 2))
        else:
            h = jnp.mean(h, axis=(1, 2))
        return EqualizedDense(self.out_features, gain=1.0, name="logit")(h)
