"""Tests of `nvs_jax.render.splat` against a naive float64 NumPy reference (loops over points and
pixels, no code shared with the implementation)."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nvs_jax.render import _splat_select as splat_select
from nvs_jax.render import splat as splat_mod
from nvs_jax.render.splat import SplatOptions, SplatResult, choose_points_per_pixel, splat_points

H, W = 9, 13
K_OFF = np.array([[9.0, 0.0, 5.3], [0.0, 8.0, 3.6], [0.0, 0.0, 1.0]], np.float32)  # off-centre cx, cy


# --------------------------------------------------------------------------------------------------
# Naive reference


def reference_splat(points, features, intrinsics, image_size, radius=4.0, k=8, gamma=1.0, falloff=None,
                    compositor="alpha", near=1e-2, clamp=False, tol=None):
    """SynSin Eq. 1-2 by brute force in float64: every point against every pixel centre."""
    pts = np.asarray(points, np.float64)
    feat = np.asarray(features, np.float64)
    kk = np.asarray(intrinsics, np.float64)
    h, w = image_size
    c = feat.shape[1]
    m = radius if falloff is None else falloff
    lists = [[[] for _ in range(w)] for _ in range(h)]
    for n in range(pts.shape[0]):
        x, y, z = pts[n]
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)) or not z > near:
            continue
        u = kk[0, 0] * x / z + kk[0, 1] * y / z + kk[0, 2]
        v = kk[1, 1] * y / z + kk[1, 2]
        for i in range(h):
            for j in range(w):
                d = math.sqrt((u - j) ** 2 + (v - i) ** 2)
                if d <= radius:
                    dc = max(d, math.sqrt(1e-3) * radius) if clamp else d
                    lists[i][j].append((z, n, max(0.0, 1.0 - dc / m)))
    out_f = np.zeros((h, w, c))
    out_z = np.zeros((h, w))
    out_a = np.zeros((h, w))
    for i in range(h):
        for j in range(w):
            frags = sorted(lists[i][j], key=lambda t: (t[0], t[1]))[:k]
            if gamma == 0:
                frags = frags[:1]
                ws = [1.0 for _ in frags]
            else:
                ws = [rho ** gamma for _, _, rho in frags]
            trans = 1.0
            total = sum(ws)
            cover = 1.0
            for (z, n, _), wt in zip(frags, ws):
                if compositor == "alpha":
                    if tol is not None and trans < tol:
                        break
                    cw = wt * trans
                    trans *= 1.0 - wt
                elif compositor == "wsum":
                    cw = wt
                else:
                    cw = wt / max(total, 1e-4)
                out_f[i, j] += cw * feat[n]
                out_z[i, j] += cw * z
                cover *= 1.0 - wt
                if tol is not None:
                    out_a[i, j] += cw
            if tol is None:
                out_a[i, j] = 1.0 - cover
    return out_f, out_z, out_a


def scene(n, c, seed, zmin=1.5, zmax=4.0, spread=1.3):
    rng = np.random.default_rng(seed)
    z = rng.uniform(zmin, zmax, n)
    x = rng.uniform(-spread, spread, n) * z * 0.5
    y = rng.uniform(-spread, spread, n) * z * 0.4
    pts = np.stack([x, y, z], -1).astype(np.float32)
    return pts, rng.uniform(-1.0, 1.0, (n, c)).astype(np.float32)


def assert_matches(res, ref, atol=1e-5, rtol=1e-5):
    np.testing.assert_allclose(np.asarray(res.features, np.float64), ref[0], atol=atol, rtol=rtol)
    np.testing.assert_allclose(np.asarray(res.depth, np.float64), ref[1], atol=atol, rtol=rtol)
    np.testing.assert_allclose(np.asarray(res.alpha, np.float64), ref[2], atol=atol, rtol=rtol)


@functools.lru_cache(maxsize=None)
def _value_and_grads_fn(kmat, kw):
    kmat = np.array(kmat, np.float32)

    def loss(p, f, cot_f, cot_d, cot_a):
        o = splat_points(p, f, kmat, **dict(kw))
        value = (jnp.sum(o.features.astype(jnp.float32) * cot_f) + jnp.sum(o.depth * cot_d)
                 + jnp.sum(o.alpha * cot_a))
        return value, o

    return jax.jit(jax.value_and_grad(loss, argnums=(0, 1), has_aux=True))


def splat_and_grads(pts, feat, cots, kmat=K_OFF, image_size=(H, W), **kw):
    """splat_points and the gradients of the linear loss <features, cot_f> + <depth, cot_d> + <alpha,
    cot_a> (``cots``; a one-hot cotangent gives one pixel's gradient) with respect to the points and
    the features -> (SplatResult, d points, d features). Jitted once per set of options and shapes:
    the output and the gradients come from one compilation, shared by every test that asks for it."""
    key = (tuple(map(tuple, np.asarray(kmat, np.float32).tolist())),
           tuple(sorted(dict(image_size=tuple(image_size), **kw).items())))
    (_, out), (gp, gf) = _value_and_grads_fn(*key)(pts, feat, *(np.asarray(c, np.float32) for c in cots))
    return out, gp, gf


def ones_cot(c):
    """Cotangents of the plain sum of every output: sum(features) + sum(depth) + sum(alpha)."""
    return np.ones((H, W, c)), np.ones((H, W)), np.ones((H, W))


def pixel_cot(c, i, j):
    """Cotangents of one pixel's sum(features[i, j]) + depth[i, j] + alpha[i, j]."""
    one = np.zeros((H, W))
    one[i, j] = 1.0
    return np.broadcast_to(one[..., None], (H, W, c)), one, one


# --------------------------------------------------------------------------------------------------
# Forward equivalence


def test_forward_compositors_gammas_ks():
    # Each compositor with several gammas, and K = 1, 4, 16 and exhaustive (N) spread over them so
    # that every value of each occurs; one compilation per case keeps the file fast.
    pts, feat = scene(24, 3, seed=1)
    n = pts.shape[0]
    # gamma = 0 composites the nearest covering point alone with weight 1, the same for every
    # compositor: one case of it.
    cases = [("alpha", 1.0, 16), ("alpha", 0.5, 4), ("alpha", 2.0, n), ("alpha", 0.0, 4), ("wsum", 2.0, 4),
             ("norm_wsum", 0.5, n), ("norm_wsum", 1.0, 1)]
    for compositor, gamma, k in cases:
        res = splat_points(pts, feat, K_OFF, image_size=(H, W), radius=2.5, points_per_pixel=k, gamma=gamma,
                           compositor=compositor)
        ref = reference_splat(pts, feat, K_OFF, (H, W), radius=2.5, k=k, gamma=gamma, compositor=compositor)
        assert np.any(ref[2] > 0) and np.any(ref[2] == 0)  # partly covered image: a real test
        assert_matches(res, ref)


@pytest.mark.parametrize("radius,falloff,c,image_size", [
    (0.5, None, 1, (9, 13)),
    (1.3, 2.0, 64, (13, 9)),
    (2.0, 1.5, 3, (9, 13)),
    (4.0, None, 3, (12, 7)),
    (6.0, 8.0, 1, (9, 13)),
])
def test_forward_radius_falloff_channels(radius, falloff, c, image_size):
    pts, feat = scene(20, c, seed=2)
    kmat = np.array([[7.0, 0.4, image_size[1] * 0.4], [0.0, 6.5, image_size[0] * 0.55], [0.0, 0.0, 1.0]],
                    np.float32)
    res = splat_points(pts, feat, kmat, image_size=image_size, radius=radius, falloff=falloff,
                       points_per_pixel=6)
    ref = reference_splat(pts, feat, kmat, image_size, radius=radius, k=6, falloff=falloff)
    assert res.features.shape == image_size + (c,) and res.depth.shape == image_size
    assert_matches(res, ref)


def test_selection_methods_and_key_pair_path_agree(monkeypatch):
    pts, feat = scene(31, 2, seed=3)
    outs = [splat_points(pts, feat, K_OFF, image_size=(H, W), radius=3.0, points_per_pixel=5,
                         options=SplatOptions(selection=s)) for s in ("scan", "sort", "peel")]
    for other in outs[1:]:
        for x, y in zip(outs[0], other):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert_matches(outs[0], reference_splat(pts, feat, K_OFF, (H, W), radius=3.0, k=5))
    monkeypatch.setattr(splat_select, "PACKED_KEY_LIMIT", 10)  # force the (pixel, rank) key-pair sort
    monkeypatch.setattr(splat_mod, "_GATHER_SCAN_MIN", 0)  # and the column-by-column composite
    pts2, feat2 = scene(33, 2, seed=3)  # a new shape, so the function is traced again
    rng = np.random.default_rng(3)
    cots = rng.normal(size=(H, W, 2)), rng.normal(size=(H, W)), rng.normal(size=(H, W))
    kw = dict(radius=3.0, points_per_pixel=7, options=SplatOptions(selection="sort"))
    res, *g_pairs = splat_and_grads(pts2, feat2, cots, **kw)  # traced (and compiled) while patched
    assert_matches(res, reference_splat(pts2, feat2, K_OFF, (H, W), radius=3.0, k=7))
    monkeypatch.undo()
    # The same scene plus one culled point (a new shape, so traced again with the default paths).
    pts3 = np.concatenate([pts2, np.array([[0.0, 0.0, -1.0]], np.float32)])
    feat3 = np.concatenate([feat2, np.zeros((1, 2), np.float32)])
    _, *g_default = splat_and_grads(pts3, feat3, cots, **kw)
    assert np.abs(np.asarray(g_default[0])).max() > 0.1
    for a, b in zip(g_pairs, g_default):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b)[:-1], atol=1e-5)


