"""GAN losses shared by the models: hinge (SynSin), non-saturating with R1 (RGBD-GAN), sigmoid
cross-entropy (DeepVoxels' PatchGAN) and discriminator feature matching (pix2pixHD, SynSin).

Pure `jnp`. Discriminator outputs come in two shapes: a single logit array ``[B, ...]``, or a
multi-scale list (one entry per discriminator) of per-layer activation lists whose last entry is the
logit map — the form `nvs_jax.nets.blocks.MultiscaleDiscriminator` returns. Functions named ``*_d``
are the discriminator's loss, ``*_g`` the generator's.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

__all__ = ["hinge_d", "hinge_g", "nonsaturating_d", "nonsaturating_g", "bce_d", "bce_g", "feature_matching",
           "r1_penalty"]


def _logits(out) -> list:
    """A logit array, or the last activation of each scale of a multi-scale output -> list of logits."""
    if isinstance(out, (list, tuple)):
        return [scale[-1] if isinstance(scale, (list, tuple)) else scale for scale in out]
    return [out]


def hinge_d(real_out, fake_out):
    """Discriminator hinge loss averaged over scales: E[max(0, 1 − D(x))] + E[max(0, 1 + D(G(z)))]."""
    terms = [jnp.mean(jax.nn.relu(1.0 - r)) + jnp.mean(jax.nn.relu(1.0 + f))
             for r, f in zip(_logits(real_out), _logits(fake_out))]
    return sum(terms) / len(terms)


def hinge_g(fake_out):
    """Generator hinge loss averaged over scales: −E[D(G(z))]."""
    logits = _logits(fake_out)
    return sum(-jnp.mean(f) for f in logits) / len(logits)


def nonsaturating_d(real_logits, fake_logits):
    """Non-saturating GAN, discriminator: E[softplus(−D(x))] + E[softplus(D(G(z)))] (RGBD-GAN, after
    StyleGAN), averaged over scales."""
    terms = [jnp.mean(jax.nn.softplus(-r)) + jnp.mean(jax.nn.softplus(f))
             for r, f in zip(_logits(real_logits), _logits(fake_logits))]
    return sum(terms) / len(terms)


def nonsaturating_g(fake_logits):
    """Non-saturating GAN, generator: E[softplus(−D(G(z)))], averaged over scales."""
    logits = _logits(fake_logits)
    return sum(jnp.mean(jax.nn.softplus(-f)) for f in logits) / len(logits)


def bce_d(real_logits, fake_logits):
    """Sigmoid cross-entropy of a PatchGAN, discriminator (real patches 1, fake 0); the same function
    as `nonsaturating_d`, named as pix2pix / DeepVoxels write it, averaged over patches and D's inputs."""
    return 0.5 * nonsaturating_d(real_logits, fake_logits)


def bce_g(fake_logits):
    """Sigmoid cross-entropy of a PatchGAN, generator (fake patches labelled 1) = `nonsaturating_g`."""
    return nonsaturating_g(fake_logits)


def feature_matching(real_out, fake_out, *, reduction: str = "mean_layers"):
    """Discriminator feature matching (pix2pixHD): L1 between the real and generated intermediate
    activations (all but the logit layer) of each scale, the real ones without gradient.

    ``reduction``: ``"mean_layers"`` averages over layers and over scales; ``"sum_layers"`` sums over
    layers and averages over scales, which is pix2pixHD's and SynSin's released weighting
    (Σ_layers λ_feat / num_D: ``"sum_layers"`` × λ_feat).
    """
    if reduction not in ("mean_layers", "sum_layers"):
        raise ValueError(f"reduction must be 'mean_layers' or 'sum_layers', got {reduction!r}")
    total = 0.0
    for r, f in zip(real_out, fake_out):
        per_layer = sum(jnp.mean(jnp.abs(jax.lax.stop_gradient(a) - b)) for a, b in zip(r[:-1], f[:-1]))
        total = total + (per_layer / (len(r) - 1) if reduction == "mean_layers" else per_layer)
    return total / len(real_out)


def r1_penalty(d_fn: Callable, real, *, weight: float = 1.0):
    """R1 regulariser (Mescheder et al. 2018) as RGBD-GAN's code applies it: ``weight`` × the mean over
    the batch of ‖∇ₓ Σ D(x)‖² at the real images (no factor ½).

    ``d_fn``: ``x [B, ...] -> logits [B, ...]`` (a multi-scale output is summed over scales); ``real``:
    the real batch. Differentiable with respect to D's parameters closed over in ``d_fn``.
    """

    def total(x):
        return sum(jnp.sum(l) for l in _logits(d_fn(x)))

    g = jax.grad(total)(real)
    per_example = jnp.sum(jnp.square(g).reshape(g.shape[0], -1), axis=1)
    return weight * jnp.mean(per_example)

