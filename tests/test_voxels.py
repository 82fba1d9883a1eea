"""Tests of `nvs_jax.render.voxels` against deliberately naive NumPy references (Python loops over
voxels, pixels and taps, sharing no code with the implementation) and against scipy's sampler."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import ndimage

from nvs_jax import camera
from nvs_jax.render import voxels as vx

# --------------------------------------------------------------------------------------------------
# Naive references


def ref_lower(center, side):
    return np.asarray(center, np.float64) - side / 2.0


def ref_bilinear(img, u, v):
    h, w, c = img.shape
    j0, i0 = math.floor(u), math.floor(v)
    out = np.zeros(c)
    for di in (0, 1):
        for dj in (0, 1):
            i, j = i0 + di, j0 + dj
            wv = (v - i0) if di else 1.0 - (v - i0)
            wu = (u - j0) if dj else 1.0 - (u - j0)
            if 0 <= i < h and 0 <= j < w:
                out += wv * wu * img[i, j]
    return out


def ref_trilinear(vol, p):
    out = np.zeros(vol.shape[-1])
    f = [math.floor(x) for x in p]
    for corner in range(8):
        idx, wgt = [], 1.0
        for axis in range(3):
            up = (corner >> axis) & 1
            idx.append(f[axis] + up)
            frac = p[axis] - f[axis]
            wgt *= frac if up else 1.0 - frac
        if all(0 <= idx[a] < vol.shape[a] for a in range(3)):
            out += wgt * vol[idx[0], idx[1], idx[2]]
    return out


def ref_taps_occupied(occ, p):
    f = [math.floor(x) for x in p]
    for corner in range(8):
        idx = [f[a] + ((corner >> a) & 1) for a in range(3)]
        if all(0 <= idx[a] < occ.shape[a] for a in range(3)) and occ[idx[0], idx[1], idx[2]]:
            return True
    return False


def ref_lift(feat, k, c2w, center, side, r, near):
    h, w, c = feat.shape
    w2c = np.linalg.inv(c2w)
    lower, vs = ref_lower(center, side), side / r
    vol = np.zeros((r, r, r, c))
    hit = np.zeros((r, r, r), bool)
    for i in range(r):
        for j in range(r):
            for l in range(r):
                p = lower + (np.array([i, j, l]) + 0.5) * vs
                x, y, z = (w2c @ np.append(p, 1.0))[:3]
                if z <= near:
                    continue
                u = k[0, 0] * x / z + k[0, 1] * y / z + k[0, 2]
                v = k[1, 1] * y / z + k[1, 2]
                if 0 <= u <= w - 1 and 0 <= v <= h - 1:
                    hit[i, j, l] = True
                    vol[i, j, l] = ref_bilinear(feat, u, v)
    return vol, hit


def ref_sample_index(k, c2w, center, side, r, row, col, z):
    """Index coordinates of the point at camera depth z on the ray through pixel (row, col)."""
    pc = np.linalg.inv(k) @ np.array([col, row, 1.0]) * z
    pw = c2w[:3, :3] @ pc + c2w[:3, 3]
    return (pw - ref_lower(center, side)) / (side / r) - 0.5


def ref_frustum(vol, k, c2w, center, side, depth_of):
    """depth_of(d, i, j) -> camera z of sample d on pixel (i, j)'s ray."""
    r = vol.shape[0]
    d_n, h, w = depth_of.shape
    out = np.zeros((d_n, h, w, vol.shape[-1]))
    for d in range(d_n):
        for i in range(h):
            for j in range(w):
                out[d, i, j] = ref_trilinear(vol, ref_sample_index(k, c2w, center, side, r, i, j, depth_of[d, i, j]))
    return out


def ref_sigmoid(x):
    return 1.0 / (1.0 + math.exp(-x)) if x >= 0 else math.exp(x) / (1.0 + math.exp(x))


def ref_composite(frustum, logits, depths, mode):
    d_n, h, w, c = frustum.shape
    feats, depth = np.zeros((h, w, c)), np.zeros((h, w))
    for i in range(h):
        for j in range(w):
            ls = [float(logits[d, i, j]) for d in range(d_n)]
            if mode == "softmax":
                m = max(ls)
                e = [math.exp(x - m) for x in ls]
                ws = [x / sum(e) for x in e]
            elif mode == "sum":
                ws = [1.0] * d_n
            else:
                ws, run = [], 0.0
                for x in ls:
                    s = ref_sigmoid(x)
                    ws.append(min(s, max(0.0, 1.0 - run)))
                    run += s
            zs = [float(depths[d]) if depths.ndim == 1 else float(depths[d, i, j]) for d in range(d_n)]
            for d in range(d_n):
                feats[i, j] += ws[d] * frustum[d, i, j]
            if sum(ws) > 0:
                depth[i, j] = sum(wd * zd for wd, zd in zip(ws, zs)) / sum(ws)
    return feats, depth


# --------------------------------------------------------------------------------------------------
# Shared scene: an off-centre grid, a skewed camera outside it, a small non-square image