def test_tiles_selection_matches_reference_and_sort():
    # Small tiles and capacities force tiles whose candidate lists span several work items (the exact
    # combination of items), every compositor, gamma = 0, K = 1 and exhaustive, falloff != radius.
    # A dropped (NaN) point throughout: it must contribute nothing and get exactly zero gradient.
    pts, feat = scene(40, 3, seed=11)
    pts[3, 1] = np.nan
    n = pts.shape[0]
    cot = np.random.default_rng(12).standard_normal((H, W, 3)).astype(np.float32)
    cots = cot, cot[..., 0], cot[..., 1]
    # Blocks of 1-3 items split a tile's items between blocks (the per-tile carries); a block of 1024
    # holds every item, several to a tile (the segmented products inside a block). The cases marked
    # with gradients check the hand-written tiled backward against the slot-table ("sort") path's
    # autodiff, with a compositor each: alpha across blocks and inside one block, wsum, norm_wsum.
    cases = [  # compositor, gamma, K, radius, falloff, tile, capacity, items per block, gradients
        ("alpha", 1.0, 16, 2.5, None, 4, 3, 2, True), ("alpha", 0.0, 4, 2.0, None, 4, 2, 1024, False),
        ("wsum", 2.0, 4, 1.3, 2.0, 3, 5, 3, True), ("norm_wsum", 0.5, n, 4.0, None, 8, 64, 1, True),
        ("alpha", 0.5, 1, 0.5, None, 2, 1, 3, False), ("alpha", 2.0, n, 6.0, 7.0, 5, 4, 1024, True),
    ]
    for compositor, gamma, k, r, m, t, cap, blk, grads in cases:
        kw = dict(image_size=(H, W), radius=r, falloff=m, points_per_pixel=k, gamma=gamma, compositor=compositor)
        tiled = dict(options=SplatOptions(selection="tiles", tile_size=t, tile_capacity=cap, tile_block=blk))
        if grads:
            res, *g_tiles = splat_and_grads(pts, feat, cots, **kw, **tiled)
            _, *g_sort = splat_and_grads(pts, feat, cots, **kw, options=SplatOptions(selection="sort"))
            for a, b in zip(g_tiles, g_sort):
                a = np.asarray(a)
                assert np.all(np.isfinite(a)) and np.all(a[3] == 0.0)
                np.testing.assert_allclose(a, np.asarray(b), atol=2e-5, rtol=1e-4)
        else:
            res = splat_points(pts, feat, K_OFF, **kw, **tiled)
        ref = reference_splat(pts, feat, K_OFF, (H, W), radius=r, falloff=m, k=k, gamma=gamma,
                              compositor=compositor)
        assert np.any(ref[2] > 0)
        assert_matches(res, ref)

    # vmap equals a loop, and so do its gradients (under vmap the block loops run one image after
    # another); the loop reuses the first case's compilation.
    tiles = dict(image_size=(H, W), radius=2.5, falloff=None, points_per_pixel=16, gamma=1.0, compositor="alpha",
                 options=SplatOptions(selection="tiles", tile_size=4, tile_capacity=3, tile_block=2))
    other = scene(40, 3, seed=13)
    batch = np.stack([pts, other[0]]), np.stack([feat, other[1]])

    def batch_loss(p, f):
        o = jax.vmap(lambda a, b: splat_points(a, b, K_OFF, **tiles))(p, f)
        return (jnp.sum(o.features * cot[None]) + jnp.sum(o.depth * cot[None, ..., 0])
                + jnp.sum(o.alpha * cot[None, ..., 1])), o

    (_, got), g_batch = jax.jit(jax.value_and_grad(batch_loss, argnums=(0, 1), has_aux=True))(*batch)
    for b in range(2):
        res, *g_one = splat_and_grads(batch[0][b], batch[1][b], cots, **tiles)
        for x, y in zip(got, res):
            np.testing.assert_allclose(np.asarray(x)[b], np.asarray(y), atol=1e-6)
        for x, y in zip(g_batch, g_one):
            np.testing.assert_allclose(np.asarray(x)[b], np.asarray(y), atol=1e-6)
    # All points outside (the same compilation again): nothing covered, no gradient.
    outside = pts.copy()
    outside[:, 0] = outside[:, 2] * 5.0
    res, *g = splat_and_grads(outside, feat, cots, **tiles)
    assert_matches(res, reference_splat(outside, feat, K_OFF, (H, W), radius=2.5, k=16))
    assert all(np.all(np.asarray(x) == 0.0) for x in (*res, *g))
    # One point, with bfloat16 features (one compilation for both edge cases).
    f = jnp.asarray(feat[:1], jnp.bfloat16)
    res = splat_points(pts[:1], f, K_OFF, **tiles)
    assert res.features.dtype == jnp.bfloat16 and np.asarray(res.alpha).max() > 0
    ref = reference_splat(pts[:1], np.asarray(f, np.float64), K_OFF, (H, W), radius=2.5, k=16)
    np.testing.assert_allclose(np.asarray(res.features, np.float64), ref[0], atol=2e-2)  # bfloat16 rounding
    np.testing.assert_allclose(np.asarray(res.depth, np.float64), ref[1], atol=1e-5, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(res.alpha, np.float64), ref[2], atol=1e-5)
    with pytest.raises(ValueError, match="transmittance_tol"):
        splat_points(pts, feat, K_OFF, image_size=(H, W), options=SplatOptions(selection="tiles"),
                     transmittance_tol=0.1)


