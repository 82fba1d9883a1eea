"""Synthetic scenes rendered offscreen by pyrender, dataset IO and deterministic batches.

The only package that imports pyrender and trimesh (lazily, in `render`, `scenes` and `generate`).
"""

from nvs_jax.data.dataset import (  # noqa: F401
    Dataset,
    DatasetError,
    batch_indices,
    get_batch,
    iterate_batches,
    load_dataset,
    load_deepvoxels,
    load_transforms,
    resize_dataset,
)

FAMILIES = ("object", "room", "category")


def generate(family, out, **kwargs):
    """Render a dataset of ``family`` into ``out``; see `nvs_jax.data.generate.generate`."""
    from nvs_jax.data.generate import generate as _generate

    return _generate(family, out, **kwargs)
