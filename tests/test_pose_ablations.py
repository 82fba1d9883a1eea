"""DeepVoxels' training-data ablations in nvs_jax.pose_tools: view subsets, rotational pose noise and the
refinement of training poses by a model's own render."""

import numpy as np
import pytest

from nvs_jax import pose_tools
from nvs_jax.data import Dataset


def _views(v=10, seed=0):
    rng = np.random.default_rng(seed)
    c2w = np.repeat(np.eye(4, dtype=np.float32)[None], v, 0)
    c2w[:, :3, 3] = rng.normal(size=(v, 3))
    k = np.repeat(np.array([[8.0, 0, 3.5], [0, 8.0, 3.5], [0, 0, 1]], np.float32)[None], v, 0)
    return Dataset(rng.uniform(size=(v, 8, 8, 3)).astype(np.float32), None, k, c2w, np.zeros(v, np.int32), None,
                   {"family": "object"})


def test_euler_rotation_against_a_naive_product():
    angles = np.array([[0.3, -0.2, 0.7], [1.0, 0.5, -1.2]])
    for ang, r in zip(angles, pose_tools.euler_rotation(angles)):
        a, b, c = ang
        rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
        rx = np.array([[1, 0, 0], [0, np.cos(c), -np.sin(c)], [0, np.sin(c), np.cos(c)]])
        np.testing.assert_allclose(r, rz @ ry @ rx, atol=1e-12)


def test_rotation_noise_turns_cameras_about_their_centres_within_the_bound():
    ds = _views()
    noisy = pose_tools.rotation_noise(ds, 5.0, seed=0)
    np.testing.assert_array_equal(noisy.c2w[:, :3, 3], ds.c2w[:, :3, 3])  # positions unchanged
    err = pose_tools.rotation_error_deg(noisy.c2w, ds.c2w)
    assert 0 < err.max() <= 5.0 * np.sqrt(3) + 1e-3 and noisy.meta["rotation_noise_deg"] == 5.0
    again = pose_tools.rotation_noise(ds, 5.0, seed=0)
    np.testing.assert_array_equal(again.c2w, noisy.c2w)  # the same draw for every training seed
    assert pose_tools.rotation_noise(ds, 0.0) is ds


def test_view_subset_keeps_evenly_spaced_views():
    ds = _views(10)
    sub = pose_tools.view_subset(ds, 0.2)
    assert sub.meta["views_kept"] == [0, 9] and len(sub.images) == 2
    np.testing.assert_array_equal(sub.c2w, ds.c2w[[0, 9]])
    assert pose_tools.view_subset(ds, 0.4).meta["views_kept"] == [0, 3, 6, 9]
    assert pose_tools.view_subset(ds, 1.0) is ds


def test_refine_training_poses_recovers_rotations_and_reads_back_its_file(tmp_path):
    import jax.numpy as jnp

    def render(params, c2w):  # an image that shows the camera's rotation: a smooth function of it
        r = c2w[:3, :3]
        u = jnp.linspace(-1.0, 1.0, 8)
        return jnp.stack([jnp.sin(r[0, 0] * u[:, None] + r[1, 2] * u[None]),
                          jnp.cos(r[2, 1] * u[:, None] - r[0, 1] * u[None]),
                          r[1, 0] * u[:, None] + r[2, 2] * u[None]], -1) * params

    clean = _views(3)
    images = np.stack([np.asarray(render(1.0, jnp.asarray(c))) for c in clean.c2w])
    clean = Dataset(images, None, clean.intrinsics, clean.c2w, clean.scene, None, clean.meta)
    noisy = pose_tools.rotation_noise(clean, 3.0, seed=1)
    path = tmp_path / "refined.npz"
    out, before, after = pose_tools.refine_training_poses(render, 1.0, noisy, path, clean.c2w)
    assert path.is_file() and out.meta["poses_refined"]
    assert before.mean() > 1.0 and after.mean() < 0.25 * before.mean()  # most of the turn recovered
    back, _, after2 = pose_tools.refine_training_poses(lambda *a: pytest.fail("refined twice"), 1.0, noisy, path,
                                                       clean.c2w)
    np.testing.assert_array_equal(back.c2w, out.c2w)
    np.testing.assert_array_equal(after2, after)
