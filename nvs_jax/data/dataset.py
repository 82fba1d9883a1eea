"""Datasets on disk and in memory, and deterministic batches.

One in-memory form, `Dataset`, for every source:

* nvs_jax's own datasets (``transforms.json`` per split + ``meta.json``, written by `nvs_jax.data.generate`),
* standard NeRF-synthetic / nerfstudio ``transforms.json`` datasets, with or without depth,
* the official DeepVoxels layout (``rgb/``, ``pose/*.txt``, ``depth/``, ``intrinsics.txt``), one scene
  folder or the ``{train,validation,test}/<object>/`` tree.

Poses in a `Dataset` are OpenCV camera-to-world and intrinsics follow our integer-pixel-centre
convention; the conversion from the files' OpenGL poses and +0.5 centres happens through
`nvs_jax.camera` only. Every missing or corrupt file raises `DatasetError` naming the file.

Batches are a pure function of (seed, step): `batch_indices` draws a fresh permutation per epoch, so a
run resumed at step s sees exactly the batches an uninterrupted run sees.
"""

from __future__ import annotations

import dataclasses
import json
import warnings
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
    "list_splits",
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


def _decode_image(path: Path, what: str = "image") -> np.ndarray:
    """The array stored in an image file, as decoded (any dtype and channel count).

    Every failure is a `DatasetError` naming the file. imageio's own message for bytes that no plugin
    recognises suggests installing more plugins; for a dataset file that is never the fix (the file is
    empty, truncated or not an image), so it is not passed on.
    """
    import imageio.v3 as iio

    if not path.is_file():
        raise DatasetError(f"{path}: {what} file not found")
    if path.stat().st_size == 0:
        raise DatasetError(f"{path}: {what} file is empty (0 bytes)")
    try:
        with warnings.catch_warnings():  # probing its legacy plugins on foreign bytes, imageio warns of them
            warnings.simplefilter("ignore", DeprecationWarning)
            return iio.imread(path)
    except Exception as e:  # imageio raises many types for truncated / foreign files
        lines = str(e).strip().splitlines()
        if not lines or "backend" in lines[0]:
            why = "not a PNG or JPEG image, or corrupt"
        else:
            why = f"{type(e).__name__}: {lines[0]}"
        raise DatasetError(f"{path}: cannot decode {what} ({why})") from None


def _read_image(path: Path, background: float | None = None, *, drop_alpha: bool = False) -> np.ndarray:
    """[H, W, 3] float32 in [0, 1]. RGBA is composited over ``background`` (default white), or its alpha
    dropped with ``drop_alpha``."""
    img = _decode_image(path)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=-1)
    if img.ndim != 3 or img.shape[-1] not in (3, 4):
        raise DatasetError(f"{path}: expected an RGB or RGBA image, got shape {img.shape}")
    scale = 65535.0 if img.dtype == np.uint16 else 255.0
    img = img.astype(np.float32) / scale
    if img.shape[-1] == 4 and drop_alpha:
        img = img[..., :3]
    elif img.shape[-1] == 4:  # NeRF-synthetic style RGBA: composite over a constant background
        a = img[..., 3:]
        bg = 1.0 if background is None else background
        img = img[..., :3] * a + bg * (1.0 - a)
    return np.ascontiguousarray(img)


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


def _field(d: dict, key: str, where: str, kind=float, default=None):
    """``d[key]`` as a ``kind`` (float or int); `DatasetError` naming the file and the field when it is
    null, text or not finite. ``default`` when the key is absent."""
    if key not in d:
        return default
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise DatasetError(f"{where}: field {key!r} must be a number, got {json.dumps(v)}")
    if not np.isfinite(v):
        raise DatasetError(f"{where}: field {key!r} must be finite, got {v}")
    if kind is int:
        if float(v) != int(v):
            raise DatasetError(f"{where}: field {key!r} must be an integer, got {v}")
        return int(v)
    return float(v)


# nerfstudio's camera models that are a pinhole camera; the distortion coefficients of its others
_PINHOLE_MODELS = ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE")
_DISTORTION_KEYS = ("k1", "k2", "k3", "k4", "p1", "p2")


