"""DeepVoxels and its baselines: the integration GRU, the neighbour sampler, occlusion compositing, the
persistent grid through checkpoints and resumption, each variant's wiring, and a smoke run that beats a
constant image."""

import functools

import numpy as np
import pytest

import jax
import jax.numpy as jnp

from nvs_jax import camera, models, train
from nvs_jax import deepvoxels as dv
from nvs_jax import deepvoxels_baselines as dvb
from nvs_jax import metrics
from nvs_jax.data import generate, load_dataset


@pytest.fixture(scope="module")
def obj(tmp_path_factory):
    path = generate("object", tmp_path_factory.mktemp("object") / "ds", size=32, views=12, seed=0, progress=False)
    return path


def _poses(n, seed=0):
    return camera.sample_hemisphere(n, radius=3.0, rng=np.random.default_rng(seed))


# --------------------------------------------------------------------------------------------------
# Integration GRU


def _gru_setup(r=4, c=3):
    """The GRU, random parameters of its shapes and random grids. NumPy draws: the module's own init
    and jax.random draws would compile their random-number kernels (seconds each), and no test here
    depends on the initial values."""
    gru = dv.IntegrationGRU(c, dropout=0.2, impl="xla")
    rng = np.random.default_rng(0)
    obs = jnp.asarray(rng.normal(size=(1, r, r, r, c)), jnp.float32)
    old = jnp.asarray(rng.normal(size=(1, r, r, r, c)), jnp.float32)
    shapes = jax.eval_shape(lambda: gru.init(jax.random.key(0), obs, old, train=False))["params"]
    params = jax.tree.map(lambda a: jnp.asarray(rng.normal(size=a.shape) * 0.3, a.dtype), shapes)
    return gru, params, obs, old


@functools.lru_cache(maxsize=None)
def _gru_apply(gru, train):
    """``(params, obs, old, dropout key) -> (new grid, update gate)``, jitted once per module and mode."""
    return jax.jit(lambda p, obs, old, key: gru.apply({"params": p}, obs, old, train=train, rngs={"dropout": key}))


def test_gru_update_gate_zero_keeps_the_grid():
    gru, params, obs, old = _gru_setup()
    params = jax.tree.map(lambda x: x, params)
    params["update"]["Conv3D_0"]["kernel"] = jnp.zeros_like(params["update"]["Conv3D_0"]["kernel"])
    params["update"]["Conv3D_0"]["bias"] = jnp.full_like(params["update"]["Conv3D_0"]["bias"], -1e4)  # u = 0
    apply = _gru_apply(gru, False)
    new, update = apply(params, obs, old, jax.random.key(0))
    assert float(jnp.max(update)) == 0.0
    np.testing.assert_array_equal(np.asarray(new), np.asarray(old))
    # with a fully open gate the grid is the candidate h̃ = relu(...) >= 0
    params["update"]["Conv3D_0"]["bias"] = jnp.full_like(params["update"]["Conv3D_0"]["bias"], 1e4)
    new, _ = apply(params, obs, old, jax.random.key(0))
    assert float(jnp.min(new)) >= 0.0 and not np.allclose(np.asarray(new), np.asarray(old))


def test_gru_tanh_candidate_bounds_a_runaway_grid():
    """Integrating the same observation again and again with an open update gate and a recurrent weight of
    gain > 1: the official ReLU candidate lets the grid grow without bound, the tanh candidate keeps every
    value in [-1, 1] (breaks if gru_candidate does not reach the cell)."""
    norms = {}
    for kind in ("relu", "tanh"):
        gru, params, obs, old = _gru_setup()
        gru = dv.IntegrationGRU(gru.features, dropout=0.2, impl="xla", candidate=kind)
        params["update"]["Conv3D_0"]["bias"] = jnp.full_like(params["update"]["Conv3D_0"]["bias"], 1e4)  # u = 1
        params["reset"]["Conv3D_0"]["bias"] = jnp.full_like(params["reset"]["Conv3D_0"]["bias"], 1e4)  # r = 1
        params["old"]["Conv3D_0"]["kernel"] = jnp.abs(params["old"]["Conv3D_0"]["kernel"]) * 3.0
        apply = _gru_apply(gru, False)
        grid = jnp.abs(old)
        for _ in range(6):
            grid, _ = apply(params, obs, grid, jax.random.key(0))
        norms[kind] = float(jnp.max(jnp.abs(grid)))
    assert norms["tanh"] <= 1.0 and norms["relu"] > 1e3, norms


