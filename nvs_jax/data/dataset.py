"""Datasets on disk and in memory, and deterministic batches.

One in-memory form, `Dataset`, for every source:

* nvs_jax's own datasets (``transforms.json`` per split + ``meta.json``, written by `nvs_jax.data.generate`),
* standard NeRF-synthetic / nerfstudio ``transforms.json`` datasets, with or without depth,
* the official DeepVoxels layout (``rgb/``, ``pose/*.txt``, ``intrinsics.txt``).

Poses in a `Dataset` are OpenCV camera-to-world and intrinsics follow our integer-pixel-centre
convention; the conversion from the files' OpenGL poses and +0.5 centres happens through
`nvs_jax.camera` only. Every missing or corrupt file raises `DatasetError` naming the file.

Batches are a pure function of (seed, step): `batch_indices` draws a fresh permutation per epoch, so a
run resumed at step s sees exactly the batches an uninterrupted run sees.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Iterator

import numpy as np

from nvs_jax import camera

__all__ = [
    "Dataset",
    "DatasetError",
    "load_dataset",
    "load_transforms",
    "load_deepvoxels",
    "resize_dataset",
    "batch_indices",
    "get_batch",
    "iterate_batches",
    "read_json",
]

FORMAT_VERSION = 1


class DatasetError(ValueError):
    """A dataset file is missing, incomplete or corrupt. The message names the file."""


@dataclasses.dataclass(frozen=True)
class Dataset:
    """A set of posed RGB(-D) frames, optionally with (source, target) pairs.

    Attributes:
      images:     [V, H, W, 3] float32 in [0, 1].
      depths:     [V, H, W] float32 z-depth, 0 = no surface; None when the source has no depth.
      intrinsics: [V, 3, 3] float32, integer pixel centres.
      c2w:        [V, 4, 4] float32 OpenCV camera-to-world.
      scene:      [V] int32 scene index (room or instance; all 0 for a single-scene dataset).
      pairs:      [P, 2] int32 (source, target) frame indices (``room``), or None.
      meta:       the dataset's ``meta.json`` (or what is known of a foreign dataset), plus ``split``.
    """

    images: np.ndarray
    depths: np.ndarray | None
    intrinsics: np.ndarray
    c2w: np.ndarray
    scene: np.ndarray
    pairs: np.ndarray | None = None
    meta: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        v = self.images.shape[0]
        if self.images.ndim != 4 or self.images.shape[-1] != 3:
            raise ValueError(f"images must have shape [V, H, W, 3], got {self.images.shape}")
        h, w = self.images.shape[1:3]
        expect = {"intrinsics": (v, 3, 3), "c2w": (v, 4, 4), "scene": (v,)}
        if self.depths is not None:
            expect["depths"] = (v, h, w)
        for name, shape in expect.items():
            got = getattr(self, name).shape
            if got != shape:
                raise ValueError(f"{name} must have shape {list(shape)}, got {list(got)}")
        if self.pairs is not None:
            if self.pairs.ndim != 2 or self.pairs.shape[1] != 2:
                raise ValueError(f"pairs must have shape [P, 2], got {self.pairs.shape}")
            if self.pairs.size and (self.pairs.min() < 0 or self.pairs.max() >= v):
                raise ValueError(f"pairs index frames outside [0, {v})")

    @property
    def family(self) -> str:
        return self.meta.get("family", "external")

    @property
    def image_size(self) -> tuple[int, int]:
        return int(self.images.shape[1]), int(self.images.shape[2])

    def __len__(self) -> int:
        """Number of items a batch draws from: pairs when there are pairs, else frames."""
        return int(self.pairs.shape[0]) if self.pairs is not None else int(self.images.shape[0])


# --------------------------------------------------------------------------------------------------
# Reading files


def read_json(path: Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: file not found")
    try:
        with open(path) as f:
            return json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(f"{path}: not valid JSON ({e})") from None


def _read_image(path: Path, background: float | None = None) -> np.ndarray:
    import imageio.v3 as iio

    if not path.is_file():
        raise DatasetError(f"{path}: image file not found")
    try:
        img = iio.imread(path)
    except Exception as e:  # imageio raises many types for truncated / foreign files
        raise DatasetError(f"{path}: cannot decode image ({type(e).__name__}: {e})") from None
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=-1)
    if img.ndim != 3 or img.shape[-1] not in (3, 4):
        raise DatasetError(f"{path}: expected an RGB or RGBA image, got shape {img.shape}")
    scale = 65535.0 if img.dtype == np.uint16 else 255.0
    img = img.astype(np.float32) / scale
    if img.shape[-1] == 4:  # NeRF-synthetic style RGBA: composite over a constant background
        a = img[..., 3:]
        bg = 1.0 if background is None else background
        img = img[..., :3] * a + bg * (1.0 - a)
    return img


def _read_depth(path: Path, shape: tuple[int, int]) -> np.ndarray:
    if not path.is_file():
        raise DatasetError(f"{path}: depth file not found")
    try:
        d = np.load(path, allow_pickle=False)
    except Exception as e:
        raise DatasetError(f"{path}: cannot read depth ({type(e).__name__}: {e})") from None
    if d.ndim == 3 and d.shape[-1] == 1:
        d = d[..., 0]
    if d.shape != shape:
        raise DatasetError(f"{path}: depth has shape {d.shape}, the image has {shape}")
    if not np.all(np.isfinite(d)) or np.any(d < 0):
        raise DatasetError(f"{path}: depth must be finite and >= 0")
    return d.astype(np.float32)


def _frame_intrinsics(spec: dict, frame: dict, width: int, height: int, where: str) -> np.ndarray:
    """nerfstudio intrinsics (frame overrides the top level) or NeRF-synthetic's camera_angle_x."""
    merged = {**spec, **frame}
    if "fl_x" in merged:
        fl_x = float(merged["fl_x"])
        fl_y = float(merged.get("fl_y", fl_x))
        cx = float(merged.get("cx", width / 2.0))
        cy = float(merged.get("cy", height / 2.0))
    elif "camera_angle_x" in merged:
        fl_x = fl_y = 0.5 * width / np.tan(0.5 * float(merged["camera_angle_x"]))
        cx, cy = width / 2.0, height / 2.0
    else:
        raise DatasetError(f"{where}: no intrinsics (need fl_x/fl_y/cx/cy or camera_angle_x)")
    try:
        return camera.intrinsics_from_file(fl_x, fl_y, cx, cy)
    except ValueError as e:
        raise DatasetError(f"{where}: bad intrinsics: {e}") from None


