"""`experiments/deepvoxels/resolution_cap.py`: the ground truth through F² features and back."""

from pathlib import Path

import jax
import numpy as np
import pytest

from nvs_jax import experiment as ex

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def cap():
    return ex.load_module(ROOT / "experiments" / "deepvoxels" / "resolution_cap.py")


def test_through_averages_blocks_then_resizes_bilinearly(cap):
    """Against a loop over the blocks (breaks if the block axes are mixed up, e.g. rows averaged with the
    channel axis, or the mean taken over a strided rather than a contiguous block)."""
    rng = np.random.default_rng(0)
    square = rng.random((2, 16, 16, 3)).astype(np.float32)
    with pytest.raises(ValueError, match="size=5"):
        cap.through(square, 5)
    small = np.zeros((2, 4, 4, 3), np.float32)
    for i in range(4):
        for j in range(4):
            small[:, i, j] = square[:, 4 * i:4 * i + 4, 4 * j:4 * j + 4].mean(axis=(1, 2))
    want = np.asarray(jax.image.resize(small, square.shape, "bilinear"))
    np.testing.assert_allclose(cap.through(square, 4), want, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(cap.through(square, 16), square)  # one pixel a block: the image itself
    flat = np.full((1, 16, 16, 3), 0.3, np.float32)
    np.testing.assert_allclose(cap.through(flat, 2), flat, atol=1e-6)