def test_synsin_clamp_and_transmittance_tol():
    pts, feat = scene(24, 3, seed=4)
    pts[0] = _on_pixel(5.0, 4.0, 1.0)  # nearest point, on a pixel centre: the clamp is active there
    res = splat_points(pts, feat, K_OFF, image_size=(H, W), radius=2.0, synsin_clamp=True)
    assert_matches(res, reference_splat(pts, feat, K_OFF, (H, W), radius=2.0, clamp=True))
    plain = splat_points(pts, feat, K_OFF, image_size=(H, W), radius=2.0)
    assert float(res.alpha[4, 5]) < float(plain.alpha[4, 5]) == pytest.approx(1.0)
    res = splat_points(pts, feat, K_OFF, image_size=(H, W), radius=2.0, transmittance_tol=0.3)
    ref = reference_splat(pts, feat, K_OFF, (H, W), radius=2.0, tol=0.3)
    assert_matches(res, ref)
    assert not np.allclose(np.asarray(res.features), np.asarray(plain.features), atol=1e-3)


# --------------------------------------------------------------------------------------------------
# Gradients


def _loss_weights(c, seed=7):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(H, W, c)), rng.normal(size=(H, W)), rng.normal(size=(H, W))


@pytest.mark.parametrize("compositor,gamma", [("alpha", 1.0), ("wsum", 2.0), ("norm_wsum", 0.5)])
def test_gradients_match_finite_differences_of_reference(compositor, gamma):
    pts, feat = scene(7, 2, seed=11, spread=0.8)
    a, b, cw = _loss_weights(2)
    opts = dict(radius=3.0, k=4, gamma=gamma, compositor=compositor)

    def ref_loss(p, f):
        o = reference_splat(p, f, K_OFF, (H, W), **opts)
        return float(np.sum(o[0] * a) + np.sum(o[1] * b) + np.sum(o[2] * cw))

    _, gp, gf = splat_and_grads(pts, feat, (a, b, cw), radius=3.0, points_per_pixel=4, gamma=gamma,
                                compositor=compositor)
    p64, f64 = pts.astype(np.float64), feat.astype(np.float64)
    eps = 1e-6
    fd_p = np.zeros_like(p64)
    for idx in np.ndindex(*p64.shape):
        hi, lo = p64.copy(), p64.copy()
        hi[idx] += eps
        lo[idx] -= eps
        fd_p[idx] = (ref_loss(hi, f64) - ref_loss(lo, f64)) / (2 * eps)
    fd_f = np.zeros_like(f64)
    for idx in np.ndindex(*f64.shape):
        hi, lo = f64.copy(), f64.copy()
        hi[idx] += eps
        lo[idx] -= eps
        fd_f[idx] = (ref_loss(p64, hi) - ref_loss(p64, lo)) / (2 * eps)
    assert np.abs(fd_p).max() > 1e-2  # the point gradient is not trivially zero
    np.testing.assert_allclose(np.asarray(gf), fd_f, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(np.asarray(gp), fd_p, rtol=2e-3, atol=2e-3 * np.abs(fd_p).max())


def test_exact_zero_gradients_outside_footprint_and_behind_k():
    # Three points on one ray: with K = 2 the farthest is hidden at every pixel it covers.
    pts = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, 3.0], [0.0, 0.0, 4.0], [0.9, 0.3, 3.0]], np.float32)
    feat = np.arange(8, dtype=np.float32).reshape(4, 2) / 8.0

    # Features enter with random weights (so no two points' feature gradients coincide by accident).
    rng = np.random.default_rng(3)
    cots = rng.normal(size=(H, W, 2)), np.ones((H, W)), np.ones((H, W))
    _, gp, gf = splat_and_grads(pts, feat, cots, radius=2.0, points_per_pixel=2)
    assert np.all(np.asarray(gp[2]) == 0.0) and np.all(np.asarray(gf[2]) == 0.0)
    assert np.any(np.asarray(gp[0]) != 0.0) and np.any(np.asarray(gf[1]) != 0.0)

    # One pixel far from point 3's footprint: exactly zero gradient to point 3 (the same compilation).
    # point 0 lands at (u, v) = (5.3, 3.6), 1.4 px from pixel (4, 4); point 3 at (8.0, 4.4), 4 px away
    _, gp, gf = splat_and_grads(pts, feat, pixel_cot(2, 4, 4), radius=2.0, points_per_pixel=2)
    assert np.all(np.asarray(gp[3]) == 0.0) and np.all(np.asarray(gf[3]) == 0.0)
    assert np.any(np.asarray(gp[0]) != 0.0)


