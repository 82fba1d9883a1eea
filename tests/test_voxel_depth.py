"""experiments/rgbdgan/voxel_depth.py: the opacity weights and the three depths it reads from a voxel
generator's logits, against the model's own compositing and hand-made columns."""

from pathlib import Path

import numpy as np

import jax.numpy as jnp

from nvs_jax import experiment as ex, rgbdgan_voxel as rv

vd = ex.load_module(Path(__file__).resolve().parents[1] / "experiments" / "rgbdgan" / "voxel_depth.py")


def test_the_reported_depth_is_the_models_composite():
    rng = np.random.default_rng(0)
    logits = rng.normal(0.0, 3.0, (2, 8, 5, 4)).astype(np.float32)
    planes = np.linspace(0.5, 1.5, 8).astype(np.float32)
    middle = rv.middle_depth(8, 0.5, 1.5)
    frustum = jnp.zeros((2, 8, 5, 4, 1), jnp.float32)
    _, depth = rv.composite_planes(frustum, jnp.asarray(logits), jnp.asarray(planes), middle, mode="opacity")
    d = vd.depths_of(vd.weights_of(logits), planes, middle)
    np.testing.assert_allclose(d["reported"], np.asarray(depth), rtol=1e-5, atol=1e-6)
    assert np.all(d["total"] <= 1.0 + 1e-12)


def test_hand_made_columns():
    planes = np.array([1.0, 2.0, 3.0, 4.0])
    big = 30.0  # sigmoid(30) = 1 to double precision's eps
    # pixel 0: one opaque plane (the third); pixel 1: empty; pixel 2: two planes of opacity 0.4 each
    logits = np.full((1, 4, 1, 3), -big)
    logits[0, 2, 0, 0] = big
    logits[0, 0, 0, 2] = logits[0, 3, 0, 2] = np.log(0.4 / 0.6)
    d = vd.depths_of(vd.weights_of(logits), planes, middle=3.0)
    np.testing.assert_allclose(d["total"][0, 0], [1.0, 0.0, 0.8], atol=1e-9)
    np.testing.assert_allclose(d["reported"][0, 0], [3.0, 3.0, 0.4 * 1 + 0.4 * 4 + 0.2 * 3], atol=1e-9)
    np.testing.assert_allclose(d["normalised"][0, 0], [3.0, 0.0, 2.5], atol=1e-9)  # 0: no surface
    np.testing.assert_allclose(d["first"][0, 0], [3.0, 0.0, 4.0], atol=1e-9)  # cum 0.4, then 0.8 at the 4th
