"""Non-learned reference rows of the view-synthesis tables, scored by the models' own evaluators.

SynSin's table (a source image and the target's camera; `synsin_reference`):

* ``copy_input`` — the prediction is the source image;
* ``mean_colour`` — a constant image of the source's mean colour;
* ``gt_depth_splat_fill`` — the source's RGB forward-splatted into the target with its ground-truth depth
  (`nvs_jax.render.splat.splat_points` at the radius SynSin uses at this size, K = 16, γ = 1, alpha
  compositing), the uncovered rest filled with the source's mean colour;
* ``gt_depth_splat_fill_<side>`` — the same image area-averaged to ``side`` pixels and bilinearly
  upsampled back: what SynSin's refinement network g keeps if nothing finer than its innermost level
  survives (two stride-2 levels and no skip: 16² at 64²). A diagnostic, not a baseline.

DeepVoxels' table (posed training views; `deepvoxels_reference`): ``nn`` — the training image whose camera
position has the highest cosine with the target's (`deepvoxels_baselines.nearest_neighbour`) — and
``mean_colour`` — the training views' mean colour.
"""

from __future__ import annotations

import numpy as np

__all__ = ["synsin_reference", "score_pairs", "deepvoxels_reference"]


def splat_source(batch, radius: float):
    """The source's RGB splatted into the target camera with its ground-truth depth: batch of pairs
    (``src_image``, ``src_depth`` (0 = no surface: no point), ``intrinsics``, ``tgt_from_src``),
    footprint ``radius`` px, K = 16, γ = 1, alpha compositing; the batched `splat_points` result."""
    import jax
    import jax.numpy as jnp

    from nvs_jax import camera
    from nvs_jax.render.splat import splat_points

    src, depth = jnp.asarray(batch["src_image"]), jnp.asarray(batch["src_depth"])
    h, w = src.shape[1:3]
    pts = camera.unproject_depth(depth, jnp.asarray(batch["intrinsics"]))
    pts = camera.transform_points(jnp.asarray(batch["tgt_from_src"])[:, None, None], pts)

    def one(p, f, k, d):
        keep = (d > 0).reshape(-1)
        p = jnp.where(keep[:, None], p.reshape(-1, 3), jnp.nan)
        return splat_points(p, f.reshape(-1, 3), k, image_size=(h, w), radius=radius, points_per_pixel=16,
                            gamma=1.0, compositor="alpha")

    return jax.vmap(one)(pts, src, jnp.asarray(batch["intrinsics"]), depth)


def synsin_reference(batch, kind: str, radius: float):
    """The ``[B, H, W, 3]`` prediction of reference ``kind`` for a batch of room pairs (``src_image``,
    ``src_depth``, ``intrinsics``, ``tgt_from_src``); ``radius``: the splat's footprint in pixels."""
    import jax
    import jax.numpy as jnp

    src = jnp.asarray(batch["src_image"])
    mean = jnp.mean(src, axis=(1, 2), keepdims=True)
    if kind == "copy_input":
        return src
    if kind == "mean_colour":
        return jnp.broadcast_to(mean, src.shape)
    if not kind.startswith("gt_depth_splat_fill"):
        raise ValueError(f"kind: unknown reference {kind!r}")
    b, h, w, _ = src.shape
    res = splat_source(batch, radius)
    image = res.features + (1.0 - res.alpha[..., None]) * mean
    if kind == "gt_depth_splat_fill":
        return image
    side = int(kind.rsplit("_", 1)[1])
    if h % side or w % side:
        raise ValueError(f"kind: a {side}-pixel bottleneck needs an image side divisible by it, got {h}×{w}")
    f = h // side
    small = image.reshape(b, h // f, f, w // f, f, 3).mean(axis=(2, 4))  # area average
    return jax.image.resize(small, image.shape, "bilinear")


def score_pairs(ds, kind: str, radius: float, evaluator, batch_size: int = 8) -> dict:
    """Per-example values (with ``index``) of SynSin reference ``kind`` over every pair of ``ds``."""
    import jax

    from nvs_jax import train
    from nvs_jax.data import get_batch

    def score(batch):
        with train.dtype_policy():
            return evaluator.per_batch(batch, {"image": synsin_reference(batch, kind, radius)})

    fn = jax.jit(score)
    acc = evaluator.init()
    for idx, count in train.padded_batches(len(ds), batch_size):
        out = {k: np.asarray(v)[:count] for k, v in fn(get_batch(ds, idx)).items()}
        acc = evaluator.update(acc, out, None)
    _, per = evaluator.result(acc)
    return dict(per) if "index" in per else {"index": np.arange(len(ds)), **per}


def deepvoxels_reference(train_ds, test_ds, kind: str, evaluator) -> dict:
    """Per-example values (with ``index``) of DeepVoxels reference ``kind`` ("nn" or "mean_colour") on
    every view of ``test_ds``, from the training views ``train_ds``."""
    from nvs_jax import deepvoxels_baselines as dvb

    if kind == "nn":
        pred = dvb.nearest_neighbour(train_ds.c2w, train_ds.images, test_ds.c2w)
    elif kind == "mean_colour":
        pred = np.broadcast_to(train_ds.images.mean(axis=(0, 1, 2)), test_ds.images.shape).astype(np.float32)
    else:
        raise ValueError(f"kind: unknown reference {kind!r}")
    b = {"tgt_image": test_ds.images, "tgt_depth": test_ds.depths}
    outputs = {k: np.asarray(v) for k, v in evaluator.per_batch(b, {"image": pred}).items()}
    _, per = evaluator.result(evaluator.update(evaluator.init(), outputs, b))
    return {"index": np.arange(len(test_ds.images)), **per}
