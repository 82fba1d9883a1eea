"""RGBD-GAN (nvs_jax.rgbdgan) and the pose recovery that measures it (nvs_jax.pose_tools).

Tiny sizes (16², widths 8): the smoke preset. Each test names what would break it.
"""

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nvs_jax import camera, losses, models, pose_tools, rgbdgan, train
from nvs_jax.data import Dataset
from nvs_jax.render import warp

S = 16


def _cfg(variant="pggan_no3d", **kw):
    return rgbdgan.variant_config(variant, "smoke", **kw)


@functools.lru_cache(maxsize=None)
def _params(cfg, key=0):
    """The model's initial parameters, by one jitted init with the trainer's PRNG (`train.KEY_IMPL`:
    an init with it compiles several times faster than with the default one); shared by the tests."""
    batch = {"image": np.zeros((2, S, S, 3), np.float32)}

    def init(k):
        with train.dtype_policy():
            return rgbdgan.init(cfg, batch, key=k)[0]

    return jax.jit(init)(jax.random.key(key, impl=train.KEY_IMPL))


def _g(params):
    return {n: params[n] for n in ("gen", "map") if n in params}


def _gen(cfg, g, seeds, az, el):
    z, nk = rgbdgan._latents(cfg, jnp.asarray(seeds, jnp.int32))
    return rgbdgan.generate(cfg, g, z, jnp.asarray(az, jnp.float32), jnp.asarray(el, jnp.float32), nk)


@pytest.mark.parametrize("variant", ["pggan", "stylegan"])
def test_depth_head_starts_at_one(variant):
    """Depth = 1 / (softplus(h) + 1e-4) with weight 0 and bias softplus⁻¹(1): every pixel starts at
    1 / (1 + 1e-4), whatever z and the camera (breaks if the bias or the weight init changes)."""
    cfg = _cfg(variant)
    with train.dtype_policy():
        p = _params(cfg)
        rgb, depth = jax.jit(lambda g: _gen(cfg, g, [0, 1, 2], [0.0, 1.0, -2.0], [0.0, 0.2, -0.3]))(_g(p))
    assert rgb.shape == (3, S, S, 3) and depth.shape == (3, S, S)
    np.testing.assert_allclose(np.asarray(depth), 1.0 / (1.0 + 1e-4), rtol=1e-6)
    assert float(jnp.std(rgb)) > 0  # RGB is not degenerate


def test_discriminator_sees_rgb_only_and_the_3d_loss_reaches_depth():
    """The GAN loss of G has exactly zero gradient into the depth head (D sees RGB only); the 3D loss
    and the depth floor give it a non-zero one (breaks if D is fed the depth channel)."""
    cfg = _cfg("pggan")
    p = _params(cfg)
    half = 2
    k = jnp.asarray(camera.intrinsics_from_fov(40.0, (S, S)), jnp.float32)

    @jax.jit
    def head_grads(g, key):  # the cameras and both gradients in one compilation
        cams = rgbdgan.sample_cameras(cfg, key, half)
        az = jnp.concatenate([cams.azimuth1, cams.azimuth2])
        el = jnp.concatenate([cams.elevation1, cams.elevation2])
        c1, c2 = cams.poses()

        def gan(gp):
            rgb, _ = _gen(cfg, gp, [0, 1, 0, 1], az, el)
            return losses.nonsaturating_g(rgbdgan._discriminate(cfg, p["dis"], rgb))

        def geo(gp):
            rgb, depth = _gen(cfg, gp, [0, 1, 0, 1], az, el)
            l3d = jax.vmap(functools.partial(warp.rgbd_consistency_loss, occlusion_aware=True, normalize="all",
                                             occlusion_tolerance=0.0, depth_weight=cfg.geo_weight),
                           in_axes=(0, 0, 0, 0, None, 0, 0))
            return (jnp.mean(l3d(rgb[:half], depth[:half], rgb[half:], depth[half:], k, c1, c2))
                    + warp.depth_floor_penalty(depth + 0.5, 1.6, reduce="mean"))

        return jax.grad(gan)(g)["gen"]["head"], jax.grad(geo)(g)["gen"]["head"]

    with train.dtype_policy():
        head_gan, head_geo = head_grads(_g(p), jax.random.key(1))
    assert float(jnp.abs(head_gan["to_rgb"]["kernel"]).max()) > 0
    for name in ("depth_kernel", "depth_bias"):
        assert np.all(np.asarray(head_gan[name]) == 0.0), name
        assert float(jnp.abs(head_geo[name]).max()) > 0, name


