"""Summaries and contact sheets of datasets: images on top, depth below (near = bright)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nvs_jax.data.dataset import Dataset
from nvs_jax.visual import colorize_depth, save_png  # noqa: F401  (re-exported)

__all__ = ["summary", "colorize_depth", "contact_sheet", "save_png"]


def summary(ds: Dataset) -> dict:
    """A JSON-able description of one split: counts, size, depth range, pose spread."""
    d = ds.depths
    surf = d[d > 0] if d is not None else np.zeros(0)
    centres = ds.c2w[:, :3, 3]
    out = {
        "family": ds.family,
        "split": ds.meta.get("split"),
        "frames": int(ds.images.shape[0]),
        "scenes": int(len(np.unique(ds.scene))),
        "image_size": list(ds.image_size),
        "pairs": None if ds.pairs is None else int(ds.pairs.shape[0]),
        "fx": float(ds.intrinsics[0, 0, 0]),
        "depth_min": float(surf.min()) if surf.size else None,
        "depth_max": float(surf.max()) if surf.size else None,
        "background_fraction": float((d == 0).mean()) if d is not None else None,
        "camera_distance_to_origin": [float(np.linalg.norm(centres, axis=1).min()),
                                      float(np.linalg.norm(centres, axis=1).max())],
    }
    if ds.pairs is not None and ds.pairs.size:
        rel = np.linalg.inv(ds.c2w[ds.pairs[:, 1]].astype(np.float64)) @ ds.c2w[ds.pairs[:, 0]].astype(np.float64)
        cos = np.clip((np.trace(rel[:, :3, :3], axis1=1, axis2=2) - 1) / 2, -1, 1)
        out["pair_rotation_deg_max"] = float(np.degrees(np.arccos(cos)).max())
        out["pair_translation_max"] = float(np.abs(rel[:, :3, 3]).max())
    return out


def contact_sheet(ds: Dataset, path, *, columns: int = 8, rows: int = 2, scale: int | None = None) -> Path:
    """Write a PNG grid: for each of ``rows`` rows of ``columns`` frames (for pair datasets: source and
    target next to each other), a strip of images over a strip of their depths."""
    frames = ds.pairs.reshape(-1) if ds.pairs is not None else np.arange(ds.images.shape[0])
    frames = frames[: columns * rows]
    h, w = ds.image_size
    if scale is None:
        scale = max(1, 128 // max(h, w))
    pad = 2
    lo = hi = None
    if ds.depths is not None and (ds.depths > 0).any():
        surf = ds.depths[frames][ds.depths[frames] > 0]
        lo, hi = float(surf.min()), float(surf.max())
    n_rows = int(np.ceil(len(frames) / columns))
    strips = 2 if ds.depths is not None else 1
    sheet = np.ones(((h + pad) * n_rows * strips + pad, (w + pad) * columns + pad, 3), np.float32)
    for n, f in enumerate(frames):
        r, c = divmod(n, columns)
        y0, x0 = pad + r * strips * (h + pad), pad + c * (w + pad)
        sheet[y0:y0 + h, x0:x0 + w] = ds.images[f]
        if ds.depths is not None:
            sheet[y0 + h + pad:y0 + 2 * h + pad, x0:x0 + w] = colorize_depth(ds.depths[f], lo, hi)
    if scale > 1:
        sheet = np.repeat(np.repeat(sheet, scale, 0), scale, 1)
    save_png(path, sheet)
    return Path(path)