def test_influence_subderivative():
    du = jnp.array([0.0, 1.2, -0.6, 2.5, 1.0], jnp.float32)
    dv = jnp.array([0.0, 0.5, 0.8, 0.0, 0.0], jnp.float32)
    # radius 3, falloff 2: d = 0, 1.3, 1.0, 2.5 (beyond M: rho = 0), 1.0
    g_u, g_v = jax.grad(lambda a, b: jnp.sum(splat_mod._influence(a, b, 3.0, 2.0, False)), argnums=(0, 1))(du, dv)
    d = np.hypot(np.asarray(du), np.asarray(dv))
    expect_u = np.where((d > 0) & (d <= 2.0), -np.asarray(du) / (2.0 * np.where(d > 0, d, 1.0)), 0.0)
    expect_v = np.where((d > 0) & (d <= 2.0), -np.asarray(dv) / (2.0 * np.where(d > 0, d, 1.0)), 0.0)
    np.testing.assert_allclose(np.asarray(g_u), expect_u, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(g_v), expect_v, rtol=1e-6)


def test_vmap_equals_loop():
    scenes = [scene(24, 3, seed=s) for s in (20, 21, 22)]
    pts = np.stack([p for p, _ in scenes])
    feat = np.stack([f for _, f in scenes])
    fn = lambda p, f: splat_points(p, f, K_OFF, image_size=(H, W), radius=2.0)  # noqa: E731
    grad_fn = jax.grad(lambda p, f: jnp.sum(fn(p, f).features))
    batched, gb = jax.jit(jax.vmap(lambda p, f: (fn(p, f), grad_fn(p, f))))(pts, feat)  # one compilation
    assert batched.features.shape == (3, H, W, 3)
    for b in range(3):
        single = fn(pts[b], feat[b])
        for x, y in zip(batched, single):
            np.testing.assert_allclose(np.asarray(x[b]), np.asarray(y), atol=1e-6)
    np.testing.assert_allclose(np.asarray(gb[1]), np.asarray(jax.jit(grad_fn)(pts[1], feat[1])), atol=1e-5)


