"""RGBD-GAN's train step and generators against what they must compute, so that a broken model fails:
the generator's loss recomputed from its logged terms with their signs and weights, the 3D term
recomputed from the step's own renders and cameras by a pixel loop, and camera conditioning of every
conditional generator. Smoke sizes (16²)."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nvs_jax import models, rgbdgan, train
from test_rgbdgan import _np_official_3d_loss

S = 16


def _setup(variant, **overrides):
    spec = models.get(f"rgbdgan_{variant}")
    tc, mc = train.resolve_config(spec, "smoke", {})
    mc = dataclasses.replace(mc, **overrides)
    k = mc.intrinsics() if mc.generator == "deepvoxels" else np.array(
        [[20.0, 0, (S - 1) / 2], [0, 20.0, (S - 1) / 2], [0, 0, 1]], np.float32)
    rng = np.random.default_rng(0)
    batch = {"image": rng.uniform(0, 1, (4, S, S, 3)).astype(np.float32), "intrinsics": np.tile(k, (4, 1, 1)),
             "seed": np.arange(4, dtype=np.int32)}
    with train.dtype_policy():
        state = jax.jit(lambda: train.init_state(spec, mc, batch, jax.random.key(0, impl=train.KEY_IMPL)))()
    return spec, mc, batch, state


@functools.lru_cache(maxsize=None)
def _one_step(variant, depth_min):
    """One real step at fraction 1 (the 3D loss on), with the floor above the initial depth so that it
    is non-zero; returns (config, state before, batch, step key, logged metrics)."""
    spec, mc, batch, state = _setup(variant, depth_min=depth_min)
    key = jax.random.key(7, impl=train.KEY_IMPL)
    opt = train.model_optimizers(spec, mc)
    with train.dtype_policy():
        _, m = jax.jit(lambda s, b, k: rgbdgan.train_step(mc, s, b, key=k, fraction=jnp.float32(1.0),
                                                          optimizers=opt))(state, batch, key)
    return mc, state, batch, key, {n: float(v) for n, v in m.items()}


@pytest.mark.parametrize("variant", ["stylegan", "pggan", "stylegan_contrast", "deepvoxels_binary"])
def test_generator_loss_is_its_terms_with_their_signs_and_weights(variant):
    """loss/g = adv [+ λ_o opacity] + λ_3D (L_3D + λ_d floor [+ λ_c contrast]) at fraction 1, from the
    logged terms (breaks if the floor's sign flips, the 3D term is multiplied by 0 or a weight is dropped)."""
    mc, _, _, _, m = _one_step(variant, 1.5)
    assert m["warmup_on"] == 1.0
    assert m["loss/g_3d"] > 1e-3 and m["loss/g_depth_floor"] > 1e-3  # both terms carry weight here
    inner = m["loss/g_3d"] + mc.lambda_depth * m["loss/g_depth_floor"]
    if mc.lambda_contrast:
        inner += mc.lambda_contrast * m["loss/g_contrast"]
    want = m["loss/g_adv"] + mc.lambda_3d * inner
    if mc.lambda_opacity:
        assert m["loss/g_opacity"] > 1e-3
        want += mc.lambda_opacity * m["loss/g_opacity"]
    np.testing.assert_allclose(m["loss/g"], want, rtol=1e-5)


@pytest.mark.parametrize("variant", ["stylegan", "pggan"])
def test_logged_3d_loss_is_the_official_loss_of_the_steps_renders(variant):
    """loss/g_3d equals a pixel-loop L_3D of the step's own renders (the generator before the update, the
    step's z, noise and cameras) with view 1 at camera 1 (breaks if the cameras are swapped at the loss's
    call, or the renders of the two views are mismatched)."""
    mc, state, batch, key, m = _one_step(variant, 1.5)
    half = batch["image"].shape[0] // 2
    with train.dtype_policy():
        cams, az, el, z, nk = rgbdgan.fake_pairs(mc, key, half)
        g = {n: state.params[n] for n in ("gen", "map") if n in state.params}
        rgb, depth = jax.jit(lambda g: rgbdgan.generate(mc, g, z, az, el, nk))(g)
        c1, c2 = cams.poses(mc.camera_radius)
    rgb, depth, c1, c2 = (np.asarray(x, np.float64) for x in (rgb, depth, c1, c2))
    k = batch["intrinsics"][0].astype(np.float64)
    args = (rgb[:half], depth[:half], rgb[half:], depth[half:], k)
    want = _np_official_3d_loss(*args, c1, c2, True, mc.geo_weight)
    swapped = _np_official_3d_loss(*args, c2, c1, True, mc.geo_weight)
    assert abs(swapped - want) > 20 * 1e-4 * want  # the test can tell the two apart
    np.testing.assert_allclose(m["loss/g_3d"], want, rtol=1e-4)


CONDITIONAL = ["pggan", "stylegan", "pggan_no3d", "stylegan_no3d", "stylegan_contrast", "deepvoxels",
               "deepvoxels_no3d", "deepvoxels_softmax", "hologan"]


@pytest.mark.parametrize("variant", CONDITIONAL)
def test_every_conditional_generator_follows_its_camera(variant):
    """One z at two cameras gives two different images for every camera-conditioned generator (breaks if
    a generator drops its camera, e.g. the DeepVoxels-based one with `conditional` read inverted)."""
    _, mc, _, state = _setup(variant)
    assert mc.conditional
    z, nk = rgbdgan._latents(mc, jnp.array([3], jnp.int32))
    g = {n: state.params[n] for n in ("gen", "map") if n in state.params}
    with train.dtype_policy():
        gen = jax.jit(lambda az, el: rgbdgan.generate(mc, g, z, az, el, nk)[0])
        a = gen(jnp.array([0.0]), jnp.array([0.0]))
        b = gen(jnp.array([1.5]), jnp.array([0.25]))
    assert float(jnp.max(jnp.abs(a - b))) > 1e-3


def test_opacity_prior_is_the_per_sample_beta_prior():
    """`opacity_prior` against a loop over samples: 0 at σ ∈ {0, 1}, log(0.36 / 0.11) at σ = ½, and the
    mean of log(0.1 + σ) + log(1.1 − σ) − log(0.11) elsewhere."""
    rng = np.random.default_rng(3)
    logits = rng.normal(0, 3, (2, 5, 3, 4)).astype(np.float32)
    want = 0.0
    for v in logits.ravel().astype(np.float64):
        s = 1.0 / (1.0 + np.exp(-v))
        want += np.log(0.1 + s) + np.log(1.1 - s) - np.log(0.1) - np.log(1.1)
    want /= logits.size
    np.testing.assert_allclose(float(rgbdgan.opacity_prior(jnp.asarray(logits))), want, rtol=1e-5)
    np.testing.assert_allclose(float(rgbdgan.opacity_prior(jnp.zeros(3))), np.log(0.36 / 0.11), rtol=1e-6)
    assert abs(float(rgbdgan.opacity_prior(jnp.array([-30.0, 30.0])))) < 1e-5


def test_opacity_prior_only_where_there_are_opacities():
    with pytest.raises(ValueError, match="lambda_opacity"):
        rgbdgan.variant_config("stylegan", "smoke", lambda_opacity=1.0)
    with pytest.raises(ValueError, match="lambda_opacity"):
        rgbdgan.variant_config("deepvoxels_softmax", "smoke", lambda_opacity=1.0)
    with pytest.raises(ValueError, match="return_logits"):
        rgbdgan.generate(rgbdgan.variant_config("pggan", "smoke"), {}, None, None, None, None, return_logits=True)