def test_gru_takes_no_gradient_into_the_old_grid():
    gru, params, obs, old = _gru_setup()

    def f(o, x):
        return jnp.sum(jnp.square(gru.apply({"params": params}, x, o, train=False)[0]))

    g_old, g_obs = jax.jit(jax.grad(f, argnums=(0, 1)))(old, obs)
    assert float(jnp.max(jnp.abs(g_old))) == 0.0
    assert float(jnp.max(jnp.abs(g_obs))) > 0.0


def test_gru_dropout_drops_whole_channels():
    gru, params, obs, old = _gru_setup(c=16)
    zero = lambda name: {"kernel": jnp.zeros_like(params[name]["Conv3D_0"]["kernel"]),  # noqa: E731
                         "bias": jnp.zeros_like(params[name]["Conv3D_0"]["bias"])}
    params = {**params, "update": zero("update"), "old": zero("old"), "new": zero("new")}
    params["update"]["bias"] = jnp.full((1,), 1e4)  # u = 1: the grid becomes h̃
    params["new"]["bias"] = jnp.ones((16,))  # h̃ = relu(dropout(1)): 1 / 0.8 where kept, 0 where dropped
    params = {k: ({"Conv3D_0": v} if "kernel" in v else v) for k, v in params.items()}
    new, _ = _gru_apply(gru, True)(params, obs, old, jax.random.key(3))
    v = np.asarray(new)[0].reshape(-1, 16)
    np.testing.assert_allclose(v, np.broadcast_to(v[:1], v.shape))  # one value per channel over the volume
    assert set(np.round(v[0], 5)) == {0.0, 1.25}  # kept and dropped channels both occur at p = 0.2


# --------------------------------------------------------------------------------------------------
# The neighbour sampler


def test_nearest_views_against_a_numpy_loop():
    c2w = _poses(15)
    got = dv.nearest_views(c2w, 4)
    for q in range(15):
        cos = []
        for v in range(15):
            a, b = c2w[q, :3, 2], c2w[v, :3, 2]
            cos.append(-np.inf if v == q else float(a @ b / np.linalg.norm(a) / np.linalg.norm(b)))
        order = sorted(range(15), key=lambda v: (-cos[v], v))[:4]
        assert list(got[q]) == order
    # queries from another set of cameras: nothing is excluded
    q = _poses(3, seed=5)
    got = dv.nearest_views(c2w, 2, queries=q, exclude_self=False)
    for i in range(3):
        cos = [float(q[i, :3, 2] @ c2w[v, :3, 2]) / np.linalg.norm(q[i, :3, 2]) / np.linalg.norm(c2w[v, :3, 2])
               for v in range(15)]
        assert list(got[i]) == sorted(range(15), key=lambda v: (-cos[v], v))[:2]


def test_neighbour_batch_draws_sources_among_the_nearest(obj):
    ds = load_dataset(obj, "train")
    cfg = dv.variant_config("deepvoxels", "smoke", image_size=32)
    nn4 = dv.nearest_views(ds.c2w, 4)
    seen = set()
    for step in range(40):
        rng = np.random.default_rng([0, 0, step])
        idx = np.array([step % len(ds.images)])
        b = dv.neighbour_batch(cfg, ds, idx, rng=rng)
        src = int(np.flatnonzero(np.all(ds.c2w == b["src_c2w"][0], axis=(1, 2)))[0])
        second = int(np.flatnonzero(np.all(ds.c2w == b["tgt2_c2w"][0], axis=(1, 2)))[0])
        assert src in nn4[idx[0]] and src != idx[0] and second != idx[0]
        seen.add(list(nn4[idx[0]]).index(src))
        np.testing.assert_array_equal(b["tgt_image"], ds.images[idx])
        b2 = dv.neighbour_batch(cfg, ds, idx, rng=np.random.default_rng([0, 0, step]))
        np.testing.assert_array_equal(b2["src_image"], b["src_image"])  # a pure function of the generator
    assert seen == {0, 1, 2, 3}  # uniform over the 4 nearest: every rank drawn


