"""DeepVoxels' joint pose refinement (beyond the paper, ``pose_refine``): a rotation vector per
training view, turned into its camera wherever the view is a target or a source, stepped on G's loss.

Checked against a step without refinement on cameras turned by scipy (the same loss and the same G
update), exact zeros for the views a step does not render, the ``pose_start`` gate, and the pose
gradient against central differences of the loss."""

import dataclasses

import numpy as np
import optax
import pytest
from scipy.spatial.transform import Rotation

import jax
import jax.numpy as jnp

from nvs_jax import models, train
from nvs_jax import deepvoxels as dv
from nvs_jax.data import generate, load_dataset


# SGD at rate 1 everywhere: a step's update is minus its gradient, so the gradients themselves are compared
SGD = {"g": optax.sgd(1.0), "d": optax.sgd(1.0), "pose": optax.sgd(1.0)}


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    path = generate("object", tmp_path_factory.mktemp("object") / "ds", size=32, views=12, seed=0, progress=False)
    spec = models.get("deepvoxels")
    tc, mc = train.resolve_config(spec, "smoke", {"num_devices": "1", "pose_refine": "true", "pose_start": "0.5"})
    ds = load_dataset(path, "train", image_size=tc.image_size)
    mc = spec.configure(mc, ds)
    batch = train.train_batch(spec, mc, ds, tc, 0)
    state = train.init_state(spec, mc, batch, jax.random.key(0, impl="rbg"))
    plain = dataclasses.replace(mc, pose_refine=False)
    steps = {"refine": _step(mc, SGD), "plain": _step(plain, {k: SGD[k] for k in ("g", "d")})}
    return spec, mc, ds, batch, state, steps


def _step(mc, opts):
    return jax.jit(lambda s, b, k, f: dv.train_step(mc, s, b, key=k, fraction=f, optimizers=opts))


def _with_pose(state, v):
    return state.replace(params={**state.params, "pose": jnp.asarray(v)})


def _turned(c2w, v):
    """c2w [4, 4] · R(v) on its rotation block, R from scipy (the reference)."""
    out = np.asarray(c2w, np.float64).copy()
    out[:3, :3] = out[:3, :3] @ Rotation.from_rotvec(np.asarray(v, np.float64)).as_matrix()
    return out.astype(np.float32)


def _views(batch):
    """The step's two targets (a set) and its source."""
    return {int(batch["index"][0]), int(batch["tgt2_index"][0])}, int(batch["src_index"][0])


def test_configure_sets_the_view_count_and_init_asks_for_it(setup):
    spec, mc, ds, batch, state, _ = setup
    assert mc.num_views == len(ds.c2w) and state.params["pose"].shape == (len(ds.c2w), 3)
    assert not np.any(np.asarray(state.params["pose"]))
    assert set(spec.optimizers(mc)) == {"g", "d", "pose"}
    with pytest.raises(ValueError, match="num_views"):
        dv.init(dataclasses.replace(mc, num_views=0), batch, key=jax.random.key(0))
    with pytest.raises(ValueError, match="pose_start"):
        dv.DeepVoxelsConfig(pose_start=1.0)
    with pytest.raises(ValueError, match="pose_lr"):
        dv.DeepVoxelsConfig(pose_lr=0.0)
    plain = dataclasses.replace(mc, pose_refine=False)
    assert "src_index" not in dv.batch(plain, ds, [0], rng=np.random.default_rng(0))


def test_the_refined_step_is_the_plain_step_at_the_turned_cameras(setup):
    spec, mc, ds, batch, state, steps = setup
    v = np.random.default_rng(3).uniform(-0.1, 0.1, (mc.num_views, 3)).astype(np.float32)
    key, f = jax.random.key(5, impl="rbg"), jnp.float32(0.75)
    new, logs = steps["refine"](_with_pose(state, v), batch, key, f)

    turned = dict(batch)
    for c2w, index in (("tgt_c2w", "index"), ("tgt2_c2w", "tgt2_index"), ("src_c2w", "src_index")):
        turned[c2w] = _turned(batch[c2w][0], v[batch[index][0]])[None]
    p_state = state.replace(params={k: state.params[k] for k in ("g", "d")},
                            opt_state={k: state.opt_state[k] for k in ("g", "d")})
    p_new, p_logs = steps["plain"](p_state, turned, key, f)
    for name in ("loss", "loss/l1", "loss/gan_g", "loss/d"):
        np.testing.assert_allclose(float(logs[name]), float(p_logs[name]), rtol=1e-4, err_msg=name)
    for net in ("g", "d"):  # the gradients (SGD at rate 1), every parameter of the net in one vector
        flat = [np.concatenate([np.ravel(x) for x in jax.tree.leaves(t)]) for t in
                (state.params[net], new.params[net], p_new.params[net])]
        ga, gb = flat[0] - flat[1], flat[0] - flat[2]
        np.testing.assert_allclose(ga, gb, rtol=1e-3, atol=1e-4 * np.abs(gb).max(), err_msg=net)
    np.testing.assert_allclose(np.asarray(new.collections["grid"]["volume"]),
                               np.asarray(p_new.collections["grid"]["volume"]), rtol=1e-4, atol=1e-5)

    # the two targets turn; every other view, the source among them unless it is a target, keeps its rotation
    targets, src = _views(batch)
    moved = np.any(np.asarray(new.params["pose"]) != v, axis=1)
    assert set(np.flatnonzero(moved)) == targets
    assert src in targets or not moved[src]
    assert np.isfinite(float(logs["pose/turn_deg"]))


def test_the_pose_gradient_is_finite_at_zero_and_gated_by_pose_start(setup):
    spec, mc, ds, batch, state, steps = setup
    key = jax.random.key(2, impl="rbg")
    before, _ = steps["refine"](state, batch, key, jnp.float32(0.25))
    after, _ = steps["refine"](state, batch, key, jnp.float32(0.5))
    assert not np.any(np.asarray(before.params["pose"]))  # exact zeros before pose_start
    pose = np.asarray(after.params["pose"])
    assert np.all(np.isfinite(pose))
    targets, _ = _views(batch)
    assert set(np.flatnonzero(np.any(pose != 0, axis=1))) == targets
    for a, b in zip(jax.tree.leaves(before.params["g"]), jax.tree.leaves(after.params["g"])):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))  # the gate touches the poses only


def test_the_pose_gradient_matches_central_differences(setup):
    spec, mc, ds, batch, state, steps = setup
    key, f = jax.random.key(7, impl="rbg"), jnp.float32(0.75)
    rng = np.random.default_rng(4)
    v = rng.uniform(-0.05, 0.05, (mc.num_views, 3)).astype(np.float32)
    grad = v - np.asarray(steps["refine"](_with_pose(state, v), batch, key, f)[0].params["pose"])
    assert np.abs(grad).max() > 0
    u = np.zeros_like(v)
    for i in _views(batch)[0]:
        u[i] = rng.normal(size=3)
    u /= np.linalg.norm(u)
    eps = 1e-4  # the loss is piecewise smooth (trilinear sampling, L1): wider steps cross its kinks

    def loss(x):
        return float(steps["refine"](_with_pose(state, x), batch, key, f)[1]["loss"])
    fd = (loss(v + eps * u) - loss(v - eps * u)) / (2 * eps)
    np.testing.assert_allclose(float(np.sum(grad * u)), fd, rtol=0.02)