# --------------------------------------------------------------------------------------------------
# Stress


def _finite_grads(pts, feat, kmat=K_OFF, cots=None, **kw):
    """Output and gradients of sum(features) + sum(depth) + sum(alpha) (or of ``cots``), checked finite."""
    cots = ones_cot(np.shape(feat)[1]) if cots is None else cots
    res, gp, gf = splat_and_grads(pts, feat, cots, kmat=kmat, **kw)
    assert np.all(np.isfinite(np.asarray(gp, np.float64))) and np.all(np.isfinite(np.asarray(gf, np.float64)))
    return res, np.asarray(gp), np.asarray(gf)


def _on_pixel(j, i, z, kmat=K_OFF):
    """Camera point that projects exactly onto (u, v) = (j, i) for the float32 intrinsics."""
    return [(j - float(kmat[0, 2])) * z / float(kmat[0, 0]), (i - float(kmat[1, 2])) * z / float(kmat[1, 1]), z]


def test_stress_pixel_centres_boundary_coincident_equal_depth():
    kmat = np.array([[4.0, 0.0, 6.0], [0.0, 4.0, 4.0], [0.0, 0.0, 1.0]], np.float32)  # exact arithmetic
    pts = np.array([
        [0.0, 0.0, 2.0],        # exactly on pixel (6, 4): d = 0, rho = 1
        [1.0, 0.0, 2.0],        # u = 8: d = 2 = r exactly to pixel (6, 4) and (10, 4)
        [1.0, 0.0, 2.0],        # coincident with the previous point
        [-1.0, 0.5, 2.0],       # equal depth, elsewhere
        [0.5, 0.5, 4.0],        # behind, on pixel (6.5, 4.5)
    ], np.float32)
    feat = np.random.default_rng(0).uniform(size=(5, 3)).astype(np.float32)
    for gamma, falloff in ((0.0, None), (0.5, 3.0), (1.0, None)):
        kw = dict(radius=2.0, gamma=gamma, falloff=falloff, points_per_pixel=3)
        if gamma != 1.0:  # the output from the same compilation as the (finite) gradients
            res, gp, _ = _finite_grads(pts, feat, kmat=kmat, **kw)
            if gamma == 0.0:
                assert np.all(gp[:, :2] == 0.0)  # hard z: no gradient through the footprint
        else:
            res = splat_points(pts, feat, kmat, image_size=(H, W), **kw)
        ref = reference_splat(pts, feat, kmat, (H, W), radius=2.0, gamma=gamma, falloff=falloff, k=3)
        assert_matches(res, ref)
        if gamma == 0.0:
            # gamma = 0 with rho = 0: the boundary point alone at pixel (10, 4) counts with weight 1.
            assert float(res.alpha[4, 10]) == 1.0
            np.testing.assert_allclose(np.asarray(res.features[4, 10]), feat[1], rtol=1e-6)