def _check_pinhole(merged: dict, where: str) -> None:
    """`DatasetError` for a camera nvs_jax would read wrongly: its models and ops assume a pinhole camera,
    so a fisheye / equirectangular model or non-zero distortion would silently misplace every pixel."""
    model = merged.get("camera_model")
    if model is not None and str(model).upper() not in _PINHOLE_MODELS:
        raise DatasetError(f"{where}: camera_model {model!r} is not a pinhole camera; nvs_jax reads pinhole cameras "
                           f"only ({', '.join(_PINHOLE_MODELS)}): undistort the images first")
    dist = {k: merged[k] for k in _DISTORTION_KEYS if k in merged}
    for k in dist:
        _field(merged, k, where)
    dist = {k: v for k, v in dist.items() if v != 0}
    if dist:
        raise DatasetError(f"{where}: lens distortion ({', '.join(f'{k}={v}' for k, v in dist.items())}) is not "
                           "supported; nvs_jax reads pinhole cameras only: undistort the images first")


def _frame_intrinsics(spec: dict, frame: dict, width: int, height: int, where: str) -> np.ndarray:
    """nerfstudio intrinsics (frame overrides the top level) or NeRF-synthetic's camera_angle_x."""
    merged = {**spec, **frame}
    _check_pinhole(merged, where)
    if "fl_x" in merged:
        fl_x = _field(merged, "fl_x", where)
        fl_y = _field(merged, "fl_y", where, default=fl_x)
        cx = _field(merged, "cx", where, default=width / 2.0)
        cy = _field(merged, "cy", where, default=height / 2.0)
    elif "camera_angle_x" in merged:
        fl_x = fl_y = 0.5 * width / np.tan(0.5 * _field(merged, "camera_angle_x", where))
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
    if not isinstance(spec, dict):
        raise DatasetError(f"{path}: expected a JSON object with 'frames', got a {type(spec).__name__}")
    frames = spec.get("frames")
    if not isinstance(frames, list) or not frames:
        raise DatasetError(f"{path}: 'frames' must be a non-empty list")
    root = path.parent
    images, depths, ks, poses, scenes = [], [], [], [], []
    has_depth = all("depth_file_path" in f for f in frames)
    for key in ("h", "w"):
        _field(spec, key, str(path), int)
    for n, fr in enumerate(frames):
        where = f"{path} (frame {n})"
        if not isinstance(fr, dict):
            raise DatasetError(f"{where}: a frame must be a JSON object, got {json.dumps(fr)[:40]}")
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
        except (ValueError, TypeError) as e:
            raise DatasetError(f"{where}: bad transform_matrix: {e}") from None
        images.append(img)
        if has_depth:
            depths.append(_read_depth(root / fr["depth_file_path"], (h, w)))
        scenes.append(_field(fr, "scene", where, int, default=0))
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


def load_dataset(path, split: str = "train", *, image_size=None, background: float | None = None,
                 object_name: str | None = None) -> Dataset:
    """Load a split of a dataset directory, whichever of the three layouts it has.

    * nvs_jax: ``path/meta.json`` (must say the dataset is complete) and ``path/<split>/transforms.json``
      (plus ``pairs.json`` for ``room``).
    * nerfstudio / NeRF-synthetic: ``path/transforms_<split>.json`` or ``path/transforms.json``.
    * DeepVoxels (see `load_deepvoxels` for one scene folder). ``path`` is any of
        - the official tree's root ``<root>/{train,validation,test}/<object>/``: ``object_name`` picks the
          object (it may be left out when the tree holds one);
        - an object's folder inside that tree, e.g. ``<root>/train/cube``: the other splits are its
          siblings ``<root>/validation/cube`` and ``<root>/test/cube``;
        - a tree of one object without the object level, ``path/{train,validation,test}/intrinsics.txt``;
        - a lone scene folder (``path/intrinsics.txt`` outside such a tree): split ``train`` only.
      The folder ``validation`` is the split ``val`` (a folder named ``val`` is accepted too). A split
      whose folder is missing raises rather than falling back to another split's views.

    ``image_size`` (int or (H, W)) resizes images and depths and rescales intrinsics consistently.
    """
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path}: dataset directory not found")
    if not path.is_dir():
        raise DatasetError(f"{path}: is a file; a dataset is a directory")
    _check_generation_finished(path)
    nerf = _nerf_splits(path)
    dv = None if (path / "meta.json").exists() or nerf else _deepvoxels_scenes(path, object_name)
    if object_name is not None and dv is None:
        raise DatasetError(f"{path}: an object name ({object_name!r}) applies only to a DeepVoxels "
                           "{train,validation,test}/<object>/ tree, and this is none")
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
            ds = dataclasses.replace(ds, pairs=pairs, meta={**meta, "split": split, "dataset_root": str(path.resolve())})
        except ValueError as e:
            raise DatasetError(f"{path / split / 'pairs.json'}: {e}") from None
    elif nerf:
        if split not in nerf:
            lone = list(nerf.values()) == [path / "transforms.json"]
            hint = (" (a lone transforms.json is the split 'train'; add transforms_<split>.json files for others)"
                    if lone else "")
            raise DatasetError(f"{path}: no split {split!r}; it has {list(nerf)}{hint}")
        ds = load_transforms(nerf[split], background=background)
        ds = dataclasses.replace(ds, meta={**ds.meta, "split": split, "dataset_root": str(path.resolve())})
    elif dv is not None:
        scenes, obj = dv
        if split not in scenes:
            lone = list(scenes.values()) == [path] and path.parent.name not in _DV_DIR_SPLIT
            hint = (" (a lone scene folder is the split 'train'; put scene folders in "
                    "<root>/{train,validation,test}/<object>/ for more)") if lone else ""
            raise DatasetError(f"{path}: no split {split!r}; this DeepVoxels data has {list(scenes)}{hint}")
        ds = load_deepvoxels(scenes[split], background=background)
        sc = Path(scenes[split]).resolve()
        root = sc.parent.parent if obj is not None else (sc.parent if sc.name in _DV_DIR_SPLIT else sc)
        ds = dataclasses.replace(ds, meta={**ds.meta, "split": split, "splits": list(scenes), "object": obj,
                                           "dataset_root": str(root)})
    else:
        raise DatasetError(f"{path}: not a dataset (no meta.json, transforms*.json or intrinsics.txt)")
    if image_size is not None:
        ds = resize_dataset(ds, image_size)
    return ds


