"""RGBD-GAN's DeepVoxels-based generator (nvs_jax.rgbdgan_voxel) as the model builds it at the smoke
size (`nvs_jax.rgbdgan.RGBDGANConfig.voxel_synthesis`: 16², an 8³ × 8 volume, D = 14, the category
data's 40° camera). Each test names what would break it. The module's networks are initialised and
compiled once per occlusion mode (cached), with the trainer's fast PRNG."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nvs_jax import camera, rgbdgan, train
from nvs_jax import rgbdgan_voxel as rv

B = 4
VARIANTS = {"opacity": "deepvoxels", "softmax": "deepvoxels_softmax", "hologan": "hologan"}


@functools.lru_cache(maxsize=None)
def _cfg(mode):
    """The model's smoke config of the variant with this occlusion mode."""
    return rgbdgan.variant_config(VARIANTS[mode], "smoke")


@functools.lru_cache(maxsize=None)
def _net(mode, **fields):
    """The `VoxelSynthesis` the model builds (with ``fields`` replaced)."""
    return _cfg(mode).voxel_synthesis().clone(**fields)


def _k(mode):
    return jnp.asarray(_cfg(mode).intrinsics())


def _poses(az, el):
    az, el = jnp.asarray(az, jnp.float32), jnp.asarray(el, jnp.float32)
    return camera.spherical_pose_jax(az, el, jnp.ones_like(az))


def _w(mode, seeds):
    """[len(seeds), W] styles of the mapping network's width."""
    return jnp.stack([jax.random.normal(jax.random.key(s), (_cfg(mode).mapping_width,)) for s in seeds])


@functools.lru_cache(maxsize=None)
def _params(mode):
    m = _net(mode)
    w = _w(mode, range(B))
    return jax.jit(m.init)(jax.random.key(0, impl=train.KEY_IMPL), w, _poses(np.zeros(B), np.zeros(B)), _k(mode))


@functools.lru_cache(maxsize=None)
def _forward(mode, overrides=(), **fields):
    """A jitted apply returning (rgb, depth, aux); ``overrides`` names the keyword inputs it takes."""
    m = _net(mode, **fields)

    @jax.jit
    def f(params, w, c2w, k, *extra):
        return m.apply(params, w, c2w, k, return_aux=True, **dict(zip(overrides, extra)))

    return f


AZ = np.array([0.0, 0.5 * np.pi, 0.0, -2.0], np.float32)
EL = np.array([0.0, 0.0, 0.0, 0.25], np.float32)


@pytest.mark.parametrize("mode", rv.OCCLUSION_MODES)
def test_shapes_finite_and_depth_range(mode):
    """Every mode renders [B, H, W, 3] RGB and [B, H, W] positive depth, all finite; with visibility
    weights the depth lies inside the frustum [near, far] (breaks if a mode's shapes, the renderer's
    strides or the compositing go wrong)."""
    m = _net(mode)
    s = m.image_size
    rgb, depth, aux = _forward(mode)(_params(mode), _w(mode, [0, 1, 2, 3]), _poses(AZ, EL), _k(mode))
    assert rgb.shape == (B, s, s, 3) and depth.shape == (B, s, s)
    r = m.resolution
    assert aux["volume"].shape == (B, r, r, r, m.feature_channels)
    assert aux["frustum"].shape == (B, m.num_depth, s, s, m.feature_channels)
    assert np.all(np.isfinite(np.asarray(rgb))) and np.all(np.isfinite(np.asarray(depth)))
    assert float(jnp.std(rgb)) > 1e-3 and float(jnp.min(depth)) > 0
    if mode != "hologan":
        assert float(jnp.min(depth)) >= m.near - 1e-5 and float(jnp.max(depth)) <= m.far + 1e-5
        assert float(jnp.std(depth)) > 0  # the depth follows the occlusion net, not a constant