R = 5
GRID = vx.VoxelGrid(center=(0.1, -0.2, 0.05), side=1.6, resolution=R)
H, W = 6, 7
K = np.array([[8.0, 0.2, 3.1], [0.0, 7.5, 2.4], [0.0, 0.0, 1.0]])
C2W = camera.look_at((2.2, 1.3, 1.7), (0.05, -0.1, 0.0))
NEAR, FAR = 1.5, 4.5
RNG = np.random.default_rng(0)
VOLUME = RNG.uniform(-1.0, 1.0, (R, R, R, 3)).astype(np.float32)

frustum_jit = jax.jit(vx.sample_frustum, static_argnames=(
    "grid", "image_size", "num_depth", "near", "far", "clip_to_grid", "max_samples"))
composite_jit = jax.jit(vx.composite_depth, static_argnames=("mode",))
lift_jit = jax.jit(vx.lift, static_argnames=("grid", "near"))
bounds_jit = jax.jit(vx.ray_grid_bounds, static_argnames=("grid", "image_size", "near", "far"))
occupied_jit = jax.jit(vx.occupied_samples, static_argnames=(
    "grid", "image_size", "num_depth", "near", "far", "clip_to_grid"))


def f32(x):
    return jnp.asarray(x, dtype=jnp.float32)


def exhaustive_depths(d_n, near=NEAR, far=FAR, h=H, w=W):
    return np.broadcast_to(np.linspace(near, far, d_n)[:, None, None], (d_n, h, w))


# --------------------------------------------------------------------------------------------------
# VoxelGrid


def test_grid_is_static_and_describes_its_voxels():
    same = vx.VoxelGrid(center=np.array([0.1, -0.2, 0.05]), side=1.6, resolution=np.int64(R))
    assert same == GRID and hash(same) == hash(GRID)
    assert isinstance(GRID.center, tuple) and GRID.voxel_size == pytest.approx(1.6 / R)
    centers = np.asarray(GRID.centers())
    lower = ref_lower(GRID.center, GRID.side)
    for i, j, l in [(0, 0, 0), (4, 1, 3), (2, 4, 0)]:
        np.testing.assert_allclose(centers[i, j, l], lower + (np.array([i, j, l]) + 0.5) * 1.6 / R, atol=1e-6)
    idx = np.asarray(GRID.world_to_index(GRID.centers()))
    np.testing.assert_allclose(idx, np.stack(np.meshgrid(*[np.arange(R)] * 3, indexing="ij"), -1), atol=1e-5)
    np.testing.assert_allclose(np.asarray(GRID.index_to_world(idx)), centers, atol=1e-6)
    # As a jit argument: static by hash, and as an ordinary argument (a pytree without leaves).
    traces = []

    def f(grid, x):
        traces.append(grid)
        return x * grid.side

    as_static = jax.jit(f, static_argnums=0)
    as_pytree = jax.jit(f)
    for fn in (as_static, as_pytree):
        np.testing.assert_allclose(float(fn(GRID, f32(2.0))), 3.2, rtol=1e-6)
        np.testing.assert_allclose(float(fn(same, f32(3.0))), 4.8, rtol=1e-6)
    assert len(traces) == 2  # one trace each, the equal grid reused it


@pytest.mark.parametrize("kwargs, name", [
    (dict(center=(0.0, 0.0), side=1.0, resolution=4), "center"),
    (dict(center=(0.0, np.nan, 0.0), side=1.0, resolution=4), "center"),
    (dict(center=(0.0, 0.0, 0.0), side=0.0, resolution=4), "side"),
    (dict(center=(0.0, 0.0, 0.0), side=1.0, resolution=0), "resolution"),
    (dict(center=(0.0, 0.0, 0.0), side=1.0, resolution=4.0), "resolution"),
])
def test_grid_rejects_bad_fields(kwargs, name):
    with pytest.raises(ValueError, match=name):
        vx.VoxelGrid(**kwargs)


# --------------------------------------------------------------------------------------------------
# Samplers


def test_bilinear_sample_matches_loop_with_zero_padding_and_floor_plus_one_gradient():
    rng = np.random.default_rng(1)
    img = rng.uniform(-1, 1, (5, 6, 2)).astype(np.float32)
    uv = np.concatenate([rng.uniform(-2.0, 7.5, (40, 2)),
                         [[0.0, 0.0], [5.0, 4.0], [5.0, 2.5], [-1.0, 2.0], [2.0, 3.0], [-0.5, 4.5]]]).astype(np.float32)
    got = np.asarray(jax.jit(vx.bilinear_sample)(img, uv))
    want = np.stack([ref_bilinear(img.astype(np.float64), float(u), float(v)) for u, v in uv])
    np.testing.assert_allclose(got, want, atol=1e-5)
    # At an integer column the u-gradient is the slope towards the next column, never zero.
    g = jax.jit(jax.grad(lambda q: vx.bilinear_sample(img, q)[0, 0]))(f32([[2.0, 3.0]]))
    np.testing.assert_allclose(np.asarray(g)[0, 0], img[3, 3, 0] - img[3, 2, 0], atol=1e-6)


