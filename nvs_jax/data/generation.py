"""Render a dataset of one scene family to disk: resumable, atomic and reproducible from a seed.

Layout (nerfstudio / NeRF ``transforms.json`` convention, see DESIGN.md)::

    OUT/meta.json                     family, seed, image size, near/far, units, version, complete
    OUT/<split>/transforms.json       fl_x fl_y cx cy w h + frames (file_path, depth_file_path,
                                      transform_matrix = OpenGL camera-to-world, scene)
    OUT/<split>/images/00000.png      RGB, 8 bit
    OUT/<split>/depth/00000.npy       float32 z-depth in scene units, 0 = background
    OUT/<split>/pairs.json            room only: [[src, tgt], ...] frame indices within the split

Every camera and every scene is drawn up front from generators seeded by (seed, family, scene), so
the plan — and with it every file — depends only on the command's arguments. Each file is written to
a temporary name and renamed; ``meta.json`` is written last with ``"complete": true``, so a dataset
whose generation was interrupted is never taken for a complete one, and running the same command
again renders only the frames that are missing.
"""

from __future__ import annotations

import dataclasses
import io
import json
import time
from pathlib import Path

import numpy as np

from nvs_jax import __version__, camera
from nvs_jax.data.dataset import FORMAT_VERSION, DatasetError, atomic_write_bytes, read_json

__all__ = ["generate", "plan", "FrameSpec", "DEFAULTS"]

_FAMILY_ID = {"object": 1, "room": 2, "category": 3}

# per family: default counts, field of view, near / far (scene units: metres for rooms)
DEFAULTS = {
    "object": dict(scenes=1, views=48, fov=36.0, radius=3.2, near=1.4, far=5.0, object_name="pedestal"),
    "room": dict(scenes=10, views=6, fov=90.0, near=0.1, far=10.0),
    "category": dict(scenes=200, views=1, fov=40.0, radius=1.0, near=0.5, far=1.5),
}


@dataclasses.dataclass(frozen=True)
class FrameSpec:
    split: str
    index: int          # index within the split
    scene: int
    c2w: np.ndarray     # [4, 4] OpenCV
    extra: tuple = ()   # ((key, value), ...) stored in the frame's JSON


def _rng(seed: int, family: str, *more: int) -> np.random.Generator:
    return np.random.default_rng([seed, _FAMILY_ID[family], *more])


def _room_split(num_rooms: int) -> dict[str, list[int]]:
    """Split rooms 80 / 10 / 10 (at least one room in val and test when there are three or more)."""
    if num_rooms < 3:
        raise ValueError(f"room needs at least 3 scenes for train/val/test splits by room, got {num_rooms}")
    n_test = max(1, round(0.1 * num_rooms))
    n_val = max(1, round(0.1 * num_rooms))
    ids = list(range(num_rooms))
    return {"train": ids[:num_rooms - n_val - n_test], "val": ids[num_rooms - n_val - n_test:num_rooms - n_test],
            "test": ids[num_rooms - n_test:]}


