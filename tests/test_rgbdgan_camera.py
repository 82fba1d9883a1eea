"""RGBD-GAN's camera prior and pair sampler (`nvs_jax.rgbdgan_camera`)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nvs_jax import camera, rgbdgan_camera


def _circular(a):
    return np.angle(np.exp(1j * np.asarray(a, np.float64)))


@pytest.mark.parametrize("mode", ["toward_center", "reflect"])
@pytest.mark.parametrize("azimuth_range", [(-np.pi, np.pi), (-3.1415, 3.1415), (-np.pi / 3, np.pi / 3),
                                           (0.2, 0.9)])
def test_camera_pairs_stay_in_the_prior_and_within_the_deltas(mode, azimuth_range):
    el_range = rgbdgan_camera.RGBD_GAN_ELEVATION_RANGE
    pair = rgbdgan_camera.sample_camera_pair(jax.random.PRNGKey(3), 4000, azimuth_range=azimuth_range, mode=mode)
    az1, el1, az2, el2 = (np.asarray(a, np.float64) for a in pair)
    full = azimuth_range[1] - azimuth_range[0] > 6.28
    lo, hi = azimuth_range
    az_hi = lo + 2 * np.pi if full else hi
    tol = 1e-6
    for a in (az1, az2):
        assert a.min() >= lo - tol and a.max() <= az_hi + tol
    for e in (el1, el2):
        assert e.min() >= el_range[0] - tol and e.max() <= el_range[1] + tol
    # official bounds: 0.5 x min(half-width, 1 rad) per angle
    az_bound = 0.5 * min(0.5 * (az_hi - lo), 1.0)
    el_bound = 0.5 * min(el_range[1], 1.0)
    d_az = _circular(az2 - az1) if full else az2 - az1
    d_el = el2 - el1
    assert np.abs(d_az).max() <= az_bound + tol and np.abs(d_el).max() <= el_bound + tol
    # the deltas use their whole range, in both directions
    assert np.abs(d_az).max() > 0.95 * az_bound and np.abs(d_el).max() > 0.95 * el_bound
    assert (d_el > 0).any() and (d_el < 0).any()
    if mode == "toward_center":  # never away from the centre of a limited range
        centre = 0.5 * sum(el_range)
        assert np.all(np.abs(el2 - centre) <= np.maximum(np.abs(el1 - centre), el_bound) + tol)
        assert np.all((el2 - el1) * (el1 - centre) <= tol)


@pytest.mark.parametrize("mode", ["toward_center", "reflect"])
def test_camera_pairs_cover_the_prior(mode):
    n = 20000
    pair = rgbdgan_camera.sample_camera_pair(jax.random.PRNGKey(0), n, mode=mode)
    for a, (lo, hi) in zip(pair, [(-np.pi, np.pi), rgbdgan_camera.RGBD_GAN_ELEVATION_RANGE] * 2):
        counts, _ = np.histogram(np.asarray(a), bins=10, range=(lo, hi))
        assert counts.sum() == n
        assert counts.min() > 0.1 * n / 10  # every tenth of the range is visited, none is a spike
        assert counts.max() < 2.0 * n / 10
    # the first camera and (with reflection, or on the circle) the second are uniform: 5 sigma; towards
    # the centre, the second elevation is denser in the middle of the range
    uniform = [pair.azimuth1, pair.elevation1, pair.azimuth2] + ([pair.elevation2] if mode == "reflect" else [])
    for a in uniform:
        counts, _ = np.histogram(np.asarray(a), bins=10)
        assert np.abs(counts - n / 10).max() < 5 * np.sqrt(n / 10)
    if mode == "toward_center":
        counts, _ = np.histogram(np.asarray(pair.elevation2), bins=10)
        assert counts[4] + counts[5] > 2 * (counts[0] + counts[9])


def test_camera_pairs_are_deterministic_given_the_key_and_jit():
    sample = lambda k: rgbdgan_camera.sample_camera_pair(k, 64, azimuth_range=(-1.0, 1.0))  # noqa: E731
    a = sample(jax.random.PRNGKey(7))
    b = jax.jit(sample)(jax.random.PRNGKey(7))
    c = sample(jax.random.PRNGKey(8))
    for x, y, z in zip(a, b, c):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
        assert not np.allclose(np.asarray(x), np.asarray(z))
    c2w1, c2w2 = a.poses()
    assert c2w1.shape == (64, 4, 4)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(c2w1)[:, :3, 3], axis=-1), 1.0, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(c2w2), np.asarray(camera.spherical_pose_jax(a.azimuth2, a.elevation2, 1.0)))


def test_camera_pair_bad_arguments_raise():
    key = jax.random.PRNGKey(0)
    with pytest.raises(ValueError, match="full circle"):
        rgbdgan_camera.sample_camera_pair(key, 4, azimuth_range=(-180.0, 180.0))
    with pytest.raises(ValueError, match="elevation_range"):
        rgbdgan_camera.sample_camera_pair(key, 4, elevation_range=(-17.5, 17.5))
    with pytest.raises(ValueError, match="mode"):
        rgbdgan_camera.sample_camera_pair(key, 4, mode="clip")
    with pytest.raises(ValueError, match="delta_fraction"):
        rgbdgan_camera.sample_camera_pair(key, 4, delta_fraction=2.0)
    with pytest.raises(ValueError, match="batch"):
        rgbdgan_camera.sample_camera_pair(key, 2.5)