def _np_bilinear(img, u, v):
    h, w = img.shape[:2]
    u0, v0 = math.floor(u), math.floor(v)
    out = np.zeros(img.shape[2:])
    for du in (0, 1):
        for dv in (0, 1):
            uu, vv = u0 + du, v0 + dv
            wt = (1 - abs(u - uu)) * (1 - abs(v - vv))
            if 0 <= uu < w and 0 <= vv < h:
                out = out + wt * img[vv, uu]
    return out


def _np_official_3d_loss(rgb1, d1, rgb2, d2, k, c1, c2, occlusion, lam_geo, near=1e-2):
    """The official LossFuncRotate with a correct bilinear sampler, looped over pixels: mean over all
    pixels (invalid = 0) of |colour| and λ_geo |depth| differences, both directions, mean over the batch."""
    total = 0.0
    b, h, w, c = rgb1.shape
    kinv = np.linalg.inv(k)
    for i in range(b):
        for ra, da, rb, db, ca, cb in ((rgb1[i], d1[i], rgb2[i], d2[i], c1[i], c2[i]),
                                       (rgb2[i], d2[i], rgb1[i], d1[i], c2[i], c1[i])):
            t = np.linalg.inv(cb) @ ca
            s_rgb = s_d = 0.0
            for y in range(h):
                for x in range(w):
                    p = da[y, x] * (kinv @ np.array([x, y, 1.0]))
                    q = t[:3, :3] @ p + t[:3, 3]
                    if q[2] <= near:
                        continue
                    u, v = k[0, 0] * q[0] / q[2] + k[0, 2], k[1, 1] * q[1] / q[2] + k[1, 2]
                    if not (0 <= u <= w - 1 and 0 <= v <= h - 1):
                        continue
                    both = _np_bilinear(np.concatenate([rb, db[..., None]], -1), u, v)
                    if occlusion and not q[2] <= both[-1]:
                        continue
                    s_rgb += np.abs(ra[y, x] - both[:c]).sum()
                    s_d += abs(q[2] - both[-1])
            total += s_rgb / (h * w * c) + lam_geo * s_d / (h * w)
    return total / b


@jax.jit
def _consistency_losses(rgb1, d1, rgb2, d2, k, c1, c2):
    """L_3D as RGBD-GAN trains with it (the shared op over all pixels, official strict occlusion test,
    mean over the pairs) without and with occlusion masking (λ_geo = 2), one compilation for both."""
    def l3d(occ):
        one = functools.partial(warp.rgbd_consistency_loss, occlusion_aware=occ, depth_weight=2.0,
                                occlusion_tolerance=0.0, normalize="all")
        return jnp.mean(jax.vmap(one, in_axes=(0, 0, 0, 0, None, 0, 0))(rgb1, d1, rgb2, d2, k, c1, c2))

    return l3d(False), l3d(True)


