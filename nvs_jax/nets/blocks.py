"""Shared flax blocks: spectrally normalised convolutions, batch norm with injected noise, BigGAN-style
ResNet blocks (up / down / identity), a U-Net on images or volumes and multi-scale patch discriminators.

Every module takes images ``[B, H, W, C]`` (volumes ``[B, D, H, W, C]``) and a keyword-only ``train``
flag. Batch statistics and spectral-norm power-iteration vectors live in the ``batch_stats`` collection
(mutable while training). Noise enters only through the ``noise`` RNG stream, so ``apply`` stays pure.
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from nvs_jax.nets.conv3d import Conv3D

__all__ = ["Conv", "NoiseBatchNorm", "ResBlock", "ResNetStack", "UNet", "PatchDiscriminator",
           "MultiscaleDiscriminator", "resample"]


def resample(x, mode: str):
    """``"up"``: bilinear x2; ``"down"``: 2x2 average pool; ``"id"``: unchanged. x: [B, H, W, C]."""
    if mode == "id":
        return x
    b, h, w, c = x.shape
    if mode == "up":
        return jax.image.resize(x, (b, 2 * h, 2 * w, c), "bilinear")
    if mode == "down":
        return nn.avg_pool(x, (2, 2), strides=(2, 2))
    raise ValueError(f"resample mode must be 'up', 'down' or 'id', got {mode!r}")


class Conv(nn.Module):
    """A 2D or 3D convolution, spectrally normalised when ``spectral`` (SynSin follows every conv with it)."""

    features: int
    kernel: Sequence[int] = (3, 3)
    strides: int = 1
    spectral: bool = True
    use_bias: bool = True

    @nn.compact
    def __call__(self, x, *, train: bool):
        conv = nn.Conv(self.features, tuple(self.kernel), strides=self.strides, padding="SAME",
                       use_bias=self.use_bias)
        if not self.spectral:
            return conv(x)
        return nn.SpectralNorm(conv, collection_name="batch_stats")(x, update_stats=train)


class NoiseBatchNorm(nn.Module):
    """Batch norm whose gain and bias are linear in a fresh Gaussian vector z per example:
    y = BN(x) (1 + W_g z) + W_b z, the "batch normalisation injected with noise" of SynSin Sec. 3.3
    (after BigGAN). With ``noise=False`` (or at evaluation) z = 0, its mean, and the output is plain BN.
    """

    noise_size: int = 20
    noise: bool = True

    @nn.compact
    def __call__(self, x, *, train: bool):
        y = nn.BatchNorm(use_running_average=not train, momentum=0.9)(x)
        if not self.noise:
            return y
        c = x.shape[-1]
        gain = nn.Dense(c, use_bias=False, kernel_init=nn.initializers.zeros, name="gain")  # BN has the affine
        bias = nn.Dense(c, use_bias=False, kernel_init=nn.initializers.zeros, name="bias")
        if train:
            z = jax.random.normal(self.make_rng("noise"), (x.shape[0], self.noise_size), x.dtype)
        else:
            z = jnp.zeros((x.shape[0], self.noise_size), x.dtype)
        shape = (x.shape[0],) + (1,) * (x.ndim - 2) + (c,)
        return y * (1.0 + gain(z).reshape(shape)) + bias(z).reshape(shape)


class ResBlock(nn.Module):
    """BigGAN's residual block (SynSin appendix, Fig. 15): BN, ReLU, resample, 3x3 conv, BN, ReLU,
    3x3 conv, plus a resampled (and 1x1-projected when needed) shortcut.

    ``mode`` is ``"up"`` (Fig. 15a), ``"down"`` (average pool, Fig. 15b) or ``"id"`` (Fig. 15c).
    """

    features: int
    mode: str = "id"
    noise: bool = False
    spectral: bool = True

    @nn.compact
    def __call__(self, x, *, train: bool):
        h = NoiseBatchNorm(noise=self.noise)(x, train=train)
        h = nn.relu(h)
        h = resample(h, self.mode)
        h = Conv(self.features, spectral=self.spectral)(h, train=train)
        h = NoiseBatchNorm(noise=self.noise)(h, train=train)
        h = nn.relu(h)
        h = Conv(self.features, spectral=self.spectral)(h, train=train)
        s = resample(x, self.mode)
        if s.shape[-1] != self.features:
            s = Conv(self.features, (1, 1), spectral=self.spectral)(s, train=train)
        return h + s


class ResNetStack(nn.Module):
    """A sequence of `ResBlock` s: ``blocks`` is ((features, mode), ...); then BN, ReLU and a 3x3 conv
    to ``out_features`` (no activation)."""

    blocks: Sequence[tuple[int, str]]
    out_features: int
    noise: bool = False
    spectral: bool = True

    @nn.compact
    def __call__(self, x, *, train: bool):
        for f, mode in self.blocks:
            x = ResBlock(f, mode, noise=self.noise, spectral=self.spectral)(x, train=train)
        x = nn.relu(nn.BatchNorm(use_running_average=not train, momentum=0.9)(x))
        return Conv(self.out_features, spectral=self.spectral)(x, train=train)


class UNet(nn.Module):
    """The pix2pix-style U-Net of SynSin's depth regressor (appendix, Fig. 17), on images (``dim=2``,
    ``[B, H, W, C]``) or volumes (``dim=3``, ``[B, D, H, W, C]``: SynSin's appendix Fig. 20 and the voxel
    baselines' occlusion network).

    Encoder blocks: LeakyReLU(0.2), 4^dim stride-2 conv, BN. Decoder blocks: ReLU, (bi/tri)linear x2,
    3^dim conv, BN (none after the last), with skip connections. The spatial sizes must be divisible by
    2**len(features). Output ``out_features`` channels without activation. 3D convolutions are
    `nvs_jax.nets.conv3d.Conv3D` (depth-stacked 2D convolutions on CPU, XLA's 3D conv elsewhere).
    """

    features: Sequence[int]
    out_features: int
    dim: int = 2

    def _conv(self, f: int, k: int, stride: int = 1):
        if self.dim == 2:
            return nn.Conv(f, (k, k), strides=stride, padding="SAME")
        if self.dim == 3:
            return Conv3D(f, (k, k, k), strides=stride, padding="SAME")
        raise ValueError(f"dim must be 2 or 3, got {self.dim}")

    @nn.compact
    def __call__(self, x, *, train: bool):
        skips = []
        h = x
        for i, f in enumerate(self.features):
            if i > 0:
                h = nn.leaky_relu(h, 0.2)
            h = self._conv(f, 4, 2)(h)
            if i > 0:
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
            h = self._conv(f, 3)(h)
            if i < len(outs) - 1:
                h = nn.BatchNorm(use_running_average=not train, momentum=0.9)(h)
                h = jnp.concatenate([h, skips.pop()], axis=-1)
        return h


class PatchDiscriminator(nn.Module):
    """pix2pixHD's multi-layer patch discriminator with spectral norm: 4x4 convs, stride 2 for the first
    ``layers``, LeakyReLU(0.2). Returns every layer's activation; the last is the patch logit map."""

    features: int = 64
    layers: int = 3

    @nn.compact
    def __call__(self, x, *, train: bool):
        outs = []
        f = self.features
        for i in range(self.layers):
            x = nn.leaky_relu(Conv(f, (4, 4), strides=2)(x, train=train), 0.2)
            outs.append(x)
            f = min(2 * f, 8 * self.features)
        x = nn.leaky_relu(Conv(f, (4, 4))(x, train=train), 0.2)
        outs.append(x)
        outs.append(Conv(1, (4, 4))(x, train=train))
        return outs


class MultiscaleDiscriminator(nn.Module):
    """SynSin's two discriminators "at a lower and higher resolution" (Sec. 3.3, after pix2pixHD):
    one on the image, one on it downsampled by 2. Returns a list (per scale) of per-layer activations."""

    features: int = 64
    layers: int = 3
    scales: int = 2

    @nn.compact
    def __call__(self, x, *, train: bool):
        results = []
        for s in range(self.scales):
            results.append(PatchDiscriminator(self.features, self.layers, name=f"scale{s}")(x, train=train))
            x = nn.avg_pool(x, (3, 3), strides=(2, 2), padding="SAME")
        return results