def test_stress_rho_one_in_the_middle_of_the_order():
    kmat = np.array([[4.0, 0.0, 6.0], [0.0, 4.0, 4.0], [0.0, 0.0, 1.0]], np.float32)
    pts = np.array([[0.3, 0.2, 1.0], [0.0, 0.0, 2.0], [0.1, 0.1, 3.0], [-0.2, 0.1, 4.0]], np.float32)
    feat = np.random.default_rng(1).uniform(size=(4, 3)).astype(np.float32)
    kw = dict(radius=3.0, points_per_pixel=4)
    res, _, _ = _finite_grads(pts, feat, kmat=kmat, **kw)
    assert_matches(res, reference_splat(pts, feat, kmat, (H, W), radius=3.0, k=4))

    # Pixel (6, 4) has rho = 1 from point 1: the points behind it get exactly zero gradient there,
    # the point in front gets the gradient of the reference (features enter linearly).
    _, gp, gf = _finite_grads(pts, feat, kmat=kmat, cots=pixel_cot(3, 4, 6), **kw)
    assert np.all(np.asarray(gf[2:]) == 0.0) and np.all(np.asarray(gp[2:]) == 0.0)
    rho0 = 1.0 - math.hypot(0.3 * 4, 0.2 * 4) / 3.0
    np.testing.assert_allclose(np.asarray(gf[0]), rho0, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(gf[1]), 1.0 - rho0, rtol=1e-5)