def test_trilinear_sample_matches_loop_and_scipy():
    rng = np.random.default_rng(2)
    vol = rng.uniform(-1, 1, (4, 5, 6, 2)).astype(np.float32)
    pts = np.concatenate([rng.uniform(-2.0, 7.0, (150, 3)),
                          rng.uniform(0.0, 1.0, (50, 3)) * (np.array(vol.shape[:3]) - 1)]).astype(np.float32)
    pts[:10] = np.round(pts[:10])  # integer coordinates: taps at floor and floor + 1
    got = np.asarray(jax.jit(vx.trilinear_sample)(vol, pts))
    want = np.stack([ref_trilinear(vol.astype(np.float64), p.astype(np.float64)) for p in pts])
    np.testing.assert_allclose(got, want, atol=1e-5)
    for c in range(2):
        # grid-constant pads with zeros and interpolates into the padding: our semantics everywhere.
        sp = ndimage.map_coordinates(vol[..., c].astype(np.float64), pts.T.astype(np.float64), order=1,
                                     mode="grid-constant", cval=0.0)
        np.testing.assert_allclose(got[:, c], sp, atol=1e-5)
        # constant returns cval outside [0, n - 1] without interpolating; inside it is the same sampler.
        inside = np.all((pts >= 0) & (pts <= np.array(vol.shape[:3]) - 1), axis=1)
        assert inside.sum() >= 50
        sp = ndimage.map_coordinates(vol[..., c].astype(np.float64), pts[inside].T.astype(np.float64), order=1,
                                     mode="constant", cval=0.0)
        np.testing.assert_allclose(got[inside, c], sp, atol=1e-5)


# --------------------------------------------------------------------------------------------------
# lift


@pytest.mark.parametrize("eye, target", [((2.2, 1.3, 1.7), (0.05, -0.1, 0.0)),   # outside, partly out of view
                                         ((0.3, -0.1, 0.2), (1.0, 1.0, 0.0))])   # inside: voxels behind it
def test_lift_matches_loop(eye, target):
    c2w = camera.look_at(eye, target)
    feat = np.random.default_rng(3).uniform(-1, 1, (H, W, 4)).astype(np.float32)
    vol, hit = lift_jit(feat, f32(K), f32(c2w), GRID, near=0.05)
    ref_vol, ref_hit = ref_lift(feat.astype(np.float64), K, c2w, GRID.center, GRID.side, R, 0.05)
    assert 0 < ref_hit.sum() < R ** 3  # both cases occur
    np.testing.assert_array_equal(np.asarray(hit), ref_hit)
    np.testing.assert_allclose(np.asarray(vol), ref_vol, atol=1e-5)
    assert np.all(np.asarray(vol)[~ref_hit] == 0.0)


# --------------------------------------------------------------------------------------------------
# Ray clipping


def dense_bounds(grid, k, c2w, h, w, near, far, n=20001):
    """Brute force: walk every ray in n steps; the first and last step inside (-1, R)³ (NaN: none)."""
    zs = np.linspace(near, far, n)
    out = np.full((h, w, 2), np.nan)
    for i in range(h):
        for j in range(w):
            ends = [ref_sample_index(k, c2w, grid.center, grid.side, grid.resolution, i, j, z) for z in (near, far)]
            idx = ends[0] + ((zs - near) / (far - near))[:, None] * (ends[1] - ends[0])  # affine in z
            inside = np.all((idx > -1) & (idx < grid.resolution), axis=1)
            if inside.any():
                out[i, j] = zs[np.argmax(inside)], zs[n - 1 - np.argmax(inside[::-1])]
    return out, zs[1] - zs[0]


# An axis-aligned camera on the grid's x axis: its central ray moves along x only, so the slab test
# meets rays with exactly zero direction components.
AXIS_C2W = np.array([[0.0, 0.0, -1.0, 3.0], [1.0, 0.0, 0.0, -0.2], [0.0, -1.0, 0.0, 0.05], [0, 0, 0, 1.0]])
AXIS_K = np.array([[4.0, 0.0, 3.0], [0.0, 4.0, 2.0], [0.0, 0.0, 1.0]])


@pytest.mark.parametrize("c2w, k", [(C2W, K), (AXIS_C2W, AXIS_K)])
def test_ray_grid_bounds_match_dense_walk(c2w, k):
    z0, z1, hit = (np.asarray(a) for a in bounds_jit(GRID, f32(k), f32(c2w), image_size=(H, W),
                                                     near=NEAR, far=FAR))
    ref, step = dense_bounds(GRID, k, c2w, H, W, NEAR, FAR)
    ref_hit = ~np.isnan(ref[..., 0])
    assert ref_hit.any() and (~ref_hit).any()
    np.testing.assert_array_equal(hit, ref_hit)
    tol = step + 1e-5
    # The exact entry (exit) lies within one step before the walk's first (after its last) inside step.
    assert np.all(np.abs(z0[ref_hit] - ref[ref_hit, 0]) <= tol)
    assert np.all(np.abs(z1[ref_hit] - ref[ref_hit, 1]) <= tol)
    assert np.all(z0[~hit] == np.float32(NEAR)) and np.all(z1[~hit] == np.float32(FAR))
    assert np.all((z0 >= np.float32(NEAR)) & (z1 <= np.float32(FAR)) & (z0 <= z1))


# --------------------------------------------------------------------------------------------------
# sample_frustum