def load_transforms(path, *, background: float | None = None) -> Dataset:
    """Load one ``transforms.json`` (nvs_jax's own, nerfstudio's or NeRF-synthetic's).

    ``file_path`` without an extension gets ``.png`` (NeRF-synthetic). RGBA images are composited over
    ``background`` (default white, as NeRF-synthetic is usually used). ``depth_file_path`` is read when
    every frame has one (``.npy`` float32 z-depth).
    """
    path = Path(path)
    spec = read_json(path)
    frames = spec.get("frames")
    if not isinstance(frames, list) or not frames:
        raise DatasetError(f"{path}: 'frames' must be a non-empty list")
    root = path.parent
    images, depths, ks, poses, scenes = [], [], [], [], []
    has_depth = all("depth_file_path" in f for f in frames)
    for n, fr in enumerate(frames):
        where = f"{path} (frame {n})"
        if "file_path" not in fr or "transform_matrix" not in fr:
            raise DatasetError(f"{where}: needs 'file_path' and 'transform_matrix'")
        img_path = root / fr["file_path"]
        if not img_path.suffix:
            img_path = img_path.with_suffix(".png")
        img = _read_image(img_path, background)
        h, w = img.shape[:2]
        if "h" in spec and "w" in spec and (int(spec["h"]), int(spec["w"])) != (h, w) and "w" not in fr:
            raise DatasetError(f"{img_path}: image is {h}x{w}, {path} says {spec['h']}x{spec['w']}")
        ks.append(_frame_intrinsics(spec, fr, w, h, where))
        try:
            c2w_gl = np.asarray(fr["transform_matrix"], dtype=np.float64)
            poses.append(camera.opengl_to_opencv(c2w_gl))
        except ValueError as e:
            raise DatasetError(f"{where}: bad transform_matrix: {e}") from None
        images.append(img)
        if has_depth:
            depths.append(_read_depth(root / fr["depth_file_path"], (h, w)))
        scenes.append(int(fr.get("scene", 0)))
    shapes = {im.shape for im in images}
    if len(shapes) > 1:
        raise DatasetError(f"{path}: frames have different image sizes {sorted(shapes)}")
    return Dataset(
        images=np.stack(images),
        depths=np.stack(depths) if has_depth else None,
        intrinsics=np.stack(ks).astype(np.float32),
        c2w=np.stack(poses).astype(np.float32),
        scene=np.asarray(scenes, dtype=np.int32),
        meta={"family": "external", "source": str(path)},
    )