def test_stress_near_plane_behind_camera_extreme_depths():
    near = 1e-4
    pts = np.array([
        _on_pixel(3.2, 2.1, near),        # exactly at the near plane: dropped
        _on_pixel(4.3, 5.2, 1e-3),        # tiny depth, kept
        _on_pixel(9.4, 3.3, 1e4),         # huge depth, kept
        [0.1, 0.2, -2.0],                 # behind the camera (mirrors into the image if not culled)
        _on_pixel(6.6, 6.6, 2.0),
        _on_pixel(6.1, 6.2, 2.0 + 1e-6),
    ], np.float32)
    feat = np.random.default_rng(2).uniform(size=(6, 3)).astype(np.float32)
    res, gp, _ = _finite_grads(pts, feat, radius=2.0, near=near, compositor="alpha")
    for compositor in ("alpha", "norm_wsum"):
        if compositor != "alpha":
            res = splat_points(pts, feat, K_OFF, image_size=(H, W), radius=2.0, near=near, compositor=compositor)
        ref = reference_splat(pts, feat, K_OFF, (H, W), radius=2.0, near=near, compositor=compositor)
        assert_matches(res, ref, atol=1e-5, rtol=1e-5)
    assert np.all(gp[0] == 0.0) and np.all(gp[3] == 0.0) and np.any(gp[1] != 0.0) and np.any(gp[2] != 0.0)


def test_stress_non_finite_points_are_dropped():
    pts, feat = scene(24, 3, seed=5)
    bad = pts.copy()
    bad[2, 0] = np.nan
    bad[5, 2] = np.inf
    bad[7, 1] = -np.inf
    keep = np.array([i not in (2, 5, 7) for i in range(24)])
    res = splat_points(bad, feat, K_OFF, image_size=(H, W), radius=2.0)
    clean = splat_points(pts[keep], feat[keep], K_OFF, image_size=(H, W), radius=2.0)
    for x, y in zip(res, clean):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=1e-6)
    assert_matches(res, reference_splat(bad, feat, K_OFF, (H, W), radius=2.0))
    _, gp, gf = _finite_grads(bad, feat, radius=2.0)
    assert np.all(gp[~keep] == 0.0) and np.all(gf[~keep] == 0.0)


def test_stress_empty_single_and_all_outside():
    for n in (0, 1):
        pts, feat = scene(n, 4, seed=6, spread=0.1)
        res = splat_points(pts, feat, K_OFF, image_size=(H, W), radius=2.0)
        assert isinstance(res, SplatResult) and res.features.shape == (H, W, 4)
        assert_matches(res, reference_splat(pts, feat, K_OFF, (H, W), radius=2.0))
        if n == 1:
            assert float(jnp.sum(res.alpha)) > 0
            _finite_grads(pts, feat, radius=2.0)
    pts, feat = scene(24, 3, seed=7)
    pts[:, 0] = pts[:, 2] * 5.0  # u = 9 * 5 + cx, far right of the image
    res = splat_points(pts, feat, K_OFF, image_size=(H, W), radius=2.0)
    assert all(float(jnp.max(jnp.abs(x))) == 0.0 for x in res)
    _, gp, gf = _finite_grads(pts, feat, radius=2.0)
    assert np.all(gp == 0.0) and np.all(gf == 0.0)


def test_stress_bfloat16_features():
    pts, feat = scene(24, 3, seed=8)
    res, gp, gf = _finite_grads(pts, jnp.asarray(feat, jnp.bfloat16), radius=2.0)
    assert res.features.dtype == jnp.bfloat16 and res.depth.dtype == jnp.float32
    ref = reference_splat(pts, np.asarray(jnp.asarray(feat, jnp.bfloat16), np.float64), K_OFF, (H, W), radius=2.0)
    np.testing.assert_allclose(np.asarray(res.features, np.float64), ref[0], atol=2e-2)
    np.testing.assert_allclose(np.asarray(res.depth, np.float64), ref[1], atol=1e-5, rtol=1e-5)
    assert gf.dtype == jnp.bfloat16 and np.any(gp != 0)


# --------------------------------------------------------------------------------------------------
# API


