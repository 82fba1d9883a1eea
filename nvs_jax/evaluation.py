"""What a model is scored on: the `Evaluator` interface and the evaluators the models share.

An evaluator turns a split into numbers in three parts, so that metrics which need the whole split
(a distribution distance over generated images) fit beside per-example ones:

* ``per_batch(batch, pred) -> {name: [B, ...]}`` — jittable, traced together with the model's
  ``predict`` (``batch`` holds the targets; ``predict`` never saw them);
* ``init() -> acc``, ``update(acc, outputs, batch) -> acc`` — host side, over the real rows of each
  batch (``outputs`` are ``per_batch``'s arrays, ``batch`` the host batch), in split order;
* ``result(acc) -> (summary {name: float}, per_example {name: [N]})`` — ``per_example`` may be empty.

``directions`` names every metric the summary can hold with ``"max"`` or ``"min"`` (which way is
better); the best checkpoint honours it. `per_example_evaluator` builds the accumulation for metrics
computed per example; `view_synthesis_evaluator` is the image / depth protocol shared by the models.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["Evaluator", "per_example_evaluator", "view_synthesis_evaluator", "finite_mean",
           "IMAGE_DIRECTIONS"]

# Directions of the metrics `view_synthesis_evaluator` can report (display order).
IMAGE_DIRECTIONS = {
    "psnr": "max", "ssim": "max", "psnr_vis": "max", "psnr_invis": "max", "ssim_vis": "max", "ssim_invis": "max",
    "abs_rel": "min", "rmse": "min", "delta1": "max", "abs_rel_med": "min", "rmse_med": "min", "delta1_med": "max",
}


@dataclasses.dataclass(frozen=True, eq=False)
class Evaluator:
    """See the module docstring. ``primary`` is the metric that picks the best checkpoint by default."""

    directions: Mapping[str, str]
    primary: str
    per_batch: Callable
    init: Callable[[], Any]
    update: Callable
    result: Callable

    def __post_init__(self):
        bad = {k: v for k, v in self.directions.items() if v not in ("max", "min")}
        if bad:
            raise ValueError(f"metric directions must be 'max' or 'min', got {bad}")
        if self.primary not in self.directions:
            raise ValueError(f"primary metric {self.primary!r} is not among {sorted(self.directions)}")


def finite_mean(values) -> float:
    """Mean over the finite entries (NaN marks an empty mask, +inf a perfect PSNR); NaN if none."""
    v = np.asarray(values, np.float64).reshape(-1)
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else float("nan")


def per_example_evaluator(per_batch: Callable, directions: Mapping[str, str], primary: str) -> Evaluator:
    """An `Evaluator` for metrics computed per example: ``per_batch`` returns ``{name: [B]}``; the
    summary is each metric's mean over the finite entries, the per-example arrays are kept in order."""

    def init():
        return {}

    def update(acc, outputs, batch):
        del batch
        for k, v in outputs.items():
            acc.setdefault(k, []).append(np.asarray(v, np.float64).reshape(-1))
        return acc

    def result(acc):
        per = {k: np.concatenate(v) for k, v in acc.items()}
        return {k: finite_mean(v) for k, v in per.items()}, per

    return Evaluator(directions=dict(directions), primary=primary, per_batch=per_batch, init=init, update=update,
                     result=result)


def view_synthesis_evaluator(*, vis_masks: bool = True, border: int = 0, ssim_padding: str = "zero") -> Evaluator:
    """PSNR / SSIM of the prediction against the target view (``tgt_image``, or ``image`` for frame
    batches); with ``vis_masks`` and a pair batch that carries the source depth, SynSin's Vis / InVis
    variants (`nvs_jax.render.warp.visibility_mask`: the input's ground-truth depth z-buffer-splatted
    into the target, dilated 3×3); where the model predicts depth and the data has it, depth errors,
    raw and after median scaling (`nvs_jax.metrics.depth_errors`).

    ``border`` pixels at each edge are left out of every metric (DeepVoxels crops 5 px at 512²): the
    images, masks and depth maps are cropped first, so the left-out pixels influence no value.
    ``ssim_padding`` is `nvs_jax.metrics.ssim`'s ``padding``: ``"zero"`` (SynSin's evaluation, the
    default) averages the same-size SSIM map over every pixel of the (cropped) image or mask, its
    windows seeing zeros beyond the (cropped) edge; ``"valid"`` is scikit-image's value, which leaves a
    further 5 px out of SSIM alone.
    """
    from nvs_jax import metrics as M
    from nvs_jax.render.warp import visibility_mask

    if border < 0:
        raise ValueError(f"border must be >= 0, got {border}")
    if ssim_padding not in ("zero", "valid"):
        raise ValueError(f"ssim_padding must be 'zero' or 'valid', got {ssim_padding!r}")

    def crop(x, spatial_from: int):
        if not border:
            return x
        sl = [slice(None)] * x.ndim
        sl[spatial_from], sl[spatial_from + 1] = slice(border, -border), slice(border, -border)
        return x[tuple(sl)]

    def per_batch(batch, pred):
        target = batch["tgt_image"] if "tgt_image" in batch else batch["image"]
        image = jnp.clip(pred["image"], 0.0, 1.0)
        vis = None
        if vis_masks and "src_depth" in batch and "tgt_from_src" in batch:
            size = target.shape[1:3]
            vis = jax.vmap(lambda d, k, t: visibility_mask(d, k, t, size))(
                batch["src_depth"], batch["intrinsics"], batch["tgt_from_src"])
            vis = crop(vis, 1)
        out = dict(M.image_metrics(crop(image, 1), crop(target, 1), vis, padding=ssim_padding))
        gt_depth = batch.get("tgt_depth", batch.get("depth"))
        if "depth" in pred and gt_depth is not None:
            for suffix, med in (("", False), ("_med", True)):
                e = M.depth_errors(crop(pred["depth"], 1), crop(gt_depth, 1), median_scaling=med)
                out.update({f"abs_rel{suffix}": e.abs_rel, f"rmse{suffix}": e.rmse, f"delta1{suffix}": e.delta1})
        return out

    return per_example_evaluator(per_batch, IMAGE_DIRECTIONS, "psnr")
