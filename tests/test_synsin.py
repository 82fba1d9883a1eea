"""SynSin and its variants at the smoke size (32² rooms): learning on a fixed batch, gradients through
the renderer, the loss terms recomputed by hand, the variants' wiring, the small footprint's coverage,
the Vis / InVis masks, and evaluation end to end with checkpoints that reload to identical outputs.

Compilation, not computation, is what these tests spend, so each compiled function is built once per
module and shared: ``synsin`` trains through the trainer's own jitted init and step (`train.make_init`,
`train.make_train_step`, cached per model, config and mesh), which `train.fit` below then reuses; the
other variants' steps are compiled with XLA's backend optimisation off (about half the compile time,
the same arithmetic), and the variants whose parameters have synsin's structure start from synsin's
initial state instead of compiling their own init.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nvs_jax import camera, evaluation, losses, models, synsin, train
from nvs_jax.data import generate, get_batch, load_dataset
from nvs_jax.render.warp import visibility_mask

STEPS = 6
SIZE = 32
FAST_COMPILE = {"xla_backend_optimization_level": 0}


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    path = generate("room", tmp_path_factory.mktemp("room") / "ds", size=SIZE, scenes=3, views=2, seed=0,
                    progress=False)
    return path, load_dataset(path, "train")


@pytest.fixture(scope="module")
def batch(room):
    return get_batch(room[1], np.arange(2))  # host arrays, as the trainer's batches


@pytest.fixture(scope="module")
def mesh():
    return train.make_mesh(0)  # every host device, as `train.fit` makes it for the smoke preset


def _spec(variant):
    return models.get("synsin" if variant == "synsin" else f"synsin_{variant}")


@dataclasses.dataclass
class Run:
    cfg: synsin.SynSinConfig
    state0: train.TrainState  # on the host
    state: train.TrainState
    metrics: list  # per step, the metrics of that step (measured before its update)


def _structure(tree):
    return jax.tree.structure(tree), [(a.shape, a.dtype) for a in jax.tree.leaves(tree)]


@pytest.fixture(scope="module")
def runs(batch, mesh):
    """``runs(variant)``: STEPS smoke-preset train steps of ``variant`` on one fixed batch, run once."""
    cache = {}
    init_key, loop_key = train.root_keys(0)

    def synsin_run():
        spec = _spec("synsin")
        cfg = spec.presets["smoke"][1]
        repl, _ = train.shardings(mesh)
        b = train.put_batch(batch, mesh)
        state = train.make_init(spec, cfg, mesh)(b, init_key, loop_key)
        state0 = jax.device_get(state)  # the trainer's step donates its input
        step = train.make_train_step(spec, cfg, mesh, nan_guard=True)  # exactly as `train.fit` asks for it
        halted = jax.device_put(jnp.asarray(False), repl)
        steps = jax.device_put(jnp.asarray(STEPS, jnp.int32), repl)
        metrics = []
        for _ in range(STEPS):
            state, halted, m = step(state, halted, b, steps)
            metrics.append({k: float(v) for k, v in jax.device_get(m).items()})
        assert not bool(halted), metrics
        return Run(cfg, state0, jax.device_get(state), metrics)

    def variant_run(variant):
        spec = _spec(variant)
        cfg = spec.presets["smoke"][1]
        b = {k: jnp.asarray(v) for k, v in batch.items()}
        abstract = jax.eval_shape(lambda bb, k: train.init_state(spec, cfg, bb, k), b, init_key)
        base = run("synsin").state0
        if _structure(abstract) == _structure(base):
            state = base  # the same networks: their initial state is synsin's
        else:
            init = jax.jit(lambda bb, k, lk: train.init_state(spec, cfg, bb, k).replace(key=lk),
                           compiler_options=FAST_COMPILE)
            state = init(b, init_key, loop_key)
        state0 = jax.device_get(state)
        bare = train.step_function(spec, cfg)

        def one(st):  # the trainer's key schedule: step s draws fold_in(loop key, s)
            new, m = bare(st, b, train.step_key(st))
            return new.replace(step=st.step + 1), m

        step = jax.jit(one, compiler_options=FAST_COMPILE)
        metrics = []
        for _ in range(STEPS):
            state, m = step(state)
            metrics.append({k: float(v) for k, v in jax.device_get(m).items()})
        return Run(cfg, state0, jax.device_get(state), metrics)

    def run(variant):
        if variant not in cache:
            cache[variant] = synsin_run() if variant == "synsin" else variant_run(variant)
        return cache[variant]

    return run


@pytest.mark.parametrize("variant", sorted(synsin.VARIANTS))
def test_variant_trains_on_a_fixed_batch(variant, runs, batch, mesh, monkeypatch):
    """A few smoke steps on one batch lower the L1 loss (each step reports L1 before its update) and
    change every network's parameters, all outputs stay finite, and the loss reaches f and d through
    the renderer, exactly where a path exists (the voxel baselines and the ground-truth-depth variant
    do not use d). Predictions of both renderers are finite images, and draw their noise at test time."""
    r = runs(variant)
    cfg, first = r.cfg, r.metrics[0]
    for m in r.metrics:
        assert all(np.isfinite(v) for v in m.values()), m
    l1 = [m["loss/l1"] for m in r.metrics]
    assert np.mean(l1[-2:]) < l1[0], (variant, l1)
    for net in ("g", "d"):  # the generator (f, d, g) and the discriminators both moved
        before, after = jax.tree.leaves(r.state0.params[net]), jax.tree.leaves(jax.device_get(r.state.params[net]))
        assert max(float(np.abs(a - b).max()) for a, b in zip(after, before)) > 0, net
    assert first["grad_norm/g_g"] > 0
    if cfg.use_features:
        assert first["grad_norm/g_f"] > 0
    # d is reached only through the splatted point positions (or its own depth loss)
    reaches_d = cfg.renderer == "points" and (cfg.depth_source == "predicted" or cfg.depth_supervision > 0)
    assert (first["grad_norm/g_d"] > 0) == reaches_d, (variant, first["grad_norm/g_d"])
    if variant in ("gt_depth", "vox_unet"):  # one prediction per renderer besides synsin's in the fit test
        spec = _spec(variant)

        def predict_inputs(state, b):  # what `train.make_predict` runs: predict sees only the model's inputs
            with train.dtype_policy():
                return spec.predict(cfg, state, train.strip_inputs(spec, b))

        predict = jax.jit(predict_inputs, compiler_options=FAST_COMPILE)
        b = {k: jnp.asarray(v) for k, v in batch.items()}
        pred = jax.device_get(predict(r.state, b))
        assert pred["image"].shape == (2, SIZE, SIZE, 3) and pred["depth"].shape == (2, SIZE, SIZE)
        assert np.all(np.isfinite(pred["image"])) and np.all(np.isfinite(pred["depth"]))
        assert 0.0 <= float(pred["image"].min()) and float(pred["image"].max()) <= 1.0
    if variant == "gt_depth":
        # the batch norm noise is drawn at test time too, from a fixed key: another key, another image
        monkeypatch.setattr(synsin, "EVAL_NOISE_SEED", synsin.EVAL_NOISE_SEED + 1)
        other = jax.device_get(jax.jit(lambda st, bb: predict_inputs(st, bb),  # a new function: traced again
                                       compiler_options=FAST_COMPILE)(r.state, b))
        assert float(np.abs(other["image"] - pred["image"]).max()) > 1e-4
        # with the true source depth, the rendered target depth is the target's true depth where covered
        gt, d = batch["tgt_depth"], pred["depth"]
        covered = d > 0
        assert covered.mean() > 0.5
        assert np.median(np.abs(d[covered] - gt[covered]) / gt[covered]) < 0.02


def test_registry_and_presets():
    names = models.names()
    for v in synsin.VARIANTS:
        name = "synsin" if v == "synsin" else f"synsin_{v}"
        assert name in names
        spec = models.get(name)
        assert spec.family == "room" and spec.needs_pairs
        assert set(spec.presets) == {"smoke", "cpu", "paper", "released", "gpu"}
        # "released" is the paper's network and schedule with the released optimisers' learning rates
        assert spec.presets["released"][0] == spec.presets["paper"][0] == train.schedule("room", "paper")
        released, paper = spec.presets["released"][1], spec.presets["paper"][1]
        assert dataclasses.replace(released, lr_g=paper.lr_g, lr_d=paper.lr_d) == paper
        # "gpu": the released networks and learning rates at the paper's 256², the noise started at zero
        gpu_sched, gpu = spec.presets["gpu"]
        assert gpu_sched["image_size"] == 256 and gpu_sched["batch_size"] == 8
        assert dataclasses.replace(gpu, noise_init=released.noise_init) == released
        assert gpu.noise_init == ("released" if v == "released_noise" else "zero")  # that variant's point
    paper = synsin.variant_config("synsin", "paper")
    assert (paper.radius_256, paper.points_per_pixel, paper.gamma, paper.compositor) == (4.0, 128, 1.0, "alpha")
    assert (paper.lr_g, paper.lr_d, paper.b1, paper.b2) == (1e-4, 1e-2, 0.0, 0.9)
    released = synsin.variant_config("synsin", "released")
    assert (released.lr_g, released.lr_d, released.b1, released.b2) == (5e-4, 2e-3, 0.0, 0.9)
    # the released networks: f 32, 32, 32, 64 x 5; g 64, 128 down, 256 down, 256, 128 up, 128 up, 128, 3
    assert [w for w, _ in paper.f_blocks] == [32, 32, 32, 64, 64, 64, 64, 64]
    assert paper.g_blocks == ((64, "id"), (128, "down"), (256, "down"), (256, "id"), (128, "up"), (128, "up"),
                              (128, "id"), (3, "id"))
    assert 2 ** len(paper.depth_features) == 256  # d goes down to 1 x 1 at 256²
    assert 2 ** len(synsin.variant_config("synsin", "cpu").depth_features) == 64  # and at the cpu preset's 64²
    assert paper.voxel_scale == 4 and synsin.variant_config("vox_ours", "cpu").voxel_scale == 2
    with pytest.raises(ValueError, match="variant"):
        synsin.variant_config("nope")
    with pytest.raises(ValueError, match="preset"):
        synsin.variant_config("synsin", "nope")
    with pytest.raises(ValueError, match="renderer"):
        synsin.SynSinConfig(renderer="mesh")
    with pytest.raises(ValueError, match="content_weights"):
        synsin.SynSinConfig(content_weights="/no/such/vgg.npz")
    with pytest.raises(ValueError, match="g_blocks"):
        synsin.SynSinConfig(g_blocks=((64, "id"),))  # g's last block is its 3-channel output
    with pytest.raises(ValueError, match="f_blocks"):
        synsin.SynSinConfig(f_blocks=((32, "id"),))  # f's last block is feature_dim wide
    with pytest.raises(ValueError, match="radius_px"):
        synsin.SynSinConfig(radius_px=-1.0)


def test_fit_evaluate_and_reload(room, tmp_path, runs, mesh):
    """`train.fit` end to end (its init and step are the ones compiled for the synsin run above),
    evaluation and a reload from the checkpoint that predicts identically."""
    runs("synsin")
    path, ds = room
    spec = models.get("synsin")
    train_cfg, model_cfg = train.resolve_config(spec, "smoke", {"steps": "2", "progress": "false", "tensorboard": "false"})
    assert train.make_mesh(train_cfg.num_devices) == mesh
    workdir = tmp_path / "run"
    result = train.fit(spec, ds, workdir, train_cfg, model_cfg, val_ds=load_dataset(path, "val"), preset="smoke",
                       data_path=path)
    example = get_batch(ds, np.arange(train_cfg.batch_size))
    restored = train.restore_state(spec, train_cfg, model_cfg, workdir, example, mesh, which="latest")
    b = train.put_batch(example, mesh)
    evaluate = train.make_eval_step(spec, model_cfg, mesh)  # compiled by fit's validation already
    a, _ = evaluate(result.state, b)
    r, _ = evaluate(restored, b)
    np.testing.assert_array_equal(np.asarray(a["image"]), np.asarray(r["image"]))
    np.testing.assert_array_equal(np.asarray(a["depth"]), np.asarray(r["depth"]))
    per = train.evaluate_dataset(spec, model_cfg, restored, load_dataset(path, "test"), train_cfg.batch_size,
                                 mesh).per_example
    assert {"psnr", "ssim", "psnr_vis", "psnr_invis"} <= set(per)
    assert np.all(np.isfinite(per["psnr"]))


@pytest.fixture(scope="module")
def recompute(batch):
    """``recompute(state, key) -> (generator outputs, discriminator outputs on [real, fake])`` of the
    synsin networks in training mode, jitted once (depth_supervised has the same networks)."""
    cfg = synsin.variant_config("synsin", "smoke")
    gen, disc = synsin._nets(cfg)
    b = {k: jnp.asarray(v) for k, v in batch.items()}

    def fwd(params, collections, key):
        with train.dtype_policy():
            out, _ = gen.apply({"params": params["g"], **collections["g"]}, *synsin._gen_inputs(b), train=True,
                               rngs={"noise": key}, mutable=["batch_stats"])
            real = b["tgt_image"] * 2.0 - 1.0
            both, _ = disc.apply({"params": params["d"], **collections["d"]},
                                 jnp.concatenate([real, out["image"] * 2.0 - 1.0]), train=True, mutable=["batch_stats"])
        return out, both

    fwd = jax.jit(fwd, compiler_options=FAST_COMPILE)
    return cfg, lambda state, key: jax.device_get(fwd(state.params, state.collections, key))


@pytest.mark.parametrize("variant", ["synsin", "depth_supervised"])
def test_losses_are_the_papers_terms_with_their_signs_and_weights(variant, runs, batch, recompute):
    """Sec. 3.4 with the released weighting: L_G = λ_l1 L1 + λ_GAN (hinge_G + λ_feat FM) (+ λ_depth
    L_depth), FM summed over D's layers and averaged over its two scales; each term recomputed here
    from the networks' outputs of the first step, and the discriminator's hinge loss likewise."""
    r = runs(variant)
    cfg, m = r.cfg, r.metrics[0]
    synsin_cfg, fwd = recompute
    assert dataclasses.replace(cfg, depth_supervision=0.0) == synsin_cfg  # the same networks
    out, both = fwd(r.state0, train.step_key(r.state0))  # the key the first step drew its noise from
    b = 2
    logits = [scale[-1] for scale in both]
    gan_ref = np.mean([-lg[b:].mean() for lg in logits])
    d_ref = np.mean([np.maximum(0, 1 - lg[:b]).mean() + np.maximum(0, 1 + lg[b:]).mean() for lg in logits])
    # the released code: Σ_D Σ_layers λ_feat / num_D · L1; here fm is that without λ_feat
    assert all(len(scale) == cfg.disc_layers + 2 for scale in both)
    fm_ref = np.mean([np.sum([np.abs(a[:b] - a[b:]).mean() for a in scale[:-1]]) for scale in both])
    l1_ref = np.abs(out["image"] - batch["tgt_image"]).mean()
    np.testing.assert_allclose(m["loss/l1"], l1_ref, rtol=1e-4)
    np.testing.assert_allclose(m["loss/gan_g"], gan_ref, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(m["loss/d"], d_ref, rtol=1e-4)
    np.testing.assert_allclose(m["loss/feature_matching"], fm_ref, rtol=1e-4)
    assert m["loss/feature_matching"] > 1e-4
    assert (cfg.l1_weight, cfg.gan_weight, cfg.fm_weight) == (1.0, 1.0, 10.0)
    expect = l1_ref + gan_ref + 10.0 * fm_ref
    if variant == "depth_supervised":
        gt = batch["src_depth"]
        mask = gt > 0
        dl_ref = np.abs(out["src_depth"] - gt)[mask].mean()
        np.testing.assert_allclose(m["loss/depth"], dl_ref, rtol=1e-4)
        assert m["loss/depth"] > 0
        expect += cfg.depth_supervision * dl_ref
    else:
        assert "loss/depth" not in m
    np.testing.assert_allclose(m["loss"], expect, rtol=1e-4)


def test_feature_matching_has_the_released_weight():
    """Hand-computed: two scales, D layers whose |real − fake| are constants, plus logit maps that
    feature matching ignores. Released: λ_feat / num_D · Σ_D Σ_layers L1 = 10 / 2 · ((1 + 2 + 3) + 0.5)."""
    def acts(values, logit):
        return [jnp.full((2, 4, 4, 3), v, jnp.float32) for v in values] + [jnp.full((2, 4, 4, 1), logit, jnp.float32)]

    real = [acts([0.0, 0.0, 0.0], 5.0), acts([1.0], 5.0)]
    fake = [acts([1.0, -2.0, 3.0], -7.0), acts([1.5], -7.0)]
    cfg = synsin.variant_config("synsin", "paper")
    np.testing.assert_allclose(cfg.fm_weight * float(synsin.feature_matching(real, fake)), 32.5, rtol=1e-6)
    # the mean over layers would give 10 / 2 · (2 + 0.5) = 12.5
    assert float(losses.feature_matching(real, fake, reduction="mean_layers")) * cfg.fm_weight == pytest.approx(12.5)


def _tree_paths(tree):
    return ["/".join(str(getattr(k, "key", k)) for k in path) for path, _ in jax.tree_util.tree_flatten_with_path(tree)[0]]


def test_variant_wiring(batch):
    """rgb splats the input colours (no f); noise-injected batch norm is in f and in g; hard z keeps one
    point per pixel; the GT-depth variant reads the source depth; small footprint shrinks the radius."""
    b = {k: jnp.asarray(v) for k, v in batch.items()}
    key = jax.random.key(0, impl=train.KEY_IMPL)

    def shapes(name, cfg):  # the parameter tree without computing (or compiling) anything
        return jax.eval_shape(lambda bb, k: train.init_state(models.get(name), cfg, bb, k), b, key)

    rgb = synsin.variant_config("rgb", "smoke")
    state = shapes("synsin_rgb", rgb)
    assert "f" not in state.params["g"] and "d" in state.params["g"]
    full = shapes("synsin", synsin.variant_config("synsin", "smoke")).params["g"]
    for net in ("f", "g"):  # the noise projections W_g, W_b of every noise-injected batch norm, in f and g
        paths = _tree_paths(full[net])
        assert any("NoiseBatchNorm" in p and p.endswith("gain/kernel") for p in paths), (net, paths)
        assert not any("NoiseBatchNorm" in p and p.endswith("scale") for p in paths)  # no affine of BN's own
    # the rendered target of the rgb variant is the source's colours (in [-1, 1]) where covered
    x = b["src_image"] * 2.0 - 1.0
    eye = jnp.broadcast_to(jnp.eye(4, dtype=jnp.float32), b["tgt_from_src"].shape)
    with train.dtype_policy():
        feats, _, alpha = jax.jit(lambda *a: synsin.render_points(rgb, *a), compiler_options=FAST_COMPILE)(
            x, b["src_depth"], eye, b["intrinsics"])
    covered = np.asarray(alpha) > 0.99
    assert covered.mean() > 0.5 and feats.shape[-1] == 3
    np.testing.assert_allclose(np.asarray(feats)[covered], np.asarray(x)[covered], atol=0.15)
    for preset in synsin.PRESETS:
        hard = synsin.variant_config("hard_z", preset)
        assert hard.points_per_pixel == 1 and hard.radius_256 == 4.0 and hard.radius_px == 0
        assert hard.splat_radius(64) == synsin.variant_config("synsin", preset).splat_radius(64) == 1.0
        assert synsin.variant_config("small_footprint", preset).points_per_pixel == 128
        assert synsin.variant_config("gt_depth", preset).depth_source == "gt"
    assert synsin.variant_config("small_footprint", "paper").splat_radius(256) == 0.5


def _box_room_depth(n):
    """z-depth of a box room seen from inside (walls x = ±2, floor y = 1.2, ceiling y = −1.5, back z = 4)."""
    k = camera.intrinsics_from_fov(60.0, (n, n)).astype(np.float32)
    j, i = np.meshgrid(np.arange(n), np.arange(n))
    rx, ry = (j - k[0, 2]) / k[0, 0], (i - k[1, 2]) / k[1, 1]
    with np.errstate(divide="ignore"):
        hits = [np.full((n, n), 4.0), np.where(rx > 0, 2.0 / rx, np.inf), np.where(rx < 0, -2.0 / rx, np.inf),
                np.where(ry > 0, 1.2 / ry, np.inf), np.where(ry < 0, -1.5 / ry, np.inf)]
    return np.min(hits, axis=0).astype(np.float32), k


def _pose(yaw, pitch, roll, t):
    def rot(axes, deg):
        a, m = np.deg2rad(deg), np.eye(3)
        i, j = axes
        m[i, i], m[i, j], m[j, i], m[j, j] = np.cos(a), -np.sin(a), np.sin(a), np.cos(a)
        return m

    m = np.eye(4, dtype=np.float32)
    m[:3, :3] = rot((0, 2), yaw) @ rot((1, 2), pitch) @ rot((0, 1), roll)
    m[:3, 3] = t
    return m


def test_small_footprint_keeps_the_papers_coverage_at_the_cpu_preset():
    """The small-footprint ablation leaves holes; what it tests is how many. Measured on room pairs
    (module docstring), r = 0.5 px at 256² covers 67.7 % of the target's Vis pixels with alpha > 0.01.
    On a constructed box room at 64² under three room-like moves, the cpu preset's footprint covers a
    share within 0.1 of that (0.5 px scaled with the image, 0.125 px, would cover about 5 %)."""
    n = 64
    depth, k = _box_room_depth(n)
    poses = np.stack([_pose(10, 5, 3, (0.2, -0.05, 0.15)), _pose(-15, 8, -5, (-0.25, 0.1, -0.2)),
                      _pose(20, -10, 10, (0.3, 0.1, 0.3))])
    depth_b, k_b = np.broadcast_to(depth, (3, n, n)), np.broadcast_to(k, (3, 3, 3))
    cfg = synsin.variant_config("small_footprint", "cpu")
    def coverage(depth_b, poses, k_b):
        with train.dtype_policy():
            _, _, alpha = synsin.render_points(cfg, jnp.ones((3, n, n, 1), jnp.float32), depth_b, poses, k_b)
            vis = jax.vmap(lambda d, p, kk: visibility_mask(d, kk, p, (n, n)))(depth_b, poses, k_b)
        return alpha, vis

    alpha, vis = jax.jit(coverage, compiler_options=FAST_COMPILE)(jnp.asarray(depth_b), jnp.asarray(poses),
                                                                  jnp.asarray(k_b))
    alpha, vis = np.asarray(alpha), np.asarray(vis)
    shares = [float((a[v] > 0.01).mean()) for a, v in zip(alpha, vis)]
    assert abs(np.mean(shares) - 0.677) < 0.1, shares
    assert all(0.55 < s < 0.9 for s in shares), shares
    assert cfg.points_per_pixel == 128 and cfg.splat_radius(n) == synsin.SMALL_FOOTPRINT_RADIUS_PX


def test_vis_and_invis_masks_on_a_constructed_example():
    """The source sees only the left half of the target (identity pose, depth only on the left): a
    prediction exact on what the source sees and wrong elsewhere has infinite Vis PSNR and finite InVis."""
    n = 16
    k = camera.intrinsics_from_fov(60.0, (n, n)).astype(np.float32)
    depth = np.zeros((1, n, n), np.float32)
    depth[:, :, : n // 2] = 2.0
    target = np.random.default_rng(0).uniform(0.2, 0.8, (1, n, n, 3)).astype(np.float32)
    pred = target.copy()
    pred[:, :, n // 2 + 1:] = np.clip(pred[:, :, n // 2 + 1:] + 0.2, 0, 1)  # the 3x3 dilation reaches column n/2
    batch = {"tgt_image": jnp.asarray(target), "src_depth": jnp.asarray(depth), "intrinsics": jnp.asarray(k[None]),
             "tgt_from_src": jnp.asarray(np.eye(4, dtype=np.float32)[None])}
    per_batch = evaluation.view_synthesis_evaluator(vis_masks=True).per_batch
    with train.dtype_policy():
        out = jax.jit(per_batch, compiler_options=FAST_COMPILE)(batch, {"image": jnp.asarray(pred)})
    assert np.isinf(float(out["psnr_vis"][0]))
    assert np.isfinite(float(out["psnr_invis"][0])) and float(out["psnr_invis"][0]) < 30
    assert float(out["ssim_vis"][0]) > float(out["ssim_invis"][0])


def test_a_few_hundred_smoke_steps_beat_copying_the_input(room, tmp_path, runs):
    """`train.fit` at the smoke preset for 300 steps on the tiny room set, then scored by the shared
    evaluator on the same pairs: the model must beat the non-learned row "copy the input" (PSNR and
    SSIM on Both). Measured breaks: the released noise initialisation at this preset (15.9 dB against
    18.1 for the copy; module docstring of `nvs_jax.synsin`) and a flipped feature-matching sign (3.7 dB).
    It is not a test of single loss terms: with L1 zeroed or its sign flipped, feature matching alone
    still reaches about 23 dB here, and the hinge loss alone 19.6 (the terms are checked one by one
    above)."""
    runs("synsin")  # the trainer's compiled init and step for the smoke preset (the fixture compiled them)
    path, ds = room
    spec = models.get("synsin")
    quiet = {"progress": "false", "tensorboard": "false", "eval_every": "0", "image_every": "0", "log_every": "50",
             "ckpt_every": "0"}
    train_cfg, model_cfg = train.resolve_config(spec, "smoke", {**quiet, "steps": "300"})
    result = train.fit(spec, ds, tmp_path / "run", train_cfg, model_cfg, preset="smoke")
    per = train.evaluate_dataset(spec, model_cfg, result.state, ds, train_cfg.batch_size,
                                 train.make_mesh(train_cfg.num_devices)).per_example
    pairs = get_batch(ds, np.arange(len(ds)))
    copy = evaluation.view_synthesis_evaluator(vis_masks=False).per_batch(
        {k: jnp.asarray(v) for k, v in pairs.items()}, {"image": jnp.asarray(pairs["src_image"])})
    for metric in ("psnr", "ssim"):
        learned, reference = float(np.mean(per[metric])), float(np.mean(np.asarray(copy[metric])))
        assert learned > reference + (0.5 if metric == "psnr" else 0.02), (metric, learned, reference)
