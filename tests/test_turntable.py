"""experiments/rgbdgan/turntable.py: the frame layout and the one depth scale per object."""

from pathlib import Path

import numpy as np

from nvs_jax import experiment as ex

tt = ex.load_module(Path(__file__).resolve().parents[1] / "experiments" / "rgbdgan" / "turntable.py")


def test_frames_put_each_object_on_a_row_image_then_depth():
    rng = np.random.default_rng(0)
    o, f, h, w = 2, 3, 4, 5
    rgb = rng.uniform(0, 1, (o, f, h, w, 3))
    depth = rng.uniform(0.5, 1.5, (o, f, h, w))
    v = tt.frames_of(rgb, depth, scale=2)
    assert v.shape == (f, o * h * 2, 2 * w * 2, 3) and v.dtype == np.uint8
    for obj in range(o):
        for fr in range(f):
            block = v[fr, obj * h * 2:(obj + 1) * h * 2]
            np.testing.assert_array_equal(block[::2, : 2 * w: 2], (rgb[obj, fr] * 255 + 0.5).astype(np.uint8))
            np.testing.assert_array_equal(block[1::2, 1: 2 * w: 2], block[::2, : 2 * w: 2])  # each pixel repeated


def test_depth_colours_share_one_scale_over_an_objects_frames():
    d = np.stack([np.full((3, 3), 0.5), np.linspace(0.0, 2.0, 9).reshape(3, 3)])  # frame 1 holds 0.5 at [0, 2]
    c = tt.depth_colours(d)
    assert c.shape == (2, 3, 3, 3)
    np.testing.assert_allclose(c[0, 0, 0], c[1, 0, 2])  # one depth, one colour, in whichever frame
    assert np.abs(c[0, 0, 0] - c[1, 1, 1]).max() > 0.05  # and not the scale's middle (1.0)
    flat = tt.depth_colours(np.full((2, 2, 2), 0.7))
    np.testing.assert_allclose(flat, np.broadcast_to(flat[0, 0, 0], flat.shape))
