"""What DeepVoxels' feature resolution leaves of an image: the ground truth pushed through an F² map and back.

    PYOPENGL_PLATFORM=egl .venv/bin/python experiments/deepvoxels/resolution_cap.py     # seconds

DeepVoxels lifts, integrates and renders through F² feature maps and upsamples to the image at the end, so
no render can carry more detail than an F² image does. This scores that ceiling on `sparse.py`'s data
(64² images): each val and spiral view averaged over F×F blocks (64 / F pixels a side) and resized back
bilinearly (`jax.image.resize`), its PSNR against the view itself, for F = 8 (the official ratio, features at
⅛ of the image), 16 (the cpu preset, ¼) and 32 (½, `features.py`'s other row). Nothing is learned.

Writes ``results/features/resolution_cap.json`` (per object, split and F: the mean and each view's PSNR)
and ``resolution_cap.md``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from nvs_jax import experiment as ex
from nvs_jax import io
from nvs_jax.data import dataset
from nvs_jax.metrics import image as image_metrics

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
SPARSE = ex.load(HERE / "sparse.py")
SIZES = (8, 16, 32)
SPLITS = ("val", "spiral")
OUT = HERE / "results" / "features"


def through(images: np.ndarray, size: int) -> np.ndarray:
    """``images`` [V, H, W, 3] averaged over (H / size)² blocks, then bilinearly back to H × W."""
    v, h, w, c = images.shape
    if h % size or w % size:
        raise ValueError(f"size={size} must divide the image size {h}×{w}")
    small = images.reshape(v, size, h // size, size, w // size, c).mean(axis=(2, 4))
    return np.asarray(jax.image.resize(jnp.asarray(small), (v, h, w, c), "bilinear"))


def main() -> int:
    rec = {"sizes": list(SIZES), "objects": {}}
    for task in SPARSE.tasks:
        path = ROOT / task.path
        if not (path / "meta.json").is_file():
            raise SystemExit(f"{path}: no dataset; generate it with sparse.py run first")
        per = rec["objects"][task.name] = {}
        for split in SPLITS:
            images = dataset.load_dataset(path, split).images
            per[split] = {}
            for size in SIZES:
                p = np.asarray(image_metrics.psnr(jnp.asarray(through(images, size)), jnp.asarray(images)))
                per[split][str(size)] = {"psnr": float(np.mean(p)), "per_view": [round(float(x), 3) for x in p]}
    OUT.mkdir(parents=True, exist_ok=True)
    io.atomic_write_bytes(OUT / "resolution_cap.json", (json.dumps(rec, indent=1) + "\n").encode())
    lines = ["# The ground truth through F² features and back (PSNR dB, 64² images; no model)", "",
             "| object | split | " + " | ".join(f"{s}²" for s in SIZES) + " |",
             "|---|---|" + "---|" * len(SIZES)]
    for name, per in rec["objects"].items():
        for split in SPLITS:
            lines.append(f"| {name} | {split} | " + " | ".join(f"{per[split][str(s)]['psnr']:.1f}" for s in SIZES)
                         + " |")
    io.atomic_write_bytes(OUT / "resolution_cap.md", ("\n".join(lines) + "\n").encode())
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