@pytest.mark.parametrize("occlusion", [False, True])
def test_3d_loss_matches_the_official_formula(occlusion):
    """The shared `warp.rgbd_consistency_loss` with ``normalize="all"`` equals a pixel-loop NumPy version
    of the official L_3D (breaks if the mean runs over valid pixels only, a direction is dropped or λ_geo
    is applied to the colour term)."""
    rng = np.random.default_rng(0)
    b, h, w = 2, 6, 7
    rgb1, rgb2 = rng.uniform(-1, 1, (2, b, h, w, 3)).astype(np.float32)
    d1, d2 = rng.uniform(0.7, 1.3, (2, b, h, w)).astype(np.float32)
    k = camera.intrinsics_from_fov(40.0, (h, w)).astype(np.float32)
    c1 = np.stack([camera.spherical_pose(a, e, 1.0) for a, e in ((0.3, 0.1), (-2.0, -0.2))]).astype(np.float32)
    c2 = np.stack([camera.spherical_pose(a, e, 1.0) for a, e in ((0.55, 0.0), (-1.7, -0.1))]).astype(np.float32)
    with train.dtype_policy():
        got = float(_consistency_losses(rgb1, d1, rgb2, d2, k, c1, c2)[occlusion])
    want = _np_official_3d_loss(rgb1.astype(np.float64), d1.astype(np.float64), rgb2.astype(np.float64),
                                d2.astype(np.float64), k.astype(np.float64), c1.astype(np.float64),
                                c2.astype(np.float64), occlusion, 2.0)
    assert want > 0.05
    np.testing.assert_allclose(got, want, rtol=2e-4)


def test_depth_floor_is_the_official_mean():
    d = jnp.array([[[0.5, 0.6], [0.7, 0.1]]], jnp.float32)
    np.testing.assert_allclose(float(warp.depth_floor_penalty(d, 0.6, reduce="mean")), (0.1 ** 2 + 0.5 ** 2) / 4,
                               rtol=1e-6)


def test_r1_penalty_closed_form():
    """R1 = weight × batch mean of ‖∇ₓD‖², no ½: for a linear D it is ‖w‖²; for D = (w·x)² it is
    mean_b 4 (w·x_b)² ‖w‖² (breaks with a ½, with the gradient of the batch sum squared, or summed over B)."""
    rng = np.random.default_rng(0)
    w = jnp.asarray(rng.normal(size=(1, 4, 4, 3)), jnp.float32)
    x = jnp.asarray(rng.normal(size=(5, 4, 4, 3)), jnp.float32)
    w2 = float(np.sum(np.asarray(w, np.float64) ** 2))
    linear = lambda v: jnp.sum(v * w, axis=(1, 2, 3))  # noqa: E731
    square = lambda v: jnp.square(jnp.sum(v * w, axis=(1, 2, 3)))  # noqa: E731
    lin, lin3, quad = jax.jit(lambda x: (losses.r1_penalty(linear, x), losses.r1_penalty(linear, x, weight=3.0),
                                         losses.r1_penalty(square, x)))(x)  # one compilation
    np.testing.assert_allclose(float(lin), w2, rtol=1e-5)
    np.testing.assert_allclose(float(lin3), 3.0 * w2, rtol=1e-5)
    dots = np.sum(np.asarray(x, np.float64) * np.asarray(w, np.float64), axis=(1, 2, 3))
    np.testing.assert_allclose(float(quad), np.mean(4 * dots ** 2 * w2), rtol=1e-4)


def test_camera_sampler_as_the_model_uses_it():
    """G's cameras: azimuth over the full circle, elevation within ±17.5°, the pair within 0.5 rad azimuth
    and 0.153 rad elevation, at distance 1 looking at the origin; predict reads the same angles back from
    c2w (breaks if the ranges or the angle convention change)."""
    cfg = _cfg("pggan")

    def sample(key):  # the sampler, the poses and the angles read back, in one compilation
        cams = rgbdgan.sample_cameras(cfg, key, 4096)
        c1, _ = cams.poses()
        return cams, c1, rgbdgan.angles_from_c2w(c1)

    cams, c1, (az, el) = jax.jit(sample)(jax.random.key(0))
    az1, el1, az2, el2 = (np.asarray(a, np.float64) for a in cams)
    lim = np.deg2rad(17.5) + 1e-6
    assert np.abs(el1).max() <= lim and np.abs(el2).max() <= lim and np.abs(el1).max() > 0.98 * lim
    assert az1.min() < -3.1 and az1.max() > 3.1 and np.all(np.abs(az1) <= np.pi + 1e-6)
    daz = np.abs(np.angle(np.exp(1j * (az2 - az1))))
    assert daz.max() <= 0.5 + 1e-5 and daz.max() > 0.49
    assert np.abs(el2 - el1).max() <= 0.5 * np.deg2rad(17.5) + 1e-5
    c1 = np.asarray(c1, np.float64)
    np.testing.assert_allclose(np.linalg.norm(c1[:, :3, 3], axis=-1), 1.0, atol=1e-5)
    np.testing.assert_allclose(np.einsum("bi,bi->b", c1[:, :3, 2], c1[:, :3, 3]), -1.0, atol=1e-5)
    np.testing.assert_allclose(np.angle(np.exp(1j * (np.asarray(az) - az1))), 0.0, atol=1e-5)
    np.testing.assert_allclose(np.asarray(el), el1, atol=1e-5)


