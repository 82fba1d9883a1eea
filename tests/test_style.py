"""RGBD-GAN's style blocks: equalised layers against plain layers with the scaled weight, the 3D conv
against lax, closed forms of pixel norm and AdaIN, the mapping network against a NumPy loop, noise
injection, and the discriminator's independence of the rest of the batch."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nvs_jax.nets import style


def _key(i):
    # The trainer's PRNG (train.KEY_IMPL): initialisers drawn with it compile several times faster than
    # with the default one, and no test here depends on the particular draws.
    return jax.random.key(i, impl="rbg")


def _normal(i, shape):
    # NumPy draws: a jax.random draw of a new shape costs an XLA compile, seconds on a busy CPU
    return jnp.asarray(np.random.default_rng(i).standard_normal(shape), jnp.float32)


# --------------------------------------------------------------------------------------------------
# Equalised learning rate


@pytest.mark.parametrize("gain, lr_multiplier", [(math.sqrt(2), 1.0), (1.0, 0.01)])
def test_equalized_dense_is_a_plain_dense_with_the_scaled_weight(gain, lr_multiplier):
    x = _normal(0, (5, 7, 48))
    layer = style.EqualizedDense(300, gain=gain, lr_multiplier=lr_multiplier, bias_init=0.3)
    v = layer.init(_key(1), x)
    w = np.asarray(v["params"]["kernel"], np.float64)
    b = np.asarray(v["params"]["bias"], np.float64)
    assert w.shape == (48, 300)
    np.testing.assert_allclose(w.std(), 1.0 / lr_multiplier, rtol=0.03)  # stored N(0, 1/m²)
    # perturb the bias so the check does not rest on its initial value
    b = b + np.linspace(-1, 1, 300)
    v = {"params": {"kernel": v["params"]["kernel"], "bias": jnp.asarray(b, jnp.float32)}}
    c = gain / math.sqrt(48) * lr_multiplier  # the He constant, written out
    ref = np.asarray(x, np.float64) @ (c * w) + lr_multiplier * b
    np.testing.assert_allclose(np.asarray(layer.apply(v, x)), ref, rtol=1e-5, atol=1e-5)
    # the effective initial bias is bias_init whatever the multiplier
    v0 = layer.init(_key(1), x)
    np.testing.assert_allclose(np.asarray(v0["params"]["bias"]) * lr_multiplier, 0.3, rtol=1e-6)


@pytest.mark.parametrize("kernel_size, strides, padding", [((3, 3), 1, "SAME"), ((4, 4), 1, "VALID"),
                                                           ((1, 1), 2, "SAME"), ((3, 1, 2), 1, "SAME"),
                                                           ((3, 3, 3), 2, "VALID")])
def test_equalized_conv_is_a_plain_conv_with_the_scaled_weight(kernel_size, strides, padding):
    n = len(kernel_size)
    x = _normal(0, (2,) + (8,) * n + (5,))
    layer = style.EqualizedConv(6, kernel_size, strides=strides, padding=padding)
    v = layer.init(_key(1), x)
    w = v["params"]["kernel"]
    assert w.shape == tuple(kernel_size) + (5, 6)
    fan_in = int(np.prod(kernel_size)) * 5  # kd kh kw Cin in 3D, not the official ksize² Cin
    c = math.sqrt(2.0) / math.sqrt(fan_in)
    spec = {2: ("NHWC", "HWIO", "NHWC"), 3: ("NDHWC", "DHWIO", "NDHWC")}[n]
    ref = jax.lax.conv_general_dilated(x, c * w, (strides,) * n, padding, dimension_numbers=spec,
                                       precision=jax.lax.Precision.HIGHEST)
    out = layer.apply(v, x)
    assert out.shape == ref.shape
    np.testing.assert_allclose(np.asarray(out), np.asarray(ref), rtol=1e-4, atol=1e-4)
    # and the 3D subclass is the same layer with a 3x3x3 default
    if kernel_size == (3, 3, 3):
        v3 = style.EqualizedConv3D(6, strides=strides, padding=padding).init(_key(1), x)
        np.testing.assert_array_equal(np.asarray(v3["params"]["kernel"]), np.asarray(w))


@pytest.mark.parametrize("kernel, strides, padding", [((2, 3, 1), (2, 1, 2), "SAME"),
                                                      ((4, 2, 3), (1, 2, 1), ((2, 1), (0, 1), (1, 1)))])
def test_3d_conv_equals_lax_with_every_implementation(kernel, strides, padding):
    x = _normal(0, (2, 7, 6, 9, 4))
    k = _normal(1, kernel + (4, 3))
    ref = jax.lax.conv_general_dilated(x, k, strides, padding, dimension_numbers=("NDHWC", "DHWIO", "NDHWC"),
                                       precision=jax.lax.Precision.HIGHEST)
    for impl in ("sliced", "xla", "auto"):
        out = jax.jit(lambda a, b: style.conv(a, b, strides=strides, padding=padding, impl=impl))(x, k)  # noqa: B023
        assert out.shape == ref.shape
        np.testing.assert_allclose(np.asarray(out), np.asarray(ref), rtol=1e-4, atol=1e-4)


# --------------------------------------------------------------------------------------------------
# Normalisations


def test_pixel_norm_and_l2_normalize_closed_forms():
    x = np.asarray(_normal(0, (3, 4, 5, 16)), np.float64) * np.linspace(0.1, 10, 16)
    out = np.asarray(style.pixel_norm(jnp.asarray(x, jnp.float32)))
    ref = x / np.sqrt((x ** 2).mean(axis=-1, keepdims=True) + 1e-8)
    np.testing.assert_allclose(out, ref, rtol=1e-5)
    np.testing.assert_allclose((out ** 2).mean(axis=-1), 1.0, rtol=1e-5)  # unit mean square per pixel
    # scale invariance per feature vector, and a zero vector stays zero
    scaled = np.asarray(style.pixel_norm(jnp.asarray(7.0 * x, jnp.float32)))
    np.testing.assert_allclose(scaled, out, rtol=1e-5)
    assert np.all(np.asarray(style.pixel_norm(jnp.zeros((2, 8)))) == 0)
    # along another axis
    out0 = np.asarray(style.pixel_norm(jnp.asarray(x, jnp.float32), axis=0))
    np.testing.assert_allclose(out0, x / np.sqrt((x ** 2).mean(axis=0, keepdims=True) + 1e-8), rtol=1e-5)
    l2 = np.asarray(style.l2_normalize(jnp.asarray(x, jnp.float32)))
    norm = np.linalg.norm(x, axis=-1, keepdims=True)
    np.testing.assert_allclose(l2, x / (norm + 1e-5), rtol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(l2, axis=-1), 1.0, rtol=1e-4)


@pytest.mark.parametrize("shape", [(3, 6, 7, 5), (2, 4, 5, 6, 5)])
def test_adain_gives_each_channel_the_style_mean_and_std(shape):
    b, c = shape[0], shape[-1]
    x = _normal(0, shape) * 3.0 + 1.5
    scale = _normal(1, (b, c)) * 2.0
    bias = _normal(2, (b, c))
    eps = 1e-5
    out = np.asarray(style.adain(x, scale, bias, eps=eps), np.float64)
    axes = tuple(range(1, len(shape) - 1))
    var = np.asarray(x, np.float64).var(axis=axes)  # [B, C]
    np.testing.assert_allclose(out.mean(axis=axes), np.asarray(bias), atol=1e-5)
    np.testing.assert_allclose(out.std(axis=axes), np.abs(np.asarray(scale)) * np.sqrt(var / (var + eps)),
                               rtol=1e-4)
    # the module: scale and bias are equalised dense layers (gain 1) of w, scale's bias starting at 1
    w = _normal(3, (b, 9))
    mod = style.AdaIN()
    v = mod.init(_key(4), x, w)
    p = jax.tree_util.tree_map(lambda a: a + 0.05, v["params"])
    got = np.asarray(mod.apply({"params": p}, x, w), np.float64)
    dense = lambda q: np.asarray(w) @ (np.asarray(q["kernel"]) / 3.0) + np.asarray(q["bias"])  # noqa: E731
    np.testing.assert_allclose(got.mean(axis=axes), dense(p["bias"]), atol=1e-4)
    np.testing.assert_allclose(got.std(axis=axes), np.abs(dense(p["scale"])) * np.sqrt(var / (var + eps)),
                               rtol=1e-3)
    np.testing.assert_allclose(np.asarray(v["params"]["scale"]["bias"]), 1.0)
    np.testing.assert_allclose(np.asarray(v["params"]["bias"]["bias"]), 0.0)


# --------------------------------------------------------------------------------------------------
# Mapping network and noise


def test_mapping_network_is_deterministic_and_matches_a_numpy_loop():
    z = _normal(0, (4, 32))
    net = style.MappingNetwork(features=24, num_layers=3)
    v = net.init(_key(1), z)
    w = net.apply(v, z)
    assert w.shape == (4, 24)
    np.testing.assert_array_equal(np.asarray(jax.jit(net.apply)(v, z)), np.asarray(w))
    np.testing.assert_array_equal(np.asarray(net.apply(net.init(_key(1), z), z)), np.asarray(w))
    assert not np.allclose(np.asarray(net.apply(v, _normal(2, (4, 32)))), np.asarray(w))
    assert not np.allclose(np.asarray(net.apply(net.init(_key(2), z), z)), np.asarray(w))
    # reference: pixel norm of z, then per layer leaky_relu_0.2(h @ (sqrt(2 / fan_in) W) + b)
    h = np.asarray(z, np.float64)
    h = h / np.sqrt((h ** 2).mean(axis=-1, keepdims=True) + 1e-8)
    for i in range(3):
        q = v["params"][f"dense{i}"]
        h = h @ (np.asarray(q["kernel"]) * math.sqrt(2.0 / h.shape[-1])) + np.asarray(q["bias"])
        h = np.where(h >= 0, h, 0.2 * h)
    np.testing.assert_allclose(np.asarray(w), h, rtol=1e-4, atol=1e-5)
    # a learning-rate multiplier leaves the initial function's distribution alone, not its parameters
    net_m = style.MappingNetwork(features=24, num_layers=3, lr_multiplier=0.01)
    v_m = net_m.init(_key(1), z)
    np.testing.assert_allclose(np.asarray(net_m.apply(v_m, z)), np.asarray(w), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.asarray(v_m["params"]["dense0"]["kernel"]),
                               100.0 * np.asarray(v["params"]["dense0"]["kernel"]), rtol=1e-5)


def test_noise_injection_shares_one_map_across_channels_and_uses_the_noise_stream():
    x = _normal(0, (2, 5, 6, 4))
    mod = style.NoiseInjection()
    v = mod.init({"params": _key(1), "noise": _key(2)}, x)
    assert v["params"]["weight"].shape == (4,)
    # weight starts at 0: the identity
    np.testing.assert_array_equal(np.asarray(mod.apply(v, x, rngs={"noise": _key(3)})), np.asarray(x))
    weight = jnp.array([0.5, -1.0, 2.0, 3.0])
    p = {"params": {"weight": weight}}
    y1 = mod.apply(p, x, rngs={"noise": _key(3)})
    y2 = mod.apply(p, x, rngs={"noise": _key(3)})
    y3 = mod.apply(p, x, rngs={"noise": _key(4)})
    np.testing.assert_array_equal(np.asarray(y1), np.asarray(y2))
    assert not np.allclose(np.asarray(y1), np.asarray(y3))
    noise = (np.asarray(y1) - np.asarray(x)) / np.asarray(weight)  # [B, H, W, C]: the same map per channel
    np.testing.assert_allclose(noise, np.broadcast_to(noise[..., :1], noise.shape), rtol=1e-5, atol=1e-5)
    assert not np.allclose(noise[0], noise[1])  # a map per example
    # explicit noise, and no noise
    n = _normal(5, (2, 5, 6, 1))
    np.testing.assert_allclose(np.asarray(mod.apply(p, x, noise=n)), np.asarray(x + n * weight[None, None, None]),
                               rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(mod.apply(p, x, add_noise=False)), np.asarray(x))
    # N(0, 1): a large 3D map has mean ~ 0 and std ~ 1
    big = mod.apply({"params": {"weight": jnp.ones(1)}}, jnp.zeros((1, 32, 32, 32, 1)), rngs={"noise": _key(6)})
    assert abs(float(jnp.mean(big))) < 0.02 and abs(float(jnp.std(big)) - 1.0) < 0.02


# --------------------------------------------------------------------------------------------------
# Discriminator


@pytest.mark.parametrize("head, size, widths, activation", [("conv", 16, (8, 8, 8), "leaky_relu"),
                                                            ("sum", 20, (8, 8), "relu"),
                                                            ("mean", 12, (8, 8, 8), "leaky_relu")])
def test_discriminator_shapes_and_no_cross_batch_normalisation(head, size, widths, activation):
    x = jnp.asarray(np.random.default_rng(0).uniform(-1.0, 1.0, (5, size, size, 3)), jnp.float32)
    d = style.ResNetDiscriminator(widths=widths, head=head, activation=activation)
    v = jax.jit(d.init)(_key(1), x)
    assert set(v) == {"params"}  # no batch statistics, no spectral-norm state
    apply = jax.jit(d.apply)
    logits = apply(v, x)
    assert logits.shape == (5, 1)
    assert np.all(np.isfinite(np.asarray(logits)))
    # each example's logit depends on that example alone: the batch equals the examples one by one
    one_by_one = np.concatenate([np.asarray(apply(v, x[i:i + 1])) for i in range(5)])
    np.testing.assert_allclose(np.asarray(logits), one_by_one, rtol=1e-5, atol=1e-5)
    # and the gradient of one example's logit is zero on every other image
    g = np.asarray(jax.jit(jax.grad(lambda a: d.apply(v, a)[2, 0]))(x))
    assert np.all(g[[0, 1, 3, 4]] == 0) and np.any(g[2] != 0)


def test_discriminator_block_layout_and_errors():
    x = _normal(0, (2, 8, 8, 3))
    blk = style.DiscriminatorBlock(8)
    v = blk.init(_key(1), x)
    assert blk.apply(v, x).shape == (2, 4, 4, 8)
    assert v["params"]["shortcut"]["kernel"].shape == (3, 3, 3, 8)  # the official 3x3 shortcut
    with pytest.raises(ValueError, match="4x4"):
        style.ResNetDiscriminator(widths=(8, 8), head="conv").init(_key(1), _normal(0, (1, 16, 16, 3)))
    with pytest.raises(ValueError, match="activation"):
        style.DiscriminatorBlock(4, activation="tanh").init(_key(1), x)
    with pytest.raises(ValueError, match="scale"):
        style.adain(x, jnp.ones((2, 4)), jnp.ones((2, 3)))
    with pytest.raises(ValueError, match="1D"):
        style.EqualizedConv(4, (3,)).init(_key(1), x)
