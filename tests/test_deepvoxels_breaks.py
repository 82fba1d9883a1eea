"""DeepVoxels wiring that a trained model can hide: tests that fail when the render's frustum runs from far to
near, when the plane depths reach ``collapse`` in the wrong order, or when ``train_step`` lifts the source
image with another view's camera. Each compares the model's own code path with a value computed
independently of it (the camera z of a known voxel; `integrate` called on the source view)."""

import numpy as np
import pytest

import jax
import jax.numpy as jnp
import flax.linen as nn

from nvs_jax import camera, models, train
from nvs_jax import deepvoxels as dv

S = 16  # image and feature side: no resize between the frustum's depth and the predicted depth map


def _cfg():
    return dv.variant_config("deepvoxels", "smoke", image_size=S, feature_size=S, conv3d_impl="xla")


def _stub_nets(grid_channels: int, gain: float):
    """An interceptor that makes the inpainting U-Net the identity on the grid (it receives [grid, coords])
    and the occlusion net a logit of ``gain`` × the frustum's first channel: the render then puts its
    visibility weight on the planes where the grid's occupancy is sampled."""

    def intercept(next_fun, args, kwargs, context):
        mod = context.module
        if context.method_name == "__call__" and isinstance(mod.parent, dv.DeepVoxelsNet):
            if mod.name == "inpaint":
                return args[0][..., :grid_channels]
            if mod.name == "occlusion":
                return gain * args[0][..., 0]
        return next_fun(*args, **kwargs)

    return intercept


@pytest.mark.parametrize("i", [1, 6], ids=["near_side", "far_side"])
def test_one_occupied_voxel_renders_at_its_planes_depth(i):
    """One occupied voxel, a camera looking straight at it along the principal ray: the depth that
    `predict` returns at the principal pixel is the voxel's camera z, to within half a plane spacing.
    Fails when the frustum is sampled from far to near, or when the depths reach `collapse` reversed:
    either puts the voxel at its depth mirrored about the middle of the plane range, 3 planes or more away."""
    cfg = _cfg()
    grid = cfg.grid
    r, c = cfg.grid_resolution, cfg.grid_features
    # a voxel on the grid's x axis, on the camera's side of the centre (i = 1) or beyond it (i = 6)
    idx = (i, r // 2, r // 2)
    centre = np.asarray(grid.lower, np.float64) + (np.asarray(idx) + 0.5) * grid.voxel_size
    eye = np.array([-3.0, 0.3, 0.8])  # the same camera position for both voxels, on the grid's -x side
    c2w = camera.look_at(eye, target=centre)  # the voxel centre on the principal ray, at camera z = |eye - centre|
    z = float(np.linalg.norm(centre - eye))
    u = v = 8
    k = np.array([[20.0, 0, u], [0, 20.0, v], [0, 0, 1]])

    volume = np.zeros((r, r, r, c), np.float32)
    volume[idx + (0,)] = 1.0
    gen = dv.DeepVoxelsNet(cfg)
    shapes = jax.eval_shape(lambda: gen.init(jax.random.key(0), jnp.zeros((1, 3, 3)), jnp.zeros((1, 4, 4)),
                                             method=lambda m, k, p: m.render(jnp.zeros((r, r, r, c)), k, p,
                                                                             train=False)))
    variables = jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), shapes)
    state = train.TrainState(step=jnp.zeros((), jnp.int32), key=jnp.zeros(4, jnp.uint32),
                             params={"g": variables["params"]}, opt_state={},
                             collections={"g": {"batch_stats": variables["batch_stats"]},
                                          "grid": {"volume": jnp.asarray(volume)}})
    inputs = {"tgt_c2w": jnp.asarray(c2w[None], jnp.float32), "intrinsics": jnp.asarray(k[None], jnp.float32)}
    with nn.intercept_methods(_stub_nets(c, 1e3)):
        depth = np.asarray(dv.predict(cfg, state, inputs)["depth"][0])

    planes = np.asarray(dv.plane_depths(cfg, jnp.asarray(c2w, jnp.float32)))
    assert planes[0] < z < planes[-1]
    mirrored = planes[0] + planes[-1] - z
    assert abs(mirrored - z) > 2.5 * grid.voxel_size  # the test can tell the two orders apart
    assert abs(depth[v, u] - z) <= 0.5 * grid.voxel_size + 1e-4, (depth[v, u], z, mirrored)


def _batch(rng):
    """A DeepVoxels training batch of random images on three distinct cameras (the second target unused here)."""
    poses = camera.sample_hemisphere(3, radius=3.0, rng=rng, min_elevation_deg=10.0, max_elevation_deg=70.0)
    k = camera.intrinsics_from_fov(40.0, (S, S))
    img = rng.uniform(size=(3, 1, S, S, 3)).astype(np.float32)
    out = {"index": np.zeros(1, np.int32)}
    for j, name in enumerate(("tgt", "src", "tgt2")):
        out[f"{name}_image"] = img[j]
        out[f"{name}_c2w"] = poses[j:j + 1].astype(np.float32)
        out["intrinsics" if name == "tgt" else f"{name}_intrinsics"] = k[None].astype(np.float32)
    return out


def test_one_step_grid_is_the_integration_of_the_source_view():
    """After one `train_step` from the empty grid, the persistent grid equals `integrate` of the source
    image at the source camera, computed from the parameters before the step (and not the integration at
    the target's camera, which the test checks is another grid). Fails when train_step lifts the source
    with the target camera."""
    spec = models.get("deepvoxels")
    tc, cfg = train.resolve_config(spec, "smoke", {"num_devices": "1", "gru_dropout": "0.0"})
    assert cfg.image_size == S
    b = _batch(np.random.default_rng(0))
    state = train.init_state(spec, cfg, b, jax.random.key(0, impl="rbg"))
    new, _ = jax.jit(train.step_function(spec, cfg))(state, b, jax.random.key(1, impl="rbg"))
    got = np.asarray(new.collections["grid"]["volume"])

    def integrate(c2w):
        g, _ = dv.integrate(cfg, state.params["g"], state.collections["g"]["batch_stats"], b["src_image"][0],
                            b["src_intrinsics"][0], c2w, state.collections["grid"]["volume"], train=True,
                            key=jax.random.key(2))
        return np.asarray(g)

    want = integrate(b["src_c2w"][0])
    other = integrate(b["tgt_c2w"][0])
    assert np.abs(want).max() > 0
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    assert np.abs(other - want).max() > 100 * (np.abs(got - want).max() + 1e-6)