def load_dataset(path, split: str = "train", *, image_size=None, background: float | None = None) -> Dataset:
    """Load a split of a dataset directory, whichever of the three layouts it has.

    * nvs_jax: ``path/meta.json`` (must say the dataset is complete) and ``path/<split>/transforms.json``
      (plus ``pairs.json`` for ``room``).
    * nerfstudio / NeRF-synthetic: ``path/transforms_<split>.json`` or ``path/transforms.json``.
    * DeepVoxels: ``path/<split>/intrinsics.txt`` or ``path/intrinsics.txt`` with ``rgb/`` and ``pose/``.

    ``image_size`` (int or (H, W)) resizes images and depths and rescales intrinsics consistently.
    """
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path}: dataset directory not found")
    if (path / "meta.json").exists():
        meta = read_json(path / "meta.json")
        if not meta.get("complete", False):
            raise DatasetError(f"{path / 'meta.json'}: dataset is incomplete (generation was interrupted; "
                               "run the same generate command again to resume)")
        if meta.get("format_version", FORMAT_VERSION) > FORMAT_VERSION:
            raise DatasetError(f"{path / 'meta.json'}: format_version {meta['format_version']} is newer than "
                               f"this nvs_jax reads ({FORMAT_VERSION})")
        splits = meta.get("splits", [])
        if split not in splits:
            raise DatasetError(f"{path}: no split {split!r}; it has {splits}")
        ds = load_transforms(path / split / "transforms.json", background=background)
        pairs = None
        if (path / split / "pairs.json").exists():
            raw = read_json(path / split / "pairs.json").get("pairs")
            try:
                pairs = np.asarray(raw, dtype=np.int32).reshape(-1, 2)
            except (TypeError, ValueError):
                raise DatasetError(f"{path / split / 'pairs.json'}: 'pairs' must be a list of [src, tgt]") from None
        try:
            ds = dataclasses.replace(ds, pairs=pairs, meta={**meta, "split": split})
        except ValueError as e:
            raise DatasetError(f"{path / split / 'pairs.json'}: {e}") from None
    elif (path / f"transforms_{split}.json").exists() or (path / "transforms.json").exists():
        f = path / f"transforms_{split}.json"
        ds = load_transforms(f if f.exists() else path / "transforms.json", background=background)
        ds = dataclasses.replace(ds, meta={**ds.meta, "split": split})
    elif (path / split / "intrinsics.txt").exists() or (path / "intrinsics.txt").exists():
        d = path / split if (path / split / "intrinsics.txt").exists() else path
        ds = load_deepvoxels(d)
        ds = dataclasses.replace(ds, meta={**ds.meta, "split": split})
    else:
        raise DatasetError(f"{path}: not a dataset (no meta.json, transforms*.json or intrinsics.txt)")
    if image_size is not None:
        ds = resize_dataset(ds, image_size)
    return ds