def test_baselines_take_the_nearest_training_view_as_their_source_at_evaluation(obj):
    spec = models.get("dv_tatarchenko")
    assert spec.eval_sources
    tc, mc = train.resolve_config(spec, "smoke", {"num_devices": "1"})
    tr, te = load_dataset(obj, "train", image_size=16), load_dataset(obj, "test", image_size=16)
    with pytest.raises(train.ConfigError, match="training split"):
        train.eval_batch(spec, mc, te, np.arange(2))
    b = train.eval_batch(spec, mc, te, np.arange(len(te.images)), 0, tr)
    # a loop: the training view whose camera direction has the highest cosine with each target's
    dirs = lambda c2w: c2w[:, :3, 2] / np.linalg.norm(c2w[:, :3, 2], axis=-1, keepdims=True)  # noqa: E731
    for i in range(len(te.images)):
        best = max(range(len(tr.images)), key=lambda j: float(dirs(tr.c2w)[j] @ dirs(te.c2w)[i]))
        np.testing.assert_array_equal(b["src_c2w"][i], tr.c2w[best])
        np.testing.assert_array_equal(b["src_image"][i], tr.images[best])
        np.testing.assert_array_equal(b["tgt_image"][i], te.images[i])
    # on the training split itself the training sampler is kept (the target is never its own source)
    b = train.eval_batch(spec, mc, tr, np.arange(len(tr.images)), 0, tr)
    assert not np.any(np.all(b["src_c2w"] == tr.c2w, axis=(1, 2)))


def test_nearest_neighbour_baseline_against_a_loop():
    c2w = _poses(9)
    images = np.random.default_rng(0).uniform(size=(9, 4, 4, 3)).astype(np.float32)
    q = _poses(4, seed=2)
    got = dvb.nearest_neighbour(c2w, images, q)
    for i in range(4):
        best = max(range(9), key=lambda v: float(q[i, :3, 3] @ c2w[v, :3, 3])
                   / np.linalg.norm(q[i, :3, 3]) / np.linalg.norm(c2w[v, :3, 3]))
        np.testing.assert_array_equal(got[i], images[best])


# --------------------------------------------------------------------------------------------------
# Occlusion and depth


def test_plane_depths_are_one_voxel_apart_from_near():
    cfg = dv.variant_config("deepvoxels", "smoke")
    c2w = jnp.asarray(camera.look_at((0.0, -3.0, 1.0)), jnp.float32)
    z = np.asarray(dv.plane_depths(cfg, c2w))
    assert z.shape == (2 * cfg.grid_resolution,)
    np.testing.assert_allclose(np.diff(z), cfg.grid.voxel_size, rtol=1e-5)
    np.testing.assert_allclose(z[0], np.sqrt(10.0) - 0.5 * np.sqrt(3.0) * cfg.grid_side, rtol=1e-5)


def test_one_hot_occlusion_logits_give_the_planes_depth():
    d, s, c = 8, 3, 2
    cfg = dv.variant_config("deepvoxels", "smoke", grid_resolution=4)
    depths = dv.plane_depths(cfg, jnp.asarray(camera.look_at((0.0, -3.0, 0.0)), jnp.float32))
    frustum = jnp.asarray(np.random.default_rng(0).normal(size=(d, s, s, c)), jnp.float32)
    plane = np.array([[0, 3, 7], [1, 1, 2], [5, 6, 4]])
    logits = 1e4 * jax.nn.one_hot(jnp.asarray(plane), d, axis=0)  # [D, s, s]
    feats, depth = dv.collapse(frustum, logits, depths)
    np.testing.assert_allclose(np.asarray(depth), np.asarray(depths)[plane], rtol=1e-6)
    pick = np.take_along_axis(np.asarray(frustum), plane[None, :, :, None], axis=0)[0]
    np.testing.assert_allclose(np.asarray(feats), pick / d, rtol=1e-6)  # the official mean over depth