def list_splits(path, *, object_name: str | None = None) -> list[str]:
    """The splits `load_dataset` finds in ``path`` (same layouts and arguments), in their stored order.

    nvs_jax datasets list theirs in ``meta.json``; a nerfstudio / NeRF-synthetic directory has those of
    its ``transforms_<split>.json`` files (``["train"]`` for a single ``transforms.json``); a DeepVoxels
    tree those of its folders.
    """
    path = Path(path)
    if not path.is_dir():
        raise DatasetError(f"{path}: dataset directory not found" if not path.exists()
                           else f"{path}: is a file; a dataset is a directory")
    _check_generation_finished(path)
    if (path / "meta.json").exists():
        return list(read_json(path / "meta.json").get("splits", []))
    nerf = _nerf_splits(path)
    if nerf:
        return list(nerf)
    dv = _deepvoxels_scenes(path, object_name)
    if dv is None:
        raise DatasetError(f"{path}: not a dataset (no meta.json, transforms*.json or intrinsics.txt)")
    return list(dv[0])


def _check_generation_finished(path: Path) -> None:
    """`DatasetError` for a directory `nvs_jax.data.generate` began and did not finish (its job file is
    there, its ``meta.json``, written last, is not)."""
    if (path / ".generate.json").exists() and not (path / "meta.json").exists():
        raise DatasetError(f"{path}: dataset is incomplete (generation was interrupted before meta.json was written; "
                           "run the same generate command again to resume)")


def _nerf_splits(path: Path) -> dict[str, Path]:
    """{split: file} of a nerfstudio / NeRF-synthetic directory: its ``transforms_<split>.json`` files, or a
    lone ``transforms.json`` as the split ``train``; empty when it has neither."""
    found = {p.name[len("transforms_"):-len(".json")]: p for p in sorted(path.glob("transforms_*.json"))}
    found = {s: p for s, p in found.items() if s}
    if not found and (path / "transforms.json").is_file():
        found = {"train": path / "transforms.json"}
    order = ["train", "val", "test"]
    return dict(sorted(found.items(), key=lambda kv: (order.index(kv[0]) if kv[0] in order else 3, kv[0])))


# --------------------------------------------------------------------------------------------------
# DeepVoxels

# our split names -> folder names of the official tree, which calls the validation split `validation`
_DV_SPLIT_DIRS = {"train": ("train",), "val": ("validation", "val"), "test": ("test",)}
_DV_DIR_SPLIT = {d: s for s, names in _DV_SPLIT_DIRS.items() for d in names}
DEEPVOXELS_DEPTH_UNIT = 1e-4  # scene units per step of the official uint16 depth PNGs (data_util.load_depth)


def _is_dv_scene(d: Path) -> bool:
    return (d / "intrinsics.txt").is_file()


def _dv_split_dirs(root: Path) -> dict[str, Path]:
    """{split: folder} of the split folders directly under ``root`` (first spelling that exists)."""
    out = {}
    for split, names in _DV_SPLIT_DIRS.items():
        for n in names:
            if (root / n).is_dir():
                out[split] = root / n
                break
    return out