def load_deepvoxels(path) -> Dataset:
    """The official DeepVoxels layout: ``rgb/*.png``, ``pose/*.txt`` (16 numbers, OpenCV camera-to-world)
    and ``intrinsics.txt`` (``f cx cy _``, grid barycenter, near plane, scale, ``H W``).

    DeepVoxels' pixel grid has integer centres, like ours, so ``cx cy`` are taken as they are (scaled
    when the images are not at the resolution the file states).
    """
    path = Path(path)
    kfile = path / "intrinsics.txt"
    try:
        lines = [ln.split() for ln in kfile.read_text().splitlines() if ln.strip()]
        f, cx, cy = (float(x) for x in lines[0][:3])
        barycenter = [float(x) for x in lines[1][:3]]
        near = float(lines[2][0])
        scale = float(lines[3][0])
        h0, w0 = (float(x) for x in lines[4][:2])
    except FileNotFoundError:
        raise DatasetError(f"{kfile}: file not found") from None
    except (IndexError, ValueError):
        raise DatasetError(f"{kfile}: expected 'f cx cy 0', grid barycenter, near plane, scale, 'H W'") from None
    rgb = sorted((path / "rgb").glob("*.png"))
    if not rgb:
        raise DatasetError(f"{path / 'rgb'}: no PNG images")
    images, poses = [], []
    for p in rgb:
        images.append(_read_image(p))
        pf = path / "pose" / (p.stem + ".txt")
        try:
            vals = np.array(pf.read_text().split(), dtype=np.float64)
        except FileNotFoundError:
            raise DatasetError(f"{pf}: pose file not found") from None
        except ValueError:
            raise DatasetError(f"{pf}: pose file must hold 16 numbers") from None
        if vals.size != 16:
            raise DatasetError(f"{pf}: pose file must hold 16 numbers, found {vals.size}")
        try:
            camera.check_pose(vals.reshape(4, 4), str(pf))
        except ValueError as e:
            raise DatasetError(str(e)) from None
        poses.append(vals.reshape(4, 4))
    h, w = images[0].shape[:2]
    k = camera.intrinsics_from_params(f * h / h0, f * h / h0, cx * w / w0, cy * h / h0)
    v = len(images)
    return Dataset(images=np.stack(images), depths=None, intrinsics=np.repeat(k[None], v, 0),
                   c2w=np.stack(poses).astype(np.float32), scene=np.zeros(v, np.int32),
                   meta={"family": "external", "source": str(path), "layout": "deepvoxels",
                         "grid_barycenter": barycenter, "near_plane": near, "scale": scale})


# --------------------------------------------------------------------------------------------------
# Resizing


def _resize_images(images: np.ndarray, h: int, w: int) -> np.ndarray:
    from PIL import Image

    out = np.empty((images.shape[0], h, w, images.shape[-1]), np.float32)
    for i, im in enumerate(images):
        chans = [np.asarray(Image.fromarray(im[..., c]).resize((w, h), Image.BOX), np.float32)
                 for c in range(im.shape[-1])]
        out[i] = np.stack(chans, -1)
    return np.clip(out, 0.0, 1.0)


def _resize_depths(depths: np.ndarray, h: int, w: int) -> np.ndarray:
    """Nearest sampling at the new pixel centres: averaging would blend surfaces with background 0."""
    h0, w0 = depths.shape[1:]
    rows = np.clip(np.floor((np.arange(h) + 0.5) * h0 / h), 0, h0 - 1).astype(int)
    cols = np.clip(np.floor((np.arange(w) + 0.5) * w0 / w), 0, w0 - 1).astype(int)
    return depths[:, rows][:, :, cols]