@pytest.fixture(scope="module")
def car_views():
    """One procedural car rendered at azimuth 0.7 and 0.7 + Δ (Δ = 0.2, 0.5), elevation 0.15, 32²."""
    from nvs_jax.data import scenes
    from nvs_jax.data.render import Renderer

    s = 32
    k = camera.intrinsics_from_fov(40.0, (s, s))
    spec = scenes.car_scene(np.random.default_rng(3))
    with Renderer((s, s)) as r:
        views = {d: r.render(spec, camera.spherical_pose(0.7 + d, 0.15, 1.0), k, znear=0.5, zfar=1.5)
                 for d in (0.0, 0.2, 0.5)}
    return k, camera.spherical_pose(0.7, 0.15, 1.0), views


@pytest.mark.parametrize("delta", [0.2, 0.5])
def test_pose_recovery_on_ground_truth_renders(car_views, delta):
    """The azimuth change between two ground-truth RGBD renders is recovered within 2° (breaks if the
    rotation's sign or the warp direction is wrong, or LM is not run: the grid alone is 0.05 rad coarse)."""
    k, c1, views = car_views
    (rgb1, d1), (rgb2, d2) = views[0.0], views[delta]
    fit = pose_tools.recover_azimuth(rgb1, d1, rgb2, d2, k, c1)
    assert abs(fit.delta - delta) < np.deg2rad(2.0), fit
    assert fit.cost <= float(jnp.mean(jnp.square(pose_tools.warp_residual(jnp.float32(fit.coarse), rgb1, d1, rgb2,
                                                                           d2, k, c1))))


def _tiny_category(n, split, seed=0):
    rng = np.random.default_rng(seed)
    k = camera.intrinsics_from_fov(40.0, (S, S)).astype(np.float32)
    poses, _ = camera.sample_azimuth_circle(n, radius=1.0, rng=rng)
    yy, xx = np.mgrid[:S, :S]
    blob = (((yy - S / 2) ** 2 + (xx - S / 2) ** 2) < (S / 3) ** 2)[None, ..., None]
    images = np.where(blob, rng.uniform(0.2, 0.9, (n, 1, 1, 3)), 1.0).astype(np.float32)
    return Dataset(images, None, np.repeat(k[None], n, 0), poses.astype(np.float32), np.arange(n, dtype=np.int32),
                   None, {"family": "category", "split": split})


def test_a_split_of_pairs_is_refused_by_name():
    """A category split with pairs.json (--views > 1) holds pairs as its items: the GAN's batch refuses it
    instead of reading the pair indices as frames (breaks if the check goes)."""
    import dataclasses as dc

    ds = dc.replace(_tiny_category(4, "train"), pairs=np.array([[0, 1], [1, 0]], np.int32))
    with pytest.raises(ValueError, match="--views 1"):
        rgbdgan.batch(_cfg(), ds, np.arange(2), rng=np.random.default_rng(0))


