"""Pictures: the one PNG writer, the one image-grid builder and the depth colourings every report,
training log and contact sheet use. NumPy only (matplotlib for colour maps, imageio for PNG)."""

from __future__ import annotations

from pathlib import Path
from typing import Mapping

import numpy as np

from nvs_jax.io import atomic_write_bytes

__all__ = ["to_uint8", "save_png", "save_figure", "image_grid", "depth_to_rgb", "colorize_depth"]


def to_uint8(image: np.ndarray) -> np.ndarray:
    """Float image in [0, 1] (values outside are clipped) -> uint8, rounded to nearest; uint8 passes."""
    image = np.asarray(image)
    if image.dtype == np.uint8:
        return image
    return np.round(np.clip(image.astype(np.float32), 0.0, 1.0) * 255.0).astype(np.uint8)


def save_figure(fig, path, *, dpi: int = 100) -> Path:
    """Lay out and write a matplotlib figure as a PNG, atomically, and close it. Returns the path."""
    import io

    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, dpi=dpi, format="png")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return path


def save_png(path, image: np.ndarray) -> Path:
    """Write ``[H, W, 3]`` (float in [0, 1] or uint8) as a PNG, atomically. Returns the path."""
    import imageio.v3 as iio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, iio.imwrite("<bytes>", to_uint8(image), extension=".png"))
    return path


def image_grid(rows: Mapping[str, np.ndarray], pad: int = 2) -> np.ndarray:
    """Rows of ``[B, H, W, 3]`` images in [0, 1] (one row per entry, in order) -> one
    ``[rows·(H + pad) + pad, B·(W + pad) + pad, 3]`` uint8 image on a white background."""
    arrays = [np.clip(np.asarray(v, np.float32), 0, 1) for v in rows.values()]
    if not arrays:
        raise ValueError("rows must not be empty")
    b, h, w, _ = arrays[0].shape
    grid = np.ones((len(arrays) * (h + pad) + pad, b * (w + pad) + pad, 3), np.float32)
    for r, a in enumerate(arrays):
        if a.shape != (b, h, w, 3):
            raise ValueError(f"row {list(rows)[r]!r} has shape {a.shape}, expected {(b, h, w, 3)}")
        for c in range(b):
            y, x = pad + r * (h + pad), pad + c * (w + pad)
            grid[y:y + h, x:x + w] = a[c]
    return to_uint8(grid)


def depth_to_rgb(depth: np.ndarray) -> np.ndarray:
    """``[B, H, W]`` depth -> ``[B, H, W, 3]`` viridis, each map normalised over its own surface pixels
    (depth > 0); no surface is black."""
    from matplotlib import colormaps

    out = []
    for d in np.asarray(depth, np.float32):
        valid = d > 0
        lo, hi = (float(d[valid].min()), float(d[valid].max())) if valid.any() else (0.0, 1.0)
        t = np.clip((d - lo) / max(hi - lo, 1e-8), 0, 1)
        rgb = colormaps["viridis"](t)[..., :3]
        out.append(np.where(valid[..., None], rgb, 0.0))
    return np.stack(out).astype(np.float32)


def colorize_depth(depth: np.ndarray, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    """``[H, W]`` depth -> ``[H, W, 3]`` float in [0, 1] with inverse-depth shading (near is bright) over
    the range [lo, hi] (default: the map's own surface range); background stays black."""
    import matplotlib

    surf = depth > 0
    if not surf.any():
        return np.zeros(depth.shape + (3,), np.float32)
    lo = float(depth[surf].min()) if lo is None else lo
    hi = float(depth[surf].max()) if hi is None else hi
    inv = np.where(surf, 1.0 / np.maximum(depth, 1e-6), 0.0)
    t = (inv - 1.0 / hi) / max(1.0 / lo - 1.0 / hi, 1e-12)
    rgb = matplotlib.colormaps["magma"](np.clip(0.15 + 0.85 * t, 0, 1))[..., :3]
    return np.where(surf[..., None], rgb, 0.0).astype(np.float32)