# --------------------------------------------------------------------------------------------------
# Wiring of every variant (traced, not compiled)


def _abstract_step(spec, mc, batch):
    state = jax.eval_shape(lambda: train.init_state(spec, mc, batch, jax.random.key(0, impl="rbg")))
    step = train.step_function(spec, mc)
    new, m = jax.eval_shape(lambda s, b: step(s, b, jax.random.key(1, impl="rbg")), state, batch)
    with train.dtype_policy():
        pred = jax.eval_shape(lambda s, i: spec.predict(mc, s, i), state, train.strip_inputs(spec, batch))
    return state, new, m, pred


@pytest.mark.parametrize("name", ["deepvoxels", "deepvoxels_no_occlusion", "dv_tatarchenko", "dv_worrall", "dv_pix2pix"])
def test_wiring(obj, name):
    spec = models.get(name)
    tc, mc = train.resolve_config(spec, "smoke", {"num_devices": "1"})
    ds = load_dataset(obj, "train", image_size=tc.image_size)
    batch = train.train_batch(spec, mc, ds, tc, 0)
    assert "tgt_image" not in spec.inputs and "tgt_depth" not in spec.inputs
    state, new, m, pred = _abstract_step(spec, mc, batch)
    assert pred["image"].shape == (1, 16, 16, 3)
    assert jax.tree.structure(new) == jax.tree.structure(state)
    assert "loss" in m and "loss/l1" in m and "grad_norm/g" in m
    if name.startswith("deepvoxels"):
        assert spec.inputs == ("tgt_c2w", "intrinsics")
        r, c = mc.grid_resolution, mc.grid_features
        assert state.collections["grid"]["volume"].shape == (r, r, r, c)
        assert ("depth" in pred) == (name == "deepvoxels")
        assert "grad_norm/d" in m
    else:
        assert "src_image" in spec.inputs and "depth" not in pred
        assert ("d" in state.params) == (name == "dv_pix2pix")


def _convs(params):
    """(kernel shape, has bias) of each `PadConv` of a module, in creation order."""
    names = sorted((n for n in params if n.startswith("PadConv")), key=lambda n: int(n.split("_")[-1]))
    conv = [next(iter(params[n].values())) for n in names]  # its one conv (2D: nn.Conv; 3D: Conv3D)
    return [(tuple(c["kernel"].shape), "bias" in c) for c in conv]


