"""Shared flax blocks: spectrally normalised convolutions, batch norm with injected noise, BigGAN-style
ResNet blocks (up / down / identity), a U-Net on images or volumes and multi-scale patch discriminators.

Every module takes images ``[B, H, W, C]`` (volumes ``[B, D, H, W, C]``) and a keyword-only ``train``
flag. Batch statistics and spectral-norm power-iteration vectors live in the ``batch_stats`` collection
(mutable while training). Noise enters only through the ``noise`` RNG stream, so ``apply`` stays pure:
a module with noise needs a ``noise`` key in training and in evaluation alike.

The layer details follow SynSin's released code where it differs from the paper's figures (the ResNet
block's resampling position and pooling, the noise layers, the U-Net's innermost level, the
discriminators' normalisation); each docstring says where.
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from nvs_jax.nets.conv3d import Conv3D

__all__ = ["Conv", "NoiseBatchNorm", "ResBlock", "ResNetStack", "UNet", "PatchDiscriminator",
           "MultiscaleDiscriminator", "resample"]


def resample(x, mode: str):
    """``"up"``: bilinear x2 (PyTorch's ``align_corners=False``); ``"down"``: a 3x3 average pool with
    stride 2 and padding 1 counting the padded zeros (PyTorch's ``AvgPool2d(3, 2, 1)``, SynSin's
    released ResNet block); ``"id"``: unchanged. x: [B, H, W, C] (H, W even for ``"down"``)."""
    if mode == "id":
        return x
    b, h, w, c = x.shape
    if mode == "up":
        return jax.image.resize(x, (b, 2 * h, 2 * w, c), "bilinear")
    if mode == "down":
        total = jax.lax.reduce_window(x, np.zeros((), x.dtype), jax.lax.add, (1, 3, 3, 1), (1, 2, 2, 1),
                                      ((0, 0), (1, 1), (1, 1), (0, 0)))
        return total / jnp.asarray(9, x.dtype)
    raise ValueError(f"resample mode must be 'up', 'down' or 'id', got {mode!r}")


class Conv(nn.Module):
    """A 2D convolution, spectrally normalised when ``spectral`` (SynSin follows every conv with it).
    ``padding``: ``"SAME"`` or explicit (lo, hi) pairs per spatial axis."""

    features: int
    kernel: Sequence[int] = (3, 3)
    strides: int = 1
    spectral: bool = True
    use_bias: bool = True
    padding: str | Sequence[tuple[int, int]] = "SAME"

    @nn.compact
    def __call__(self, x, *, train: bool):
        conv = nn.Conv(self.features, tuple(self.kernel), strides=self.strides, padding=self.padding,
                       use_bias=self.use_bias)
        if not self.spectral:
            return conv(x)
        return nn.SpectralNorm(conv, collection_name="batch_stats")(x, update_stats=train)


class NoiseBatchNorm(nn.Module):
    """Batch norm whose gain and bias are linear in a fresh Gaussian vector z per example (SynSin Sec. 3.3,
    after BigGAN): y = BN(x) (1 + W_g z) + W_b z, with BN itself carrying no affine parameters, as
    SynSin's released ``LinearNoiseLayer``.

    W_g and W_b are bias-free linear layers, spectrally normalised when ``spectral`` and initialised
    like any dense layer, so the noise modulates the features by order 1 from the first step (about
    ±0.4 per channel for 32 channels, ±0.2 for 256). z is drawn from the ``noise`` RNG stream in
    training *and* in evaluation, as the released code draws it in every forward pass: the caller
    decides whether evaluation is repeatable by the key it passes. With ``noise=False`` the layer is
    plain batch norm with a learned affine.

    ``noise_init``: ``"dense"`` (the released initialisation above) or ``"zeros"``: W_g and W_b start at
    zero, so the layer starts as plain batch norm and learns how much noise to let in. With ``spectral``,
    zeros also switch the spectral normalisation of W_g, W_b off for good: the power iteration of a zero
    matrix stores u = 0 and σ = 0 at the first training step, and from then on flax divides by 1, so the
    two projections train as plain linear layers.
    """

    noise_size: int = 20
    noise: bool = True
    spectral: bool = True
    noise_init: str = "dense"

    @nn.compact
    def __call__(self, x, *, train: bool):
        y = nn.BatchNorm(use_running_average=not train, momentum=0.9, use_scale=not self.noise,
                         use_bias=not self.noise)(x)
        if not self.noise:
            return y
        if self.noise_init not in ("dense", "zeros"):
            raise ValueError(f"noise_init must be 'dense' or 'zeros', got {self.noise_init!r}")
        c = x.shape[-1]
        z = jax.random.normal(self.make_rng("noise"), (x.shape[0], self.noise_size), x.dtype)
        init = nn.initializers.zeros if self.noise_init == "zeros" else nn.linear.default_kernel_init

        def project(name):
            dense = nn.Dense(c, use_bias=False, kernel_init=init, name=name)
            if not self.spectral:
                return dense(z)
            return nn.SpectralNorm(dense, collection_name="batch_stats", name=f"{name}_sn")(z, update_stats=train)

        shape = (x.shape[0],) + (1,) * (x.ndim - 2) + (c,)
        return y * (1.0 + project("gain").reshape(shape)) + project("bias").reshape(shape)


class ResBlock(nn.Module):
    """BigGAN's residual block as SynSin's released code builds it: noise BN, ReLU, 3x3 conv, noise BN,
    ReLU, 3x3 conv, then the resampling; the shortcut is a 1x1 conv then the same resampling (the conv
    is skipped only when neither the width nor the resolution changes).

    ``mode`` is ``"up"`` (bilinear x2), ``"down"`` (3x3 stride-2 average pool) or ``"id"``. The paper's
    Fig. 15 draws BigGAN's order instead (resampling between the first ReLU and the first conv); the
    released code is followed.
    """

    features: int
    mode: str = "id"
    noise: bool = False
    spectral: bool = True
    noise_init: str = "dense"

    @nn.compact
    def __call__(self, x, *, train: bool):
        h = NoiseBatchNorm(noise=self.noise, spectral=self.spectral, noise_init=self.noise_init)(x, train=train)
        h = nn.relu(h)
        h = Conv(self.features, spectral=self.spectral)(h, train=train)
        h = NoiseBatchNorm(noise=self.noise, spectral=self.spectral, noise_init=self.noise_init)(h, train=train)
        h = nn.relu(h)
        h = Conv(self.features, spectral=self.spectral)(h, train=train)
        h = resample(h, self.mode)
        s = x
        if self.mode != "id" or s.shape[-1] != self.features:
            s = Conv(self.features, (1, 1), spectral=self.spectral)(s, train=train)
        return h + resample(s, self.mode)


class ResNetStack(nn.Module):
    """A sequence of `ResBlock` s: ``blocks`` is ((features, mode), ...). SynSin's released f and g are
    exactly that (the last block's width is the output's); with ``out_features`` a head of BN, ReLU
    and a 3x3 conv to ``out_features`` (no activation) follows."""

    blocks: Sequence[tuple[int, str]]
    out_features: int | None = None
    noise: bool = False
    spectral: bool = True
    noise_init: str = "dense"

    @nn.compact
    def __call__(self, x, *, train: bool):
        for f, mode in self.blocks:
            x = ResBlock(f, mode, noise=self.noise, spectral=self.spectral, noise_init=self.noise_init)(x, train=train)
        if self.out_features is None:
            return x
        x = nn.relu(nn.BatchNorm(use_running_average=not train, momentum=0.9)(x))
        return Conv(self.out_features, spectral=self.spectral)(x, train=train)


class UNet(nn.Module):
    """The pix2pix-style U-Net of SynSin's depth regressor (appendix, Fig. 17), on images (``dim=2``,
    ``[B, H, W, C]``) or volumes (``dim=3``, ``[B, D, H, W, C]``: SynSin's appendix Fig. 20 and the voxel
    baselines' occlusion network).

    Encoder blocks: LeakyReLU(0.2), 4^dim stride-2 conv (padding 1), BN — the first block has neither
    the activation nor BN and, as in the released code, neither has the innermost one (its BN would
    normalise a 1x1 map over the batch alone). Decoder blocks: ReLU, (bi/tri)linear x2, 3^dim conv, BN
    (none after the last), with skip connections. ``spectral`` normalises every (2D) convolution, as the
    released U-Nets do. The spatial sizes must be divisible by 2**len(features). Output ``out_features``
    channels without activation. 3D convolutions are `nvs_jax.nets.conv3d.Conv3D` (depth-stacked 2D
    convolutions on CPU, XLA's 3D conv elsewhere).
    """

    features: Sequence[int]
    out_features: int
    dim: int = 2
    spectral: bool = False

    def _conv(self, f: int, k: int, stride: int, x, train: bool):
        pad = ((1, 1),) * self.dim  # k = 4, stride 2 halves the size; k = 3, stride 1 keeps it
        if self.dim == 2:
            return Conv(f, (k, k), strides=stride, padding=pad, spectral=self.spectral)(x, train=train)
        if self.dim == 3:
            if self.spectral:
                raise ValueError("spectral normalisation is implemented for 2D U-Nets only")
            return Conv3D(f, (k, k, k), strides=stride, padding=pad)(x)
        raise ValueError(f"dim must be 2 or 3, got {self.dim}")

    @nn.compact
    def __call__(self, x, *, train: bool):
        skips = []
        h = x
        last = len(self.features) - 1
        for i, f in enumerate(self.features):
            if i > 0:
                h = nn.leaky_relu(h, 0.2)
            h = self._conv(f, 4, 2, h, train)
            if 0 < i < last:
                h = nn.BatchNorm(use_running_average=not train, momentum=0.9)(h)
            skips.append(h)
        skips.pop()
        outs = list(reversed(self.features[:-1])) + [self.out_features]
        for i, f in enumerate(outs):
            h = nn.relu(h)
            if self.dim == 2:
                h = resample(h, "up")
            else:
                b, d, hh, ww, c = h.shape
                h = jax.image.resize(h, (b, 2 * d, 2 * hh, 2 * ww, c), "trilinear")
            h = self._conv(f, 3, 1, h, train)
            if i < len(outs) - 1:
                h = nn.BatchNorm(use_running_average=not train, momentum=0.9)(h)
                h = jnp.concatenate([h, skips.pop()], axis=-1)
        return h


class PatchDiscriminator(nn.Module):
    """pix2pixHD's multi-layer patch discriminator as SynSin's released code configures it
    (``norm_D = "spectralinstance"``): 4x4 convs with LeakyReLU(0.2) — the first (stride 2) plain, the
    next ``layers - 1`` (stride 2) and one more (stride 1, doubling up to 8x the first width) each
    spectrally normalised and followed by instance norm without affine — and a plain 4x4 conv to the
    patch logits. Returns every layer's activation; the last is the patch logit map."""

    features: int = 64
    layers: int = 3

    @nn.compact
    def __call__(self, x, *, train: bool):
        outs = []
        f = self.features
        x = nn.leaky_relu(Conv(f, (4, 4), strides=2, spectral=False)(x, train=train), 0.2)
        outs.append(x)
        for i in range(1, self.layers + 1):
            f = min(2 * f, 8 * self.features)
            stride = 2 if i < self.layers else 1
            x = Conv(f, (4, 4), strides=stride, use_bias=False)(x, train=train)  # bias: cancelled by the norm
            x = nn.InstanceNorm(epsilon=1e-5, use_scale=False, use_bias=False)(x)
            x = nn.leaky_relu(x, 0.2)
            outs.append(x)
        outs.append(Conv(1, (4, 4), spectral=False)(x, train=train))
        return outs


class MultiscaleDiscriminator(nn.Module):
    """SynSin's two discriminators "at a lower and higher resolution" (Sec. 3.3, after pix2pixHD):
    one on the image, one on it downsampled by a 3x3 stride-2 average pool (padding 1, padded zeros not
    counted, as pix2pixHD). Returns a list (per scale) of per-layer activations."""

    features: int = 64
    layers: int = 3
    scales: int = 2

    @nn.compact
    def __call__(self, x, *, train: bool):
        results = []
        for s in range(self.scales):
            results.append(PatchDiscriminator(self.features, self.layers, name=f"scale{s}")(x, train=train))
            x = nn.avg_pool(x, (3, 3), strides=(2, 2), padding=((1, 1), (1, 1)), count_include_pad=False)
        return results