def test_sample_frustum_matches_loop_exhaustive_and_clipped():
    d_n = 4
    frustum, depths = frustum_jit(VOLUME, GRID, f32(K), f32(C2W), image_size=(H, W), num_depth=d_n,
                                  near=NEAR, far=FAR)
    np.testing.assert_allclose(np.asarray(depths), np.linspace(NEAR, FAR, d_n), rtol=1e-6)
    ref = ref_frustum(VOLUME.astype(np.float64), K, C2W, GRID.center, GRID.side, exhaustive_depths(d_n))
    assert np.abs(ref).max() > 0.1
    np.testing.assert_allclose(np.asarray(frustum), ref, atol=1e-5)

    clipped, cdepths = frustum_jit(VOLUME, GRID, f32(K), f32(C2W), image_size=(H, W), num_depth=d_n,
                                   near=NEAR, far=FAR, clip_to_grid=True)
    z0, z1, hit = (np.asarray(a) for a in bounds_jit(GRID, f32(K), f32(C2W), image_size=(H, W),
                                                     near=NEAR, far=FAR))
    cdepths = np.asarray(cdepths)
    assert cdepths.shape == (d_n, H, W)
    want_depths = z0[None] + np.linspace(0, 1, d_n)[:, None, None] * (z1 - z0)[None]
    np.testing.assert_allclose(cdepths, want_depths, atol=1e-5)
    ref = ref_frustum(VOLUME.astype(np.float64), K, C2W, GRID.center, GRID.side, cdepths.astype(np.float64))
    np.testing.assert_allclose(np.asarray(clipped), ref, atol=1e-5)


def test_clipping_loses_nothing_and_equals_exhaustive_inside_the_grid():
    d_n = 24
    args = (VOLUME, GRID, f32(K), f32(C2W))
    kw = dict(image_size=(H, W), num_depth=d_n, near=NEAR, far=FAR)
    full, _ = frustum_jit(*args, **kw)
    clipped, _ = frustum_jit(*args, **kw, clip_to_grid=True)
    z0, z1, hit = (np.asarray(a) for a in bounds_jit(GRID, f32(K), f32(C2W), image_size=(H, W),
                                                     near=NEAR, far=FAR))
    z = np.linspace(NEAR, FAR, d_n)[:, None, None]
    outside = (z < z0[None] - 1e-4) | (z > z1[None] + 1e-4) | ~hit[None]
    assert outside.mean() > 0.2  # the exhaustive frustum spends many samples outside the grid ...
    assert np.all(np.asarray(full)[outside] == 0.0)  # ... and every one of them reads exactly zero
    assert np.all(np.asarray(clipped)[:, ~hit] == 0.0)
    assert np.all((z1 - z0)[hit] <= FAR - NEAR)  # so the clipped samples are at least as dense

    # A camera inside the grid with a short [near, far]: every ray stays in the grid, nothing to clip.
    c2w = camera.look_at((0.2, -0.1, 0.1), (1.0, 0.5, 0.3))
    kw = dict(image_size=(H, W), num_depth=5, near=0.05, far=0.3)
    a, da = frustum_jit(VOLUME, GRID, f32(K), f32(c2w), **kw)
    b, db = frustum_jit(VOLUME, GRID, f32(K), f32(c2w), **kw, clip_to_grid=True)
    np.testing.assert_allclose(np.asarray(db), np.broadcast_to(np.asarray(da)[:, None, None], (5, H, W)), atol=1e-7)
    np.testing.assert_allclose(np.asarray(b), np.asarray(a), atol=1e-6)


# --------------------------------------------------------------------------------------------------
# Occupancy


def test_occupancy_skipping_equals_exhaustive():
    rng = np.random.default_rng(4)
    occ = rng.uniform(size=(R, R, R)) < 0.15
    vol = (VOLUME * occ[..., None]).astype(np.float32)  # zero on every unoccupied voxel
    d_n = 6
    kw = dict(image_size=(H, W), num_depth=d_n, near=NEAR, far=FAR)
    args = (vol, GRID, f32(K), f32(C2W))
    full, _ = frustum_jit(*args, **kw)
    full = np.asarray(full)

    touches = np.asarray(occupied_jit(occ, GRID, f32(K), f32(C2W), **kw))
    ref_touch = np.zeros((d_n, H, W), bool)
    zs = np.linspace(NEAR, FAR, d_n)
    for d in range(d_n):
        for i in range(H):
            for j in range(W):
                p = ref_sample_index(K, C2W, GRID.center, GRID.side, R, i, j, zs[d])
                ref_touch[d, i, j] = ref_taps_occupied(occ, p)
    np.testing.assert_array_equal(touches, ref_touch)
    count = int(touches.sum())
    assert 0 < count < 0.8 * touches.size
    assert np.all(full[~touches] == 0.0)

    masked, _ = frustum_jit(*args, **kw, occupancy=occ)
    np.testing.assert_allclose(np.asarray(masked), full, atol=1e-6)
    compact, _ = frustum_jit(*args, **kw, occupancy=occ, max_samples=count)
    np.testing.assert_allclose(np.asarray(compact), full, atol=1e-6)

    # A budget below the count keeps the first samples in (plane, row, column) order, zeros the rest.
    budget = count // 2
    short, _ = frustum_jit(*args, **kw, occupancy=occ, max_samples=budget)
    order = np.cumsum(ref_touch.reshape(-1)).reshape(ref_touch.shape)
    kept = ref_touch & (order <= budget)
    np.testing.assert_allclose(np.asarray(short)[kept], full[kept], atol=1e-6)
    assert np.all(np.asarray(short)[~kept] == 0.0)

    # With clipping too: the same as clipping alone.
    clip_only, _ = frustum_jit(*args, **kw, clip_to_grid=True)
    both, _ = frustum_jit(*args, **kw, clip_to_grid=True, occupancy=occ, max_samples=touches.size)
    np.testing.assert_allclose(np.asarray(both), np.asarray(clip_only), atol=1e-6)

    # The compacted path's gradient is the exhaustive one restricted to the samples it reads.
    weight = np.arange(full.size, dtype=np.float32).reshape(full.shape) / full.size

    def loss(v, wgt, **extra):
        f, _ = vx.sample_frustum(v, GRID, f32(K), f32(C2W), **kw, **extra)
        return jnp.sum(f * wgt)

    g_compact = jax.jit(jax.grad(lambda v: loss(v, f32(weight), occupancy=occ, max_samples=count)))(f32(vol))
    g_ref = jax.jit(jax.grad(lambda v: loss(v, f32(weight * touches[..., None]))))(f32(vol))
    assert np.abs(np.asarray(g_ref)).max() > 0
    np.testing.assert_allclose(np.asarray(g_compact), np.asarray(g_ref), atol=1e-5)


