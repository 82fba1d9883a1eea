"""The cheap probe of RGBD-GAN's 3D loss on ground-truth car pairs (`nvs_jax.rgbdgan_probe`): which depths
and which images does the loss prefer? 32², the cpu preset's size; 12 pairs from the training sampler."""

import jax
import numpy as np
import pytest

from nvs_jax import rgbdgan_probe as probe
from nvs_jax import train
from nvs_jax.data.car_pairs import render_car_pairs

FRACTIONS = (0.0, 0.5, 1.0)


@pytest.fixture(scope="module")
def pairs():
    return {f: render_car_pairs(12, 0, 32, fraction=f)[:2] for f in FRACTIONS}


def _scores(k, pr, name, ratio=0.5, depth_weight=2.0, **kw):
    d1, d2 = probe.probe_depths(k, pr)[name]
    with train.dtype_policy():
        return probe.probe_scores(k, pr, d1, d2, depth_weight=depth_weight, contrast_ratio=ratio, **kw)


def test_ground_truth_depth_scores_lowest(pairs):
    """With the true images, the true depth scores below the generators' flat initial depth and below a
    background nearer than the car, with PGGAN's weights (λ_geo 1; breaks if the warp's direction, the poses
    or the depth term are wrong). The margin over the flat depth is thin (~14 %): the depth gradient
    at the initial depth is weak, one reason depth is slow to emerge."""
    k, pr = pairs[1.0]
    truth, flat, nearer = (_scores(k, pr, n, depth_weight=1.0)["l3d"] for n in ("truth", "flat", "background_nearer"))
    assert truth < 0.93 * flat and truth < 0.6 * nearer, (truth, flat, nearer)


def test_official_loss_pulls_toward_camera_ignoring_images(pairs):
    """The diagnosed trouble, kept as a fact: at the flat initial depth, the official L_3D is lower the less
    of the commanded camera change the second image follows (lowest when it ignores the camera)."""
    flat = [_scores(*pairs[f], "flat")["l3d"] for f in FRACTIONS]
    assert flat[0] < flat[1] < flat[2], flat


@pytest.mark.parametrize("depth", ["flat", "truth"])
def test_camera_contrast_removes_the_pull(pairs, depth):
    """The stylegan_contrast / pggan_contrast variants shape the images by the contrast term only (L_3D's
    RGB gradient stopped): it falls as the second image follows more of the camera change, at the flat
    initial depth and at the true depth, and a camera-ignoring pair pays the most (breaks if its hinge is
    reversed or L_still is computed from one image). On the probe only: in training the term is met
    without the images following the camera (its L_still counts pixels its L_warp cannot see; README)."""
    c = [_scores(*pairs[f], depth)["contrast"] for f in FRACTIONS]
    assert c[0] > 2 * c[1] and c[1] >= c[2], c
    assert c[0] > 5e-3


def test_valid_pixel_contrast_keeps_the_pull_at_the_flat_depth(pairs):
    """Measured over the same (valid) pixels, the contrast rises as the second image follows the camera at
    the flat initial depth: no image change is explained by a flat depth's warp, so the valid-pixel form
    gives the images no reason to follow the camera before the depth does (why it was not trained)."""
    c = [_scores(*pairs[f], "flat", contrast_mean="valid", occlusion_tolerance=0.01)["contrast"] for f in FRACTIONS]
    assert c[0] < c[1] < c[2], c


def test_probe_arguments_are_checked():
    with pytest.raises(ValueError, match="fraction"):
        render_car_pairs(1, 0, 8, fraction=1.5)
    with pytest.raises(ValueError, match="radius"):
        probe.sphere_depth(np.eye(3), 4, 0.5)


def _motion(generator, **kw):
    import jax.numpy as jnp

    from nvs_jax import rgbdgan

    cfg = rgbdgan.variant_config(generator, "smoke", **kw)
    params, _ = rgbdgan.init(cfg, {"image": jnp.zeros((1, cfg.image_size, cfg.image_size, 3))}, key=jax.random.key(0))
    g = {k: v for k, v in params.items() if k in ("gen", "map")}
    return probe.camera_motion(cfg, g, key=jax.random.key(1), n=16)


def test_camera_motion_measures_the_camera_pathway():
    """`camera_motion` at init: an unconditional generator's image does not move with the camera (ratio
    exactly 0); a larger camera embedding moves it more -- PGGAN's camera_gain, StyleGAN's camera_levels
    (breaks if either knob does not reach the network, or if the measure compares the wrong renders)."""
    assert _motion("stylegan_uncond")["camera"] == 0.0
    official = _motion("stylegan")
    assert 0.0 < official["ratio"] < _motion("stylegan", camera_levels=3)["ratio"]
    assert _motion("pggan")["ratio"] * 2 < _motion("pggan", camera_gain=16.0)["ratio"]
    with pytest.raises(ValueError, match="n must be"):
        probe.camera_motion(None, None, key=jax.random.key(0), n=1)


def test_camera_embedding_arguments_are_checked():
    from nvs_jax import rgbdgan

    with pytest.raises(ValueError, match="camera_levels"):
        rgbdgan.variant_config("stylegan", "smoke", camera_levels=4)  # smoke has 3 levels
    with pytest.raises(ValueError, match="camera_gain"):
        rgbdgan.variant_config("pggan", "smoke", camera_gain=0.0)
