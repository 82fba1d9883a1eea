"""nvs_jax.angular against deliberately naive NumPy loops."""

import math

import numpy as np
import pytest

from nvs_jax import angular, camera


def _poses(n, seed):
    return camera.sample_hemisphere(n, radius=3.0, rng=np.random.default_rng(seed))


def _naive_gap(q, t):
    gaps, nearest = [], []
    for i in range(len(q)):
        a = [q[i][r][2] for r in range(3)]
        best, arg = math.inf, -1
        for j in range(len(t)):
            b = [t[j][r][2] for r in range(3)]
            na, nb = math.sqrt(sum(x * x for x in a)), math.sqrt(sum(x * x for x in b))
            c = sum(x * y for x, y in zip(a, b)) / (na * nb)
            ang = math.degrees(math.acos(max(-1.0, min(1.0, c))))
            if ang < best - 1e-12:
                best, arg = ang, j
        gaps.append(best)
        nearest.append(arg)
    return np.array(gaps), np.array(nearest)


def test_angular_gap_against_a_loop():
    q, t = _poses(17, 1), _poses(9, 2)
    gap, nearest = angular.angular_gap(q, t)
    want_gap, want_nearest = _naive_gap(q, t)
    np.testing.assert_allclose(gap, want_gap, atol=1e-6)
    np.testing.assert_array_equal(nearest, want_nearest)
    # a training view queried against its own set: gap 0, itself the nearest
    gap, nearest = angular.angular_gap(t, t)
    np.testing.assert_allclose(gap, 0.0, atol=1e-6)
    np.testing.assert_array_equal(nearest, np.arange(len(t)))


def test_angular_gap_small_angles_and_look_at_equivalence():
    """A camera turned 0.01° away keeps that gap (arccos alone would lose it), and for cameras that look at
    the origin the viewing-direction gap is the angle between the camera positions."""
    eye = np.array([3.0, 0.0, 1.0])
    rot = np.deg2rad(0.01)
    eye2 = np.array([3.0 * np.cos(rot), 3.0 * np.sin(rot), 1.0])
    gap, _ = angular.angular_gap(camera.look_at(eye2)[None], camera.look_at(eye)[None])
    a, b = eye / np.linalg.norm(eye), eye2 / np.linalg.norm(eye2)
    want = np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b)), a @ b))
    np.testing.assert_allclose(gap, [want], rtol=1e-6)
    q, t = _poses(6, 3), _poses(5, 4)
    gap, nearest = angular.angular_gap(q, t)
    for i in range(6):
        pa = q[i, :3, 3] / np.linalg.norm(q[i, :3, 3])
        pb = t[nearest[i], :3, 3] / np.linalg.norm(t[nearest[i], :3, 3])
        np.testing.assert_allclose(gap[i], np.degrees(np.arccos(np.clip(pa @ pb, -1, 1))), atol=1e-5)


def test_gap_bins_against_a_loop():
    edges = [0.0, 5.0, 10.0, 15.0, 25.0, np.inf]
    gaps = np.array([0.0, 4.999, 5.0, 9.0, 14.9, 15.0, 24.99, 25.0, 80.0, -1.0, np.nan])
    got = angular.gap_bins(gaps, edges)
    for g, b in zip(gaps, got):
        want = -1
        for k in range(len(edges) - 1):
            if edges[k] <= g < edges[k + 1]:
                want = k
        assert b == want, (g, b, want)
    closed = angular.gap_bins([3.0, 30.0], [0.0, 10.0, 20.0])
    np.testing.assert_array_equal(closed, [0, -1])
    assert angular.bin_labels(edges) == ["0–5°", "5–10°", "10–15°", "15–25°", "≥ 25°"]


def test_bad_input_names_the_argument():
    with pytest.raises(ValueError, match="c2w"):
        angular.angular_gap(np.zeros((3, 4)), _poses(2, 0))
    with pytest.raises(ValueError, match="edges"):
        angular.gap_bins([1.0], [5.0, 1.0])
    with pytest.raises(ValueError, match="no views"):
        angular.angular_gap(_poses(2, 0), np.zeros((0, 4, 4)))