# --------------------------------------------------------------------------------------------------
# composite_depth


def test_composite_depth_matches_loop():
    rng = np.random.default_rng(5)
    d_n = 5
    frustum = rng.uniform(-1, 1, (d_n, 3, 4, 2)).astype(np.float32)
    logits = rng.normal(0, 3, (d_n, 3, 4)).astype(np.float32)
    plane_depths = np.linspace(0.5, 2.5, d_n).astype(np.float32)
    ray_depths = np.sort(rng.uniform(0.5, 2.5, (d_n, 3, 4)), axis=0).astype(np.float32)
    for depths in (plane_depths, ray_depths):
        for mode in vx.COMPOSITE_MODES:
            feats, depth = composite_jit(frustum, logits, depths, mode=mode)
            ref_f, ref_d = ref_composite(frustum.astype(np.float64), logits.astype(np.float64),
                                         depths.astype(np.float64), mode)
            np.testing.assert_allclose(np.asarray(feats), ref_f, atol=1e-5, err_msg=mode)
            np.testing.assert_allclose(np.asarray(depth), ref_d, atol=1e-5, err_msg=mode)


def weights_of(logits, mode):
    """The per-plane weights, read off by compositing one-hot features (F_d = e_d)."""
    d_n = logits.shape[0]
    onehot = jnp.broadcast_to(jnp.eye(d_n, dtype=logits.dtype).reshape((d_n,) + (1,) * (logits.ndim - 1) + (d_n,)),
                              logits.shape + (d_n,))
    feats, _ = composite_jit(onehot, logits, jnp.linspace(1.0, 2.0, d_n, dtype=logits.dtype), mode=mode)
    return np.moveaxis(np.asarray(feats), -1, 0)


def test_composite_numerics_huge_logits_weight_sums_and_depth_range():
    rng = np.random.default_rng(6)
    d_n = 8
    big = np.float32(3e38)
    huge = np.stack([rng.normal(0, 1, (4, 5)) * s for s in (1e30, 1e4, 1.0, -1e30, 50, 1e30, 3e38, -3e38)])
    huge = np.clip(huge, -big, big).astype(np.float32)
    huge[:, 0, 0] = 1e30  # ties at a huge value
    huge[:, 0, 1] = -1e30
    # softmax: finite, and equal to the loop's max-subtracted softmax.
    w = weights_of(f32(huge), "softmax")
    assert np.all(np.isfinite(w))
    ref_f, _ = ref_composite(np.broadcast_to(np.eye(d_n).reshape(d_n, 1, 1, d_n), (d_n, 4, 5, d_n)),
                             huge.astype(np.float64), np.linspace(1.0, 2.0, d_n), "softmax")
    np.testing.assert_allclose(np.moveaxis(w, 0, -1), ref_f, atol=1e-6)
    np.testing.assert_allclose(w.sum(0), 1.0, atol=1e-6)

    frustum = f32(rng.uniform(-1, 1, (d_n, 4, 5, 2)))
    depths = np.sort(rng.uniform(0.3, 7.0, (d_n, 4, 5)), axis=0).astype(np.float32)
    near, far = depths.min(0), depths.max(0)
    for scale in (0.3, 3.0, 30.0, 1e4):
        logits = f32(rng.normal(0, scale, (d_n, 4, 5)) + rng.uniform(-2, 2))
        for logit_set in (logits, f32(huge)):
            wo = weights_of(logit_set, "opacity")
            assert np.all(wo >= 0) and np.all(wo.sum(0) <= 1.0 + 1e-6)  # opacity: Σ_d w_d <= 1 on every ray
            for mode in vx.COMPOSITE_MODES:
                feats, depth = composite_jit(frustum, logit_set, f32(depths), mode=mode)
                depth = np.asarray(depth)
                assert np.all(np.isfinite(np.asarray(feats))) and np.all(np.isfinite(depth))
                live = depth != 0
                assert np.all(live) or mode == "opacity"
                tol = 1e-5 * far
                assert np.all((depth[live] >= near[live] - tol[live]) & (depth[live] <= far[live] + tol[live])), mode

    # Opacity running sums that cross 1 exactly where the loop says, and rays with no opacity at all.
    logits = np.full((d_n, 1, 3), -1e4, np.float32)
    logits[2:, 0, 1] = 1e4          # fully opaque from plane 2: all weight on plane 2
    logits[:, 0, 2] = 0.0           # σ = 1/2 on each plane: weights 1/2, 1/2, 0, ...
    wo = weights_of(f32(logits), "opacity")
    np.testing.assert_allclose(wo[:, 0, 0], 0.0, atol=1e-30)
    np.testing.assert_allclose(wo[:, 0, 1], np.eye(d_n)[2], atol=1e-6)
    np.testing.assert_allclose(wo[:, 0, 2], [0.5, 0.5] + [0.0] * (d_n - 2), atol=1e-6)
    _, depth = composite_jit(frustum[:, :1, :3], f32(logits), jnp.linspace(1.0, 2.0, d_n), mode="opacity")
    np.testing.assert_allclose(np.asarray(depth)[0], [0.0, 1.0 + 2 / (d_n - 1), 1.0 + 0.5 / (d_n - 1)], atol=1e-6)

    # Gradients stay finite at every one of these extremes.
    def total(l, f, mode):
        return sum(jnp.sum(o) for o in vx.composite_depth(f, l, f32(depths[:, :2, :3]), mode=mode))

    grads = jax.jit(lambda l, f: [jax.grad(total, argnums=(0, 1))(l, f, m) for m in vx.COMPOSITE_MODES])
    for g in grads(f32(np.concatenate([logits, huge[:, :1, :3]], axis=1)), frustum[:, :2, :3]):
        assert all(np.all(np.isfinite(np.asarray(x))) for x in g)


