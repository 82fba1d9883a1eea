"""RGBD-GAN inversion (nvs_jax.rgbdgan_inversion): fit G's latent to posed source views, render targets.

Smoke sizes (16², z 8, widths 8). The generators are randomly initialised, not trained, with two
changes to their output head so that the test can fail: the depth head's kernel starts at 0 (every
depth is 1 whatever the latent and the camera, so a depth check at the target camera would pass for
any latent), so it is drawn here; and the StyleGAN-like generator's RGB at init spans ~[-4, 4], so its
to-RGB layer is scaled by 0.2 to bring the source mostly inside [0, 1] (a clipped pixel carries no
information about the latent). With those, G's RGB and depth depend on both the latent and the camera
(the PGGAN-like generator through [z, 10 θ], the StyleGAN-like one through its camera MLP).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nvs_jax import camera, metrics, rgbdgan, train
from nvs_jax import rgbdgan_inversion as inv

S = 16


def _generator(variant, *, depth_scale, rgb_scale):
    cfg = rgbdgan.variant_config(variant, "smoke")

    def init(k):
        with train.dtype_policy():
            return rgbdgan.init(cfg, {"image": np.zeros((2, S, S, 3), np.float32)}, key=k)[0]

    params = jax.jit(init)(jax.random.key(0, impl=train.KEY_IMPL))
    head = params["gen_ema"]["gen"]["head"]
    head = {**head, "depth_kernel": depth_scale * jax.random.normal(jax.random.key(5), head["depth_kernel"].shape),
            "to_rgb": jax.tree.map(lambda x: rgb_scale * x, head["to_rgb"])}
    params = {**params, "gen_ema": {**params["gen_ema"], "gen": {**params["gen_ema"]["gen"], "head": head}}}
    return cfg, params


@pytest.fixture(scope="module")
def pggan():
    return _generator("pggan", depth_scale=1.0, rgb_scale=1.0)


@pytest.fixture(scope="module")
def stylegan():
    return _generator("stylegan", depth_scale=0.3, rgb_scale=0.2)


def _cams(azimuths, elevations):
    return np.stack([camera.spherical_pose(a, e, 1.0) for a, e in zip(azimuths, elevations)]).astype(np.float32)


def _model_render(cfg, g, z, c2w, noise_key):
    """G(z, camera) by the model's own `rgbdgan.generate`, clipped as `rgbdgan.predict` clips it."""
    az, el = rgbdgan.angles_from_c2w(jnp.asarray(c2w))
    v = c2w.shape[0]
    with train.dtype_policy():
        rgb, depth = jax.jit(lambda g, z: rgbdgan.generate(cfg, g, jnp.broadcast_to(z, (v, cfg.z_dim)), az, el,
                                                           jnp.broadcast_to(noise_key, (v,))))(g, z)
    return np.clip(0.5 * (np.asarray(rgb) + 1.0), 0.0, 1.0), np.asarray(depth)


# (generator, space, method, steps, source azimuths); the starts are mapped for Levenberg-Marquardt and
# vmapped for Adam (InversionConfig.starts_in="auto"), so both paths run. Measured at these settings
# (4 starts): PGGAN z by Levenberg-Marquardt, starts 25-28 dB, refits 143-145 dB (float precision) in
# 20 steps, the targets 142-145 dB, depth error < 1e-6; StyleGAN w by Adam, 300 steps, starts 9-16 dB,
# best refit ~127 dB, its targets ~127 dB, depth error ~1e-5.
CASES = [("pggan", "z", "lm", 20, (0.7,)), ("stylegan", "w", "adam", 300, (0.7, 1.1))]


@pytest.mark.parametrize("variant,space,method,steps,azimuths", CASES, ids=[c[0] + "-" + c[2] for c in CASES])
def test_inversion_recovers_a_latent_the_generator_rendered(request, variant, space, method, steps, azimuths):
    """Sources rendered by the model at z_true; the fit from random starts (none of them the answer:
    each start's PSNR < 30 dB) reaches >= 60 dB on every source, and the fitted latent renders two other
    cameras (0.6 and 2.0 rad away, another elevation) as G(z_true) does: PSNR >= 50 dB, depth within
    1e-3 of the truth (depth spans ~0.6-3). Breaks if the fit takes no step, fits at the wrong camera,
    or the w path loses the camera; the second call must reuse the compiled fit."""
    cfg, params = request.getfixturevalue(variant)
    g = inv.generator_params(params)
    noise_key = jax.random.key(11, impl=train.KEY_IMPL)
    z_true = jax.random.normal(jax.random.key(3), (cfg.z_dim,))
    v = len(azimuths)
    src_c2w = _cams(azimuths, [0.15] * v)
    tgt_c2w = _cams([azimuths[0] + 0.6, azimuths[0] - 2.0], [-0.2, 0.25])
    truth, truth_depth = _model_render(cfg, g, z_true, np.concatenate([src_c2w, tgt_c2w]), noise_key)
    src, tgt, tgt_depth = truth[:v], truth[v:], truth_depth[v:]
    assert tgt_depth.max() - tgt_depth.min() > 0.3  # the depth check below is not trivial

    opts = inv.InversionConfig(space=space, method=method, starts=4, steps=steps)
    fit = inv.invert(cfg, g, src, src_c2w, key=jax.random.key(1), options=opts, noise_key=noise_key)
    assert fit.latent.shape == fit.start_latent.shape == (4, inv.latent_dim(cfg, space))
    assert fit.psnr.shape == fit.start_psnr.shape == (4, v) and fit.num_steps.shape == (4,)
    assert fit.start_psnr.max() < 30.0, fit.start_psnr
    assert fit.psnr[fit.best].min() >= 60.0, (fit.start_psnr, fit.psnr)
    assert fit.seconds > 0 and fit.compile_seconds > 0

    image, depth = inv.render_targets(cfg, g, fit.best_latent, tgt_c2w, noise_key=fit.noise_key, space=space)
    assert image.shape == (2, S, S, 3) and depth.shape == (2, S, S)
    with train.dtype_policy():
        target_psnr = np.asarray(metrics.psnr(jnp.asarray(image), jnp.asarray(tgt)))
    assert target_psnr.min() >= 50.0, target_psnr
    np.testing.assert_allclose(depth, tgt_depth, atol=1e-3)

    again = inv.invert(cfg, g, src, src_c2w, key=jax.random.key(2), options=opts, noise_key=noise_key)
    assert again.compile_seconds < 0.1 * fit.compile_seconds
    assert not np.allclose(again.start_latent, fit.start_latent)  # the key draws the starts