def resize_dataset(ds: Dataset, image_size) -> Dataset:
    """Resize images (box filter) and depths (nearest) to ``image_size`` and rescale the intrinsics."""
    h, w = (image_size, image_size) if np.isscalar(image_size) else tuple(int(s) for s in image_size)
    if (h, w) == ds.image_size:
        return ds
    sy, sx = h / ds.image_size[0], w / ds.image_size[1]
    return dataclasses.replace(
        ds,
        images=_resize_images(ds.images, h, w),
        depths=None if ds.depths is None else _resize_depths(ds.depths, h, w),
        intrinsics=np.stack([camera.scale_intrinsics(k, sx, sy) for k in ds.intrinsics]),
    )


# --------------------------------------------------------------------------------------------------
# Batches


def batch_indices(num_items: int, batch_size: int, *, seed: int, step: int) -> np.ndarray:
    """[batch_size] item indices of batch ``step``: epochs are fresh permutations seeded by (seed, epoch).

    A pure function of its arguments, so training resumes with exactly the same data order. Batches
    run across epoch boundaries without dropping or repeating items within an epoch.
    """
    if num_items <= 0:
        raise ValueError(f"num_items must be positive, got {num_items}")
    if batch_size <= 0:
        raise ValueError(f"batch_size must be positive, got {batch_size}")
    start = step * batch_size
    out = np.empty(batch_size, np.int64)
    filled = 0
    while filled < batch_size:
        epoch, offset = divmod(start + filled, num_items)
        perm = np.random.default_rng([seed, epoch]).permutation(num_items)
        take = min(batch_size - filled, num_items - offset)
        out[filled:filled + take] = perm[offset:offset + take]
        filled += take
    return out


def get_batch(ds: Dataset, indices) -> dict[str, np.ndarray]:
    """Model-ready arrays for items ``indices`` [B].

    Frames: ``image [B,H,W,3]``, ``depth [B,H,W]``, ``intrinsics [B,3,3]``, ``c2w [B,4,4]``, ``index [B]``.
    Pairs (datasets with pairs): ``src_image``, ``src_depth``, ``src_c2w``, ``tgt_image``, ``tgt_depth``,
    ``tgt_c2w``, ``intrinsics`` (the source's), ``tgt_from_src [B,4,4]``, ``index [B]`` (pair index).
    ``depth`` keys are missing when the dataset has no depth.
    """
    idx = np.asarray(indices, dtype=np.int64)
    if ds.pairs is None:
        batch = {"image": ds.images[idx], "intrinsics": ds.intrinsics[idx], "c2w": ds.c2w[idx],
                 "index": idx.astype(np.int32)}
        if ds.depths is not None:
            batch["depth"] = ds.depths[idx]
        return batch
    src, tgt = ds.pairs[idx, 0], ds.pairs[idx, 1]
    c2w_src, c2w_tgt = ds.c2w[src].astype(np.float64), ds.c2w[tgt].astype(np.float64)
    tgt_from_src = np.linalg.inv(c2w_tgt) @ c2w_src
    batch = {"src_image": ds.images[src], "tgt_image": ds.images[tgt], "src_c2w": ds.c2w[src],
             "tgt_c2w": ds.c2w[tgt], "intrinsics": ds.intrinsics[src],
             "tgt_from_src": tgt_from_src.astype(np.float32), "index": idx.astype(np.int32)}
    if ds.depths is not None:
        batch["src_depth"], batch["tgt_depth"] = ds.depths[src], ds.depths[tgt]
    return batch


def iterate_batches(ds: Dataset, batch_size: int, *, seed: int, start_step: int = 0) -> Iterator[dict]:
    """Endless deterministic batches from ``start_step`` on (see `batch_indices`)."""
    step = start_step
    while True:
        yield get_batch(ds, batch_indices(len(ds), batch_size, seed=seed, step=step))
        step += 1


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that a reader sees either the old file or the whole new one."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
