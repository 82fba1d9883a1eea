"""Shared flax blocks: shapes, the noise-free limit of noisy batch norm, and VGG19 loading checked
against an independent torch forward pass with the same weights."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nvs_jax.nets import blocks, vgg


def _init_apply(module, x, train=False, rngs=None):
    with jax.numpy_dtype_promotion("standard"):
        v = module.init({"params": jax.random.PRNGKey(0), "noise": jax.random.PRNGKey(1)}, x, train=False)
        if train:
            out, _ = module.apply(v, x, train=True, rngs=rngs, mutable=["batch_stats"])
        else:
            out = module.apply(v, x, train=False)
    return v, out


@pytest.mark.parametrize("mode, scale", [("id", 1), ("down", 0.5), ("up", 2)])
def test_resblock_shapes(mode, scale):
    x = jnp.ones((2, 8, 12, 5))
    _, y = _init_apply(blocks.ResBlock(7, mode, noise=True), x, train=True, rngs={"noise": jax.random.PRNGKey(2)})
    assert y.shape == (2, int(8 * scale), int(12 * scale), 7)
    assert np.all(np.isfinite(np.asarray(y)))


def test_noise_batchnorm_is_plain_bn_at_evaluation_and_noisy_in_training():
    x = jax.random.normal(jax.random.PRNGKey(0), (4, 6, 6, 3))
    mod = blocks.NoiseBatchNorm()
    with jax.numpy_dtype_promotion("standard"):
        v = mod.init({"params": jax.random.PRNGKey(0), "noise": jax.random.PRNGKey(1)}, x, train=False)
        # give the noise projections non-zero weights so that noise shows
        p = jax.tree_util.tree_map(lambda a: a + 0.1, v["params"])
        ev = mod.apply({**v, "params": p}, x, train=False)
        bn = blocks.nn.BatchNorm(use_running_average=True).apply({"params": p["BatchNorm_0"],
                                                                 "batch_stats": v["batch_stats"]["BatchNorm_0"]}, x)
        t1, _ = mod.apply({**v, "params": p}, x, train=True, rngs={"noise": jax.random.PRNGKey(3)}, mutable=["batch_stats"])
        t2, _ = mod.apply({**v, "params": p}, x, train=True, rngs={"noise": jax.random.PRNGKey(4)}, mutable=["batch_stats"])
    np.testing.assert_allclose(np.asarray(ev), np.asarray(bn), rtol=1e-6)
    assert float(jnp.abs(t1 - t2).max()) > 1e-3


def test_unets_and_discriminator_shapes():
    _, y = _init_apply(blocks.UNet((4, 8, 8), 2), jnp.ones((1, 16, 24, 3)))
    assert y.shape == (1, 16, 24, 2)
    _, y = _init_apply(blocks.UNet((4, 8), 1, dim=3), jnp.ones((1, 8, 8, 8, 3)))
    assert y.shape == (1, 8, 8, 8, 1)
    _, outs = _init_apply(blocks.MultiscaleDiscriminator(4, 2, 2), jnp.ones((2, 32, 32, 3)))
    assert len(outs) == 2 and all(len(o) == 4 for o in outs)
    assert outs[0][-1].shape[-1] == 1 and outs[1][-1].shape[1] < outs[0][-1].shape[1]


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