def test_smoke_fit_predict_and_evaluate(tmp_path):
    """A smoke run through train.fit: finite losses, the no-3D variant leaves the depth head at its
    initial value (D sees RGB only), the evaluator scores SWD at the val split's cameras, predict is
    deterministic per seed and independent of the batch it is in, and the batch hides training poses."""
    spec = models.get("rgbdgan_pggan_no3d")
    tc, mc = train.resolve_config(spec, "smoke", {"progress": "false", "tensorboard": "false"})
    train_ds, val_ds = _tiny_category(12, "train"), _tiny_category(8, "val", seed=1)
    b = rgbdgan.batch(mc, train_ds, np.arange(4), rng=np.random.default_rng(0))
    assert set(b) == {"image", "intrinsics", "seed"}
    assert "tgt_c2w" in rgbdgan.batch(mc, val_ds, np.arange(4), rng=np.random.default_rng(0))
    res = train.fit(spec, train_ds, tmp_path / "run", tc, mc, val_ds=val_ds)
    params = res.state.params
    assert np.all(np.asarray(params["gen"]["head"]["depth_kernel"]) == 0.0)
    np.testing.assert_array_equal(np.asarray(params["gen"]["head"]["depth_bias"]), np.float32(rgbdgan.DEPTH_BIAS))
    assert not np.allclose(np.asarray(params["gen"]["head"]["to_rgb"]["kernel"]),
                           np.asarray(params["gen_ema"]["gen"]["head"]["to_rgb"]["kernel"]))
    scored = train.score_run(tmp_path / "run", val_ds, "val")
    assert np.isfinite(scored.evaluation.summary["swd"]) and scored.evaluation.directions["swd"] == "min"
    predict = train.make_predict(spec, mc, train.make_mesh(1))
    c2w = np.stack([camera.spherical_pose(a, 0.0, 1.0) for a in (0.0, 1.0, 0.0, 2.0)]).astype(np.float32)
    p1 = predict(scored.state, {"tgt_c2w": c2w, "seed": np.array([3, 3, 5, 7], np.int32)})
    # rows 2 and 0 again, in other places and among other rows (the same shape: no new compilation)
    c2w_other = np.stack([camera.spherical_pose(a, 0.3, 1.0) for a in (2.5, -1.0)]).astype(np.float32)
    p2 = predict(scored.state, {"tgt_c2w": np.concatenate([c2w[[2, 0]], c2w_other]),
                                "seed": np.array([5, 3, 11, 13], np.int32)})
    img1, img2 = np.asarray(p1["image"]), np.asarray(p2["image"])
    np.testing.assert_allclose(img1[2], img2[0], atol=1e-6)
    np.testing.assert_allclose(img1[0], img2[1], atol=1e-6)
    assert not np.allclose(img1[0], img1[2]) and not np.allclose(img1[0], img1[1])
    assert 0.0 <= img1.min() and img1.max() <= 1.0 and p1["depth"].shape == (4, S, S)


def test_the_deepvoxels_generator_trains_through_fit(tmp_path):
    """The DeepVoxels-based generator through `train.fit` (where ``init`` is traced, so its intrinsics
    check runs on the host data in `configure`): two finite steps with the 3D loss, and data whose
    intrinsics differ from the generator's static ones refused before the work dir is written."""
    spec = models.get("rgbdgan_deepvoxels")
    tc, mc = train.resolve_config(spec, "smoke", {"progress": "false", "tensorboard": "false", "steps": "2"})
    ds = _tiny_category(8, "train")
    ds = dataclasses.replace(ds, intrinsics=np.repeat(mc.intrinsics()[None], len(ds), 0))
    res = train.fit(spec, ds, tmp_path / "run", tc, mc)
    assert res.state.step == 2
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(res.state.params))
    wide = dataclasses.replace(ds, intrinsics=ds.intrinsics * np.array([[2.0, 1, 1], [1, 2.0, 1], [1, 1, 1]],
                                                                        np.float32))
    with pytest.raises(ValueError, match="fov_deg"):
        train.fit(spec, wide, tmp_path / "wide", tc, mc)
    assert not (tmp_path / "wide").exists()


