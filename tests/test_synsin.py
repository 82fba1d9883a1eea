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
    cfg = synsin.variant_config(variant, "smoke", lr_g=3e-3)
    state = synsin.init(cfg, batch, key=jax.random.PRNGKey(0))
    predict = jax.jit(lambda s, b: synsin.predict(cfg, s, b))
    before = predict(state, batch)
    assert before["image"].shape == (2, 32, 32, 3) and before["depth"].shape == (2, 32, 32)
    assert np.all(np.isfinite(np.asarray(before["image"]))) and np.all(np.isfinite(np.asarray(before["depth"])))
    assert 0.0 <= float(before["image"].min()) and float(before["image"].max()) <= 1.0
    step = jax.jit(lambda s, b, k: synsin.train_step(cfg, s, b, key=k))
    for i in range(6):
        state, metrics = step(state, batch, jax.random.PRNGKey(10 + i))
        assert all(np.isfinite(float(v)) for v in metrics.values()), metrics
    after = predict(state, batch)
    l1 = lambda p: float(jnp.mean(jnp.abs(p["image"] - batch["tgt_image"])))  # noqa: E731
    assert l1(after) < l1(before), (variant, l1(before), l1(after))


def _l1_grads(cfg, state, batch):
    gen, _ = synsin._nets(cfg)

    def loss(params):
        with jax.numpy_dtype_promotion("standard"):
            out = gen.apply({"params": params, "batch_stats": state.batch_stats["g"]}, *synsin._gen_inputs(batch),
                            train=False)
        return jnp.mean(jnp.abs(out["image"] - batch["tgt_image"]))

    return jax.grad(loss)(state.params["g"])


@pytest.mark.parametrize("variant", ["synsin", "vox_ours"])
def test_gradients_reach_f_and_d_through_the_renderer(variant, batch):
    cfg = synsin.variant_config(variant, "smoke")
    state = synsin.init(cfg, batch, key=jax.random.PRNGKey(1))
    grads = _l1_grads(cfg, state, batch)
    norms = {k: float(jnp.sqrt(sum(jnp.sum(x ** 2) for x in jax.tree_util.tree_leaves(v)))) for k, v in grads.items()}
    assert all(np.isfinite(n) for n in norms.values()), norms
    assert norms["f"] > 0 and norms["g"] > 0
    if variant == "synsin":  # the depth regressor is trained only through the splatted point positions
        assert norms["d"] > 0
    else:  # the voxel baseline ignores d: no path from the image to it
        assert norms["d"] == 0


def test_gt_depth_variant_uses_the_given_depth(batch):
    cfg = synsin.variant_config("gt_depth", "smoke")
    state = synsin.init(cfg, batch, key=jax.random.PRNGKey(2))
    out = synsin.predict(cfg, state, batch)
    # with the true source depth, the target view's rendered depth matches the target's depth where covered
    gt = np.asarray(batch["tgt_depth"])
    d = np.asarray(out["depth"])
    covered = d > 0
    assert covered.mean() > 0.5
    rel = np.abs(d[covered] - gt[covered]) / gt[covered]
    assert np.median(rel) < 0.05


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
    train_cfg, model_cfg = train.resolve_config(spec, "smoke", {"steps": "2", "progress": "false"})
    workdir = tmp_path / "run"
    result = train.fit(spec, ds, workdir, train_cfg, model_cfg, val_ds=load_dataset(path, "val"), preset="smoke",
                       data_path=path)
    mesh = train.make_mesh(train_cfg.num_devices)
    example = get_batch(ds, np.arange(train_cfg.batch_size))
    restored = train.restore_state(spec, train_cfg, model_cfg, workdir, example, mesh, which="latest")
    b = train.put_batch(example, mesh)
    a = synsin.predict(model_cfg, result.state, b)
    r = synsin.predict(model_cfg, restored, b)
    np.testing.assert_array_equal(np.asarray(a["image"]), np.asarray(r["image"]))
    np.testing.assert_array_equal(np.asarray(a["depth"]), np.asarray(r["depth"]))
    eval_fn = train.make_eval_step(spec, model_cfg, mesh)
    per, _, _ = train.evaluate_dataset(eval_fn, restored, load_dataset(path, "test"), train_cfg.batch_size, mesh)
    assert {"psnr", "ssim"} <= set(per)
    assert np.all(np.isfinite(per["psnr"]))
