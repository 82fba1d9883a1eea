"""Synthetic scenes rendered offscreen by pyrender, dataset IO and deterministic batches.

The only package that imports pyrender and trimesh (lazily, in `render`, `scenes` and `generation`).
"""

from nvs_jax.data.dataset import (  # noqa: F401
    Dataset,
    DatasetError,
    batch_indices,
    get_batch,
    iterate_batches,
    list_splits,
    load_dataset,
    load_deepvoxels,
    load_transforms,
    resize_dataset,
)
from nvs_jax.data.generation import ArgumentError, generate  # noqa: F401  (pyrender is imported only when rendering)

FAMILIES = ("object", "room", "category")
