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