def _deepvoxels_scenes(path: Path, object_name: str | None) -> tuple[dict[str, Path], str | None] | None:
    """({split: scene folder}, object) of the DeepVoxels data at ``path``, or None when it is none.

    See `load_dataset` for the four places ``path`` may point to.
    """
    if _is_dv_scene(path):
        if path.parent.name in _DV_DIR_SPLIT:  # <root>/<split>/<object>
            root, obj = path.parent.parent, path.name
        elif path.name in _DV_DIR_SPLIT:  # <root>/<split>, a tree of one object
            root, obj = path.parent, None
        else:
            if object_name is not None:
                raise DatasetError(f"{path}: a lone DeepVoxels scene folder; an object name ({object_name!r}) "
                                   "applies only to a {train,validation,test}/<object>/ tree")
            return {"train": path}, None
        if object_name is not None and object_name != obj:
            raise DatasetError(f"{path}: this is the folder of object {obj!r}, not {object_name!r}")
    else:
        dirs = _dv_split_dirs(path)
        if not dirs:
            return None
        if any(_is_dv_scene(d) for d in dirs.values()):
            root, obj = path, None
            if object_name is not None:
                raise DatasetError(f"{path}: a DeepVoxels tree without object folders; an object name "
                                   f"({object_name!r}) does not apply")
        else:
            objects = sorted({c.name for d in dirs.values() for c in d.iterdir() if c.is_dir() and _is_dv_scene(c)})
            if not objects:
                return None
            if object_name is None:
                if len(objects) > 1:
                    raise DatasetError(f"{path}: a DeepVoxels tree of several objects ({', '.join(objects)}); "
                                       "name one (object_name=..., or --object on the command line)")
                object_name = objects[0]
            elif object_name not in objects:
                raise DatasetError(f"{path}: no object {object_name!r} in this DeepVoxels tree; it has {objects}")
            root, obj = path, object_name
    scenes = {}
    for split, d in _dv_split_dirs(root).items():
        scene = d if obj is None else d / obj
        if _is_dv_scene(scene):
            scenes[split] = scene
        elif scene.is_dir() and ((scene / "rgb").is_dir() or (scene / "pose").is_dir()):
            # the split's views are there but not its camera: refuse rather than leave the split out
            raise DatasetError(f"{scene / 'intrinsics.txt'}: file not found (the {split!r} split"
                               + (f" of object {obj!r}" if obj else "") + ")")
    return scenes, obj


def _read_intrinsics_txt(kfile: Path) -> dict:
    """``intrinsics.txt`` parsed the way the official ``util.parse_intrinsics`` reads it."""
    if not kfile.is_file():
        raise DatasetError(f"{kfile}: file not found")
    try:
        lines = [ln.split() for ln in kfile.read_text().splitlines() if ln.strip()]
    except UnicodeDecodeError:
        raise DatasetError(f"{kfile}: not a text file") from None
    try:
        f, cx, cy = (float(x) for x in lines[0][:3])
        barycenter = [float(x) for x in lines[1][:3]]
        near = float(lines[2][0])
        scale = float(lines[3][0])
        h0, w0 = (float(x) for x in lines[4][:2])
    except (IndexError, ValueError):
        raise DatasetError(f"{kfile}: expected the lines 'f cx cy 0.', grid barycenter 'x y z', near plane, "
                           "scale, 'H W' (and optionally 1 when the poses are world-to-camera)") from None
    if len(barycenter) != 3 or not all(np.isfinite([f, cx, cy, near, scale, h0, w0, *barycenter])):
        raise DatasetError(f"{kfile}: the grid barycenter needs three numbers and every value must be finite")
    if f <= 0 or h0 <= 0 or w0 <= 0:
        raise DatasetError(f"{kfile}: focal length and image size must be positive, got f={f}, H W = {h0} {w0}")
    if scale <= 0:
        raise DatasetError(f"{kfile}: the grid scale (line 4) must be positive, got {scale}")
    if near < 0:
        raise DatasetError(f"{kfile}: the near plane (line 3) must be >= 0, got {near}")
    try:  # like the official parser: a sixth line that is no integer means camera-to-world poses
        world2cam = bool(int(lines[5][0])) if len(lines) > 5 else False
    except ValueError:
        world2cam = False
    return dict(f=f, cx=cx, cy=cy, barycenter=barycenter, near=near, scale=scale, size=(h0, w0),
                world2cam=world2cam)