def test_official_unet_blocks_are_the_official_layers():
    """``official``: in-layer, prep + down per level, up + post per level, out-layer (BN + ReLU when not
    linear), no norm (a bias) at the innermost level's down and up convs; the compact net keeps one conv
    per level. Breaks if a prep, post or in-layer conv is dropped, or the centre block gets a norm."""
    x = jnp.ones((1, 16, 16, 3))
    keys = {"params": jax.random.key(0), "dropout": jax.random.key(1)}
    compact = jax.eval_shape(lambda: dv.UNet((4, 8, 8), 2).init(keys, x, train=True))["params"]
    assert _convs(compact) == [((4, 4, 3, 4), True), ((4, 4, 4, 8), False), ((4, 4, 8, 8), True),
                               ((3, 3, 8, 8), False), ((3, 3, 16, 4), False), ((3, 3, 8, 4), False),
                               ((3, 3, 7, 2), True)]
    net = dv.UNet((4, 8, 8), 2, official=True, out_linear=False)
    official = jax.eval_shape(lambda: net.init(keys, x, train=True))["params"]
    assert _convs(official) == [
        ((3, 3, 3, 4), False),                                            # in-layer
        ((3, 3, 4, 4), False), ((4, 4, 4, 4), False),                     # level 0: prep, down
        ((3, 3, 4, 4), False), ((4, 4, 4, 8), False),                     # level 1
        ((3, 3, 8, 8), True), ((4, 4, 8, 8), True),                       # innermost: no norm
        ((3, 3, 8, 8), True), ((3, 3, 8, 8), False),                      # its up (no norm), post
        ((3, 3, 16, 4), False), ((3, 3, 4, 4), False),                    # up, post
        ((3, 3, 8, 4), False), ((3, 3, 4, 4), False),                     # up, post
        ((3, 3, 8, 2), False)]                                            # out-layer, then BN + ReLU
    assert sum(n.startswith("BatchNorm") for n in official) == 11
    v = net.init(keys, x, train=True)
    ramp = jnp.broadcast_to(jnp.arange(16.0)[None, :, None, None] / 16, x.shape)
    y = net.apply(v, x + ramp, train=True, rngs={"dropout": jax.random.key(2)}, mutable=["batch_stats"])[0]
    assert float(y.min()) >= 0.0 and float(y.max()) > 0.0  # the non-linear out-layer
    cfg = dv.DeepVoxelsConfig(image_size=32, feature_size=8, grid_resolution=8, grid_features=4, nf0=4,
                              max_features=8, occlusion_widths="official", blocks="compact")
    occ = dv.OcclusionNet(cfg)
    f = jnp.ones((1, 16, 8, 8, 4))
    p = jax.eval_shape(lambda: occ.init(keys, f, train=True))["params"]
    assert [k[0][-1] for k in _convs(p["UNet_0"])][:3] == [8, 16, 16]  # 4 -> 8 -> 16, capped at 4x
    with pytest.raises(ValueError, match="blocks"):
        dv.DeepVoxelsConfig(blocks="pytorch")
    with pytest.raises(ValueError, match="occlusion_widths"):
        dv.DeepVoxelsConfig(occlusion_widths="wide")


@pytest.mark.parametrize("over", [{"blocks": "official"}, {"blocks": "official", "occlusion_widths": "official"}])
def test_official_blocks_wire_through_the_model(obj, over):
    spec = models.get("deepvoxels")
    tc, mc = train.resolve_config(spec, "smoke", {"num_devices": "1", **over})
    ds = load_dataset(obj, "train", image_size=tc.image_size)
    state, new, m, pred = _abstract_step(spec, mc, train.train_batch(spec, mc, ds, tc, 0))
    _, compact = train.resolve_config(spec, "smoke", {"num_devices": "1"})
    state0, *_ = _abstract_step(spec, compact, train.train_batch(spec, compact, ds, tc, 0))
    count = lambda s: sum(int(np.prod(x.shape)) for x in jax.tree.leaves(s.params["g"]))  # noqa: E731
    assert count(state) > count(state0) and pred["image"].shape == (1, 16, 16, 3) and "depth" in pred


def test_baseline_pose_codes():
    c2w = jnp.asarray(_poses(2), jnp.float32)
    code = dvb.pose_code(c2w, c2w)
    np.testing.assert_allclose(np.asarray(code), np.tile(np.eye(4)[:3].reshape(1, 12), (2, 1)), atol=1e-5)
    rot = dvb.relative_rotation(c2w[:1], c2w[1:])
    want = np.linalg.inv(np.asarray(c2w[1])) @ np.asarray(c2w[0])
    np.testing.assert_allclose(np.asarray(rot[0]), want[:3, :3], atol=1e-5)


def test_config_validation():
    with pytest.raises(ValueError, match="powers of 2"):
        dv.DeepVoxelsConfig(image_size=48)
    with pytest.raises(ValueError, match="grid_resolution"):
        dv.DeepVoxelsConfig(grid_resolution=10)
    with pytest.raises(ValueError, match="kind"):
        dvb.BaselineConfig(kind="vae")
    assert dv.border_pixels(512) == 5 and dv.border_pixels(64) == 1 and dv.border_pixels(16) == 1


# --------------------------------------------------------------------------------------------------
# The persistent grid through train.fit: checkpointed, resumed bit-identically; a smoke run that learns