def _bad(pggan, **kw):
    cfg, params = pggan
    args = dict(g_params=inv.generator_params(params), images=np.full((S, S, 3), 0.5, np.float32),
                c2w=_cams([0.7], [0.1])[0], key=jax.random.key(0))
    args.update(kw)
    return inv.invert(cfg, args.pop("g_params"), args.pop("images"), args.pop("c2w"), **args)


@pytest.mark.parametrize("kw,message", [
    (dict(images=np.zeros((S, 8, 3), np.float32)), r"images must be \[H, W, 3\] or \[V, H, W, 3\] with H = W = "
                                                   r"image_size 16, got shape \(16, 8, 3\)"),
    (dict(images=np.full((S, S, 3), 1.5, np.float32)), r"images must be finite and in \[0, 1\]"),
    (dict(images=np.zeros((S, S, 3), np.uint8)), r"images must be float"),
    (dict(images=np.zeros((2, S, S, 3), np.float32)), r"c2w must hold one camera per source image \(2\), got 1"),
    (dict(c2w=np.eye(3, dtype=np.float32)), r"c2w must be \[4, 4\] or \[V, 4, 4\]"),
    (dict(c2w=np.eye(4, dtype=np.float32)), r"c2w has a camera centre at the origin"),
    (dict(c2w=np.full((4, 4), np.nan, np.float32)), r"c2w must be finite"),
    (dict(key=np.zeros(2, np.uint32)), r"key must be one typed PRNG key"),
    (dict(noise_key=jax.random.split(jax.random.key(0), 2)), r"noise_key must be one typed PRNG key"),
    (dict(options=inv.InversionConfig(space="w")), r"space='w' fits the StyleGAN-like generator's mapped latent"),
    (dict(options=dict(method="lm")), r"options must be an InversionConfig"),
    (dict(g_params={"map": {}}), r"g_params must hold \('gen',\)"),
])
def test_invert_refuses_bad_arguments_naming_them(pggan, kw, message):
    with pytest.raises(ValueError, match=message) as err:
        _bad(pggan, **kw)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("kw,message", [
    (dict(method="newton"), r"method must be one of \('adam', 'lm'\), got 'newton'"),
    (dict(space="x"), r"space must be one of \('z', 'w'\)"),
    (dict(starts=0), r"starts must be an integer >= 1, got 0"),
    (dict(steps=2.5), r"steps must be an integer >= 1"),
    (dict(learning_rate=-1.0), r"learning_rate must be a finite number > 0"),
    (dict(starts_in="pmap"), r"starts_in must be 'auto', 'vmap' or 'map', got 'pmap'"),
])
def test_inversion_config_is_validated(kw, message):
    with pytest.raises(ValueError, match=message):
        inv.InversionConfig(**kw)


def test_the_deepvoxels_generator_is_refused():
    cfg = rgbdgan.variant_config("deepvoxels", "smoke")
    with pytest.raises(ValueError, match=r"generator='deepvoxels' is not supported"):
        inv.invert(cfg, {}, np.zeros((S, S, 3), np.float32), _cams([0.7], [0.1]), key=jax.random.key(0))


def test_render_targets_and_generator_params_refuse_bad_arguments(pggan):
    cfg, params = pggan
    g = inv.generator_params(params)
    c2w = _cams([0.7], [0.1])
    with pytest.raises(ValueError, match=r"latent must be \[8\] \(space='z'\), got shape \(4,\)"):
        inv.render_targets(cfg, g, np.zeros(4, np.float32), c2w, noise_key=jax.random.key(0))
    with pytest.raises(ValueError, match=r"c2w must be \[4, 4\] or \[V, 4, 4\]"):
        inv.render_targets(cfg, g, np.zeros(8, np.float32), c2w[:, :3], noise_key=jax.random.key(0))
    with pytest.raises(ValueError, match=r"params has no 'gen_ema'"):
        inv.generator_params({"gen": g["gen"]})
    assert inv.generator_params(params, ema=False).keys() == {"gen"}