def _read_dv_pose(pf: Path, world2cam: bool) -> np.ndarray:
    if not pf.is_file():
        raise DatasetError(f"{pf}: pose file not found")
    try:
        vals = np.array(pf.read_text().split(), dtype=np.float64)
    except (ValueError, UnicodeDecodeError):
        raise DatasetError(f"{pf}: pose file must hold 16 numbers") from None
    if vals.size != 16:
        raise DatasetError(f"{pf}: pose file must hold 16 numbers, found {vals.size}")
    pose = vals.reshape(4, 4)
    try:
        camera.check_pose(pose, str(pf))
    except ValueError as e:
        raise DatasetError(str(e)) from None
    return np.linalg.inv(pose) if world2cam else pose


def _read_dv_depth(path: Path, shape: tuple[int, int]) -> np.ndarray:
    raw = _decode_image(path, "depth image")
    if raw.ndim == 3:  # the official loader keeps the first channel of a multi-channel depth image
        raw = raw[..., 0]
    if raw.ndim != 2 or not np.issubdtype(raw.dtype, np.integer):
        raise DatasetError(f"{path}: expected a one-channel integer (uint16) depth PNG, got {raw.dtype} {raw.shape}")
    if raw.shape != shape:
        raise DatasetError(f"{path}: depth has shape {raw.shape}, the image has {shape}")
    return (raw.astype(np.float64) * DEEPVOXELS_DEPTH_UNIT).astype(np.float32)


def load_deepvoxels(path, *, background: float | None = None) -> Dataset:
    """One scene folder of the official DeepVoxels layout (vsitzmann/deepvoxels: ``dataio.py``,
    ``data_util.py``, ``util.parse_intrinsics``).

    * ``rgb/*.png`` (or ``.jpg``): the views, in sorted order. An alpha channel is dropped as the official
      loader does, unless ``background`` is given (then RGBA is composited over it).
    * ``pose/<stem>.txt``: 16 numbers (one line, or four lines of four), the camera-to-world matrix in
      OpenCV axes — DeepVoxels' own convention (its README), so it is used as it is.
    * ``depth/<stem>.png`` (optional; when the folder exists every view needs one): z-depth in units of
      1e-4 (uint16, `DEEPVOXELS_DEPTH_UNIT`), 0 = no surface.
    * ``intrinsics.txt``::

          f cx cy 0.          focal length and principal point in pixels (only the first three are read)
          x y z               barycenter of the voxel grid, world coordinates
          near                near plane in world units (0: DeepVoxels falls back to its default √3/2)
          scale               scale of the voxel grid
          H W                 the image size f, cx, cy refer to
          1                   optional: the pose files hold world-to-camera matrices (inverted here)

    DeepVoxels puts pixel centres at integer coordinates, like nvs_jax, so ``f cx cy`` are used as they
    are. Images of another size than ``H W`` get the intrinsics `camera.scale_intrinsics` gives (pixel
    edges scale); the official code scales cx and cy by the size ratio alone, up to half a pixel off.
    Barycenter, near plane and scale are kept in ``meta``.
    """
    path = Path(path)
    k = _read_intrinsics_txt(path / "intrinsics.txt")
    rgb = sorted(p for p in (path / "rgb").glob("*") if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
    if not rgb:
        raise DatasetError(f"{path / 'rgb'}: no PNG or JPEG images")
    has_depth = (path / "depth").is_dir()
    images, depths, poses = [], [], []
    for p in rgb:
        img = _read_image(p, background, drop_alpha=background is None)
        if images and img.shape != images[0].shape:
            raise DatasetError(f"{p}: image is {img.shape[0]}x{img.shape[1]}, {rgb[0].name} is "
                               f"{images[0].shape[0]}x{images[0].shape[1]}")
        images.append(img)
        poses.append(_read_dv_pose(path / "pose" / (p.stem + ".txt"), k["world2cam"]))
        if has_depth:
            depths.append(_read_dv_depth(path / "depth" / (p.stem + ".png"), img.shape[:2]))
    h, w = images[0].shape[:2]
    h0, w0 = k["size"]
    try:
        kk = camera.intrinsics_from_params(k["f"], k["f"], k["cx"], k["cy"])
        if (h, w) != (h0, w0):
            kk = camera.scale_intrinsics(kk, w / w0, h / h0)
    except ValueError as e:
        raise DatasetError(f"{path / 'intrinsics.txt'}: bad intrinsics: {e}") from None
    v = len(images)
    return Dataset(images=np.stack(images), depths=np.stack(depths) if has_depth else None,
                   intrinsics=np.repeat(kk[None], v, 0), c2w=np.stack(poses).astype(np.float32),
                   scene=np.zeros(v, np.int32),
                   meta={"family": "external", "source": str(path), "layout": "deepvoxels",
                         "grid_barycenter": k["barycenter"], "near_plane": k["near"], "scale": k["scale"],
                         "world2cam_poses": k["world2cam"]})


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