# --------------------------------------------------------------------------------------------------
# Gradients


def test_gradients_finite_and_zero_for_rays_missing_the_grid():
    # The grid is behind the first camera and beside the second: no ray meets it.
    away = camera.look_at((3.0, 0.0, 0.0), (6.0, 0.0, 0.0))
    beside = camera.look_at((0.0, 6.0, 0.0), (3.0, 6.0, 1.0))
    occ = np.ones((R, R, R), bool)

    @jax.jit
    def grads(vol, c2w, k):
        def loss(vol, c2w_t, k, clip):
            pose = c2w.at[:3, 3].add(c2w_t)
            skip = dict(occupancy=occ, max_samples=32) if clip else {}
            f, d = vx.sample_frustum(vol, GRID, k, pose, image_size=(H, W), num_depth=4, near=0.5, far=2.0,
                                     clip_to_grid=clip, **skip)
            total = jnp.zeros(())
            for mode in vx.COMPOSITE_MODES:
                feats, depth = vx.composite_depth(f, 10.0 * f[..., 0], d, mode=mode)
                total = total + jnp.sum(feats ** 2) + jnp.sum(depth)
            return total

        return [jax.grad(loss, argnums=(0, 1, 2))(vol, jnp.zeros(3), k, clip) for clip in (False, True)]

    for c2w in (away, beside):
        for g in grads(f32(VOLUME), f32(c2w), f32(K)):
            assert all(np.all(np.isfinite(np.asarray(x))) for x in g)
            assert np.all(np.asarray(g[0]) == 0.0)  # no sample touches the volume
    feat = f32(np.random.default_rng(7).uniform(size=(H, W, 2)))
    g = jax.jit(jax.grad(lambda f, t: jnp.sum(vx.lift(f, f32(K), f32(away).at[:3, 3].add(t), GRID)[0]),
                         argnums=(0, 1)))(feat, jnp.zeros(3))
    assert all(np.all(np.asarray(x) == 0.0) for x in g)  # grid behind the camera: nothing hit