def plan(family: str, *, seed: int, scenes: int, views: int, radius: float | None = None, **_) -> dict:
    """Every frame of the dataset, as {split: [FrameSpec]}, plus room pairs {split: [[src, tgt]]}."""
    frames: dict[str, list[FrameSpec]] = {}
    pairs: dict[str, list[list[int]]] = {}
    if family == "object":
        rng = _rng(seed, family, 0, 1)
        n_test = max(4, views // 4)
        train = camera.sample_hemisphere(views, radius=radius, rng=rng, min_elevation_deg=5.0, max_elevation_deg=85.0)
        test = camera.sample_hemisphere(n_test, radius=radius, rng=rng, min_elevation_deg=5.0, max_elevation_deg=85.0)
        spiral = camera.spiral_path(max(24, n_test), radius=radius, min_elevation_deg=10.0, max_elevation_deg=60.0)
        for split, poses in (("train", train), ("test", test), ("spiral", spiral)):
            frames[split] = [FrameSpec(split, i, 0, p) for i, p in enumerate(poses)]
    elif family == "room":
        for split, rooms in _room_split(scenes).items():
            frames[split], pairs[split] = [], []
            for room in rooms:
                rng = _rng(seed, family, room, 1)
                size = _room_size(seed, room)
                for _ in range(views):
                    eye = np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6),
                                    rng.uniform(1.2, min(1.7, size[2] - 0.6))])
                    yaw, pitch = rng.uniform(0, 2 * np.pi), np.deg2rad(rng.uniform(-10, 10))
                    look = np.array([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)])
                    src = camera.look_at(eye, eye + look)
                    # SynSin's Habitat protocol: up to ±20° per axis and ±0.32 m
                    tgt = camera.perturb_pose(src, rng=rng, max_angle_deg=20.0, max_translation=0.32)
                    n = len(frames[split])
                    frames[split] += [FrameSpec(split, n, room, src), FrameSpec(split, n + 1, room, tgt)]
                    pairs[split].append([n, n + 1])
    elif family == "category":
        n_test = max(1, scenes // 10)
        ids = {"train": range(scenes - n_test), "test": range(scenes - n_test, scenes)}
        for split, inst in ids.items():
            frames[split] = []
            for i, k in enumerate(inst):
                poses, angles = camera.sample_azimuth_circle(1, radius=radius, rng=_rng(seed, family, k, 1),
                                                             max_elevation_deg=17.5)
                frames[split].append(FrameSpec(split, i, k, poses[0],
                                               (("azimuth", float(angles[0, 0])), ("elevation", float(angles[0, 1])))))
    else:
        raise ValueError(f"unknown family {family!r}; choose from {sorted(_FAMILY_ID)}")
    return {"frames": frames, "pairs": pairs}


def _room_size(seed: int, room: int) -> np.ndarray:
    from nvs_jax.data.scenes import room_bounds

    return room_bounds(_rng(seed, "room", room, 0))


def _scene(family: str, seed: int, scene: int, object_name: str):
    from nvs_jax.data import scenes

    rng = _rng(seed, family, scene, 0)
    if family == "object":
        return scenes.object_scene(object_name, rng)
    if family == "room":
        return scenes.room_scene(rng)[0]
    return scenes.car_scene(rng)


def _png_bytes(rgb_u8: np.ndarray) -> bytes:
    import imageio.v3 as iio

    return iio.imwrite("<bytes>", rgb_u8, extension=".png")


def _npy_bytes(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=False)
    return buf.getvalue()


def _frame_done(split_dir: Path, name: str) -> bool:
    return (split_dir / "images" / f"{name}.png").is_file() and (split_dir / "depth" / f"{name}.npy").is_file()


def generate(family: str, out, *, size: int = 64, seed: int = 0, scenes: int | None = None,
             views: int | None = None, object_name: str | None = None, progress: bool = True,
             _on_frame=None) -> Path:
    """Render ``family`` into directory ``out`` and return its path.

    Args:
      family: "object", "room" or "category".
      size: image side in pixels (square images).
      seed: the only source of randomness; the same arguments give identical files.
      scenes: rooms (room) or car instances (category); object always has one scene.
      views: object: training views (plus max(4, views // 4) held-out views and a spiral path);
        room: image pairs per room; category: ignored (one image per instance).
      object_name: the object of the ``object`` family (see `nvs_jax.data.scenes.OBJECTS`).
      progress: show a progress bar.

    Re-running an interrupted command resumes it; re-running a finished one does nothing. A directory
    that holds anything else is refused.
    """
    if family not in DEFAULTS:
        raise ValueError(f"unknown family {family!r}; choose from {sorted(DEFAULTS)}")
    if int(size) < 8:
        raise ValueError(f"size must be at least 8 pixels, got {size}")
    cfg = dict(DEFAULTS[family])
    if scenes is not None:
        cfg["scenes"] = int(scenes)
    if views is not None:
        cfg["views"] = int(views)
    if family == "object":
        cfg["scenes"] = 1
        if object_name is not None:
            cfg["object_name"] = object_name
        from nvs_jax.data.scenes import OBJECTS

        if cfg["object_name"] not in OBJECTS:
            raise ValueError(f"unknown object {cfg['object_name']!r}; choose from {sorted(OBJECTS)}")
    elif object_name is not None:
        raise ValueError("object_name only applies to the object family")
    if family == "category":
        cfg["views"] = 1
    if cfg["scenes"] < 1 or cfg["views"] < 1:
        raise ValueError(f"scenes and views must be positive, got scenes={cfg['scenes']} views={cfg['views']}")

    out = Path(out)
    request = {"family": family, "size": int(size), "seed": int(seed), **cfg, "generator_version": __version__}
    meta_path, job_path = out / "meta.json", out / ".generate.json"
    if meta_path.exists():
        meta = read_json(meta_path)
        if meta.get("complete") and meta.get("request") == request:
            return out
        raise DatasetError(f"{meta_path}: {out} already holds a different dataset "
                           f"({meta.get('request')}); choose another directory")
    if job_path.exists():
        if read_json(job_path) != request:
            raise DatasetError(f"{job_path}: {out} holds an interrupted generation with other arguments "
                               f"({read_json(job_path)}); resume it with those or choose another directory")
    elif out.exists() and any(out.iterdir()):
        raise DatasetError(f"{out}: directory is not empty and holds no nvs_jax dataset; choose another")
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(job_path, json.dumps(request, indent=1).encode())

    p = plan(family, seed=seed, **cfg)
    k = camera.intrinsics_from_fov(cfg["fov"], (size, size))
    todo = [f for split in p["frames"].values() for f in split
            if not _frame_done(out / f.split, f"{f.index:05d}")]
    total = sum(len(v) for v in p["frames"].values())

    from nvs_jax.data.render import Renderer

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, initial=total - len(todo), desc=f"render {family}", unit="view")
    t0 = time.perf_counter()
    if todo:
        todo.sort(key=lambda f: (f.scene, f.split, f.index))  # build each scene once
        scene_cache = (None, None)
        with Renderer((size, size)) as renderer:
            for f in todo:
                if scene_cache[0] != f.scene:
                    scene_cache = (f.scene, _scene(family, seed, f.scene, cfg.get("object_name")))
                rgb, depth = renderer.render(scene_cache[1], f.c2w, k, znear=0.05, zfar=100.0)
                split_dir = out / f.split
                (split_dir / "images").mkdir(parents=True, exist_ok=True)
                (split_dir / "depth").mkdir(parents=True, exist_ok=True)
                name = f"{f.index:05d}"
                atomic_write_bytes(split_dir / "depth" / f"{name}.npy", _npy_bytes(depth))
                rgb_u8 = np.round(rgb * 255.0).astype(np.uint8)
                atomic_write_bytes(split_dir / "images" / f"{name}.png", _png_bytes(rgb_u8))
                if bar is not None:
                    bar.update(1)
                if _on_frame is not None:
                    _on_frame(f)
    elapsed = time.perf_counter() - t0
    if bar is not None:
        bar.close()

    file_k = camera.intrinsics_to_file(k)
    for split, frames in p["frames"].items():
        spec = {**file_k, "w": int(size), "h": int(size), "camera_model": "OPENCV",
                "depth_unit": "z-depth in scene units, 0 = no surface", "frames": []}
        for f in frames:
            fr = {"file_path": f"images/{f.index:05d}.png", "depth_file_path": f"depth/{f.index:05d}.npy",
                  "transform_matrix": np.round(camera.opencv_to_opengl(f.c2w), 12).tolist(), "scene": f.scene}
            fr.update(dict(f.extra))
            spec["frames"].append(fr)
        atomic_write_bytes(out / split / "transforms.json", json.dumps(spec, indent=1).encode())
        if split in p["pairs"]:
            atomic_write_bytes(out / split / "pairs.json", json.dumps({"pairs": p["pairs"][split]}).encode())
    meta = {"generator": "nvs_jax.data.generate", "generator_version": __version__, "format_version": FORMAT_VERSION,
            "family": family, "seed": int(seed), "image_size": [int(size), int(size)], "near": cfg["near"],
            "far": cfg["far"], "units": "metres" if family == "room" else "scene units", "world_up": "+z",
            "splits": list(p["frames"]), "frames": {s: len(v) for s, v in p["frames"].items()},
            "request": request, "complete": True}
    if family == "object":
        meta["object"] = cfg["object_name"]
        meta["object_radius"] = 1.0
    if family == "category":
        meta["category"] = "car"
        meta["camera_distance"] = cfg["radius"]
    atomic_write_bytes(meta_path, json.dumps(meta, indent=1).encode())
    job_path.unlink(missing_ok=True)
    if progress and todo:
        print(f"rendered {len(todo)} views in {elapsed:.1f} s ({len(todo) / max(elapsed, 1e-9):.0f} views/s) -> {out}")
    return out
