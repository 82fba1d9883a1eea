"""Shared flax blocks: shapes and layer layout (as SynSin's released code builds them), noise-injected
batch norm, and VGG19 loading checked against an independent torch forward pass with the same weights."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nvs_jax.nets import blocks, vgg

KEY = jax.random.key(0, impl="rbg")  # the trainer's PRNG: small inits compile several times faster


def _init_apply(module, x, train=False, rngs=None):
    """Variables and output of ``module`` on ``x``: init and apply in one jitted function (tiny modules
    compile faster than they run op by op, and one compilation is cheaper than two)."""
    kp, kn = jax.random.split(KEY)
    rngs = rngs or {"noise": jax.random.fold_in(kn, 1)}

    def both(x):
        v = module.init({"params": kp, "noise": kn}, x, train=False)
        if train:
            return v, module.apply(v, x, train=True, rngs=rngs, mutable=["batch_stats"])[0]
        return v, module.apply(v, x, train=False, rngs=rngs)

    with jax.numpy_dtype_promotion("standard"):
        return jax.jit(both)(x)


def _paths(tree):
    return ["/".join(str(getattr(k, "key", k)) for k in path) for path, _ in jax.tree_util.tree_flatten_with_path(tree)[0]]


def test_resample_is_the_released_pooling_and_upsampling():
    x = jax.random.normal(KEY, (1, 6, 8, 2))
    down = np.asarray(blocks.resample(x, "down"))
    # PyTorch's AvgPool2d(3, stride=2, padding=1): the padded zeros count, every window divides by 9
    xp = np.pad(np.asarray(x), ((0, 0), (1, 1), (1, 1), (0, 0)))
    ref = np.stack([np.stack([xp[:, 2 * i:2 * i + 3, 2 * j:2 * j + 3].sum((1, 2)) / 9 for j in range(4)], 1)
                    for i in range(3)], 1)
    np.testing.assert_allclose(down, ref, rtol=1e-5, atol=1e-6)
    up = np.asarray(blocks.resample(x, "up"))
    assert up.shape == (1, 12, 16, 2)
    # align_corners=False: output pixel 1 sits at input coordinate 0.25
    np.testing.assert_allclose(up[:, 1, 1], (0.75 * (0.75 * x[:, 0, 0] + 0.25 * x[:, 0, 1])
                                            + 0.25 * (0.75 * x[:, 1, 0] + 0.25 * x[:, 1, 1])), rtol=1e-5)


def test_resblock_shapes_and_layout():
    """Each mode's output shape; the released block order resamples after both convs and gives the
    shortcut a 1x1 conv whenever the block resamples or changes width."""
    x = jnp.ones((2, 8, 12, 5))

    class Three(blocks.nn.Module):  # the three modes in one module: one compilation
        @blocks.nn.compact
        def __call__(self, x, *, train):
            return [blocks.ResBlock(f, mode, noise=True, name=mode)(x, train=train)
                    for mode, f in (("id", 7), ("down", 5), ("up", 7))]

    v, ys = _init_apply(Three(), x, train=True)
    for y, shape in zip(ys, [(2, 8, 12, 7), (2, 4, 6, 5), (2, 16, 24, 7)]):
        assert y.shape == shape and np.all(np.isfinite(np.asarray(y)))

    def shortcuts(params):  # 1x1 conv kernels
        return [a for a in jax.tree.leaves(params) if a.ndim == 4 and a.shape[:2] == (1, 1)]

    for mode in ("id", "down", "up"):  # "down" keeps the width (5 -> 5) and still has one
        assert len(shortcuts(v["params"][mode])) == 1, mode
    same = jax.eval_shape(lambda x: blocks.ResBlock(5, "id").init({"params": KEY}, x, train=False), x)
    assert not shortcuts(same["params"])  # neither width nor resolution changes: identity shortcut


def test_noise_batchnorm_draws_order_one_noise_in_training_and_at_test_time():
    """Released ``LinearNoiseLayer``: y = BN(x) (1 + W_g z) + W_b z with spectrally normalised
    projections that start non-zero, so the noise changes the output by order 1 from the first step;
    z is drawn at evaluation too (from the caller's key: the same key, the same output)."""
    x = jax.random.normal(KEY, (4, 6, 6, 32))
    mod = blocks.NoiseBatchNorm()
    with jax.numpy_dtype_promotion("standard"):
        v = jax.jit(lambda x: mod.init({"params": KEY, "noise": KEY}, x, train=False))(x)
        assert "BatchNorm_0" not in v["params"]  # BN has no affine of its own: the noise gives it
        ev = jax.jit(lambda v, x, k: mod.apply(v, x, train=False, rngs={"noise": k}))
        tr = jax.jit(lambda v, x, k: mod.apply(v, x, train=True, rngs={"noise": k}, mutable=["batch_stats"])[0])
        k1, k2 = jax.random.split(jax.random.fold_in(KEY, 7))
        e1, e1b, e2 = ev(v, x, k1), ev(v, x, k1), ev(v, x, k2)
        t1, t2 = tr(v, x, k1), tr(v, x, k2)
        # plain BN with the running statistics (mean 0, variance 1 at init): x / sqrt(1 + eps)
        bn = x / np.sqrt(1.0 + 1e-5)
    np.testing.assert_array_equal(np.asarray(e1), np.asarray(e1b))
    for a, b in ((e1, e2), (t1, t2)):  # noise at evaluation and in training
        assert float(jnp.abs(a - b).max()) > 0.1
    # order 1 at initialisation: the noise moves the output by tenths of its own spread
    rel = float(np.std(np.asarray(e1) - np.asarray(bn)) / np.std(np.asarray(bn)))
    assert 0.1 < rel < 2.0, rel
    plain = blocks.NoiseBatchNorm(noise=False)
    with jax.numpy_dtype_promotion("standard"):
        vp = plain.init({"params": KEY}, x, train=False)
        np.testing.assert_allclose(np.asarray(plain.apply(vp, x, train=False)), np.asarray(bn), rtol=1e-5, atol=1e-6)


def test_unets_and_discriminator_shapes():
    """Shapes of the 2D / 3D U-Nets and the two-scale discriminator, and their released layout: no
    batch norm on the U-Net's innermost level; D's first and last convs plain, the others spectrally
    normalised and instance-normed."""
    v, y = _init_apply(blocks.UNet((4, 8, 8), 2, spectral=True), jnp.ones((1, 16, 24, 3)))
    assert y.shape == (1, 16, 24, 2)
    # encoder BN on levels 1 .. n-2 only, decoder BN after every conv but the last: 1 + 2
    assert sum(1 for k in v["params"] if k.startswith("BatchNorm")) == 3
    assert len(v["batch_stats"]) >= 6  # spectral norm state of all six convs (plus BN statistics)
    _, y = _init_apply(blocks.UNet((4, 8), 1, dim=3), jnp.ones((1, 8, 8, 8, 3)))
    assert y.shape == (1, 8, 8, 8, 1)
    v, outs = _init_apply(blocks.MultiscaleDiscriminator(4, 2, 2), jnp.ones((2, 32, 32, 3)))
    assert len(outs) == 2 and all(len(o) == 4 for o in outs)
    assert outs[0][-1].shape[-1] == 1 and outs[1][-1].shape[1] < outs[0][-1].shape[1]
    assert [o.shape[1] for o in outs[0]] == [16, 8, 8, 8]
    sn = sorted({p.split("/")[0] for p in _paths(v["batch_stats"]["scale0"])})
    assert sn == ["Conv_1", "Conv_2"], sn  # the first (Conv_0) and the logit conv (Conv_3) are plain


def _fake_vgg_npz(path, rng):
    arrays = {}
    for idx, c_in, c_out in vgg._conv_indices():
        arrays[f"features.{idx}.weight"] = (rng.normal(size=(c_out, c_in, 3, 3)) * np.sqrt(2 / (9 * c_in))).astype(np.float32)
        arrays[f"features.{idx}.bias"] = rng.normal(size=c_out).astype(np.float32) * 0.1
    np.savez(path, **arrays)
    return arrays


def test_vgg19_matches_torch_with_the_same_weights(tmp_path):
    import torch

    rng = np.random.default_rng(0)
    arrays = _fake_vgg_npz(tmp_path / "vgg.npz", rng)
    params = vgg.load_vgg19(tmp_path / "vgg.npz")
    img = rng.uniform(size=(1, 32, 32, 3)).astype(np.float32)
    feats = vgg.vgg19_features(params, jnp.asarray(img))
    # the same network in torch, built from torchvision's layer list by hand
    x = torch.from_numpy(((img - vgg._MEAN) / vgg._STD).transpose(0, 3, 1, 2))
    idx, taps = 0, {}
    for v in vgg._CFG:
        if v == "M":
            x = torch.nn.functional.max_pool2d(x, 2)
            idx += 1
            continue
        x = torch.nn.functional.conv2d(x, torch.from_numpy(arrays[f"features.{idx}.weight"]),
                                       torch.from_numpy(arrays[f"features.{idx}.bias"]), padding=1).relu()
        taps[idx] = x
        idx += 2
    for conv_idx, name in vgg._TAPS.items():
        ref = taps[conv_idx].numpy().transpose(0, 2, 3, 1)
        np.testing.assert_allclose(np.asarray(feats[name]), ref, rtol=2e-3, atol=2e-4 * np.abs(ref).max())
    loss = vgg.content_loss(params, jnp.asarray(img), jnp.asarray(img))
    assert float(loss) == 0.0
    assert float(vgg.content_loss(params, jnp.asarray(img), jnp.asarray(img[:, ::-1]))) > 0


def test_vgg19_bad_files_raise(tmp_path):
    with pytest.raises(ValueError, match="not found"):
        vgg.load_vgg19(tmp_path / "none.npz")
    np.savez(tmp_path / "bad.npz", **{"features.0.weight": np.zeros((64, 3, 3, 3), np.float32)})
    with pytest.raises(ValueError, match="missing features.0"):
        vgg.load_vgg19(tmp_path / "bad.npz")