def test_finite_differences():
    """Central differences along random directions against the VJP, in float64, for every op at once
    (one compilation for the outputs and their VJP): <ct, (f(x + εt) - f(x - εt)) / 2ε> = <vjp(ct), t>,
    checked for each output separately by zeroing the cotangent of the others."""
    rng = np.random.default_rng(8)
    with jax.enable_x64(True):
        vol = jnp.asarray(VOLUME, jnp.float64)
        k = jnp.asarray(K, jnp.float64)
        pose = jnp.asarray(C2W, jnp.float64)
        kw = dict(image_size=(H, W), num_depth=5, near=NEAR, far=FAR)

        def outputs(p):
            pts, feat, t, fx, v, scale, angle, shift = p
            out = {"lift": vx.lift(feat, k.at[0, 0].set(fx), pose.at[:3, 3].add(t), GRID)[0],
                   "trilinear": vx.trilinear_sample(v, pts)}
            f, d = vx.sample_frustum(v, GRID, k, pose.at[:3, 3].add(t), **kw)
            for mode in vx.COMPOSITE_MODES:
                out[mode] = vx.composite_depth(f, scale * f[..., 0], d, mode=mode)
            c, s = jnp.cos(angle), jnp.sin(angle)
            rot = jnp.stack([jnp.stack([c, -s, 0.0 * c]), jnp.stack([s, c, 0.0 * c]), jnp.eye(3, dtype=c.dtype)[2]])
            m = jnp.eye(4, dtype=c.dtype).at[:3, :3].set(rot).at[:3, 3].set(shift)
            out["transform_volume"] = vx.transform_volume(v, GRID, m)
            return out

        params = (jnp.asarray(rng.uniform(-0.9, 4.9, (6, 3))), jnp.asarray(rng.uniform(-1, 1, (H, W, 2))),
                  jnp.asarray([0.01, -0.02, 0.03]), jnp.asarray(8.0), vol, jnp.asarray(2.5), jnp.asarray(0.3),
                  jnp.asarray([0.05, -0.1, 0.02]))
        @jax.jit
        def value_and_vjp(p, ct):  # outputs and VJP from one compilation
            out, pull = jax.vjp(outputs, p)
            return out, pull(ct)[0]

        # NumPy float64 throughout (no weak types), so that every call hits the one compilation
        params = tuple(np.asarray(a, np.float64) for a in params)
        zero_ct = jax.tree_util.tree_map(lambda o: np.zeros(o.shape), jax.eval_shape(outputs, params))
        f = lambda p: value_and_vjp(p, zero_ct)[0]  # noqa: E731
        vjp = lambda p, ct: value_and_vjp(p, ct)[1]  # noqa: E731
        out = f(params)
        eps = 1e-6
        for _ in range(2):
            tangent = tuple(rng.normal(size=np.shape(a)) for a in params)
            plus = f(tuple(np.asarray(a) + eps * t for a, t in zip(params, tangent)))
            minus = f(tuple(np.asarray(a) - eps * t for a, t in zip(params, tangent)))
            for name in out:  # (host-side sums: no compilation per dot product)
                ct = jax.tree_util.tree_map(lambda o: np.zeros(o.shape), out)
                ct[name] = jax.tree_util.tree_map(lambda o: rng.normal(size=o.shape), out[name])
                analytic = sum(float(np.vdot(np.asarray(g), np.asarray(t))) for g, t in zip(vjp(params, ct), tangent))
                numeric = sum(float(np.vdot(c, (np.asarray(p) - np.asarray(m)) / (2 * eps))) for c, p, m in zip(
                    *(jax.tree_util.tree_leaves(x[name]) for x in (ct, plus, minus))))
                assert abs(numeric) > 1e-3, name
                np.testing.assert_allclose(analytic, numeric, rtol=1e-6, err_msg=name)


# --------------------------------------------------------------------------------------------------
# Rigid resampling