@pytest.mark.parametrize("variant", ["pggan_uncond", "stylegan_uncond"])
def test_the_unconditional_baseline_ignores_the_camera(variant):
    """The paper's baseline rows are unconditional GANs: the same z at two cameras gives the same image,
    where the conditional generator of the same weights gives two (breaks if the camera code leaks in).
    Each camera is its own call of one compiled function, so the two images come from the same program
    on the same inputs unless the camera enters: bit-identical. (Two rows of one batch need not be: XLA's
    CPU kernels may round batch rows differently.)"""
    cfg = _cfg(variant)
    assert not cfg.conditional and not cfg.use_3d
    cond = dataclasses.replace(cfg, conditional=True)
    with train.dtype_policy():
        g = _g(_params(cfg))
        gen, gen_c = (jax.jit(lambda g, az, el, c=c: _gen(c, g, [4], az, el)[0]) for c in (cfg, cond))
        a, b = (jnp.array([0.0]), jnp.array([0.0])), (jnp.array([2.0]), jnp.array([0.3]))
        rgb_a, rgb_b = gen(g, *a), gen(g, *b)
        rgb_ca, rgb_cb = gen_c(g, *a), gen_c(g, *b)
    np.testing.assert_array_equal(np.asarray(rgb_a), np.asarray(rgb_b))
    assert float(jnp.max(jnp.abs(rgb_ca - rgb_cb))) > 1e-3
    with pytest.raises(ValueError, match="use_3d=False"):
        rgbdgan.variant_config("pggan", "smoke", conditional=False)


@pytest.mark.parametrize("variant,occlusion,floor", [("stylegan", True, 10.0), ("stylegan_no_occlusion", False, 10.0),
                                                     ("stylegan_no_floor", True, 0.0)])
def test_the_3d_ablations_switch_their_term(monkeypatch, variant, occlusion, floor):
    """After the warm-up, L_3D masks occlusions except in the no-occlusion ablation, and the depth floor's
    weight is 10 except in the no-floor ablation (read from the traced step: breaks if a variant's knob
    does not reach the loss)."""
    cfg = _cfg(variant)
    assert cfg.lambda_depth == floor
    seen = {}
    real = warp.rgbd_consistency_loss

    def spy(*args, **kw):
        seen["occlusion_aware"] = kw["occlusion_aware"]
        seen["normalize"] = kw["normalize"]
        return real(*args, **kw)

    monkeypatch.setattr(warp, "rgbd_consistency_loss", spy)
    spec = models.get(f"rgbdgan_{variant}")
    tc, mc = train.resolve_config(spec, "smoke", {})
    batch = {"image": np.zeros((4, S, S, 3), np.float32), "intrinsics": np.tile(np.eye(3, dtype=np.float32), (4, 1, 1)),
             "seed": np.arange(4, dtype=np.int32)}
    state = jax.eval_shape(lambda: train.init_state(spec, mc, batch, jax.random.key(0, impl=train.KEY_IMPL)))
    step = functools.partial(rgbdgan.train_step, mc, fraction=jnp.float32(1.0), optimizers=train.model_optimizers(spec, mc))
    jax.eval_shape(lambda s, b: step(s, b, key=jax.random.key(1, impl=train.KEY_IMPL)), state, batch)
    assert seen["normalize"] == "all"  # RGBD-GAN trains through the shared op, normalised as the official code
    if occlusion:
        assert not isinstance(seen["occlusion_aware"], bool)  # the traced warm-up switch
    else:
        assert seen["occlusion_aware"] is False