def test_grid_resumes_bit_identically_and_the_model_beats_a_constant(obj, tmp_path):
    spec = models.get("deepvoxels")
    ds = load_dataset(obj, "train", image_size=16)
    quiet = {"progress": "false", "tensorboard": "false", "num_devices": "1", "eval_every": "0", "image_every": "0",
             "log_every": "20"}

    def config(steps, ckpt_every):
        return train.resolve_config(spec, "smoke", {**quiet, "steps": str(steps), "ckpt_every": str(ckpt_every)})

    # Resumption on a short schedule (one compiled step serves every fit): 8 steps in one go equal
    # 4 steps, a checkpoint, and 4 more, bit for bit -- the persistent grid included.
    tc, mc = config(8, 4)
    full = train.fit(spec, ds, tmp_path / "full", tc, mc, preset="smoke")
    train.fit(spec, ds, tmp_path / "resumed", config(4, 4)[0], mc, preset="smoke")
    resumed = train.fit(spec, ds, tmp_path / "resumed", tc, mc, preset="smoke")
    assert resumed.start_step == 4
    grid = np.asarray(full.state.collections["grid"]["volume"])
    assert np.abs(grid).max() > 0  # the grid was integrated into
    same = jax.tree.map(lambda a, b: bool(np.array_equal(np.asarray(a), np.asarray(b))), full.state, resumed.state)
    assert all(jax.tree.leaves(same)), same

    # A run long enough to learn (checkpoints at the start and the end only); the checkpoint holds the
    # grid: a scored run renders from it
    learned = train.fit(spec, ds, tmp_path / "learned", *config(160, 0), preset="smoke")
    grid = np.asarray(learned.state.collections["grid"]["volume"])
    scored = train.score_run(tmp_path / "learned", obj, "test", checkpoint="latest")
    assert scored.step == 160
    ckpt_grid = np.asarray(scored.state.collections["grid"]["volume"])
    np.testing.assert_array_equal(ckpt_grid, grid)
    test = load_dataset(obj, "test", image_size=16)
    constant = np.broadcast_to(ds.images.mean(axis=(0, 1, 2)), test.images.shape)
    b = dv.border_pixels(16)
    crop = lambda x: jnp.asarray(x[:, b:-b, b:-b])  # noqa: E731
    psnr_constant = float(np.mean(np.asarray(metrics.psnr(crop(constant.astype(np.float32)), crop(test.images)))))
    assert scored.evaluation.summary["psnr"] > psnr_constant + 0.2, (scored.evaluation.summary["psnr"], psnr_constant)
    assert np.isfinite(scored.evaluation.summary["abs_rel"])

    # pose refinement differentiates the render in the camera's rotation; training renders take no
    # gradient in the pose (exact zeros)
    from nvs_jax import pose_tools

    c2w0 = jnp.asarray(test.c2w[0], jnp.float32)
    inputs = {"intrinsics": jnp.asarray(test.intrinsics[:1])}
    weights = jnp.asarray(np.random.default_rng(0).normal(size=(16, 16, 3)), jnp.float32)

    def rotation_grad(pose_gradient):
        def score(v):
            pose = pose_tools.turn_camera(c2w0, v)[None]
            img = dv.predict(mc, learned.state, {**inputs, "tgt_c2w": pose}, pose_gradient=pose_gradient)["image"][0]
            return jnp.sum(img * weights)
        return np.asarray(jax.jit(jax.grad(score))(jnp.zeros(3, jnp.float32)))

    g = rotation_grad(True)
    assert np.all(np.isfinite(g)) and np.abs(g).max() > 1e-3, g
    np.testing.assert_array_equal(rotation_grad(False), np.zeros(3))


# --------------------------------------------------------------------------------------------------
# Pose refinement (the pose-noise ablation's recovery)


