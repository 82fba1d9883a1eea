"""Camera conventions: round trips, look_at, samplers' ranges, and errors on inputs that are no camera."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nvs_jax import camera


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def _k(h=24, w=32):
    return camera.intrinsics_from_params(30.0, 28.0, (w - 1) / 2 + 1.3, (h - 1) / 2 - 0.7)


def test_project_unproject_roundtrip(rng):
    k = _k()
    pts = np.stack([rng.uniform(-2, 2, 100), rng.uniform(-2, 2, 100), rng.uniform(0.1, 10, 100)], -1).astype(np.float32)
    uv, z = camera.project(pts, k)
    back = camera.unproject(uv, z, k)
    np.testing.assert_allclose(np.asarray(back), pts, rtol=1e-5, atol=1e-5)
    # projection formula by hand: u = fx X / Z + cx, v = fy Y / Z + cy
    np.testing.assert_allclose(np.asarray(uv[:, 0]), k[0, 0] * pts[:, 0] / pts[:, 2] + k[0, 2], rtol=1e-5)
    np.testing.assert_allclose(np.asarray(uv[:, 1]), k[1, 1] * pts[:, 1] / pts[:, 2] + k[1, 2], rtol=1e-5)


def test_project_batched_over_leading_axes(rng):
    pts = rng.uniform(0.5, 2, (2, 3, 5, 3)).astype(np.float32)
    ks = np.stack([_k(), _k(10, 12)])[:, None, None]  # [2, 1, 1, 3, 3]
    uv, _ = camera.project(pts, ks)
    assert uv.shape == (2, 3, 5, 2)
    loop = np.stack([np.asarray(camera.project(pts[b], ks[b, 0, 0])[0]) for b in range(2)])
    np.testing.assert_allclose(np.asarray(uv), loop, rtol=1e-6)


def test_unproject_depth_pixel_centres_are_integers():
    k = _k(6, 8)
    depth = np.full((6, 8), 2.0, np.float32)
    pts = camera.unproject_depth(depth, k)
    uv, z = camera.project(pts.reshape(-1, 3), k)
    v, u = np.mgrid[0:6, 0:8]
    np.testing.assert_allclose(np.asarray(uv).reshape(6, 8, 2), np.stack([u, v], -1), atol=1e-5)
    np.testing.assert_allclose(np.asarray(z), 2.0)


def test_project_jits_and_is_finite_at_z0():
    k = _k()
    f = jax.jit(lambda p: camera.project(p, k)[0])
    uv = f(jnp.zeros((4, 3)))
    assert np.all(np.isfinite(np.asarray(uv)))


def test_opengl_opencv_roundtrip(rng):
    for _ in range(5):
        c2w = camera.look_at(rng.normal(size=3) * 3, rng.normal(size=3) * 0.1)
        gl = camera.opencv_to_opengl(c2w)
        np.testing.assert_allclose(camera.opengl_to_opencv(gl), c2w, atol=1e-12)
        # OpenGL looks down -z: its -z axis equals OpenCV's +z axis, its +y is OpenCV's -y
        np.testing.assert_allclose(-gl[:3, 2], c2w[:3, 2], atol=1e-12)
        np.testing.assert_allclose(-gl[:3, 1], c2w[:3, 1], atol=1e-12)


def test_look_at_points_z_at_target_and_keeps_up(rng):
    for _ in range(10):
        eye, target = rng.normal(size=3) * 4, rng.normal(size=3)
        c2w = camera.look_at(eye, target)
        camera.check_pose(c2w)
        d = target - eye
        np.testing.assert_allclose(c2w[:3, 2], d / np.linalg.norm(d), atol=1e-12)
        assert c2w[2, 1] <= 1e-12  # image down (y) never points up in a z-up world
        # the target projects to the principal point
        k = _k()
        p = camera.transform_points(camera.invert_pose(c2w), target)
        uv, z = camera.project(np.asarray(p, np.float32), k)
        np.testing.assert_allclose(np.asarray(uv), k[:2, 2], atol=1e-3)
        assert float(z) > 0


def test_relative_transform_direction(rng):
    a = camera.look_at([3.0, 0, 1], [0, 0, 0])
    b = camera.look_at([0, 3.0, 1], [0, 0, 0])
    tgt_from_src = np.asarray(camera.relative_transform(a, b))
    x_world = np.array([0.2, -0.1, 0.3])
    x_a = np.linalg.inv(a) @ np.append(x_world, 1)
    x_b = np.linalg.inv(b) @ np.append(x_world, 1)
    np.testing.assert_allclose(tgt_from_src @ x_a, x_b, atol=1e-5)  # jnp float32


def test_intrinsics_file_convention_and_fov():
    k = camera.intrinsics_from_fov(90.0, (64, 64))
    np.testing.assert_allclose(k[0, 0], 32.0, rtol=1e-6)  # half the image over tan(45°)
    np.testing.assert_allclose(k[:2, 2], [31.5, 31.5])
    f = camera.intrinsics_to_file(k)
    assert f["cx"] == 32.0 and f["cy"] == 32.0
    np.testing.assert_allclose(camera.intrinsics_from_file(**f), k)


def test_scale_intrinsics_keeps_pixel_edges():
    k = camera.intrinsics_from_fov(60.0, (64, 48))
    k2 = camera.scale_intrinsics(k, 0.5)
    # the image edge at u = -0.5 stays at the edge, and the centre stays at the centre
    np.testing.assert_allclose(k2[:2, 2], [(24 - 1) / 2, (32 - 1) / 2])
    np.testing.assert_allclose(k2[0, 0], k[0, 0] / 2)


def test_sample_hemisphere_ranges(rng):
    poses = camera.sample_hemisphere(200, radius=2.5, rng=rng, min_elevation_deg=10, max_elevation_deg=80)
    centres = poses[:, :3, 3]
    np.testing.assert_allclose(np.linalg.norm(centres, axis=1), 2.5, rtol=1e-9)
    el = np.degrees(np.arcsin(centres[:, 2] / 2.5))
    assert el.min() >= 10 - 1e-9 and el.max() <= 80 + 1e-9
    for p in poses[:10]:
        camera.check_pose(p)
        np.testing.assert_allclose(p[:3, 2], -p[:3, 3] / 2.5, atol=1e-9)  # looks at the origin


def test_sample_azimuth_circle_ranges(rng):
    poses, ang = camera.sample_azimuth_circle(500, radius=1.0, rng=rng, max_elevation_deg=17.5)
    assert np.abs(np.degrees(ang[:, 1])).max() <= 17.5
    assert ang[:, 0].min() < -3.0 and ang[:, 0].max() > 3.0  # the full circle is covered
    el = np.degrees(np.arcsin(poses[:, 2, 3]))
    np.testing.assert_allclose(el, np.degrees(ang[:, 1]), atol=1e-9)
    az = np.arctan2(poses[:, 1, 3], poses[:, 0, 3])
    np.testing.assert_allclose(np.cos(az - ang[:, 0]), 1.0, atol=1e-9)


def test_perturb_pose_ranges(rng):
    base = camera.look_at([0.3, 0.2, 1.5], [3.0, 1.0, 1.4])
    for _ in range(200):
        p = camera.perturb_pose(base, rng=rng, max_angle_deg=20, max_translation=0.32)
        camera.check_pose(p)
        delta = np.linalg.inv(base) @ p  # in the base camera's frame
        assert np.abs(delta[:3, 3]).max() <= 0.32 + 1e-12
        r = delta[:3, :3]
        # R = Rz Ry Rx: recover the three angles and check each bound
        b = -np.arcsin(r[2, 0])
        a = np.arctan2(r[2, 1], r[2, 2])
        c = np.arctan2(r[1, 0], r[0, 0])
        assert np.degrees(np.abs([a, b, c])).max() <= 20 + 1e-9


def test_spiral_path_is_smooth():
    poses = camera.spiral_path(60, radius=3.0)
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    assert steps.max() < 3 * np.median(steps)


@pytest.mark.parametrize(
    "k, msg",
    [
        (np.eye(2), "shape"),
        (np.array([[0.0, 0, 1], [0, 1, 1], [0, 0, 1]]), "positive focal"),
        (np.array([[-5.0, 0, 1], [0, 5, 1], [0, 0, 1]]), "positive focal"),
        (np.array([[5.0, 0, np.nan], [0, 5, 1], [0, 0, 1]]), "non-finite"),
        (np.array([[5.0, 0, 1], [0, 5, 1], [0, 1, 1]]), "last row"),
    ],
)
def test_bad_intrinsics_raise(k, msg):
    with pytest.raises(ValueError, match=msg) as e:
        camera.project(np.ones((2, 3), np.float32), k)
    assert "intrinsics" in str(e.value)


@pytest.mark.parametrize(
    "pose, msg",
    [
        (np.eye(3), "shape"),
        (np.diag([1.0, 1.0, 2.0, 1.0]), "orthonormal"),
        (np.diag([1.0, 1.0, -1.0, 1.0]), "determinant"),
        (np.where(np.eye(4) > 0, np.inf, 0.0), "non-finite"),
    ],
)
def test_bad_poses_raise(pose, msg):
    with pytest.raises(ValueError, match=msg) as e:
        camera.relative_transform(pose, np.eye(4))
    assert "c2w_src" in str(e.value)


def test_other_bad_inputs_raise():
    with pytest.raises(ValueError, match="points"):
        camera.project(np.ones((4, 2), np.float32), _k())
    with pytest.raises(ValueError, match="coincide"):
        camera.look_at([1.0, 1, 1], [1.0, 1, 1])
    with pytest.raises(ValueError, match="eye"):
        camera.look_at([np.nan, 1, 1])
    with pytest.raises(ValueError, match="fov_y_deg"):
        camera.intrinsics_from_fov(0.0, (8, 8))
    with pytest.raises(ValueError, match="image_size"):
        camera.intrinsics_from_fov(40.0, (0, 8))
    with pytest.raises(ValueError, match="rng"):
        camera.sample_hemisphere(3, radius=1.0, rng=0)


def test_transform_points_one_transform_many_points(rng):
    t = camera.look_at([1.0, 2.0, 3.0], [0.0, 0.0, 0.0])
    pts = rng.normal(size=(4, 5, 3)).astype(np.float32)
    out = np.asarray(camera.transform_points(t, pts))  # [4, 4] against [H, W, 3], strict rank promotion
    ref = pts @ t[:3, :3].T + t[:3, 3]
    np.testing.assert_allclose(out, ref, rtol=1e-5, atol=1e-5)


# --------------------------------------------------------------------------------------------------
# jnp poses: equal to the NumPy ones, traced under jit / vmap / grad


def _random_look_at_inputs(rng, n):
    eye = rng.normal(size=(n, 3)) * 3
    target = rng.normal(size=(n, 3))
    up = rng.normal(size=(n, 3))
    return eye, target, up


def test_look_at_jax_equals_look_at_batched_jit_and_vmap(rng):
    eye, target, up = _random_look_at_inputs(rng, 20)
    ref = np.stack([camera.look_at(e, t, u) for e, t, u in zip(eye, target, up)])
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    batched = camera.look_at_jax(f32(eye), f32(target), f32(up))
    jitted = jax.jit(camera.look_at_jax)(f32(eye), f32(target), f32(up))
    vmapped = jax.vmap(camera.look_at_jax)(f32(eye), f32(target), f32(up))
    for out in (batched, jitted, vmapped):
        assert out.shape == (20, 4, 4) and out.dtype == jnp.float32
        np.testing.assert_allclose(np.asarray(out), ref, atol=2e-6)
    # broadcasting over leading axes: many eyes, one target, the default z-up
    grid = rng.normal(size=(2, 3, 3)) * 3
    out = np.asarray(camera.look_at_jax(f32(grid), f32(target[0])))
    ref = np.stack([camera.look_at(e, target[0]) for e in grid.reshape(-1, 3)]).reshape(2, 3, 4, 4)
    np.testing.assert_allclose(out, ref, atol=2e-6)


def test_spherical_pose_jax_equals_spherical_pose_poles_included(rng):
    n = 40
    az = rng.uniform(-2 * np.pi, 2 * np.pi, n)
    el = rng.uniform(-np.pi / 2, np.pi / 2, n)
    el[:4] = [np.pi / 2, -np.pi / 2, np.pi / 2 - 1e-6, -np.pi / 2 + 1e-6]  # the poles and next to them
    radius = rng.uniform(0.5, 3.0, n)
    target = rng.normal(size=(n, 3))
    ref = np.stack([camera.spherical_pose(a, e, r, t) for a, e, r, t in zip(az, el, radius, target)])
    args = [jnp.asarray(a, jnp.float32) for a in (az, el, radius, target)]
    for out in (camera.spherical_pose_jax(*args), jax.jit(camera.spherical_pose_jax)(*args),
                jax.vmap(camera.spherical_pose_jax)(*args)):
        assert out.shape == (n, 4, 4)
        np.testing.assert_allclose(np.asarray(out), ref, atol=2e-6)
        camera.check_pose(np.asarray(out))
    # the documented pole convention: image up (-y) at the north pole is -(cos a, sin a, 0)
    north = np.asarray(camera.spherical_pose_jax(0.3, np.pi / 2, 1.0))
    np.testing.assert_allclose(-north[:3, 1], [-np.cos(0.3), -np.sin(0.3), 0.0], atol=1e-6)
    # scalar radius and target against [B] angles
    out = camera.spherical_pose_jax(args[0], args[1], 1.0)
    ref = np.stack([camera.spherical_pose(a, e, 1.0) for a, e in zip(az, el)])
    np.testing.assert_allclose(np.asarray(out), ref, atol=2e-6)


def test_jax_pose_gradients_finite_at_and_near_the_poles():
    def loss(angles):
        c2w = camera.spherical_pose_jax(angles[..., 0], angles[..., 1], 2.0)
        return jnp.sum(jnp.sin(3.0 * c2w))  # every entry of the pose matters

    els = np.array([np.pi / 2, -np.pi / 2, np.pi / 2 - 1e-4, -np.pi / 2 + 1e-4, 0.0])
    angles = np.stack([np.full_like(els, 0.4), els], axis=-1).astype(np.float32)
    g = np.asarray(jax.jit(jax.grad(loss))(angles))  # [5, 2]: the poses are independent, so row b is the
    assert np.all(np.isfinite(g)) and np.any(g != 0)  # gradient at angles[b]
    # the closed form is smooth across the pole: central differences match the gradient there (row 0)
    x = np.array([0.4, np.pi / 2], np.float64)
    h = 1e-3
    steps = np.stack([x + h * e for e in np.eye(2)] + [x - h * e for e in np.eye(2)]).astype(np.float32)
    values = np.asarray(jax.jit(jax.vmap(loss))(steps), np.float64)  # the four losses in one call
    fd = (values[:2] - values[2:]) / (2 * h)
    np.testing.assert_array_equal(angles[0], np.float32(x))
    np.testing.assert_allclose(g[0], fd, rtol=2e-2, atol=2e-3)

    # look_at_jax: eye straight above the target with up = +z is parallel; traced, it falls back to a
    # rotation with finite gradients, and near parallel the gradients are large but finite
    def look(eye):
        return jnp.sum(jnp.sin(3.0 * camera.look_at_jax(eye, jnp.zeros(3))))

    look_grad, look_at = jax.jit(jax.grad(look)), jax.jit(camera.look_at_jax)  # one compilation each
    for eye in ([0.0, 0.0, 2.0], [1e-6, 0.0, 2.0], [0.0, 0.0, -2.0]):
        eye = jnp.asarray(eye, jnp.float32)
        assert np.all(np.isfinite(np.asarray(look_grad(eye))))
        pose = np.asarray(look_at(eye, jnp.zeros(3)))
        camera.check_pose(pose)
        np.testing.assert_allclose(pose[:3, 2], -np.asarray(eye) / np.linalg.norm(eye), atol=1e-6)


def test_look_at_jax_stays_orthonormal_when_nearly_parallel_in_float32(rng):
    # a general up vector almost along the viewing direction: |forward x up| is far below float32's
    # rounding of its terms, yet the pose stays a rotation and still looks at the target
    up = rng.normal(size=(200, 3))
    up /= np.linalg.norm(up, axis=-1, keepdims=True)
    target = rng.normal(size=(200, 3))
    eye = target - 1.7 * up + rng.normal(size=(200, 3)) * 10.0 ** rng.uniform(-7, -4, (200, 1))
    pose = np.asarray(jax.jit(camera.look_at_jax)(*(jnp.asarray(a, jnp.float32) for a in (eye, target, up))))
    camera.check_pose(pose, atol=1e-5)
    d = target - eye
    np.testing.assert_allclose(pose[:, :3, 2], d / np.linalg.norm(d, axis=-1, keepdims=True), atol=1e-6)
    # traced eye == target cannot raise: a valid pose looking along +x, and a finite gradient
    pose = np.asarray(jax.jit(lambda e: camera.look_at_jax(e, jnp.ones(3)))(jnp.ones(3)))
    camera.check_pose(pose)
    np.testing.assert_allclose(pose[:3, 2], [1.0, 0.0, 0.0])
    for target in (jnp.ones(3), jnp.ones(3) + 1e-7):
        g = jax.grad(lambda e: jnp.sum(jnp.sin(3.0 * camera.look_at_jax(e, target))))(jnp.ones(3))  # noqa: B023
        assert np.all(np.isfinite(np.asarray(g)))


def test_look_at_jax_raises_like_look_at_on_concrete_degenerate_inputs():
    with pytest.raises(ValueError, match="coincide"):
        camera.look_at_jax(jnp.ones(3), jnp.ones(3))
    with pytest.raises(ValueError, match="parallel"):
        camera.look_at_jax(jnp.array([[0.0, 0, 2], [1, 0, 0]]), jnp.zeros(3))
    with pytest.raises(ValueError, match="eye"):
        camera.look_at_jax(jnp.array([jnp.nan, 1, 1]))
    with pytest.raises(ValueError, match="up"):
        camera.look_at_jax(jnp.ones(3), up=jnp.ones(2))
    with pytest.raises(ValueError, match="radius"):
        camera.spherical_pose_jax(0.0, 0.0, -1.0)