@pytest.mark.parametrize("variant", ["deepvoxels", "deepvoxels_no3d", "deepvoxels_softmax", "hologan"])
def test_the_deepvoxels_generator_variants_are_wired(variant):
    """The DeepVoxels-based generator through the trainer's interface (traced, not run): the official
    loss weights (λ_3D 0.3, λ_geo 3), its occlusion setting, the mapping network in its own optimizer
    group, the 3D loss only where the variant has it, depth and RGB of the image's size; intrinsics other
    than its static ones are refused at init."""
    spec = models.get(f"rgbdgan_{variant}")
    tc, mc = train.resolve_config(spec, "smoke", {})
    assert mc.generator == "deepvoxels" and mc.geo_weight == 3.0
    assert mc.occlusion == {"deepvoxels": "opacity", "deepvoxels_no3d": "opacity", "deepvoxels_softmax": "softmax",
                            "hologan": "hologan"}[variant]
    assert mc.use_3d == (variant in ("deepvoxels", "deepvoxels_softmax"))
    if mc.use_3d:
        assert mc.lambda_3d == 0.3
    k = mc.intrinsics()
    batch = {"image": np.zeros((4, S, S, 3), np.float32), "intrinsics": np.tile(k, (4, 1, 1)),
             "seed": np.arange(4, dtype=np.int32)}
    state = jax.eval_shape(lambda: train.init_state(spec, mc, batch, jax.random.key(0, impl=train.KEY_IMPL)))
    assert set(state.params) == {"gen", "map", "dis", "gen_ema"}
    assert set(train.model_optimizers(spec, mc)) == {"gen", "map", "dis"}
    new, m = jax.eval_shape(lambda s, b: train.step_function(spec, mc)(s, b, jax.random.key(1, impl=train.KEY_IMPL)),
                            state, batch)
    assert ("loss/g_3d" in m) == mc.use_3d
    with train.dtype_policy():
        pred = jax.eval_shape(lambda st: spec.predict(mc, st, {"tgt_c2w": jnp.tile(jnp.eye(4), (2, 1, 1)),
                                                               "seed": jnp.arange(2, dtype=jnp.int32)}), new)
    assert pred["image"].shape == (2, S, S, 3) and pred["depth"].shape == (2, S, S)
    bad = {**batch, "intrinsics": np.tile(k * np.array([[2.0, 1, 1], [1, 2.0, 1], [1, 1, 1]], np.float32), (4, 1, 1))}
    with pytest.raises(ValueError, match="fov_deg"):
        jax.eval_shape(lambda: train.init_state(spec, mc, bad, jax.random.key(0, impl=train.KEY_IMPL)))


@pytest.mark.parametrize("variant,groups", [("pggan", {"gen": 1e-3, "dis": 3e-3}),
                                            ("stylegan", {"gen": 1e-3, "dis": 3e-3, "map": 1e-5})])
def test_optimizer_groups_have_the_official_learning_rates(variant, groups):
    """G 1e-3, D 3e-3, the mapping network 1e-5 (Adam β1 = 0: the first update of a constant gradient is
    -lr in every coordinate); every group clips its gradient norm at 5 first, so a huge gradient gives
    the same first step (breaks if a group gets another group's rate or the clip is dropped: Adam alone
    is scale-free at step 1, so the clip is checked on the second step of a changed gradient)."""
    opts = rgbdgan.optimizers(_cfg(variant))
    assert set(opts) == set(groups)
    for name, lr in groups.items():
        p = {"w": jnp.ones(4, jnp.float32)}
        with train.dtype_policy():  # optax mixes Python scalars and int32 counters, as in the trainer
            st = opts[name].init(p)
            upd, st = opts[name].update({"w": jnp.ones(4, jnp.float32)}, st, p)
            # second step: a gradient 1000x larger; with the clip at 5 its clipped size is what Adam sees
            big, _ = opts[name].update({"w": jnp.full(4, 1000.0, jnp.float32)}, st, p)
        np.testing.assert_allclose(np.asarray(upd["w"]), -lr, rtol=1e-3)
        clipped = 5.0 / 2.0  # 4 coordinates of 1000 -> norm 2000 -> scaled to norm 5 -> 2.5 each
        m = clipped  # β1 = 0: the first moment is the last gradient
        v = 0.999 * (0.001 * 1.0) + 0.001 * clipped ** 2  # after the first step's g = 1
        want = -lr * (m / (1 - 0.0 ** 2)) / (np.sqrt(v / (1 - 0.999 ** 2)) + 1e-8)
        np.testing.assert_allclose(np.asarray(big["w"]), want, rtol=1e-3)
