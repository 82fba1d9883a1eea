"""`nvs_jax.nets.conv3d`: the depth-sliced 3D convolutions against naive NumPy loops (float64) and
against ``lax.conv_general_dilated`` / ``lax.conv_transpose`` (values and gradients with respect to the
input and the kernel), under jit and vmap; the flax modules against ``nn.Conv`` / ``nn.ConvTranspose``."""

import math

import flax.linen as nn
import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax
from jax.test_util import check_grads

from nvs_jax.nets import conv3d as c3

DN3 = ("NDHWC", "DHWIO", "NDHWC")

# name -> (function, kernel size, stride)
CONFIGS = {"k3s1": (c3.conv3d, 3, 1), "k4s2": (c3.conv3d, 4, 2), "transpose_k4s2": (c3.conv3d_transpose, 4, 2)}
# (B, D, H, W, Cin, Cout): odd and even sizes, D != H != W, one and several channels, batch 1 and 2
SHAPES = [(1, 4, 4, 4, 1, 1), (2, 5, 6, 7, 3, 2), (1, 7, 3, 6, 1, 4), (2, 6, 9, 4, 2, 1)]


# --------------------------------------------------------------------------------------------------
# Naive references: loops, float64, no shared code with the implementation


def _same_pad(n, k, s):
    """TF / XLA SAME: output ceil(n / s), total pad split with the odd element at the high end."""
    out = -(-n // s)
    total = max((out - 1) * s + k - n, 0)
    return total // 2, total - total // 2


def naive_conv3d(x, k, stride):
    """SAME cross-correlation: out[o] = sum_t x_pad[o * s + t] @ k[t]."""
    x, k = np.asarray(x, np.float64), np.asarray(k, np.float64)
    b, d, h, w, _ = x.shape
    kd, kh, kw, _, cout = k.shape
    pads = [_same_pad(n, kk, stride) for n, kk in zip((d, h, w), (kd, kh, kw))]
    xp = np.pad(x, [(0, 0)] + pads + [(0, 0)])
    do, ho, wo = (-(-n // stride) for n in (d, h, w))
    out = np.zeros((b, do, ho, wo, cout))
    for bi in range(b):
        for i in range(do):
            for j in range(ho):
                for l in range(wo):
                    for td in range(kd):
                        for th in range(kh):
                            for tw in range(kw):
                                tap = xp[bi, i * stride + td, j * stride + th, l * stride + tw]
                                out[bi, i, j, l] += tap @ k[td, th, tw]
    return out


def naive_conv3d_transpose(x, k, stride):
    """SAME ``lax.conv_transpose`` (kernel not flipped) written as a scatter: the input dilated by s
    and padded by lo is correlated with k, so input voxel i reaches output i * s + lo - t through tap t."""
    x, k = np.asarray(x, np.float64), np.asarray(k, np.float64)
    b, d, h, w, _ = x.shape
    kd, kh, kw, _, cout = k.shape

    def lo(kk):
        total = kk + stride - 2
        return kk - 1 if stride > kk - 1 else math.ceil(total / 2)

    los = [lo(kk) for kk in (kd, kh, kw)]
    shape = (d * stride, h * stride, w * stride)
    out = np.zeros((b, *shape, cout))
    for bi in range(b):
        for i in range(d):
            for j in range(h):
                for l in range(w):
                    for td in range(kd):
                        for th in range(kh):
                            for tw in range(kw):
                                o = (i * stride + los[0] - td, j * stride + los[1] - th, l * stride + los[2] - tw)
                                if all(0 <= oi < n for oi, n in zip(o, shape)):
                                    out[(bi,) + o] += x[bi, i, j, l] @ k[td, th, tw]
    return out


def lax_ref(name, x, k, stride, padding="SAME"):
    if CONFIGS[name][0] is c3.conv3d_transpose:
        return lax.conv_transpose(x, k, (stride,) * 3, padding, dimension_numbers=DN3)
    return lax.conv_general_dilated(x, k, (stride,) * 3, padding, dimension_numbers=DN3)


def _data(shape, ksize, dtype=np.float32, seed=0):
    b, d, h, w, cin, cout = shape
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(b, d, h, w, cin)).astype(dtype)
    k = (rng.normal(size=(ksize,) * 3 + (cin, cout)) / np.sqrt(ksize ** 3 * cin)).astype(dtype)
    return x, k


def _close(actual, desired, tol):
    """Relative and absolute tolerance, the absolute part scaled by the reference's magnitude."""
    desired = np.asarray(desired)
    scale = max(float(np.max(np.abs(desired))), 1.0) if desired.size else 1.0
    np.testing.assert_allclose(np.asarray(actual), desired, rtol=tol, atol=tol * scale)


def _value_and_grads(f, x, k, cot):
    """f(x, k) and the gradients of <f(x, k), cot> with respect to x and k."""
    y, vjp = jax.vjp(f, x, k)
    gx, gk = vjp(cot)
    return y, gx, gk


def _ours_and_ref(ours_fn, ref_fn, x, k, seed):
    """`_value_and_grads` of both functions for one random cotangent, in one jitted call (one
    compilation instead of one per operation)."""
    shape = jax.eval_shape(ref_fn, x, k)
    cot = np.random.default_rng(seed).normal(size=shape.shape).astype(shape.dtype)
    both = jax.jit(lambda x, k, cot: (_value_and_grads(ours_fn, x, k, cot), _value_and_grads(ref_fn, x, k, cot)))
    return both(x, k, cot)


# --------------------------------------------------------------------------------------------------
# Against the naive loops


@pytest.mark.parametrize("name", list(CONFIGS))
@pytest.mark.parametrize("impl", ["sliced", "xla"])
def test_matches_naive_loops_in_float64(name, impl):
    f, ksize, stride = CONFIGS[name]
    naive = naive_conv3d_transpose if f is c3.conv3d_transpose else naive_conv3d
    for shape in [(1, 3, 4, 5, 2, 3), (2, 4, 3, 2, 1, 1)]:
        x, k = _data(shape, ksize, np.float64)
        with jax.enable_x64(True):
            y = jax.jit(lambda x, k: f(x, k, stride=stride, impl=impl))(x, k)  # noqa: B023
            assert y.dtype == jnp.float64
        np.testing.assert_allclose(np.asarray(y), naive(x, k, stride), rtol=1e-12, atol=1e-12)


def test_naive_transpose_is_the_adjoint_of_naive_conv_with_a_flipped_kernel():
    # An independent check of the scatter reference: for k = 4, s = 2 and even sizes the SAME conv
    # pads (1, 1) and the SAME transposed conv pads its dilated input by (2, 2) = k - 1 - 1, so with the
    # kernel flipped and its channel axes swapped the two are adjoint: <conv(u, k), v> = <u, convT(v, k')>.
    rng = np.random.default_rng(3)
    u = rng.normal(size=(1, 6, 4, 8, 2))
    k = rng.normal(size=(4, 4, 4, 2, 3))
    v = rng.normal(size=(1, 3, 2, 4, 3))
    kt = np.ascontiguousarray(k[::-1, ::-1, ::-1].transpose(0, 1, 2, 4, 3))
    lhs = np.sum(naive_conv3d(u, k, 2) * v)
    rhs = np.sum(u * naive_conv3d_transpose(v, kt, 2))
    np.testing.assert_allclose(lhs, rhs, rtol=1e-12)


# --------------------------------------------------------------------------------------------------
# Against lax: values and gradients


@pytest.mark.parametrize("shape", SHAPES, ids=lambda s: "x".join(map(str, s)))
@pytest.mark.parametrize("name", list(CONFIGS))
def test_values_and_grads_match_lax_float32(name, shape):
    f, ksize, stride = CONFIGS[name]
    x, k = _data(shape, ksize)
    ours, ref = _ours_and_ref(lambda x, k: f(x, k, stride=stride, impl="sliced"),
                              lambda x, k: lax_ref(name, x, k, stride), x, k, seed=1)
    assert [a.shape for a in ours] == [a.shape for a in ref]
    for a, r in zip(ours, ref):
        _close(a, r, 1e-5)


@pytest.mark.parametrize("name", list(CONFIGS))
def test_values_and_grads_match_lax_float64(name):
    f, ksize, stride = CONFIGS[name]
    x, k = _data((2, 5, 6, 3, 3, 2), ksize, np.float64)
    with jax.enable_x64(True):
        ours, ref = _ours_and_ref(lambda x, k: f(x, k, stride=stride, impl="sliced"),
                                  lambda x, k: lax_ref(name, x, k, stride), x, k, seed=1)
        assert all(a.dtype == jnp.float64 for a in ours)
    for a, r in zip(ours, ref):
        _close(a, r, 1e-12)


@pytest.mark.parametrize("name", list(CONFIGS))
def test_grads_match_finite_differences_float64(name):
    f, ksize, stride = CONFIGS[name]
    x, k = _data((1, 3, 4, 2, 2, 2), ksize, np.float64)
    with jax.enable_x64(True):
        # jitted: check_grads calls it and its VJP many times; each then runs one compiled program
        check_grads(jax.jit(lambda x, k: f(x, k, stride=stride, impl="sliced")), (jnp.asarray(x), jnp.asarray(k)),
                    order=1, modes=("rev",), eps=1e-4)


@pytest.mark.parametrize("fn, ksize, stride, padding", [
    (c3.conv3d, 3, 2, "SAME"),                                    # odd kernel, stride 2
    (c3.conv3d, 2, (1, 2, 3), "SAME"),                            # per-axis strides
    (c3.conv3d, 3, 1, "VALID"),
    (c3.conv3d, 4, 2, "VALID"),
    (c3.conv3d, 3, 2, [(1, 2), (0, 1), (-1, 2)]),                 # explicit, with a crop
    (c3.conv3d, 1, 1, "SAME"),
    (c3.conv3d_transpose, 3, 2, "SAME"),
    (c3.conv3d_transpose, 4, 2, "VALID"),
    (c3.conv3d_transpose, 4, 1, "SAME"),
    (c3.conv3d_transpose, 2, 3, "SAME"),                          # phases that no tap reaches
    (c3.conv3d_transpose, 4, (2, 1, 3), "SAME"),
    (c3.conv3d_transpose, 3, 2, [(1, 2), (0, 1), (-1, 2)]),
])
def test_other_kernels_strides_and_paddings_match_lax(fn, ksize, stride, padding):
    x, k = _data((2, 7, 6, 9, 2, 3), ksize)
    strides = (stride,) * 3 if isinstance(stride, int) else stride
    if fn is c3.conv3d_transpose:
        ref_fn = lambda x, k: lax.conv_transpose(x, k, strides, padding, dimension_numbers=DN3)  # noqa: E731
    else:
        ref_fn = lambda x, k: lax.conv_general_dilated(x, k, strides, padding, dimension_numbers=DN3)  # noqa: E731
    ours, ref = _ours_and_ref(lambda x, k: fn(x, k, stride=stride, padding=padding, impl="sliced"), ref_fn, x, k,
                              seed=2)
    for a, r in zip(ours, ref):
        assert a.shape == r.shape
        _close(a, r, 1e-5)


def _conv_ranks(jaxpr):
    """Ranks of the input of every convolution in a closed jaxpr, sub-jaxprs included."""
    ranks = []
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "conv_general_dilated":
            ranks.append(eqn.invars[0].aval.ndim)
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            ranks += _conv_ranks(sub)
    return ranks


@pytest.mark.parametrize("name", list(CONFIGS))
def test_auto_runs_only_2d_convs_on_cpu_forward_and_backward(name):
    f, ksize, stride = CONFIGS[name]
    x, k = _data((1, 4, 4, 4, 2, 2), ksize)

    def ranks(impl):
        loss = lambda x, k: jnp.sum(f(x, k, stride=stride, impl=impl))  # noqa: E731
        return _conv_ranks(jax.make_jaxpr(jax.value_and_grad(loss, argnums=(0, 1)))(x, k).jaxpr)

    assert c3.resolve_impl("auto") == "sliced"
    auto = ranks("auto")
    assert auto and set(auto) == {4}
    assert 5 in ranks("xla")


# --------------------------------------------------------------------------------------------------
# jit and vmap


@pytest.mark.parametrize("name", list(CONFIGS))
def test_jit_and_vmap(name):
    f, ksize, stride = CONFIGS[name]
    rng = np.random.default_rng(4)
    xs = rng.normal(size=(3, 2, 5, 4, 6, 2)).astype(np.float32)  # [V, B, D, H, W, Cin]
    ks = (rng.normal(size=(3, ksize, ksize, ksize, 2, 3)) * 0.2).astype(np.float32)
    g = lambda x, k: f(x, k, stride=stride, impl="sliced")  # noqa: E731
    _close(jax.jit(g)(xs[0], ks[0]), g(xs[0], ks[0]), 1e-6)
    # over x only, and over x and the kernel, against a loop over lax (jitted: one compilation serves
    # every example)
    ref = jax.jit(lambda x, k: lax_ref(name, x, k, stride))
    loop = np.stack([ref(xs[i], ks[0]) for i in range(3)])
    _close(jax.jit(jax.vmap(g, in_axes=(0, None)))(xs, ks[0]), loop, 1e-5)
    loop = np.stack([ref(xs[i], ks[i]) for i in range(3)])
    _close(jax.jit(jax.vmap(g))(xs, ks), loop, 1e-5)
    # per-example gradients under vmap
    loss = lambda x, k: jnp.sum(jnp.sin(g(x, k)))  # noqa: E731
    ref_loss = lambda x, k: jnp.sum(jnp.sin(lax_ref(name, x, k, stride)))  # noqa: E731
    gx, gk = jax.jit(jax.vmap(jax.grad(loss, argnums=(0, 1))))(xs, ks)
    ref_grad = jax.jit(jax.grad(ref_loss, argnums=(0, 1)))
    for i in range(3):
        rx, rk = ref_grad(xs[i], ks[i])
        _close(gx[i], rx, 1e-5)
        _close(gk[i], rk, 1e-5)


# --------------------------------------------------------------------------------------------------
# Flax modules


MODULES = [
    (dict(features=4), c3.Conv3D, nn.Conv, dict(features=4, kernel_size=(3, 3, 3), padding="SAME")),
    (dict(features=3, kernel_size=(4, 4, 4), strides=2), c3.Conv3D, nn.Conv,
     dict(features=3, kernel_size=(4, 4, 4), strides=2, padding="SAME")),
    (dict(features=2, kernel_size=(3, 1, 2), use_bias=False), c3.Conv3D, nn.Conv,
     dict(features=2, kernel_size=(3, 1, 2), padding="SAME", use_bias=False)),
    (dict(features=3), c3.ConvTranspose3D, nn.ConvTranspose,
     dict(features=3, kernel_size=(4, 4, 4), strides=(2, 2, 2), padding="SAME")),
    (dict(features=1, kernel_size=3, strides=(1, 2, 2), use_bias=False), c3.ConvTranspose3D, nn.ConvTranspose,
     dict(features=1, kernel_size=(3, 3, 3), strides=(1, 2, 2), padding="SAME", use_bias=False)),
]


@pytest.mark.parametrize("ours_kw, ours_cls, flax_cls, flax_kw", MODULES)
def test_modules_have_flax_params_and_outputs(ours_kw, ours_cls, flax_cls, flax_kw):
    x = jnp.asarray(np.random.default_rng(5).normal(size=(2, 3, 4, 5, 2)), jnp.float32)
    key = jax.random.PRNGKey(0)
    ours, theirs = ours_cls(**ours_kw), flax_cls(**flax_kw)
    # the same tree, with the same shapes and dtypes
    s_ours, s_theirs = jax.eval_shape(ours.init, key, x), jax.eval_shape(theirs.init, key, x)
    assert jax.tree_util.tree_structure(s_ours) == jax.tree_util.tree_structure(s_theirs)
    for a, b in zip(jax.tree_util.tree_leaves(s_ours), jax.tree_util.tree_leaves(s_theirs)):
        assert a.shape == b.shape and a.dtype == b.dtype
    if not ours_kw.get("use_bias", True):  # one case per module: the same initial values (compiling
        p_ours, p_theirs = jax.jit(ours.init)(key, x), jax.jit(theirs.init)(key, x)  # them takes seconds)
        for a, b in zip(jax.tree_util.tree_leaves(p_ours), jax.tree_util.tree_leaves(p_theirs)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # random parameters, the bias non-zero so that its broadcast is checked too
    rng = np.random.default_rng(7)
    params = jax.tree_util.tree_map(lambda a: jnp.asarray(rng.normal(size=a.shape) * 0.3, a.dtype), s_theirs)
    apply_ours, apply_theirs = jax.jit(ours.apply), jax.jit(theirs.apply)
    _close(apply_ours(params, x), apply_theirs(params, x), 1e-5)
    # unbatched and extra leading batch axes, as flax accepts them
    _close(apply_ours(params, x[0]), apply_theirs(params, x[0]), 1e-5)
    xx = x.reshape((1, 2) + x.shape[1:])
    _close(apply_ours(params, xx), apply_theirs(params, xx), 1e-5)
    # the module's lax path gives the same
    _close(jax.jit(ours_cls(**ours_kw, impl="xla").apply)(params, x), apply_theirs(params, x), 1e-5)


def test_module_gradients_match_flax():
    x = jnp.asarray(np.random.default_rng(6).normal(size=(1, 3, 4, 2, 2)), jnp.float32)
    ours, theirs = c3.ConvTranspose3D(3), nn.ConvTranspose(3, (4, 4, 4), strides=(2, 2, 2), padding="SAME")
    rng = np.random.default_rng(8)
    params = jax.tree_util.tree_map(lambda a: jnp.asarray(rng.normal(size=a.shape) * 0.3, a.dtype),
                                    jax.eval_shape(theirs.init, jax.random.PRNGKey(1), x))
    g_ours = jax.jit(jax.grad(lambda p, x: jnp.sum(jnp.sin(ours.apply(p, x))), argnums=(0, 1)))(params, x)
    g_theirs = jax.jit(jax.grad(lambda p, x: jnp.sum(jnp.sin(theirs.apply(p, x))), argnums=(0, 1)))(params, x)
    for a, b in zip(jax.tree_util.tree_leaves(g_ours), jax.tree_util.tree_leaves(g_theirs)):
        _close(a, b, 1e-5)


# --------------------------------------------------------------------------------------------------
# Errors


def test_errors_name_the_problem():
    x = jnp.zeros((1, 4, 4, 4, 2))
    k = jnp.zeros((3, 3, 3, 2, 1))
    with pytest.raises(ValueError, match=r"\[B, D, H, W, Cin\]"):
        c3.conv3d(x[0], k)
    with pytest.raises(ValueError, match="kernel must be"):
        c3.conv3d(x, k[0])
    with pytest.raises(ValueError, match="does not match"):
        c3.conv3d(x, jnp.zeros((3, 3, 3, 5, 1)))
    with pytest.raises(ValueError, match="same dtype"):
        c3.conv3d(x, k.astype(jnp.bfloat16))
    with pytest.raises(ValueError, match="impl must be"):
        c3.conv3d(x, k, impl="cudnn")
    for impl in ("sliced", "xla"):
        with pytest.raises(ValueError, match="padding must be"):
            c3.conv3d(x, k, padding="FULL", impl=impl)
    with pytest.raises(ValueError, match="padding must be"):
        c3.conv3d_transpose(x, k, padding=[(1, 1)], impl="sliced")
    with pytest.raises(ValueError, match="stride must be"):
        c3.conv3d(x, k, stride=(1, 2))
    with pytest.raises(ValueError, match="empty"):
        c3.conv3d(jnp.zeros((1, 2, 4, 4, 2)), k, padding="VALID", impl="sliced")