def test_transform_volume_matches_loop_and_exact_permutations():
    rng = np.random.default_rng(9)
    rot = camera.rotation_matrix(rng.uniform(-1, 1, 3))
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = rot, rng.uniform(-0.3, 0.3, 3)
    out_grid = vx.VoxelGrid(center=(0.0, 0.1, -0.1), side=2.0, resolution=4)
    transform = jax.jit(vx.transform_volume, static_argnames=("grid", "out_grid"))
    got = np.asarray(transform(VOLUME, GRID, f32(m), out_grid=out_grid))
    inv = np.linalg.inv(m)
    ref = np.zeros((4, 4, 4, 3))
    lower_out = ref_lower(out_grid.center, out_grid.side)
    for i in range(4):
        for j in range(4):
            for l in range(4):
                p = lower_out + (np.array([i, j, l]) + 0.5) * out_grid.voxel_size
                q = inv[:3, :3] @ p + inv[:3, 3]
                ref[i, j, l] = ref_trilinear(VOLUME.astype(np.float64), (q - ref_lower(GRID.center, GRID.side)) / GRID.voxel_size - 0.5)
    assert np.abs(ref).max() > 0.1
    np.testing.assert_allclose(got, ref, atol=1e-5)

    np.testing.assert_allclose(np.asarray(transform(VOLUME, GRID, f32(np.eye(4)))), VOLUME, atol=1e-6)
    # 90° about z through the grid's centre permutes voxels exactly like np.rot90 over (x, y).
    c = np.array(GRID.center)
    rz = np.eye(4)
    rz[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    rz[:3, 3] = c - rz[:3, :3] @ c
    np.testing.assert_allclose(np.asarray(transform(VOLUME, GRID, f32(rz))), np.rot90(VOLUME, 1, axes=(0, 1)),
                               atol=1e-5)
    # One voxel along +x: content shifts up one index and zeros enter at i = 0.
    shift = np.eye(4)
    shift[0, 3] = GRID.voxel_size
    moved = np.asarray(transform(VOLUME, GRID, f32(shift)))
    np.testing.assert_allclose(moved[1:], VOLUME[:-1], atol=1e-5)
    np.testing.assert_allclose(moved[0], 0.0, atol=1e-5)


# --------------------------------------------------------------------------------------------------
# vmap, jit, dtypes, errors


def test_vmap_equals_loop_and_no_recompilation():
    rng = np.random.default_rng(10)
    poses = np.stack([camera.look_at(e, (0.05, -0.1, 0.0)) for e in ((2.2, 1.3, 1.7), (-1.9, 1.6, 1.2), (0.4, -2.5, 1.9))])
    feats = rng.uniform(-1, 1, (3, H, W, 2)).astype(np.float32)
    vols = rng.uniform(-1, 1, (3, R, R, R, 2)).astype(np.float32)
    traces = []

    @jax.jit
    def view(feat, vol, pose):
        traces.append(1)
        lifted, hit = vx.lift(feat, f32(K), pose, GRID)
        f, d = vx.sample_frustum(vol + lifted, GRID, f32(K), pose, image_size=(H, W), num_depth=4, near=NEAR,
                                 far=FAR, clip_to_grid=True)
        return vx.composite_depth(f, f[..., 0], d, mode="opacity") + (hit,)

    batched = jax.jit(jax.vmap(view))(f32(feats), f32(vols), f32(poses))
    looped = [view(f32(feats[0]), f32(vols[0]), f32(poses[0]))]
    n_traces = len(traces)
    looped += [view(f32(feats[b]), f32(vols[b]), f32(poses[b])) for b in (1, 2)]
    assert len(traces) == n_traces  # new values, same shapes: no new trace
    for out, name in zip(range(3), ("features", "depth", "hit")):
        np.testing.assert_allclose(np.asarray(batched[out]), np.stack([np.asarray(x[out]) for x in looped]),
                                   atol=1e-6, err_msg=name)
    assert view._cache_size() == 1


def test_bfloat16_runs_and_stays_close():
    vol = jnp.asarray(VOLUME, jnp.bfloat16)
    f, d = frustum_jit(vol, GRID, jnp.asarray(K, jnp.bfloat16), jnp.asarray(C2W, jnp.bfloat16), image_size=(H, W),
                       num_depth=8, near=NEAR, far=FAR, clip_to_grid=True)
    assert f.dtype == jnp.bfloat16
    feats, depth = composite_jit(f, 4 * f[..., 0], d, mode="opacity")
    f32_f, f32_d = frustum_jit(VOLUME, GRID, f32(K), f32(C2W), image_size=(H, W), num_depth=8, near=NEAR, far=FAR,
                               clip_to_grid=True)
    ref, ref_d = composite_jit(f32_f, 4 * f32_f[..., 0], f32_d, mode="opacity")
    assert np.all(np.isfinite(np.asarray(feats, np.float32)))
    np.testing.assert_allclose(np.asarray(feats, np.float32), np.asarray(ref), atol=0.1)


def test_bad_input_raises_value_error_naming_the_argument():
    feat = np.zeros((H, W, 2), np.float32)
    kw = dict(image_size=(H, W), num_depth=4, near=NEAR, far=FAR)
    bad_pose = C2W.copy()
    bad_pose[0, 0] = 3.0
    cases = [
        (lambda: vx.lift(feat[0], K, C2W, GRID), "features"),
        (lambda: vx.lift(feat, K[:2], C2W, GRID), "intrinsics"),
        (lambda: vx.lift(feat, K, bad_pose, GRID), "c2w"),
        (lambda: vx.lift(feat, K, C2W, (0, 1, 4)), "grid"),
        (lambda: vx.sample_frustum(VOLUME[:4], GRID, K, C2W, **kw), "volume"),
        (lambda: vx.sample_frustum(VOLUME, GRID, K, C2W, **{**kw, "image_size": (0, 3)}), "image_size"),
        (lambda: vx.sample_frustum(VOLUME, GRID, K, C2W, **{**kw, "num_depth": 0}), "num_depth"),
        (lambda: vx.sample_frustum(VOLUME, GRID, K, C2W, **{**kw, "near": 2.0, "far": 1.0}), "near"),
        (lambda: vx.sample_frustum(VOLUME, GRID, K, C2W, **kw, occupancy=np.ones((R, R, 2), bool)), "occupancy"),
        (lambda: vx.sample_frustum(VOLUME, GRID, K, C2W, **kw, occupancy=np.ones((R, R, R))), "occupancy"),
        (lambda: vx.sample_frustum(VOLUME, GRID, K, C2W, **kw, max_samples=8), "max_samples"),
        (lambda: vx.sample_frustum(VOLUME, GRID, K, C2W, **kw, occupancy=np.ones((R, R, R), bool), max_samples=0),
         "max_samples"),
        (lambda: vx.composite_depth(np.zeros((4, 2, 2, 1)), np.zeros((4, 2, 2)), np.zeros(4), mode="mean"), "mode"),
        (lambda: vx.composite_depth(np.zeros((4, 2, 2, 1)), np.zeros((4, 2, 3)), np.zeros(4), mode="sum"), "logits"),
        (lambda: vx.composite_depth(np.zeros((4, 2, 2, 1)), np.zeros((4, 2, 2)), np.zeros(3), mode="sum"), "depths"),
        (lambda: vx.transform_volume(VOLUME, GRID, bad_pose), "new_from_old"),
        (lambda: vx.transform_volume(VOLUME, GRID, np.eye(4), out_grid=4), "out_grid"),
        (lambda: vx.trilinear_sample(VOLUME, np.zeros((2, 2))), "coords"),
        (lambda: vx.bilinear_sample(feat, np.zeros((2, 3))), "uv"),
    ]
    for fn, name in cases:
        with pytest.raises(ValueError, match=name):
            fn()