def test_rotation_vector_against_scipy_and_errors():
    from scipy.spatial.transform import Rotation

    from nvs_jax import pose_tools

    for v in ([0.0, 0.0, 0.0], [0.3, -0.2, 0.1], [1e-7, 0.0, 0.0], [0.0, 2.5, -1.0]):
        np.testing.assert_allclose(np.asarray(pose_tools.rotation_matrix(jnp.asarray(v, jnp.float32))),
                                   Rotation.from_rotvec(v).as_matrix(), atol=2e-6)
    g = jax.grad(lambda v: jnp.sum(pose_tools.rotation_matrix(v)))(jnp.zeros(3, jnp.float32))
    assert np.all(np.isfinite(np.asarray(g)))
    c2w = jnp.asarray(_poses(1)[0], jnp.float32)
    turned = pose_tools.turn_camera(c2w, jnp.asarray([0.0, 0.0, np.deg2rad(4.0)], jnp.float32))
    np.testing.assert_allclose(pose_tools.rotation_error_deg(turned, c2w), 4.0, atol=1e-3)
    np.testing.assert_array_equal(np.asarray(turned[:3, 3]), np.asarray(c2w[:3, 3]))  # the centre stays


def test_refine_rotation_recovers_a_turned_camera():
    """Levenberg-Marquardt on the photometric residual of a differentiable renderer (Gaussian blobs of
    coloured 3D points) brings a camera turned by ~5° back to within 0.2° of the truth."""
    from nvs_jax import pose_tools

    s = 32
    rng = np.random.default_rng(0)
    params = (jnp.asarray(rng.uniform(-0.8, 0.8, (40, 3)), jnp.float32), jnp.asarray(rng.uniform(0, 1, (40, 3)), jnp.float32))
    k = jnp.asarray([[40.0, 0, 15.5], [0, 40.0, 15.5], [0, 0, 1]], jnp.float32)

    def render(p, c2w):
        pts, cols = p
        w2c = jnp.linalg.inv(c2w)
        pc = pts @ w2c[:3, :3].T + w2c[None, :3, 3]
        uv = pc @ k.T
        uv = uv[:, :2] / uv[:, 2:3]
        yy, xx = jnp.mgrid[0:s, 0:s].astype(jnp.float32)
        d2 = (xx[..., None] - uv[None, None, :, 0]) ** 2 + (yy[..., None] - uv[None, None, :, 1]) ** 2
        return jnp.exp(-d2 / 8.0) @ cols

    truth = jnp.asarray(_poses(1)[0], jnp.float32)
    image = render(params, truth)
    noisy = pose_tools.turn_camera(truth, jnp.deg2rad(jnp.asarray([3.0, -2.0, 4.0], jnp.float32)))
    assert pose_tools.rotation_error_deg(noisy, truth) > 5.0
    fit = pose_tools.refine_rotation(render, params, image, noisy, border=1)
    assert pose_tools.rotation_error_deg(fit.c2w, truth) < 0.2
    assert fit.cost < 1e-3 * fit.cost_start
    np.testing.assert_array_equal(fit.c2w[:3, 3], np.asarray(noisy[:3, 3]))
    with pytest.raises(ValueError, match="border"):
        pose_tools.refine_rotation(render, params, image, noisy, border=16)
    # the viewing direction alone: the roll stays exactly where it started, the direction is recovered
    rolled = pose_tools.turn_camera(truth, jnp.deg2rad(jnp.asarray([3.0, -2.0, 0.0], jnp.float32)))
    rolled = pose_tools.turn_camera(rolled, jnp.deg2rad(jnp.asarray([0.0, 0.0, 2.0], jnp.float32)))
    fit2 = pose_tools.refine_rotation(render, params, image, rolled, border=1, axes=(0, 1))
    assert fit2.v[2] == 0.0
    z_err = np.rad2deg(np.arccos(np.clip(np.dot(fit2.c2w[:3, 2], np.asarray(truth[:3, 2])), -1, 1)))
    assert z_err < 0.5 < pose_tools.rotation_error_deg(fit2.c2w, truth)
    with pytest.raises(ValueError, match="axes"):
        pose_tools.refine_rotation(render, params, image, noisy, axes=(0, 3))
