"""The per-run measures of nvs_jax.rgbdgan_measures that an experiment records: the cached pose
regressor, the commanded cameras, the per-object columns and the sample sweep."""

import numpy as np
import pytest

from nvs_jax import rgbdgan_measures as rm


def _cars(n=8, size=16, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(size=(n, size, size, 3)).astype(np.float32), rng.uniform(-np.pi, np.pi, n), \
        rng.uniform(-0.3, 0.3, n)


def test_commanded_cameras_are_fixed_and_inside_the_prior():
    az, el = rm.commanded_cameras((-np.pi, np.pi), (-0.3, 0.3), 48)
    az2, _ = rm.commanded_cameras((-np.pi, np.pi), (-0.3, 0.3), 48)
    np.testing.assert_array_equal(az, az2)
    assert az.shape == (48,) and np.all(np.abs(az) <= np.pi) and np.all(np.abs(el) <= 0.3)


@pytest.fixture(scope="module")
def regressor(tmp_path_factory):
    images, az, el = _cars()
    path = tmp_path_factory.mktemp("reg") / "reg.msgpack"
    params, rid = rm.cached_pose_regressor(images, az, el, path, steps=2)
    return path, params, rid


def test_cached_pose_regressor_trains_once_and_names_its_weights(regressor, monkeypatch):
    images, az, el = _cars()
    path, params, rid = regressor
    assert len(rid) == 16 and path.is_file()
    monkeypatch.setattr(rm, "fit_pose_regressor", lambda *a, **k: pytest.fail("trained twice"))
    again, rid2 = rm.cached_pose_regressor(images, az, el, path, steps=2)
    assert rid2 == rid
    np.testing.assert_array_equal(rm.predict_pose(again, images)[0], rm.predict_pose(params, images)[0])


def test_pose_columns_are_the_measures_of_pose_accuracy_and_their_chance(regressor):
    _, reg, _ = regressor
    images, az, el = _cars()
    per, fit = rm.pose_columns(reg, images, az, el)
    pa, pe = rm.predict_pose(reg, images)
    acc = rm.pose_accuracy(pa, pe, az, el)
    np.testing.assert_array_equal(per["az_err_mod180_aligned"], acc["azimuth_error_mod180_aligned_deg"])
    shuf = rm.shuffled_pose_accuracy(pa, pe, az, el, rng=np.random.default_rng(1), permutations=8)
    np.testing.assert_allclose(per["az_err_mod180_aligned_shuffled"],
                               np.asarray(shuf["azimuth_error_mod180_aligned_deg"]).reshape(8, -1).mean(0))
    np.testing.assert_allclose(per["cmd_az"], np.rad2deg(az))
    assert fit["pose_sign"] == acc["sign"] and set(per) - set(rm.ANGLES) <= set(rm.DIRECTIONS)
    real, none = rm.pose_columns(reg, images, az, el, align=False)
    assert none == {} and np.allclose(real["az_err"], rm.pose_accuracy(pa, pe, az, el, align=False)["azimuth_error_deg"])


def test_sweep_rows():
    def render(a, e, seeds):
        n = len(a)
        return np.full((n, 4, 4, 3), 0.5, np.float32), np.ones((n, 4, 4), np.float32)

    rows = rm.sweep(render, (-0.3, 0.3), seeds=(0, 1))
    assert list(rows)[:2] == ["azimuth rgb 0", "azimuth depth 0"] and len(rows) == 8
    assert all(v.shape == (8, 4, 4, 3) for v in rows.values())
    np.testing.assert_array_equal(rows["elevation rgb 0"][5:], 1.0)  # the shorter elevation rows: white