def test_gradients_reach_volume_constant_and_3d_convs():
    """Gradients of an RGB + depth loss are finite everywhere and non-zero into the learned 4³ constant,
    every 3D convolution, the occlusion net and the renderer (breaks if the frustum sampling, the
    compositing or the volume path stops the gradient)."""
    mode = "opacity"
    m = _net(mode)
    w, c2w, k = _w(mode, [0, 1, 2, 3]), _poses(AZ, EL), _k(mode)
    tr = jax.random.normal(jax.random.key(7), (B, m.image_size, m.image_size, 3))

    @jax.jit
    def grads(p):
        def loss(p):
            rgb, depth = m.apply(p, w, c2w, k)
            return jnp.mean(jnp.abs(rgb - tr)) + jnp.mean(jnp.square(depth - 0.9))

        return jax.grad(loss)(p)

    g = grads(_params(mode))["params"]
    for path, leaf in jax.tree_util.tree_flatten_with_path(g)[0]:
        assert np.all(np.isfinite(np.asarray(leaf))), path
    vol = g["volume"]
    convs = [n for n in vol if n.startswith("conv")]
    assert len(convs) == 2 * len(m.volume_widths) - 1
    for name in ["to_features"] + convs:
        assert float(jnp.max(jnp.abs(vol[name]["kernel"]))) > 0, name
    assert float(jnp.max(jnp.abs(vol["const"]))) > 0
    assert float(jnp.max(jnp.abs(g["occlusion"]["conv0"]["kernel"]))) > 0
    assert float(jnp.max(jnp.abs(g["renderer"]["to_rgb"]["kernel"]))) > 0


def _official_composite(frustum, logits, near, step, mode):
    """The official code's compositing of one frustum, naive NumPy: the weights (softmax, or the
    differences of clip(cumsum(sigmoid), 0, 1)), the features Σ w F, and the depth from normalised
    plane coordinates c_d = (d - D/2) / D mapped by (m + 0.5) D Δ + near."""
    d = logits.shape[0]
    if mode == "softmax":
        e = np.exp(logits - logits.max(axis=0))
        wts = e / e.sum(axis=0)
    else:
        sig = 1.0 / (1.0 + np.exp(-logits))
        cum = np.concatenate([np.zeros_like(sig[:1]), np.clip(np.cumsum(sig, axis=0), 0.0, 1.0)])
        wts = cum[1:] - cum[:-1]
    feats = np.zeros(frustum.shape[1:])
    m = np.zeros(logits.shape[1:])
    for i in range(d):
        feats += wts[i][..., None] * frustum[i]
        m += wts[i] * (i - d / 2) / d
    return feats, (m + 0.5) * d * step + near