def test_no_recompilation_on_second_call():
    pts, feat = scene(24, 3, seed=9)
    kw = dict(image_size=(H, W), radius=2.0)
    splat_points(pts, feat, K_OFF, **kw)
    before = splat_mod._splat._cache_size()
    out = splat_points(pts + 0.01, feat * 2.0, K_OFF, **kw)
    assert splat_mod._splat._cache_size() == before
    traces = []

    @jax.jit
    def wrapped(p, f):
        traces.append(1)
        return splat_points(p, f, K_OFF, **kw).features

    wrapped(pts, feat)
    wrapped(pts * 1.01, feat)
    assert len(traces) == 1 and out.features.shape == (H, W, 3)


def test_options_are_static_values_and_checked():
    # Equal options built twice (NumPy integers included) and None (the defaults) hit one compilation
    # each, with identical outputs: the options are hashed by value, not by identity.
    pts, feat = scene(26, 3, seed=10)
    kw = dict(image_size=(H, W), radius=2.0, points_per_pixel=4)
    scan = splat_points(pts, feat, K_OFF, **kw, options=SplatOptions(selection="scan", tile_size=4))
    before = splat_mod._splat._cache_size()
    again = splat_points(pts, feat, K_OFF, **kw, options=SplatOptions(selection="scan", tile_size=np.int64(4)))
    assert splat_mod._splat._cache_size() == before
    default = splat_points(pts, feat, K_OFF, **kw)
    before = splat_mod._splat._cache_size()
    none = splat_points(pts, feat, K_OFF, **kw, options=None)
    assert splat_mod._splat._cache_size() == before
    for a, b in zip((*scan, *default), (*again, *none)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for x, y in zip(scan, default):  # and "auto" (peel at K <= 2, else scan on CPU) agrees with scan
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    for fields, name in ((dict(selection="fast"), "selection"), (dict(tile_size=0), "tile_size"),
                         (dict(tile_capacity=2.5), "tile_capacity"), (dict(tile_block=True), "tile_block"),
                         (dict(tile_block="512"), "tile_block")):
        with pytest.raises(ValueError, match=rf"SplatOptions\.{name}"):
            SplatOptions(**fields)
    with pytest.raises(ValueError, match="options"):
        splat_points(pts, feat, K_OFF, **kw, options={"selection": "scan"})


@pytest.mark.parametrize("kwargs,match", [
    (dict(points=np.zeros((5, 2))), "points"),
    (dict(points=np.zeros((2, 5, 3))), "points"),
    (dict(features=np.zeros((4, 3))), "features"),
    (dict(features=np.zeros((5,))), "features"),
    (dict(intrinsics=np.eye(4)), "intrinsics"),
    (dict(image_size=(0, 3)), "image_size"),
    (dict(radius=-1.0), "radius"),
    (dict(falloff=0.0), "falloff"),
    (dict(points_per_pixel=0), "points_per_pixel"),
    (dict(gamma=-1.0), "gamma"),
    (dict(compositor="max"), "compositor"),
    (dict(near=float("nan")), "near"),
])
def test_bad_inputs_raise(kwargs, match):
    args = dict(points=np.ones((5, 3), np.float32), features=np.ones((5, 3), np.float32), intrinsics=K_OFF,
                image_size=(H, W))
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        splat_points(args.pop("points"), args.pop("features"), args.pop("intrinsics"), **args)


def test_choose_points_per_pixel():
    # 24 points: the exhaustive reference (K = N by default) stays on the slot-table path, which
    # compiles faster than the tiled one (K > 32; the result does not depend on the path), and K = 16
    # reuses the compilation of test_forward_compositors_gammas_ks.
    scenes = [scene(24, 3, seed=s) for s in (30, 31)]
    tol = 0.05
    k, errors = choose_points_per_pixel(scenes, K_OFF, image_size=(H, W), candidates=(1, 4, 16), tol=tol,
                                        radius=2.5)
    assert errors[k] < tol and all(errors[c] >= tol for c in errors if c < k)
    # The reported error is the worst case over the scenes, against the reference at the full K.
    worst = 0.0
    for p, f in scenes:
        a = reference_splat(p, f, K_OFF, (H, W), radius=2.5, k=k)
        b = reference_splat(p, f, K_OFF, (H, W), radius=2.5, k=24)
        worst = max(worst, np.abs(a[0] - b[0]).max(), np.abs(a[2] - b[2]).max())
    np.testing.assert_allclose(errors[k], worst, atol=1e-5)
    assert errors[1] > errors[16]
