"""SynSin and its variants at the smoke size: shapes, finiteness, learning on a fixed batch, gradients
through the renderer, evaluation end to end and checkpoints that reload to identical outputs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nvs_jax import models, synsin, train
from nvs_jax.data import generate, get_batch, load_dataset


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    path = generate("room", tmp_path_factory.mktemp("room") / "ds", size=32, scenes=3, views=2, seed=0,
                    progress=False)
    return path, load_dataset(path, "train")


@pytest.fixture(scope="module")
def batch(room):
    return {k: jnp.asarray(v) for k, v in get_batch(room[1], np.arange(2)).items()}


@pytest.mark.parametrize("variant", sorted(synsin.VARIANTS))
def test_variant_trains_on_a_fixed_batch(variant, batch):
    """A few smoke steps on one batch lower the L1 loss (each step reports L1 before its update), all
    outputs stay finite, and the loss reaches f and d through the renderer, exactly where a path exists
    (the voxel baselines and the ground-truth-depth variant do not use d)."""
    cfg = synsin.variant_config(variant, "smoke", lr_g=3e-3)
    spec = models.get("synsin" if variant == "synsin" else f"synsin_{variant}")
    opts = train.model_optimizers(spec, cfg)
    with train.dtype_policy():
        params, cols = synsin.init(cfg, batch, key=jax.random.PRNGKey(0))
        state = train.create_state(params, opts, collections=cols)

    def one(s, b, k):
        with train.dtype_policy():
            return synsin.train_step(cfg, s, b, key=k, fraction=jnp.float32(0), optimizers=opts)

    step = jax.jit(one)
    l1, first = [], None
    for i in range(6):
        state, metrics = step(state, batch, jax.random.PRNGKey(10 + i))
        assert all(np.isfinite(float(v)) for v in metrics.values()), metrics
        first = first or {k: float(v) for k, v in metrics.items()}
        l1.append(float(metrics["loss/l1"]))
    assert np.mean(l1[-2:]) < l1[0], (variant, l1)
    assert first["grad_norm/g_g"] > 0
    if cfg.use_features:
        assert first["grad_norm/g_f"] > 0
    # d is reached only through the splatted point positions (or its own depth loss)
    reaches_d = cfg.renderer == "points" and (cfg.depth_source == "predicted" or cfg.depth_supervision > 0)
    assert (first["grad_norm/g_d"] > 0) == reaches_d, (variant, first["grad_norm/g_d"])
    if variant in ("gt_depth", "vox_unet"):  # one prediction per renderer
        pred = train.make_predict(spec, cfg, train.make_mesh(1))(state, batch)
        assert pred["image"].shape == (2, 32, 32, 3) and pred["depth"].shape == (2, 32, 32)
        assert np.all(np.isfinite(np.asarray(pred["image"]))) and np.all(np.isfinite(np.asarray(pred["depth"])))
        assert 0.0 <= float(pred["image"].min()) and float(pred["image"].max()) <= 1.0
    if variant == "gt_depth":
        # with the true source depth, the rendered target depth is the target's true depth where covered
        gt, d = np.asarray(batch["tgt_depth"]), np.asarray(pred["depth"])
        covered = d > 0
        assert covered.mean() > 0.5
        assert np.median(np.abs(d[covered] - gt[covered]) / gt[covered]) < 0.02


def test_registry_and_presets():
    names = models.names()
    for v in synsin.VARIANTS:
        name = "synsin" if v == "synsin" else f"synsin_{v}"
        assert name in names
        spec = models.get(name)
        assert spec.family == "room" and spec.needs_pairs
        assert set(spec.presets) >= {"smoke", "cpu", "paper"}
    paper = synsin.variant_config("synsin", "paper")
    assert (paper.radius_256, paper.points_per_pixel, paper.gamma, paper.compositor) == (4.0, 128, 1.0, "alpha")
    assert (paper.lr_g, paper.lr_d, paper.b1, paper.b2) == (1e-4, 1e-2, 0.0, 0.9)
    assert synsin.variant_config("hard_z", "cpu").points_per_pixel == 1
    assert synsin.variant_config("small_footprint", "cpu").radius_256 == 0.5
    with pytest.raises(ValueError, match="variant"):
        synsin.variant_config("nope")
    with pytest.raises(ValueError, match="renderer"):
        synsin.SynSinConfig(renderer="mesh")
    with pytest.raises(ValueError, match="content_weights"):
        synsin.SynSinConfig(content_weights="/no/such/vgg.npz")


def test_fit_evaluate_and_reload(room, tmp_path):
    path, ds = room
    spec = models.get("synsin")
    train_cfg, model_cfg = train.resolve_config(spec, "smoke", {"steps": "2", "progress": "false", "tensorboard": "false"})
    workdir = tmp_path / "run"
    result = train.fit(spec, ds, workdir, train_cfg, model_cfg, val_ds=load_dataset(path, "val"), preset="smoke",
                       data_path=path)
    mesh = train.make_mesh(train_cfg.num_devices)
    example = get_batch(ds, np.arange(train_cfg.batch_size))
    restored = train.restore_state(spec, train_cfg, model_cfg, workdir, example, mesh, which="latest")
    b = train.put_batch(example, mesh)
    predict = train.make_predict(spec, model_cfg, mesh)
    a = predict(result.state, b)
    r = predict(restored, b)
    np.testing.assert_array_equal(np.asarray(a["image"]), np.asarray(r["image"]))
    np.testing.assert_array_equal(np.asarray(a["depth"]), np.asarray(r["depth"]))
    per = train.evaluate_dataset(spec, model_cfg, restored, load_dataset(path, "test"), train_cfg.batch_size,
                                 mesh).per_example
    assert {"psnr", "ssim"} <= set(per)
    assert np.all(np.isfinite(per["psnr"]))


def _one_step(variant, batch, key=3):
    cfg = synsin.variant_config(variant, "smoke")
    spec = models.get("synsin" if variant == "synsin" else f"synsin_{variant}")
    state = train.init_state(spec, cfg, batch, jax.random.PRNGKey(0))
    new, metrics = jax.jit(train.step_function(spec, cfg))(state, batch, jax.random.PRNGKey(key))
    return cfg, state, {k: float(v) for k, v in metrics.items()}


@pytest.mark.parametrize("variant", ["synsin", "depth_supervised"])
def test_losses_are_the_papers_terms_with_their_signs_and_weights(variant, batch):
    """Sec. 3.4: L_G = λ_l1 L1 + λ_GAN (hinge_G + λ_fm FM) (+ λ_depth L_depth), each term recomputed here
    from the networks' outputs; the discriminator's hinge loss likewise."""
    cfg, state, m = _one_step(variant, batch)
    gen, disc = synsin._nets(cfg)
    with train.dtype_policy():
        out, _ = gen.apply({"params": state.params["g"], **state.collections["g"]}, *synsin._gen_inputs(batch),
                           train=True, rngs={"noise": jax.random.PRNGKey(3)}, mutable=["batch_stats"])
        real = batch["tgt_image"] * 2.0 - 1.0
        fake = out["image"] * 2.0 - 1.0
        both, _ = disc.apply({"params": state.params["d"], **state.collections["d"]}, jnp.concatenate([real, fake]),
                             train=True, mutable=["batch_stats"])
    b = real.shape[0]
    logits = [np.asarray(scale[-1]) for scale in both]
    gan_ref = np.mean([-lg[b:].mean() for lg in logits])
    d_ref = np.mean([np.maximum(0, 1 - lg[:b]).mean() + np.maximum(0, 1 + lg[b:]).mean() for lg in logits])
    fm_ref = np.mean([np.mean([np.abs(np.asarray(a[:b]) - np.asarray(a[b:])).mean() for a in scale[:-1]])
                      for scale in both])
    l1_ref = np.abs(np.asarray(out["image"]) - np.asarray(batch["tgt_image"])).mean()
    np.testing.assert_allclose(m["loss/l1"], l1_ref, rtol=1e-4)
    np.testing.assert_allclose(m["loss/gan_g"], gan_ref, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(m["loss/d"], d_ref, rtol=1e-4)
    np.testing.assert_allclose(m["loss/feature_matching"], fm_ref, rtol=1e-4)
    assert m["loss/feature_matching"] > 1e-4
    expect = cfg.l1_weight * m["loss/l1"] + cfg.gan_weight * (m["loss/gan_g"] + cfg.fm_weight * m["loss/feature_matching"])
    if variant == "depth_supervised":
        gt = np.asarray(batch["src_depth"])
        mask = gt > 0
        dl_ref = np.abs(np.asarray(out["src_depth"]) - gt)[mask].mean()
        np.testing.assert_allclose(m["loss/depth"], dl_ref, rtol=1e-4)
        assert m["loss/depth"] > 0
        expect += cfg.depth_supervision * m["loss/depth"]
    else:
        assert "loss/depth" not in m
    np.testing.assert_allclose(m["loss"], expect, rtol=1e-5)


def test_variant_wiring(batch):
    """rgb splats the input colours (no f); hard z keeps one point per pixel; the GT-depth variant reads the
    source depth and no depth network reaches the render; small footprint shrinks the radius."""
    rgb = synsin.variant_config("rgb", "smoke")
    def shapes(name, cfg):  # the parameter tree without computing (or compiling) anything
        return jax.eval_shape(lambda b, k: train.init_state(models.get(name), cfg, b, k), batch, jax.random.PRNGKey(0))

    state = shapes("synsin_rgb", rgb)
    assert "f" not in state.params["g"] and "d" in state.params["g"]
    assert "f" in shapes("synsin", synsin.variant_config("synsin", "smoke")).params["g"]
    # the rendered target of the rgb variant is the source's colours (in [-1, 1]) where covered
    cfg = rgb
    x = batch["src_image"] * 2.0 - 1.0
    eye = jnp.broadcast_to(jnp.eye(4, dtype=jnp.float32), batch["tgt_from_src"].shape)
    with train.dtype_policy():
        feats, _, alpha = synsin.render_points(cfg, x, batch["src_depth"], eye, batch["intrinsics"])
    covered = np.asarray(alpha) > 0.99
    assert covered.mean() > 0.5 and feats.shape[-1] == 3
    np.testing.assert_allclose(np.asarray(feats)[covered], np.asarray(x)[covered], atol=0.15)
    assert synsin.variant_config("hard_z", "smoke").points_per_pixel == 1
    assert synsin.variant_config("hard_z", "cpu").radius_256 == synsin.variant_config("synsin", "cpu").radius_256
    assert synsin.variant_config("gt_depth", "smoke").depth_source == "gt"


def test_vis_and_invis_masks_on_a_constructed_example():
    """The source sees only the left half of the target (identity pose, depth only on the left): a
    prediction exact on what the source sees and wrong elsewhere has infinite Vis PSNR and finite InVis."""
    from nvs_jax import camera, evaluation

    n = 16
    k = camera.intrinsics_from_fov(60.0, (n, n)).astype(np.float32)
    depth = np.zeros((1, n, n), np.float32)
    depth[:, :, : n // 2] = 2.0
    target = np.random.default_rng(0).uniform(0.2, 0.8, (1, n, n, 3)).astype(np.float32)
    pred = target.copy()
    pred[:, :, n // 2 + 1:] = np.clip(pred[:, :, n // 2 + 1:] + 0.2, 0, 1)  # the 3x3 dilation reaches column n/2
    batch = {"tgt_image": jnp.asarray(target), "src_depth": jnp.asarray(depth), "intrinsics": jnp.asarray(k[None]),
             "tgt_from_src": jnp.asarray(np.eye(4, dtype=np.float32)[None])}
    with train.dtype_policy():
        out = evaluation.view_synthesis_evaluator(vis_masks=True).per_batch(batch, {"image": jnp.asarray(pred)})
    assert np.isinf(float(out["psnr_vis"][0]))
    assert np.isfinite(float(out["psnr_invis"][0])) and float(out["psnr_invis"][0]) < 30
    assert float(out["ssim_vis"][0]) > float(out["ssim_invis"][0])