@pytest.mark.parametrize("mode", ["opacity", "softmax"])
def test_composite_planes_matches_official_depth_formula(mode):
    """`composite_planes` equals the official weights and depth map (leftover 1 - Σw on plane D/2) on
    random logits whose opacities stop short of 1 on some rays (breaks if the leftover goes elsewhere,
    if the depth is normalised by Σw, or if the weights differ)."""
    rng = np.random.default_rng(0)
    d, h, w, c = 10, 3, 4, 2
    near, far = 0.4, 1.3
    frustum = rng.normal(size=(1, d, h, w, c)).astype(np.float32)
    logits = (rng.normal(size=(1, d, h, w)) * 3 - 3).astype(np.float32)
    planes = jnp.asarray(rv.plane_depths(d, near, far))
    feats, depth = rv.composite_planes(jnp.asarray(frustum), jnp.asarray(logits), planes, rv.middle_depth(d, near, far),
                                       mode=mode)
    ref_f, ref_d = _official_composite(frustum[0].astype(np.float64), logits[0].astype(np.float64), near,
                                       (far - near) / (d - 1), mode)
    np.testing.assert_allclose(np.asarray(feats[0]), ref_f, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(depth[0]), ref_d, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("mode", ["opacity", "softmax"])
def test_one_hot_occlusion_gives_that_planes_depth(mode):
    """Logits that put all the weight on plane k of each ray give exactly that plane's depth (the
    plane depths the module samples at), per pixel; in opacity mode, all-transparent logits put the
    whole (left-over) weight on the middle plane (breaks with wrong plane depths or weights)."""
    m = _net(mode)
    s, d = m.image_size, m.num_depth
    planes = rv.plane_depths(d, m.near, m.far)
    rng = np.random.default_rng(1)
    k_idx = rng.integers(0, d, size=(B, s, s))
    logits = np.where(np.arange(d)[None, :, None, None] == k_idx[:, None], 30.0, -30.0).astype(np.float32)
    f = _forward(mode, ("occlusion_logits",))
    _, depth, aux = f(_params(mode), _w(mode, [0, 1, 2, 3]), _poses(AZ, EL), _k(mode), jnp.asarray(logits))
    np.testing.assert_allclose(np.asarray(aux["plane_depths"]), planes, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(depth), planes[k_idx], rtol=1e-5, atol=1e-5)
    # the composited features are that plane's frustum features
    fr = np.asarray(aux["frustum"])
    picked = np.take_along_axis(fr, k_idx[:, None, :, :, None], axis=1)[:, 0]
    np.testing.assert_allclose(np.asarray(aux["features"]), picked, rtol=1e-4, atol=1e-5)
    if mode == "opacity":
        _, depth0, _ = f(_params(mode), _w(mode, [0, 1, 2, 3]), _poses(AZ, EL), _k(mode),
                         jnp.full((B, d, s, s), -60.0, jnp.float32))
        np.testing.assert_allclose(np.asarray(depth0), planes[d // 2], rtol=1e-6)
        assert rv.middle_depth(d, m.near, m.far) == pytest.approx(float(planes[d // 2]))


def test_hologan_depth_is_the_documented_constant():
    """HoloGAN-like: depth is one constant over pixels, images and cameras: the official near + 1.5 D Δ
    (1.877 in the paper's geometry: √3/4 + 1.5 · 56 · 0.55/32), or the middle plane with
    ``hologan_depth="middle"`` (breaks if the depth follows the frustum or the formula changes)."""
    assert rv.hologan_constant_depth(56, math.sqrt(3) / 4, math.sqrt(3) / 4 + 55 * 0.55 / 32) == pytest.approx(
        math.sqrt(3) / 4 + 1.5 * 56 * 0.55 / 32, rel=1e-9)
    m = _net("hologan")
    args = (_params("hologan"), _w("hologan", [0, 1, 2, 3]), _poses(AZ, EL), _k("hologan"))
    _, depth, _ = _forward("hologan")(*args)
    d = m.num_depth
    expected = m.near + 1.5 * d * (m.far - m.near) / (d - 1)
    np.testing.assert_allclose(np.asarray(depth), expected, rtol=1e-6)
    _, depth_mid, _ = _forward("hologan", hologan_depth="middle")(*args)
    np.testing.assert_allclose(np.asarray(depth_mid), rv.plane_depths(d, m.near, m.far)[d // 2], rtol=1e-6)


def test_image_follows_camera_and_is_deterministic():
    """Rotating the camera 90° in azimuth changes the RGB; the same (w, c2w) twice in a batch, and in a
    second call, gives identical RGB and depth (breaks if the pose is ignored, or if examples mix or
    draw fresh randomness)."""
    mode = "opacity"
    w = _w(mode, [5, 5, 5, 6])
    c2w = _poses(np.array([0.3, 0.3 + 0.5 * np.pi, 0.3, 0.3], np.float32), np.array([0.1, 0.1, 0.1, 0.1], np.float32))
    f = _forward(mode)
    rgb, depth, _ = f(_params(mode), w, c2w, _k(mode))
    rgb2, depth2, _ = f(_params(mode), w, c2w, _k(mode))
    rgb, rgb2, depth = np.asarray(rgb), np.asarray(rgb2), np.asarray(depth)
    np.testing.assert_array_equal(rgb[0], rgb[2])
    np.testing.assert_array_equal(depth[0], depth[2])
    np.testing.assert_array_equal(rgb, rgb2)
    np.testing.assert_array_equal(np.asarray(depth2), depth)
    change = np.mean(np.abs(rgb[0] - rgb[1])) / np.mean(np.abs(rgb[0]))
    assert change > 0.05, change
    assert np.mean(np.abs(rgb[0] - rgb[3])) > 0  # another object


def test_bright_voxel_appears_where_its_centre_projects():
    """Volumes that are zero but for one off-centre voxel (two examples each for two voxels, just above
    and just below the equator): the composited features (before the renderer) are non-zero only
    around the pixel where the voxel's centre projects (NumPy pinhole projection of the centre with
    w2c and K), and the four cameras put it in the four quadrants of the image (breaks with a
    transposed volume, a wrong grid centre or side, a mirrored camera or wrong intrinsics in the
    frustum sampling)."""
    mode = "softmax"
    m = _net(mode)
    s, r, c, d = m.image_size, m.resolution, m.feature_channels, m.num_depth
    idx = [(5, 2, 3), (5, 2, 3), (5, 2, 4), (5, 2, 4)]
    vol = np.zeros((B, r, r, r, c), np.float32)
    for b, ijk in enumerate(idx):
        vol[(b,) + ijk + (0,)] = 1.0
    az = np.array([0.0, np.pi, np.pi, 0.0], np.float32)
    el = np.array([0.25, -0.25, 0.25, -0.25], np.float32)
    c2w = _poses(az, el)
    k = _k(mode)
    f = _forward(mode, ("volume", "occlusion_logits"))
    _, _, aux = f(_params(mode), _w(mode, [0, 1, 2, 3]), c2w, k, jnp.asarray(vol), jnp.zeros((B, d, s, s), jnp.float32))
    feats = np.asarray(aux["features"])[..., 0]  # uniform weights 1/D: the mean over the planes
    vox = m.grid_side / r
    kk = np.asarray(k, np.float64)
    sides = set()
    for b in range(B):
        centre = -m.grid_side / 2 + (np.asarray(idx[b]) + 0.5) * vox
        w2c = np.linalg.inv(np.asarray(c2w[b], np.float64))
        p = w2c[:3, :3] @ centre + w2c[:3, 3]
        u, v = kk[0, 0] * p[0] / p[2] + kk[0, 2], kk[1, 1] * p[1] / p[2] + kk[1, 2]
        img = feats[b]
        assert img.max() > 0
        ii, jj = np.nonzero(img > 0)
        assert np.all(np.abs(jj - u) < 3.0) and np.all(np.abs(ii - v) < 3.0), (b, u, v, ii, jj)
        wt = img[ii, jj]
        cu, cv = np.sum(wt * jj) / wt.sum(), np.sum(wt * ii) / wt.sum()
        assert abs(cu - u) < 0.35 and abs(cv - v) < 0.35, (b, (u, v), (cu, cv))
        sides.add((bool(cu > (s - 1) / 2), bool(cv > (s - 1) / 2)))
    assert len(sides) == 4, sides  # each camera sees the voxel in another quadrant


def test_model_sizes_geometry_and_errors():
    """The model's paper preset builds the official sizes (64², R 32 × 32, D 56 = ceil(√3 R)) on the
    grid of its 40° camera at distance 1 (side 1.1 · 2 tan 20°, [near, far] = 1 ∓ (√3/2) side); the
    module's defaults are the official generator and geometry (fx = 2 W: side 0.55, near √3/4, plane
    spacing 0.55/32); bad inputs raise an actionable error (breaks if a preset or a default drifts)."""
    p = rgbdgan.variant_config("deepvoxels", "paper").voxel_synthesis()
    official = rv.VoxelSynthesis()
    for m in (p, official):
        assert (m.image_size, m.resolution, m.feature_channels, m.num_depth) == (64, 32, 32, 56)
        assert m.num_depth == math.ceil(math.sqrt(3) * m.resolution)
        assert tuple(m.render_widths) == (512, 1024, 1024, 512, 256)
    side = 1.1 * 2 * math.tan(math.radians(20))
    assert p.grid_side == pytest.approx(side, rel=1e-6)
    assert (p.near, p.far) == pytest.approx((1 - math.sqrt(3) / 2 * side, 1 + math.sqrt(3) / 2 * side), rel=1e-6)
    assert official.grid_side == pytest.approx(rv.grid_side_for_intrinsics(
        np.array([[128.0, 0, 32], [0, 128.0, 32], [0, 0, 1]]), (64, 64)))
    assert official.near == pytest.approx(math.sqrt(3) / 4)
    assert (official.far - official.near) / 55 == pytest.approx(0.55 / 32)
    cpu = rgbdgan.variant_config("deepvoxels", "cpu").voxel_synthesis()
    assert cpu.image_size == 32 and cpu.resolution == 16
    m, w, k = _net("opacity"), _w("opacity", [0, 1]), _k("opacity")
    with pytest.raises(ValueError, match="c2w"):
        m.init(jax.random.key(0), w, jnp.zeros((2, 3, 4)), k)
    with pytest.raises(ValueError, match="occlusion"):
        m.clone(occlusion="alpha").init(jax.random.key(0), w, _poses(np.zeros(2), np.zeros(2)), k)
