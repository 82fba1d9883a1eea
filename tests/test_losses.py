"""The shared GAN losses against values computed by hand with NumPy loops."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nvs_jax import losses


def _rng(seed=0):
    return np.random.default_rng(seed)


def _multiscale(rng, scales=2, layers=3, shape=(2, 4, 4, 3)):
    return [[rng.normal(size=shape).astype(np.float32) for _ in range(layers)] for _ in range(scales)]


def test_hinge_losses_by_hand():
    rng = _rng()
    real, fake = _multiscale(rng), _multiscale(rng)
    d_ref = []
    for r, f in zip(real, fake):
        lr, lf = r[-1].ravel(), f[-1].ravel()
        d_ref.append(sum(max(0.0, 1 - float(v)) for v in lr) / lr.size + sum(max(0.0, 1 + float(v)) for v in lf) / lf.size)
    np.testing.assert_allclose(float(losses.hinge_d(real, fake)), np.mean(d_ref), rtol=1e-5)
    g_ref = np.mean([-float(np.mean(f[-1])) for f in fake])
    np.testing.assert_allclose(float(losses.hinge_g(fake)), g_ref, rtol=1e-5)
    # a discriminator sure of itself (real ≥ 1, fake ≤ −1) pays nothing
    assert float(losses.hinge_d(jnp.full((3,), 2.0), jnp.full((3,), -2.0))) == 0.0
    assert float(losses.hinge_d(jnp.full((3,), -2.0), jnp.full((3,), 2.0))) == pytest.approx(6.0)


def test_nonsaturating_and_bce_by_hand():
    rng = _rng(1)
    r, f = rng.normal(size=(5, 3)).astype(np.float32), rng.normal(size=(5, 3)).astype(np.float32)
    sp = lambda x: np.log1p(np.exp(x))  # noqa: E731
    d = np.mean([sp(-v) for v in r.ravel()]) + np.mean([sp(v) for v in f.ravel()])
    np.testing.assert_allclose(float(losses.nonsaturating_d(r, f)), d, rtol=1e-5)
    np.testing.assert_allclose(float(losses.nonsaturating_g(f)), np.mean([sp(-v) for v in f.ravel()]), rtol=1e-5)
    # cross-entropy with labels 1 for real and 0 for fake, averaged over both halves
    bce = 0.5 * (np.mean(-np.log(1 / (1 + np.exp(-r)))) + np.mean(-np.log(1 - 1 / (1 + np.exp(-f)))))
    np.testing.assert_allclose(float(losses.bce_d(r, f)), bce, rtol=1e-5)
    np.testing.assert_allclose(float(losses.bce_g(f)), np.mean(-np.log(1 / (1 + np.exp(-f)))), rtol=1e-5)


def test_feature_matching_by_hand_and_its_gradient_reaches_only_the_fake():
    rng = _rng(2)
    real, fake = _multiscale(rng, layers=4), _multiscale(rng, layers=4)
    per_scale = [[float(np.mean(np.abs(a - b))) for a, b in zip(r[:-1], f[:-1])] for r, f in zip(real, fake)]
    np.testing.assert_allclose(float(losses.feature_matching(real, fake)), np.mean([np.mean(p) for p in per_scale]),
                               rtol=1e-5)
    np.testing.assert_allclose(float(losses.feature_matching(real, fake, reduction="sum_layers")),
                               np.mean([np.sum(p) for p in per_scale]), rtol=1e-5)
    g_real = jax.grad(lambda r: losses.feature_matching(r, fake))(real)
    assert all(float(jnp.abs(x).max()) == 0.0 for s in g_real for x in s)
    g_fake = jax.grad(lambda f: losses.feature_matching(real, f))(fake)
    assert float(jnp.abs(g_fake[0][0]).max()) > 0 and float(jnp.abs(g_fake[0][-1]).max()) == 0.0  # not the logits
    with pytest.raises(ValueError, match="reduction"):
        losses.feature_matching(real, fake, reduction="max")


def test_r1_in_closed_form_for_a_linear_discriminator():
    """D(x) = Σ a·x + b: ∇ₓD = a for every example, so R1 = weight · ‖a‖²."""
    rng = _rng(3)
    a = jnp.asarray(rng.normal(size=(4, 4, 3)).astype(np.float32))
    x = jnp.asarray(rng.normal(size=(6, 4, 4, 3)).astype(np.float32))
    d = lambda v: jnp.sum(v * a[None], axis=(1, 2, 3)) + 0.5  # noqa: E731
    np.testing.assert_allclose(float(losses.r1_penalty(d, x, weight=1.0)), float(jnp.sum(a * a)), rtol=1e-5)
    np.testing.assert_allclose(float(losses.r1_penalty(d, x, weight=10.0)), 10 * float(jnp.sum(a * a)), rtol=1e-5)
    # a quadratic D: ∇ = 2x per example, R1 = mean over the batch of 4‖x‖²
    q = lambda v: jnp.sum(v * v, axis=(1, 2, 3))  # noqa: E731
    ref = np.mean([4 * float(np.sum(np.asarray(xi) ** 2)) for xi in x])
    np.testing.assert_allclose(float(losses.r1_penalty(q, x)), ref, rtol=1e-5)
