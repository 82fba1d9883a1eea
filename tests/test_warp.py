"""Tests of `nvs_jax.render.warp` against naive NumPy loops, kornia and rendered geometry.

The NumPy references below are deliberately plain (Python loops over pixels, float64, a general
inverse of K) and share no code with the implementation. Comparisons at 1e-5 or tighter run under
``jax.enable_x64`` so that float32 rounding of sampling coordinates (which a random, per-pixel
texture amplifies) does not hide real differences; float32 runs are checked separately.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nvs_jax import camera
from nvs_jax.render import warp

# --------------------------------------------------------------------------------------------------
# Naive references


def ref_bilinear(img, u, v):
    """img [H, W, C] sampled at (u, v) with integer pixel centres; taps outside count as 0."""
    h, w, c = img.shape
    out = np.zeros(c)
    if not (np.isfinite(u) and np.isfinite(v)):
        return out
    j0, i0 = math.floor(u), math.floor(v)
    for i, wi in ((i0, 1.0 - (v - i0)), (i0 + 1, v - i0)):
        for j, wj in ((j0, 1.0 - (u - j0)), (j0 + 1, u - j0)):
            if 0 <= i < h and 0 <= j < w:
                out += wi * wj * img[i, j]
    return out


def ref_lift(k, j, i, d):
    return d * (np.linalg.inv(k) @ np.array([j, i, 1.0]))


def ref_backward_warp(src, depth, k, t, near=1e-2, k_src=None):
    k_src = k if k_src is None else k_src
    hs, ws, c = src.shape
    h, w = depth.shape
    out = np.zeros((h, w, c))
    valid = np.zeros((h, w), bool)
    for i in range(h):
        for j in range(w):
            d = depth[i, j]
            if not (np.isfinite(d) and d > 0):
                continue
            q = t[:3, :3] @ ref_lift(k, j, i, d) + t[:3, 3]
            if not np.all(np.isfinite(q)) or q[2] <= near:
                continue
            p = k_src @ q
            u, v = p[0] / p[2], p[1] / p[2]
            if 0 <= u <= ws - 1 and 0 <= v <= hs - 1:
                valid[i, j] = True
                out[i, j] = ref_bilinear(src, u, v)
    return out, valid


def ref_project_depth(depth, k, t):
    h, w = depth.shape
    out = np.zeros((h, w))
    for i in range(h):
        for j in range(w):
            if np.isfinite(depth[i, j]) and depth[i, j] > 0:
                out[i, j] = (t[:3, :3] @ ref_lift(k, j, i, depth[i, j]) + t[:3, 3])[2]
    return out


def ref_direction(rgb_a, d_a, rgb_b, d_b, k, c2w_a, c2w_b, occlusion_aware, tol=1e-2, near=1e-2):
    h, w, c = rgb_a.shape
    t = np.linalg.inv(c2w_b) @ c2w_a
    s_rgb = s_d = 0.0
    n = 0
    for i in range(h):
        for j in range(w):
            if not d_a[i, j] > 0:
                continue
            q = t[:3, :3] @ ref_lift(k, j, i, d_a[i, j]) + t[:3, 3]
            if q[2] <= near:
                continue
            p = k @ q
            u, v = p[0] / p[2], p[1] / p[2]
            if not (0 <= u <= w - 1 and 0 <= v <= h - 1):
                continue
            col = ref_bilinear(rgb_b, u, v)
            dep = ref_bilinear(d_b[..., None], u, v)[0]
            if occlusion_aware and q[2] > dep * (1 + tol):
                continue
            n += 1
            s_rgb += np.mean(np.abs(rgb_a[i, j] - col))
            s_d += abs(q[2] - dep)
    return s_rgb / max(n, 1), s_d / max(n, 1), n


def ref_loss(rgb1, d1, rgb2, d2, k, c2w1, c2w2, occlusion_aware, depth_weight):
    r12, e12, _ = ref_direction(rgb1, d1, rgb2, d2, k, c2w1, c2w2, occlusion_aware)
    r21, e21, _ = ref_direction(rgb2, d2, rgb1, d1, k, c2w2, c2w1, occlusion_aware)
    return r12 + r21 + depth_weight * (e12 + e21)


def ref_zbuffer(depth, k, t, size, near=1e-2):
    h, w = size
    zbuf = np.full((h, w), np.inf)
    for i in range(depth.shape[0]):
        for j in range(depth.shape[1]):
            if not depth[i, j] > 0:
                continue
            q = t[:3, :3] @ ref_lift(k, j, i, depth[i, j]) + t[:3, 3]
            if q[2] <= near:
                continue
            p = k @ q
            jj, ii = math.floor(p[0] / p[2] + 0.5), math.floor(p[1] / p[2] + 0.5)
            if 0 <= ii < h and 0 <= jj < w:
                zbuf[ii, jj] = min(zbuf[ii, jj], q[2])
    return np.where(np.isfinite(zbuf), zbuf, 0.0)


def ref_dilate(mask):
    h, w = mask.shape
    out = np.zeros_like(mask)
    for i in range(h):
        for j in range(w):
            out[i, j] = any(mask[a, b] for a in range(max(i - 1, 0), min(i + 2, h))
                            for b in range(max(j - 1, 0), min(j + 2, w)))
    return out


def ref_floor_penalty(depth, d_min):
    flat = depth.reshape(-1, *depth.shape[-2:])
    totals = []
    for img in flat:
        s = 0.0
        for x in img.ravel():
            s += max(0.0, d_min - x) ** 2
        totals.append(s)
    return float(np.mean(totals))


# --------------------------------------------------------------------------------------------------
# Test data


H, W = 9, 13  # non-square on purpose


def intrinsics(h=H, w=W, skew=0.0):
    return np.array([[1.1 * w, skew, (w - 1) / 2 + 0.3], [0.0, 0.9 * w, (h - 1) / 2 - 0.2], [0.0, 0.0, 1.0]])


def rigid(rng, max_deg=12.0, max_t=0.25):
    t = np.eye(4)
    t[:3, :3] = camera.rotation_matrix(np.deg2rad(rng.uniform(-max_deg, max_deg, 3)))
    t[:3, 3] = rng.uniform(-max_t, max_t, 3)
    return t


def random_depth(rng, h=H, w=W, lo=1.0, hi=3.0, holes=0.15):
    d = rng.uniform(lo, hi, (h, w))
    d[rng.uniform(size=(h, w)) < holes] = 0.0
    return d


ROT_Y_180 = np.diag([-1.0, 1.0, -1.0, 1.0])  # every point in front of the target lands behind the source

# One jitted entry point per function, shared by the tests so that each shape compiles once.
WARP = jax.jit(warp.backward_warp)
PROJ = jax.jit(warp.project_depth)
_TERMS = jax.jit(warp.rgbd_consistency_terms)  # occlusion_aware and depth_weight are traced: no recompiling


def TERMS(*args, occlusion_aware=True, depth_weight=1.0):  # noqa: N802
    """`_TERMS` always called with the same keywords, so that one compilation per shape serves all tests."""
    return _TERMS(*args, occlusion_aware=occlusion_aware, depth_weight=depth_weight)
ZBUF = jax.jit(warp.splat_depth_zbuffer, static_argnums=3)
VIS = jax.jit(warp.visibility_mask, static_argnums=3)
LOSS_TRACES = []


def _counted_loss(*args):
    LOSS_TRACES.append(1)  # runs once per trace, not per call
    return warp.rgbd_consistency_loss(*args)


LOSS_VG = jax.jit(jax.value_and_grad(_counted_loss, argnums=(0, 1, 2, 3, 5, 6)))
ZBUF_VIS = jax.jit(lambda d, k, t, size: (warp.splat_depth_zbuffer(d, k, t, size), warp.visibility_mask(d, k, t, size)),
                   static_argnums=3)


# --------------------------------------------------------------------------------------------------
# Bilinear sampling


def test_bilinear_sample_matches_reference():
    rng = np.random.default_rng(0)
    img = rng.uniform(size=(H, W, 2))
    uv = np.concatenate([
        rng.uniform(-2.5, [W + 1.5, H + 1.5], (40, 2)),  # inside, in the fading border, far outside
        np.array([[0.0, 0.0], [W - 1.0, H - 1.0], [3.0, 4.0], [-1.0, 2.0], [2.0, H - 0.5], [-0.5, -0.5]]),
        np.array([[np.nan, 1.0], [np.inf, 2.0], [1.0, -np.inf], [1e30, 1e30]]),
    ])
    with jax.enable_x64(True):
        got = np.asarray(jax.jit(warp.bilinear_sample)(img, uv))
    want = np.stack([ref_bilinear(img, u, v) for u, v in uv])
    np.testing.assert_allclose(got, want, atol=1e-12)
    # Zero padding fades over the last pixel: half a pixel outside keeps half the border value.
    assert got[-5, 0] == pytest.approx(0.25 * img[0, 0, 0])


def test_bilinear_coordinate_gradient_is_forward_difference_at_integers():
    rng = np.random.default_rng(1)
    img = rng.uniform(size=(H, W, 1)).astype(np.float32)

    def f(uv):
        return warp.bilinear_sample(img, uv)[0, 0]

    g = jax.jit(jax.grad(f))
    for j, i in [(3, 4), (0, 0), (W - 2, H - 2)]:
        du, dv = np.asarray(g(jnp.array([[j, i]], jnp.float32)))[0]
        assert du == pytest.approx(img[i, j + 1, 0] - img[i, j, 0], abs=1e-6)
        assert dv == pytest.approx(img[i + 1, j, 0] - img[i, j, 0], abs=1e-6)
        assert du != 0.0 and dv != 0.0
    # At the last column the right-hand tap is padding: the derivative is 0 - img.
    du, _ = np.asarray(g(jnp.array([[W - 1.0, 2.0]], jnp.float32)))[0]
    assert du == pytest.approx(-img[2, W - 1, 0], abs=1e-6)
    # Further than one pixel outside: value and gradient exactly 0.
    assert np.all(np.asarray(g(jnp.array([[-1.5, 2.0]], jnp.float32))) == 0.0)


# --------------------------------------------------------------------------------------------------
# backward_warp and project_depth against the references


def warp_cases():
    rng = np.random.default_rng(2)
    src = rng.uniform(size=(H, W, 3))
    depth = random_depth(rng)
    depth[0, 0], depth[0, 1], depth[1, 0], depth[1, 1] = -1.0, np.nan, np.inf, 1e-3
    return [
        (src, depth, intrinsics(skew=0.4), rigid(rng), None),
        (src, depth, intrinsics(), rigid(rng, 40.0, 1.5), None),  # many points leave the image or go behind
        (src, depth, intrinsics(), ROT_Y_180, None),
        (rng.uniform(size=(7, 17, 2)), depth, intrinsics(), rigid(rng), intrinsics(7, 17)),  # other source size
    ]


def test_backward_warp_and_project_depth_match_reference():
    f = jax.jit(lambda s, d, k, t, ks: warp.backward_warp(s, d, k, t, src_intrinsics=ks))
    pd = PROJ
    for src, depth, k, t, ks in warp_cases():
        want, want_valid = ref_backward_warp(src, depth, k, t, k_src=ks)
        with jax.enable_x64(True):
            got, valid = f(src, depth, k, t, k if ks is None else ks)
            proj = pd(depth, k, t)
        np.testing.assert_array_equal(np.asarray(valid), want_valid)
        np.testing.assert_allclose(np.asarray(got), want, atol=1e-9)
        finite = np.isfinite(depth)
        np.testing.assert_allclose(np.asarray(proj)[finite], ref_project_depth(depth, k, t)[finite], atol=1e-9)
        assert np.all(np.asarray(proj)[~finite] == 0.0)
        # float32: same mask, values at float32 rounding of the coordinates.
        got32, valid32 = f(*(None if a is None else np.asarray(a, np.float32) for a in (src, depth, k, t)),
                           np.asarray(k if ks is None else ks, np.float32))
        both = np.asarray(valid32) & want_valid
        assert both.sum() >= 0.98 * want_valid.sum()
        np.testing.assert_allclose(np.asarray(got32)[both], want[both], atol=2e-4)


def test_identity_warp_is_exact():
    rng = np.random.default_rng(3)
    src = rng.uniform(size=(H, W, 3)).astype(np.float32)
    depth = random_depth(rng).astype(np.float32)
    got, valid = WARP(src, depth, intrinsics().astype(np.float32), np.eye(4, dtype=np.float32))
    np.testing.assert_array_equal(np.asarray(valid), depth > 0)
    np.testing.assert_array_equal(np.asarray(got), np.where((depth > 0)[..., None], src, 0.0))


# --------------------------------------------------------------------------------------------------
# kornia as an independent reference


def _kornia(src, depth, k, t, dtype):
    torch = pytest.importorskip("torch")
    kornia = pytest.importorskip("kornia")
    assert kornia.__version__ == "0.9.2", "pin: warp_frame_depth's z-divide differs between versions"
    from kornia.geometry.camera.perspective import project_points
    from kornia.geometry.depth import depth_to_3d_v2, warp_frame_depth
    from kornia.geometry.linalg import transform_points

    tt = lambda a: torch.as_tensor(np.asarray(a), dtype=dtype)  # noqa: E731
    out = warp_frame_depth(tt(src).permute(0, 3, 1, 2), tt(depth)[:, None], tt(t), tt(k))
    # kornia's own geometry, to know which of its pixels are meaningful.
    pts = transform_points(tt(t)[:, None], depth_to_3d_v2(tt(depth), tt(k)))
    uv = project_points(pts, tt(k)[:, None, None])
    return out.permute(0, 2, 3, 1).numpy(), pts[..., 2].numpy(), uv.numpy()


def test_backward_warp_matches_kornia():
    import torch

    rng = np.random.default_rng(4)
    b = 4
    src = rng.uniform(size=(b, H, W, 3))
    depth = np.stack([random_depth(rng, lo=0.5, hi=3.0) for _ in range(b)])
    k = np.stack([intrinsics()] * b)
    t = np.stack([rigid(rng, 6.0, 0.15) for _ in range(b)])
    f = jax.jit(jax.vmap(warp.backward_warp))
    for dtype, jdtype, atol in ((torch.float64, np.float64, 1e-9), (torch.float32, np.float32, 1e-4)):
        with jax.enable_x64(jdtype == np.float64):
            got, valid = f(*(np.asarray(a, jdtype) for a in (src, depth, k, t)))
        kor, z, uv = _kornia(src, depth, k, t, dtype)
        valid = np.asarray(valid)
        kornia_ok = (depth > 0) & (z > 1e-2) & (uv[..., 0] >= 0) & (uv[..., 0] <= W - 1) \
            & (uv[..., 1] >= 0) & (uv[..., 1] <= H - 1)
        both = valid & kornia_ok
        assert both.sum() > 0.5 * valid.size
        assert (valid != kornia_ok).sum() <= 2
        err = np.abs(np.asarray(got) - kor)[both].max()
        print(f"kornia 0.9.2 vs backward_warp ({jdtype.__name__}): max abs error {err:.3g} on {both.sum()} pixels")
        assert err <= atol
        assert np.all(np.asarray(got)[~valid] == 0.0)


def test_kornia_samples_points_behind_the_camera_that_we_mask():
    rng = np.random.default_rng(5)
    src = rng.uniform(0.5, 1.0, (1, H, W, 3))
    depth = rng.uniform(1.0, 2.0, (1, H, W))
    import torch

    kor, z, _ = _kornia(src, depth, intrinsics()[None], ROT_Y_180[None], torch.float32)
    got, valid = WARP(src[0].astype(np.float32), depth[0].astype(np.float32),
                      intrinsics().astype(np.float32), ROT_Y_180.astype(np.float32))
    assert np.all(z < 0) and not np.any(np.asarray(valid))
    assert np.mean(kor != 0) > 0.5  # kornia returns mirrored samples here ...
    assert np.all(np.asarray(got) == 0.0)  # ... that backward_warp masks
    # Depth 0 under the identity: kornia samples the principal point, backward_warp reports no surface.
    depth[0, :2, :3] = 0.0
    kor, _, _ = _kornia(src, depth, intrinsics()[None], np.eye(4)[None], torch.float64)
    k = intrinsics()
    np.testing.assert_allclose(kor[0, :2, :3], np.broadcast_to(ref_bilinear(src[0], k[0, 2], k[1, 2]), (2, 3, 3)),
                               atol=1e-9)
    got, valid = WARP(src[0].astype(np.float32), depth[0].astype(np.float32), k.astype(np.float32),
                      np.eye(4, dtype=np.float32))
    assert np.all(np.asarray(got)[:2, :3] == 0.0) and not np.any(np.asarray(valid)[:2, :3])


# --------------------------------------------------------------------------------------------------
# Consistency loss, depth floor, visibility against the references


def loss_case(seed=6, h=H, w=W):
    rng = np.random.default_rng(seed)
    rgb1, rgb2 = rng.uniform(size=(2, h, w, 3))
    d1, d2 = random_depth(rng, h, w), random_depth(rng, h, w)
    c2w1 = camera.spherical_pose(0.3, 0.5, 3.0)
    c2w2 = camera.spherical_pose(0.4, 0.45, 3.2)
    return rgb1, d1, rgb2, d2, intrinsics(h, w), c2w1, c2w2


def test_consistency_loss_matches_reference():
    rgb1, d1, rgb2, d2, k, c2w1, c2w2 = case = loss_case()
    losses, counts = {}, {}
    for occ, dw in ((True, 1.0), (False, 0.5)):
        with jax.enable_x64(True):
            terms = TERMS(*case, occlusion_aware=occ, depth_weight=dw)
        losses[occ] = float(terms.loss)
        want = ref_loss(rgb1, d1, rgb2, d2, k, c2w1, c2w2, occ, dw)
        assert float(terms.loss) == pytest.approx(want, abs=1e-9)
        r12, e12, n12 = ref_direction(rgb1, d1, rgb2, d2, k, c2w1, c2w2, occ)
        assert float(terms.rgb[0]) == pytest.approx(r12, abs=1e-9)
        assert float(terms.depth[0]) == pytest.approx(e12, abs=1e-9)
        assert int(terms.count[0]) == n12 > 10
        counts[occ] = np.asarray(terms.count)
    # The occlusion mask removes pixels on this random pair, and so changes the loss.
    assert np.all(counts[True] < counts[False])
    assert losses[True] != pytest.approx(losses[False], rel=1e-3)


def test_consistency_loss_is_exactly_zero_for_identical_views_and_consistent_pairs():
    rgb1, d1, _, _, k, c2w1, _ = (np.asarray(a, np.float32) for a in loss_case())
    for occ in (True, False):
        # Identical poses (a generic, non-trivial pose): the displacement is exactly 0.
        terms = TERMS(rgb1, d1, rgb1, d1, k, c2w1, c2w1, occlusion_aware=occ)
        assert float(terms.loss) == 0.0
        np.testing.assert_array_equal(np.asarray(terms.count), [np.sum(d1 > 0)] * 2)
    # A consistent pair with different poses: a fronto-parallel plane at depth 2 and a sideways step of
    # 0.5 that moves the image by exactly fx * 0.5 / 2 = 2 pixels (all values dyadic, so exact).
    h, w = H, W
    k = np.array([[8.0, 0.0, (w - 1) / 2], [0.0, 8.0, (h - 1) / 2], [0.0, 0.0, 1.0]], np.float32)
    rng = np.random.default_rng(7)
    rgb1 = rng.uniform(size=(h, w, 3)).astype(np.float32)
    rgb2 = rng.uniform(size=(h, w, 3)).astype(np.float32)
    rgb2[:, : w - 2] = rgb1[:, 2:]
    depth = np.full((h, w), 2.0, np.float32)
    c2w2 = np.eye(4, dtype=np.float32)
    c2w2[0, 3] = 0.5
    for occ in (True, False):
        terms = TERMS(rgb1, depth, rgb2, depth, k, np.eye(4, dtype=np.float32), c2w2, occlusion_aware=occ)
        assert float(terms.loss) == 0.0
        np.testing.assert_array_equal(np.asarray(terms.count), [h * (w - 2)] * 2)
    # ... and a wrong pairing of the same images is not consistent.
    assert float(TERMS(rgb1, depth, rgb1, depth, k, np.eye(4, dtype=np.float32), c2w2,
                       occlusion_aware=True).loss) > 0.1


def test_depth_floor_penalty_matches_reference_with_exact_zero_gradient_above_floor():
    rng = np.random.default_rng(8)
    depth = rng.uniform(0.2, 2.0, (3, H, W)).astype(np.float32)
    depth[0, 0, 0] = 1.0  # exactly at the floor
    got = jax.jit(warp.depth_floor_penalty)(depth, 1.0)
    assert float(got) == pytest.approx(ref_floor_penalty(depth.astype(np.float64), 1.0), rel=1e-5)
    g = np.asarray(jax.grad(warp.depth_floor_penalty)(depth, 1.0))
    np.testing.assert_array_equal(g[depth >= 1.0], 0.0)
    np.testing.assert_allclose(g[depth < 1.0], (-2.0 * (1.0 - depth) / 3)[depth < 1.0], rtol=1e-5)
    assert float(warp.depth_floor_penalty(depth[0], 0.1)) == 0.0


# The options RGBD-GAN trains with: the official normalisation over all pixels, the occlusion tolerance,
# which inputs carry the gradient, and the floor's mean over pixels.
TERMS_OPTS = jax.jit(warp.rgbd_consistency_terms, static_argnames=("normalize", "gradient"))


def test_normalize_all_is_the_mean_over_all_pixels_at_any_occlusion_tolerance():
    """``normalize="all"``: each direction's sums over its valid pixels divided by all H W pixels (the
    official ``LossFuncRotate``), against the pixel loop; the tolerance reaches the occlusion test
    (breaks if "all" divides by the valid count, or the tolerance is ignored)."""
    rgb1, d1, rgb2, d2, k, c2w1, c2w2 = case = loss_case()
    counts = {}
    for tol in (0.0, 0.05):
        with jax.enable_x64(True):
            terms = TERMS_OPTS(*case, occlusion_aware=True, depth_weight=2.0, occlusion_tolerance=tol,
                               normalize="all")
        want = 0.0
        for i, (ra, da, rb, db, ca, cb) in enumerate(((rgb1, d1, rgb2, d2, c2w1, c2w2),
                                                      (rgb2, d2, rgb1, d1, c2w2, c2w1))):
            r, e, n = ref_direction(ra, da, rb, db, k, ca, cb, True, tol=tol)
            assert int(terms.count[i]) == n > 10
            assert float(terms.rgb[i]) == pytest.approx(r * n / (H * W), abs=1e-9)
            assert float(terms.depth[i]) == pytest.approx(e * n / (H * W), abs=1e-9)
            want += (r + 2.0 * e) * n / (H * W)
        assert float(terms.loss) == pytest.approx(want, abs=1e-9)
        counts[tol] = np.asarray(terms.count)
    assert np.all(counts[0.05] > counts[0.0])  # the margin keeps pixels the strict test drops


def test_gradient_option_holds_the_other_inputs_fixed():
    """``gradient="depth"`` passes no gradient to the colours and the same gradient to the depths as
    "rgbd"; ``gradient="rgb"`` the reverse (breaks if an option stops the wrong inputs)."""
    rgb1, d1, rgb2, d2, k, c2w1, c2w2 = (np.asarray(a, np.float32) for a in loss_case())

    @functools.partial(jax.jit, static_argnames="gradient")
    def grads(r1, e1, r2, e2, gradient):
        def f(r1, e1, r2, e2):
            return warp.rgbd_consistency_loss(r1, e1, r2, e2, k, c2w1, c2w2, normalize="all", gradient=gradient)
        return jax.grad(f, argnums=(0, 1, 2, 3))(r1, e1, r2, e2)

    full = [np.asarray(g) for g in grads(rgb1, d1, rgb2, d2, "rgbd")]
    assert all(np.abs(g).max() > 0 for g in full)
    for option, kept in (("depth", (1, 3)), ("rgb", (0, 2))):
        got = [np.asarray(g) for g in grads(rgb1, d1, rgb2, d2, option)]
        for i in range(4):
            if i in kept:
                np.testing.assert_array_equal(got[i], full[i])
            else:
                assert np.all(got[i] == 0.0), (option, i)


def test_depth_floor_mean_over_pixels_matches_reference():
    rng = np.random.default_rng(8)
    depth = rng.uniform(0.2, 2.0, (3, H, W)).astype(np.float32)
    got = jax.jit(functools.partial(warp.depth_floor_penalty, reduce="mean"))(depth, 1.0)
    assert float(got) == pytest.approx(ref_floor_penalty(depth.astype(np.float64), 1.0) / (H * W), rel=1e-5)
    with pytest.raises(ValueError, match="reduce"):
        warp.depth_floor_penalty(depth, 1.0, reduce="max")
    for name, kw in (("normalize", {"normalize": "pixels"}), ("gradient", {"gradient": "colour"})):
        with pytest.raises(ValueError, match=name):
            warp.rgbd_consistency_loss(depth[0][..., None], depth[0], depth[0][..., None], depth[0], intrinsics(),
                                       np.eye(4), np.eye(4), **kw)


def test_visibility_mask_and_zbuffer_match_reference():
    rng = np.random.default_rng(9)
    cases = [(random_depth(rng), intrinsics(), rigid(rng, 15.0, 0.4), (H, W)),
             (random_depth(rng, holes=0.5), intrinsics(), np.eye(4), (H, W)),
             (random_depth(rng), intrinsics(), rigid(rng, 10.0, 0.2), (6, 21)),  # other target size
             (random_depth(rng), intrinsics(), ROT_Y_180, (H, W))]
    for depth, k, t, size in cases:
        want = ref_zbuffer(depth, k, t, size)
        with jax.enable_x64(True):
            got, mask = (np.asarray(a) for a in ZBUF_VIS(depth, k, t, size))
        np.testing.assert_allclose(got, want, atol=1e-9)
        np.testing.assert_array_equal(mask, ref_dilate(want > 0))
    # z-buffer: of two source pixels landing on one target pixel, the nearer wins.
    depth = np.zeros((H, W))
    depth[4, 6] = 2.0
    t = np.eye(4)
    got, mask = (np.asarray(a) for a in ZBUF_VIS(*(a.astype(np.float32) for a in (depth, intrinsics(), t)), (H, W)))
    assert got[4, 6] == 2.0 and np.count_nonzero(got) == 1
    assert mask.sum() == 9 and mask[3:6, 5:8].all()


def test_zbuffer_keeps_the_nearest_of_colliding_points():
    # A large source view squeezed into a 2x2 target: many points per target pixel.
    rng = np.random.default_rng(10)
    depth = rng.uniform(1.0, 3.0, (H, W))
    k_tgt = np.array([[1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, 0.0, 1.0]])
    got = np.asarray(ZBUF(depth, intrinsics(), np.eye(4), (2, 2), tgt_intrinsics=k_tgt))
    want = np.full((2, 2), np.inf)
    for i in range(H):
        for j in range(W):
            q = ref_lift(intrinsics(), j, i, depth[i, j])
            u, v = q[0] / q[2] + 0.5, q[1] / q[2] + 0.5
            ii, jj = math.floor(v + 0.5), math.floor(u + 0.5)
            if 0 <= ii < 2 and 0 <= jj < 2:
                want[ii, jj] = min(want[ii, jj], q[2])
    np.testing.assert_allclose(got, np.where(np.isfinite(want), want, 0.0), rtol=1e-6)
    assert np.count_nonzero(got) >= 3


# --------------------------------------------------------------------------------------------------
# Gradients


@functools.lru_cache(maxsize=None)
def _value_and_grad(f, n_args):
    """jit(value_and_grad(f)) in the first ``n_args`` arguments, once per function: one compilation
    for both, shared by calls that differ only in their traced ``extra`` arguments."""
    return jax.jit(jax.value_and_grad(f, argnums=tuple(range(n_args))))


def _fd_check(f, args, rng, extra=(), n_dirs=3, eps=1e-6, rtol=1e-5):
    """Directional finite differences of a scalar f(*args, *extra) (float64) against jax.grad in every
    argument of ``args``."""
    vg = _value_and_grad(f, len(args))
    _, grads = vg(*args, *extra)
    for _ in range(n_dirs):
        dirs = [rng.normal(size=np.shape(a)) for a in args]
        plus = [a + eps * d for a, d in zip(args, dirs)]
        minus = [a - eps * d for a, d in zip(args, dirs)]
        fd = (float(vg(*plus, *extra)[0]) - float(vg(*minus, *extra)[0])) / (2 * eps)
        analytic = sum(float(np.sum(np.asarray(g) * d)) for g, d in zip(grads, dirs))
        assert analytic == pytest.approx(fd, rel=rtol, abs=1e-8)
    return grads


def test_gradients_match_finite_differences():
    rng = np.random.default_rng(11)
    src, depth, k, t, _ = warp_cases()[0]
    depth = np.where(np.isfinite(depth) & (depth > 0.5), depth, 0.0)
    weights = rng.normal(size=(H, W, 3))
    rgb1, d1, rgb2, d2, kl, c2w1, c2w2 = loss_case(12)
    with jax.enable_x64(True):
        # backward_warp in the image, the depth and the (4x4, not necessarily rigid) transform.
        _, g_depth, _ = _fd_check(lambda s, d, tt: jnp.sum(weights * warp.backward_warp(s, d, k, tt)[0]),
                                  (src, depth, t), rng)
        assert np.all(np.asarray(g_depth)[depth == 0] == 0.0) and np.count_nonzero(g_depth) > 20
        # The loss in both depths, both images and rigid motions of both poses.
        loss = lambda r1, e1, r2, e2, x1, x2, occ: warp.rgbd_consistency_loss(  # noqa: E731
            r1, e1, r2, e2, kl, c2w1 @ rigid_motion(x1), c2w2 @ rigid_motion(x2), occlusion_aware=occ)
        for occ in (True, False):
            _fd_check(loss, (rgb1, d1, rgb2, d2, np.zeros(6), np.zeros(6)), rng, extra=(occ,))


def rigid_motion(xi):
    """[4, 4] rigid transform of a 6-vector (Cayley rotation of xi[:3], translation xi[3:]); smooth at 0."""
    a = jnp.array([[0.0, -xi[2], xi[1]], [xi[2], 0.0, -xi[0]], [-xi[1], xi[0], 0.0]])
    r = jnp.linalg.solve(jnp.eye(3) - a, jnp.eye(3) + a)
    top = jnp.concatenate([r, xi[3:, None]], axis=1)
    return jnp.concatenate([top, jnp.array([[0.0, 0.0, 0.0, 1.0]])], axis=0)


def test_edge_cases_have_finite_values_and_gradients():
    rng = np.random.default_rng(13)
    f32 = np.float32
    src = rng.uniform(size=(H, W, 3)).astype(f32)
    k = intrinsics().astype(f32)
    grazing = (1.0 / np.maximum(np.linspace(1.0, 1e-7, H), 1e-7))[:, None] * np.ones((1, W))  # up to 1e7
    extreme = np.exp(rng.uniform(np.log(1e-6), np.log(1e6), (H, W)))
    extreme[0, :4] = [1e30, 1e-30, np.inf, np.nan]
    near_plane = np.full((H, W), 1.0)
    t_near = np.eye(4)
    t_near[2, 3] = -1.0 + 1e-2 + rng.uniform(-1e-3, 1e-3)  # lands right at the near plane
    cases = {
        "depth 0": (np.zeros((H, W)), rigid(rng)),
        "behind": (random_depth(rng), ROT_Y_180),
        "grazing": (grazing, rigid(rng, 5.0, 0.1)),
        "extreme": (extreme, rigid(rng)),
        "near plane": (near_plane, t_near),
        "identity": (random_depth(rng), np.eye(4)),
    }

    def warp_loss(s, d, t):
        out, valid = warp.backward_warp(s, d, k, t)
        return jnp.sum(out) + jnp.sum(jnp.where(valid, warp.project_depth(d, k, t), 0.0))

    vg = jax.jit(jax.value_and_grad(warp_loss, argnums=(0, 1, 2)))
    c2w = camera.spherical_pose(0.2, 0.6, 2.0).astype(f32)
    lg = LOSS_VG
    for name, (depth, t) in cases.items():
        depth, t = depth.astype(f32), t.astype(f32)
        value, grads = vg(src, depth, t)
        assert np.isfinite(float(value)), name
        for g in grads:
            assert np.all(np.isfinite(np.asarray(g))), name
        if name in ("depth 0", "behind"):
            assert float(value) == 0.0 and all(np.all(np.asarray(g) == 0.0) for g in grads), name
        c2w2 = (c2w @ np.linalg.inv(t).astype(f32)).astype(f32)
        value, grads = lg(src, depth, src[::-1], depth[::-1], k, c2w, c2w2)
        assert np.isfinite(float(value)), name
        for g in grads:
            assert np.all(np.isfinite(np.asarray(g))), name
        mask = VIS(depth, k, t, (H, W))
        assert mask.dtype == jnp.bool_ and (name != "behind" or not np.any(np.asarray(mask)))
    # bf16 images with float32 geometry.
    out, _ = WARP(src.astype(jnp.bfloat16), random_depth(rng).astype(f32), k, rigid(rng).astype(f32))
    assert out.dtype == jnp.bfloat16 and np.all(np.isfinite(np.asarray(out, np.float32)))


# --------------------------------------------------------------------------------------------------
# vmap, recompilation, bad input


def test_vmap_equals_loop():
    rng = np.random.default_rng(14)
    b = 3
    f32 = np.float32
    src = rng.uniform(size=(b, H, W, 3)).astype(f32)
    depth = np.stack([random_depth(rng) for _ in range(b)]).astype(f32)
    t = np.stack([rigid(rng) for _ in range(b)]).astype(f32)
    k = intrinsics().astype(f32)
    c2w = np.stack([camera.spherical_pose(0.1 * i, 0.5, 3.0) for i in range(b)]).astype(f32)
    c2w2 = np.stack([camera.spherical_pose(0.1 * i + 0.05, 0.55, 3.0) for i in range(b)]).astype(f32)
    batched = jax.jit(lambda s, d, t, c1, c2: (
        jax.vmap(warp.backward_warp, in_axes=(0, 0, None, 0))(s, d, k, t),
        jax.vmap(warp.project_depth, in_axes=(0, None, 0))(d, k, t),
        jax.vmap(warp.rgbd_consistency_loss, in_axes=(0, 0, 0, 0, None, 0, 0))(s, d, s[::-1], d[::-1], k, c1, c2),
        jax.vmap(warp.visibility_mask, in_axes=(0, None, 0, None))(d, k, t, (H, W))))
    (out, valid), proj, loss, vis = batched(src, depth, t, c2w, c2w2)
    for i in range(b):
        o, v = WARP(src[i], depth[i], k, t[i])
        np.testing.assert_allclose(np.asarray(out[i]), np.asarray(o), atol=1e-6)
        np.testing.assert_array_equal(np.asarray(valid[i]), np.asarray(v))
        np.testing.assert_allclose(np.asarray(proj[i]), np.asarray(PROJ(depth[i], k, t[i])), atol=1e-6)
        ref = TERMS(src[i], depth[i], src[b - 1 - i], depth[b - 1 - i], k, c2w[i], c2w2[i]).loss
        assert float(loss[i]) == pytest.approx(float(ref), abs=1e-6)
        np.testing.assert_array_equal(np.asarray(vis[i]), np.asarray(VIS(depth[i], k, t[i], (H, W))))
    np.testing.assert_allclose(np.asarray(warp.depth_floor_penalty(depth, 1.5)),
                               np.mean([np.asarray(warp.depth_floor_penalty(d, 1.5)) for d in depth]), rtol=1e-6)


def test_second_call_does_not_recompile():
    calls = [[np.asarray(a, np.float32) for a in loss_case(seed)] for seed in (20, 21, 22)]
    before = len(LOSS_TRACES)
    LOSS_VG(*calls[0])
    traced, cached = len(LOSS_TRACES), LOSS_VG._cache_size()
    assert traced - before <= 1
    for args in calls[1:]:  # new values, same shapes
        value, grads = LOSS_VG(*args)
        assert np.isfinite(float(value)) and np.all(np.isfinite(np.asarray(grads[1])))
    assert len(LOSS_TRACES) == traced and LOSS_VG._cache_size() == cached
    # Switching the occlusion mask (a training-schedule change) does not recompile either.
    on = TERMS(*calls[0], occlusion_aware=True, depth_weight=1.0)
    n = _TERMS._cache_size()
    off = TERMS(*calls[0], occlusion_aware=False, depth_weight=3.0)
    assert _TERMS._cache_size() == n
    assert np.all(np.asarray(on.count) < np.asarray(off.count))


def test_bad_input_raises_value_error_naming_the_argument():
    f32 = np.float32
    src = np.zeros((H, W, 3), f32)
    depth = np.ones((H, W), f32)
    k = intrinsics().astype(f32)
    eye = np.eye(4, dtype=f32)
    bad = [
        (lambda: warp.backward_warp(src[0], depth, k, eye), "src"),
        (lambda: warp.backward_warp(src, depth[None], k, eye), "depth_tgt"),
        (lambda: warp.backward_warp(src, depth, k[:2], eye), "intrinsics"),
        (lambda: warp.backward_warp(src, depth, -k, eye), "intrinsics"),
        (lambda: warp.backward_warp(src, depth, k, 2 * eye), "src_from_tgt"),
        (lambda: warp.backward_warp(src, depth, k, eye[:3]), "src_from_tgt"),
        (lambda: warp.backward_warp(src, depth, k, eye, near=0.0), "near"),
        (lambda: warp.backward_warp(src, depth.astype(np.int32), k, eye), "depth_tgt"),
        (lambda: warp.bilinear_sample(src, np.zeros((5, 3), f32)), "uv"),
        (lambda: warp.project_depth(depth[0], k, eye), "depth"),
        (lambda: warp.project_depth(depth, k, np.full((4, 4), np.nan, f32)), "tgt_from_src"),
        (lambda: warp.rgbd_consistency_loss(src, depth, src[:-1], depth, k, eye, eye), "rgb2"),
        (lambda: warp.rgbd_consistency_loss(src, depth, src, depth[:-1], k, eye, eye), "depth2"),
        (lambda: warp.rgbd_consistency_loss(src, depth, src, depth, k, eye, eye[::-1]), "c2w2"),
        (lambda: warp.depth_floor_penalty(depth[0], 1.0), "depth"),
        (lambda: warp.depth_floor_penalty(depth, np.ones(2)), "d_min"),
        (lambda: warp.visibility_mask(depth, k, eye, (0, W)), "image_size"),
        (lambda: warp.visibility_mask(depth, k, eye, "big"), "image_size"),
        (lambda: warp.dilate_mask(depth > 0, -1), "radius"),
    ]
    for fn, name in bad:
        with pytest.raises(ValueError, match=name):
            fn()


# --------------------------------------------------------------------------------------------------
# Geometry on rendered data


@pytest.fixture(scope="module")
def object_views(tmp_path_factory):
    from nvs_jax import data

    out = tmp_path_factory.mktemp("object_scene") / "object"
    data.generate("object", out, size=64, seed=0, views=8, progress=False)
    ds = data.load_dataset(out, split="train")
    # The pair of views whose optical axes are closest.
    fwd = ds.c2w[:, :3, 2]
    cos = fwd @ fwd.T - 2.0 * np.eye(len(fwd))
    a, b = np.unravel_index(np.argmax(cos), cos.shape)
    return ds, int(a), int(b), float(np.degrees(np.arccos(np.clip(cos[a, b], -1, 1))))


def _perturb(c2w, kind, amount):
    delta = np.eye(4)
    if kind == "translate":
        delta[:3, 3] = [amount, 0.5 * amount, 0.0]
    else:
        axis = {"pitch": (1.0, 0.0, 0.0), "yaw": (0.0, 1.0, 0.0), "roll": (0.0, 0.0, 1.0)}[kind]
        delta[:3, :3] = camera.rotation_matrix(np.deg2rad(amount) * np.asarray(axis))
    return (np.asarray(c2w, np.float64) @ delta).astype(np.float32)


def test_rendered_views_warp_onto_each_other(object_views):
    ds, a, b, angle = object_views
    k = ds.intrinsics[a]
    assert np.allclose(ds.intrinsics[a], ds.intrinsics[b])
    warp_j = WARP

    def visible_error(c2w_b):
        b_from_a = np.asarray(camera.relative_transform(ds.c2w[a], c2w_b), np.float32)
        warped, valid = warp_j(ds.images[b], ds.depths[a], k, b_from_a)
        warped_depth, _ = warp_j(ds.depths[b][..., None], ds.depths[a], k, b_from_a)
        proj = np.asarray(PROJ(ds.depths[a], k, b_from_a))
        # Visible in B: the point's depth in camera B agrees with what B rendered there.
        visible = np.asarray(valid) & (np.abs(proj - np.asarray(warped_depth)[..., 0]) <= 0.01 * proj)
        err = np.abs(np.asarray(warped) - ds.images[a]).mean(-1)
        return err[visible], visible

    err, visible = visible_error(ds.c2w[b])
    wrong, _ = visible_error(_perturb(ds.c2w[b], "yaw", 2.0))
    unwarped = np.abs(ds.images[b] - ds.images[a]).mean(-1)[visible]
    print(f"object scene, views {a} and {b} ({angle:.1f} deg apart), {visible.sum()} visible pixels: "
          f"mean |A - warp(B)| = {err.mean():.4f}, median {np.median(err):.4f}, p95 {np.percentile(err, 95):.4f}; "
          f"pose off by 2 deg: {wrong.mean():.4f}; no warp: {unwarped.mean():.4f}")
    assert visible.sum() > 0.5 * (ds.depths[a] > 0).sum()
    assert err.mean() < 0.02 and np.median(err) < 0.01
    assert err.mean() < 0.5 * wrong.mean() and err.mean() < 0.25 * unwarped.mean()


def test_consistency_loss_is_minimal_at_the_true_pose(object_views):
    ds, a, b, _ = object_views
    loss = lambda *a: TERMS(*a).loss  # noqa: E731
    args = (ds.images[a], ds.depths[a], ds.images[b], ds.depths[b], ds.intrinsics[a], ds.c2w[a])
    true = float(loss(*args, ds.c2w[b]))
    curves = {}
    for kind, amounts in (("yaw", (0.25, 0.5, 1, 2, 4, 8)), ("pitch", (0.25, 0.5, 1, 2, 4, 8)),
                          ("roll", (0.5, 1, 2, 4, 8)), ("translate", (0.01, 0.02, 0.05, 0.1, 0.2))):
        curves[kind] = [true] + [float(loss(*args, _perturb(ds.c2w[b], kind, s))) for s in amounts]
        assert np.all(np.diff(curves[kind]) > 0), (kind, curves[kind])
    print(f"consistency loss at the true pose {true:.4f}; perturbed: "
          + "; ".join(f"{k}: " + ", ".join(f"{v:.3f}" for v in c[1:]) for k, c in curves.items()))
    assert true < 0.05 and true < 0.2 * curves["yaw"][-1]
