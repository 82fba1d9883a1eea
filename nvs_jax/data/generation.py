"""Render a dataset of one scene family to disk: resumable, atomic and reproducible from a seed.

Layout (nerfstudio / NeRF ``transforms.json`` convention, see docs/architecture.md)::

    OUT/meta.json                     family, seed, image size, near/far, units, version, splits, complete
    OUT/<split>/transforms.json       fl_x fl_y cx cy w h + frames (file_path, depth_file_path,
                                      transform_matrix = OpenGL camera-to-world, scene)
    OUT/<split>/images/00000.png      RGB, 8 bit
    OUT/<split>/depth/00000.npy       float32 z-depth in scene units, 0 = background
    OUT/<split>/pairs.json            room, and category with views > 1: {"pairs": [[src, tgt], ...]},
                                      frame indices within the split

Splits: ``object`` has train / val / test / spiral, ``room`` train / val / test (split by room),
``category`` train / val / test (split by instance) and, when asked for (``orbit``), the held-out
multi-view split ``orbit``.

``category`` with ``views`` K > 1 renders K views of every train, val and test instance. The frames of
a split are ordered view-major, frame ``v * N + i`` being view v of the split's i-th instance (N
instances), and view 0 of every instance is the camera it has with K = 1: the split's first N files
are byte for byte those of the single-view dataset. Views 1 .. K-1 lie within ``pair_azimuth`` degrees
of view 0 in azimuth (elevation from the training prior), and ``pairs.json`` lists every ordered pair
of two views of one instance whose relative azimuth is within that range, so SynSin can train on pairs
of the same car. ``orbit`` holds further instances, numbered from `ORBIT_FIRST_INSTANCE` so that they
are never a train, val or test car and are the same cars whatever ``scenes`` is; each has
``orbit_azimuths`` equally spaced azimuths (from a random phase per instance) at each of
``orbit_elevations`` elevations inside the training prior's range, the camera at the category's
distance looking at the origin. Its frames are ordered (instance, elevation, azimuth) and each records
its instance (``scene``), ``azimuth``, ``elevation`` (radians) and ``view`` (elevation index x
azimuths + azimuth index).

Every camera and every scene is drawn up front from generators seeded by (seed, family, scene), so
the plan — and with it every file — depends only on the command's arguments. Arguments are checked
before anything is written. Each file is written to a temporary name and renamed; the resume record
``.generate.json`` appears once the first view has rendered, and ``meta.json`` is written last with
``"complete": true``, so a dataset whose generation was interrupted is never taken for a complete one,
and running the same command again renders only the frames that are missing. A dataset written before
a split was added to its family (``val`` of ``object`` and ``category``) gains it the same way: the
same command renders the new split and leaves every existing file as it is.
"""

from __future__ import annotations

import dataclasses
import io
import json
import numbers
import time
from pathlib import Path

import numpy as np

from nvs_jax import __version__, camera
from nvs_jax.data.dataset import FORMAT_VERSION, DatasetError, read_json
from nvs_jax.io import atomic_write_bytes

__all__ = ["generate", "plan", "FrameSpec", "DEFAULTS", "ArgumentError", "MIN_SIZE", "MAX_SIZE",
           "CATEGORY_ELEVATION_DEG", "PAIR_AZIMUTH_DEG", "ORBIT_DEFAULTS", "ORBIT_FIRST_INSTANCE",
           "orbit_elevations_deg"]

_FAMILY_ID = {"object": 1, "room": 2, "category": 3}

# per family: default counts, field of view, near / far (scene units: metres for rooms). object's
# val_views None means "as many as the test split, at most 8" (see `_val_views`).
DEFAULTS = {
    "object": dict(scenes=1, views=48, fov=36.0, radius=3.2, near=1.4, far=5.0, object_name="pedestal",
                   val_views=None),
    "room": dict(scenes=10, views=6, fov=90.0, near=0.1, far=10.0),
    "category": dict(scenes=200, views=1, fov=40.0, radius=1.0, near=0.5, far=1.5),
}


# category: the training prior's elevation range (±, degrees; RGBD-GAN's ±17.5°), the default range of
# a pair's relative azimuth (degrees), the orbit split's default layout, and its first instance id
CATEGORY_ELEVATION_DEG = 17.5
PAIR_AZIMUTH_DEG = 45.0
ORBIT_DEFAULTS = dict(orbit_azimuths=12, orbit_elevations=2)
ORBIT_FIRST_INSTANCE = 1_000_000

MIN_SIZE = 8
# The renderer draws every view 3x3 supersampled, so a 4096-pixel image needs 12288-pixel GL buffers:
# within the 16384 of Mesa's llvmpipe (GPU drivers allow as much or more; the driver's own limit is
# checked too, when the renderer starts), and a few GB of host memory while a view is read back.
MAX_SIZE = 4096

# request keys that an older nvs_jax did not record, or that add a split to a finished dataset (orbit): a
# dataset written without them matches a request with them, and gains what they ask for
_ADDED_KEYS = ("val_views", "orbit", "orbit_azimuths", "orbit_elevations")


class ArgumentError(ValueError):
    """A bad argument to `generate`, raised before anything is written.

    ``argument`` is the parameter's name and ``reason`` the rest of the message, so that the command
    line can name its own flag instead (``argument --size: must be ...``).
    """

    def __init__(self, argument: str, reason: str):
        super().__init__(f"{argument} {reason}")
        self.argument = argument
        self.reason = reason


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


def _val_views(views: int, val_views: int | None) -> int:
    """object's val views: as many as test (max(4, views // 4)) but at most 8, since a trainer renders
    them at every validation; ``val_views`` overrides."""
    return min(8, max(4, views // 4)) if val_views is None else int(val_views)


def _wrap(angle: float) -> float:
    """``angle`` (radians) wrapped into [-pi, pi)."""
    return float((angle + np.pi) % (2 * np.pi) - np.pi)


def orbit_elevations_deg(n: int) -> list[float]:
    """The orbit's ``n`` elevations (degrees): the centres of ``n`` equal bins of the training prior's
    range ±`CATEGORY_ELEVATION_DEG` (2: ±8.75°)."""
    e = CATEGORY_ELEVATION_DEG
    return [-e + 2 * e * (j + 0.5) / n for j in range(n)]


def _category_views(seed: int, k: int, views: int, radius: float, pair_azimuth_deg: float | None):
    """The ``views`` cameras of instance ``k``: [(c2w, azimuth, elevation)], radians.

    View 0 comes from the instance's stream (seed, family, k, 1), as the single view did before there
    were more; views 1.. from a stream of their own (seed, family, k, 2), drawn one view at a time, so
    that the first views of K are those of any K' > K: azimuth uniform within ±pair_azimuth_deg of
    view 0, elevation uniform in the prior's ±`CATEGORY_ELEVATION_DEG`.
    """
    poses, angles = camera.sample_azimuth_circle(1, radius=radius, rng=_rng(seed, "category", k, 1),
                                                 max_elevation_deg=CATEGORY_ELEVATION_DEG)
    out = [(poses[0], float(angles[0, 0]), float(angles[0, 1]))]
    if views > 1:
        rng = _rng(seed, "category", k, 2)
        half, e = np.deg2rad(pair_azimuth_deg), np.deg2rad(CATEGORY_ELEVATION_DEG)
        for _ in range(views - 1):
            az = _wrap(out[0][1] + rng.uniform(-half, half))
            el = float(rng.uniform(-e, e))
            out.append((camera.spherical_pose(az, el, radius), az, el))
    return out


def _same_instance_pairs(frames: list[FrameSpec], pair_azimuth_deg: float) -> list[list[int]]:
    """Every ordered [src, tgt] of two frames of one instance whose relative azimuth (wrapped to
    [-180°, 180°)) is within ±pair_azimuth_deg, sorted."""
    limit = np.deg2rad(pair_azimuth_deg) + 1e-9  # a drawn offset of exactly ±limit stays in after wrapping
    by_scene: dict[int, list[tuple[int, float]]] = {}
    for f in frames:
        by_scene.setdefault(f.scene, []).append((f.index, dict(f.extra)["azimuth"]))
    return sorted([a, b] for views in by_scene.values() for a, az_a in views for b, az_b in views
                  if a != b and abs(_wrap(az_b - az_a)) <= limit)


def plan(family: str, *, seed: int, scenes: int, views: int, radius: float | None = None,
         val_views: int | None = None, pair_azimuth_deg: float | None = None, orbit: int = 0,
         orbit_azimuths: int | None = None, orbit_elevations: int | None = None, **_) -> dict:
    """Every frame of the dataset, as {split: [FrameSpec]}, plus pairs {split: [[src, tgt]]} (room;
    category with views > 1)."""
    frames: dict[str, list[FrameSpec]] = {}
    pairs: dict[str, list[list[int]]] = {}
    if family == "object":
        rng = _rng(seed, family, 0, 1)
        n_test = max(4, views // 4)
        hemisphere = dict(radius=radius, min_elevation_deg=5.0, max_elevation_deg=85.0)
        train = camera.sample_hemisphere(views, rng=rng, **hemisphere)
        test = camera.sample_hemisphere(n_test, rng=rng, **hemisphere)
        # val comes from a stream of its own, so that train and test are the cameras they were before the
        # split existed, and stay so whatever number of val views is asked for
        val = camera.sample_hemisphere(_val_views(views, val_views), rng=_rng(seed, family, 0, 2), **hemisphere)
        spiral = camera.spiral_path(max(24, n_test), radius=radius, min_elevation_deg=10.0, max_elevation_deg=60.0)
        for split, poses in (("train", train), ("val", val), ("test", test), ("spiral", spiral)):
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
        n_val = max(1, scenes // 10)
        # val instances are numbered after the `scenes` instances of train and test rather than taken from
        # train: every train and test instance stays what it was before the split existed
        ids = {"train": range(scenes - n_test), "val": range(scenes, scenes + n_val),
               "test": range(scenes - n_test, scenes)}
        for split, inst in ids.items():
            cams = [_category_views(seed, k, views, radius, pair_azimuth_deg) for k in inst]
            frames[split] = []
            for v in range(views):  # view-major: the first len(inst) frames are the single-view split
                for k, c in zip(inst, cams):
                    c2w, az, el = c[v]
                    extra = (("azimuth", az), ("elevation", el)) + ((("view", v),) if views > 1 else ())
                    frames[split].append(FrameSpec(split, len(frames[split]), k, c2w, extra))
            if views > 1:
                pairs[split] = _same_instance_pairs(frames[split], pair_azimuth_deg)
        if orbit:
            frames["orbit"] = []
            els = np.deg2rad(orbit_elevations_deg(orbit_elevations))
            for j in range(orbit):
                k = ORBIT_FIRST_INSTANCE + j
                phase = _rng(seed, family, k, 1).uniform(-np.pi, np.pi)
                for ei, el in enumerate(els):
                    for a in range(orbit_azimuths):
                        az = _wrap(phase + 2 * np.pi * a / orbit_azimuths)
                        frames["orbit"].append(FrameSpec(
                            "orbit", len(frames["orbit"]), k, camera.spherical_pose(az, float(el), radius),
                            (("azimuth", az), ("elevation", float(el)), ("view", ei * orbit_azimuths + a))))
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


def _integer(argument: str, value, low: int, high: int | None = None, unit: str = "") -> int:
    """``value`` as an int in [low, high]; `ArgumentError` naming ``argument`` otherwise."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ArgumentError(argument, f"must be an integer, got {value!r}")
    v = int(value)
    if high is not None and not low <= v <= high:
        raise ArgumentError(argument, f"must be between {low} and {high}{unit}, got {v}")
    if v < low:
        raise ArgumentError(argument, f"must be {'a non-negative integer' if low == 0 else f'at least {low}'}"
                                      f"{unit}, got {v}")
    return v


def _degrees(argument: str, value, low: float, high: float) -> float:
    """``value`` as a float in (low, high] degrees; `ArgumentError` naming ``argument`` otherwise."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ArgumentError(argument, f"must be a number of degrees, got {value!r}")
    v = float(value)
    if not (np.isfinite(v) and low < v <= high):
        raise ArgumentError(argument, f"must be more than {low:g} and at most {high:g} degrees, got {v:g}")
    return v


def _check_category(cfg: dict, *, views, pair_azimuth, orbit, orbit_azimuths, orbit_elevations) -> None:
    """category's views, pair range and orbit split, into ``cfg``. A key that keeps its default stays out
    of ``cfg`` (and so of the recorded request): a default dataset is written as it was before them."""
    if views is not None:
        cfg["views"] = _integer("views", views, 1)
    if pair_azimuth is not None and cfg["views"] < 2:
        raise ArgumentError("pair_azimuth", f"only applies with views of 2 or more (pairs of views of one "
                            f"instance), got views {cfg['views']}")
    if cfg["views"] > 1:
        cfg["pair_azimuth_deg"] = (PAIR_AZIMUTH_DEG if pair_azimuth is None
                                   else _degrees("pair_azimuth", pair_azimuth, 0.0, 180.0))
    n = 0 if orbit is None else _integer("orbit", orbit, 0)
    for name, value in (("orbit_azimuths", orbit_azimuths), ("orbit_elevations", orbit_elevations)):
        if value is not None and n == 0:
            raise ArgumentError(name, "only applies with an orbit split (orbit of 1 or more instances)")
    if n:
        cfg["orbit"] = n
        for name, value in (("orbit_azimuths", orbit_azimuths), ("orbit_elevations", orbit_elevations)):
            cfg[name] = ORBIT_DEFAULTS[name] if value is None else _integer(name, value, 1, 360)
        held = cfg["scenes"] + max(1, cfg["scenes"] // 10)
        if held > ORBIT_FIRST_INSTANCE:
            raise ArgumentError("scenes", f"must leave the orbit's instance ids (from {ORBIT_FIRST_INSTANCE}) "
                                f"free: train, test and val use {held}")


def _check_arguments(family: str, out: Path, *, size, seed, scenes, views, val_views, object_name,
                     pair_azimuth=None, orbit=None, orbit_azimuths=None, orbit_elevations=None) -> dict:
    """The resolved per-family config; every check that does not need the disk's state, done first."""
    if family not in DEFAULTS:
        raise ArgumentError("family", f"must be one of {sorted(DEFAULTS)}, got {family!r}")
    _integer("size", size, MIN_SIZE, MAX_SIZE, " pixels (views render 3x3 supersampled)")
    _integer("seed", seed, 0)
    cfg = dict(DEFAULTS[family])
    if scenes is not None:
        cfg["scenes"] = _integer("scenes", scenes, 1)
    if views is not None and family != "category":
        cfg["views"] = _integer("views", views, 1)
    if family != "category":
        for name, value in (("pair_azimuth", pair_azimuth), ("orbit", orbit), ("orbit_azimuths", orbit_azimuths),
                            ("orbit_elevations", orbit_elevations)):
            if value is not None:
                raise ArgumentError(name, f"only applies to the category family, not {family}")
    if family == "object":
        from nvs_jax.data.scenes import OBJECTS

        cfg["scenes"] = 1
        if object_name is not None:
            cfg["object_name"] = object_name
        if cfg["object_name"] not in OBJECTS:
            raise ArgumentError("object_name", f"names an unknown object {cfg['object_name']!r}; "
                                f"choose from {sorted(OBJECTS)}")
        cfg["val_views"] = _val_views(cfg["views"], None if val_views is None else _integer("val_views", val_views, 1))
    else:
        if object_name is not None:
            raise ArgumentError("object_name", "only applies to the object family")
        if val_views is not None:
            raise ArgumentError("val_views", f"only applies to the object family ({family} holds out whole "
                                f"{'rooms' if family == 'room' else 'instances'} for val)")
    if family == "room" and cfg["scenes"] < 3:
        raise ArgumentError("scenes", f"must be at least 3 for room (train, val and test are split by room), "
                            f"got {cfg['scenes']}")
    if family == "category":
        if cfg["scenes"] < 2:
            raise ArgumentError("scenes", f"must be at least 2 for category (train and test instances), "
                                f"got {cfg['scenes']}")
        _check_category(cfg, views=views, pair_azimuth=pair_azimuth, orbit=orbit, orbit_azimuths=orbit_azimuths,
                        orbit_elevations=orbit_elevations)
    if out.exists() and not out.is_dir():
        raise ArgumentError("out", f"is an existing file, not a directory: {out}")
    for parent in out.parents:
        if parent.exists():
            if not parent.is_dir():
                raise ArgumentError("out", f"lies inside {parent}, which is a file, not a directory")
            break
    return cfg


def _same_request(stored, request: dict) -> bool:
    """Whether ``stored`` (a resume record or a finished dataset's request) asks for ``request``'s data.

    Keys of `_ADDED_KEYS` that ``stored`` lacks were written by an nvs_jax that did not have them yet;
    their data (a new split) is what the rerun adds.
    """
    if not isinstance(stored, dict):
        return False
    return {k: v for k, v in request.items() if k in stored or k not in _ADDED_KEYS} == stored


def _grows_orbit(stored, request: dict) -> bool:
    """Whether ``request`` asks for ``stored``'s dataset with more orbit instances and nothing else
    changed: the orbit's instance ids and cameras are per instance (`plan`), so its first instances'
    frames are the same and the rerun renders the new ones only."""
    if not isinstance(stored, dict) or not isinstance(stored.get("orbit"), int):
        return False
    return (isinstance(request.get("orbit"), int) and request["orbit"] > stored["orbit"]
            and _same_request(stored, {**request, "orbit": stored["orbit"]}))


def _write_if_changed(path: Path, data: bytes) -> None:
    """Atomically write ``data`` unless ``path`` holds it already (a rerun leaves finished files alone)."""
    if path.is_file() and path.read_bytes() == data:
        return
    atomic_write_bytes(path, data)


def generate(family: str, out, *, size: int = 64, seed: int = 0, scenes: int | None = None,
             views: int | None = None, object_name: str | None = None, val_views: int | None = None,
             pair_azimuth: float | None = None, orbit: int | None = None, orbit_azimuths: int | None = None,
             orbit_elevations: int | None = None, progress: bool = True, _on_frame=None) -> Path:
    """Render ``family`` into directory ``out`` and return its path.

    Args:
      family: "object", "room" or "category".
      size: image side in pixels (square images), `MIN_SIZE` to `MAX_SIZE`.
      seed: a non-negative integer, the only source of randomness; the same arguments give identical files.
      scenes: rooms (room; at least 3, split 80 / 10 / 10 into train / val / test) or car instances of
        train and test (category; at least 2, the last max(1, scenes // 10) are test). category's val
        split holds max(1, scenes // 10) further instances. object always has one scene.
      views: object: training views (plus max(4, views // 4) held-out test views and a spiral path);
        room: image pairs per room; category: views of every train, val and test instance (default 1,
        the dataset of one image per instance that RGBD-GAN trains on; more add ``pairs.json``).
      object_name: the object of the ``object`` family (see `nvs_jax.data.scenes.OBJECTS`).
      val_views: object only: held-out views of the val split, on the training hemisphere (default:
        as many as test, at most 8). They are drawn from a random stream of their own, so train, test
        and spiral are the same with any number of them.
      pair_azimuth: category with views > 1: the largest relative azimuth (degrees, in (0, 180]) of a
        pair, and the range around view 0 the other views are drawn in (default `PAIR_AZIMUTH_DEG`).
      orbit: category: instances of the held-out multi-view split ``orbit`` (default 0: none). A
        finished dataset without one gains it when the command is run again with ``orbit``, and one
        with fewer orbit instances (all else the same) gains the new instances.
      orbit_azimuths, orbit_elevations: the orbit of each of those instances (default 12 x 2).
      progress: show a progress bar.

    Bad arguments raise `ArgumentError` (a ``ValueError``) before anything is written. Re-running an
    interrupted command resumes it; re-running a finished one does nothing, except that a dataset
    written before its family had a ``val`` split gains one. A directory that holds anything else is
    refused with a `DatasetError`.
    """
    out = Path(out)
    cfg = _check_arguments(family, out, size=size, seed=seed, scenes=scenes, views=views, val_views=val_views,
                           object_name=object_name, pair_azimuth=pair_azimuth, orbit=orbit,
                           orbit_azimuths=orbit_azimuths, orbit_elevations=orbit_elevations)
    size, seed = int(size), int(seed)
    request = {"family": family, "size": size, "seed": seed, **cfg, "generator_version": __version__}
    p = plan(family, seed=seed, **cfg)
    meta_path, job_path = out / "meta.json", out / ".generate.json"
    adding = []  # splits a finished dataset lacks: an older nvs_jax wrote it, or it had no orbit
    if meta_path.exists():
        meta = read_json(meta_path)
        grows = bool(meta.get("complete")) and _grows_orbit(meta.get("request"), request)
        if not (meta.get("complete") and (grows or _same_request(meta.get("request"), request))):
            raise DatasetError(f"{meta_path}: {out} already holds a different dataset "
                               f"({meta.get('request')}); choose another directory")
        adding = [s for s in p["frames"] if s not in meta.get("splits", []) or (grows and s == "orbit")]
        if not adding:
            return out
    elif job_path.exists() and not any(x != job_path for x in out.iterdir()):
        # a record and not one frame: an attempt that failed before its first view (older versions wrote
        # the record first), which claims nothing; these arguments replace it
        job_path.unlink()
    elif job_path.exists():
        if not _same_request(read_json(job_path), request):
            raise DatasetError(f"{job_path}: {out} holds an interrupted generation with other arguments "
                               f"({read_json(job_path)}); resume it with those or choose another directory")
    elif out.exists() and any(out.iterdir()):
        raise DatasetError(f"{out}: directory is not empty and holds no nvs_jax dataset; choose another")
    created = not out.exists()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ArgumentError("out", f"cannot be created: {out} ({e.strerror or e})") from None
    # the resume record claims the directory for these arguments; it is written only once a view has
    # rendered, so arguments the renderer rejects leave nothing behind that refuses the corrected command
    record = not meta_path.exists() and not job_path.exists()

    k = camera.intrinsics_from_fov(cfg["fov"], (size, size))
    todo = [f for split in p["frames"].values() for f in split
            if not _frame_done(out / f.split, f"{f.index:05d}")]
    total = sum(len(v) for v in p["frames"].values())
    if adding and progress:
        print(f"{out}: rendering the views it lacks of {', '.join(adding)}")

    from nvs_jax.data.render import ImageTooLarge, Renderer

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, initial=total - len(todo), desc=f"render {family}", unit="view")
    t0 = time.perf_counter()
    try:
        if todo:
            todo.sort(key=lambda f: (f.scene, f.split, f.index))  # build each scene once
            scene_cache = (None, None)
            try:
                renderer = Renderer((size, size))
            except ImageTooLarge as e:
                raise ArgumentError("size", f"is too large for this GL driver: {e}") from None
            with renderer:
                for f in todo:
                    if scene_cache[0] != f.scene:
                        scene_cache = (f.scene, _scene(family, seed, f.scene, cfg.get("object_name")))
                    rgb, depth = renderer.render(scene_cache[1], f.c2w, k, znear=0.05, zfar=100.0)
                    if record:
                        atomic_write_bytes(job_path, json.dumps(request, indent=1).encode())
                        record = False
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
    except BaseException:
        if created and out.is_dir() and not any(out.iterdir()):
            out.rmdir()  # nothing rendered: leave no trace of this attempt
        raise
    finally:
        if bar is not None:
            bar.close()
    elapsed = time.perf_counter() - t0

    file_k = camera.intrinsics_to_file(k)
    for split, frames in p["frames"].items():
        spec = {**file_k, "w": size, "h": size, "camera_model": "OPENCV",
                "depth_unit": "z-depth in scene units, 0 = no surface", "frames": []}
        for f in frames:
            fr = {"file_path": f"images/{f.index:05d}.png", "depth_file_path": f"depth/{f.index:05d}.npy",
                  "transform_matrix": np.round(camera.opencv_to_opengl(f.c2w), 12).tolist(), "scene": f.scene}
            fr.update(dict(f.extra))
            spec["frames"].append(fr)
        _write_if_changed(out / split / "transforms.json", json.dumps(spec, indent=1).encode())
        if split in p["pairs"]:
            _write_if_changed(out / split / "pairs.json", json.dumps({"pairs": p["pairs"][split]}).encode())
    meta = {"generator": "nvs_jax.data.generate", "generator_version": __version__, "format_version": FORMAT_VERSION,
            "family": family, "seed": seed, "image_size": [size, size], "near": cfg["near"],
            "far": cfg["far"], "units": "metres" if family == "room" else "scene units", "world_up": "+z",
            "splits": list(p["frames"]), "frames": {s: len(v) for s, v in p["frames"].items()},
            "request": request, "complete": True}
    if family == "object":
        meta["object"] = cfg["object_name"]
        meta["object_radius"] = 1.0
    if family == "category":
        meta["category"] = "car"
        meta["camera_distance"] = cfg["radius"]
        if cfg["views"] > 1:
            meta["views_per_instance"] = cfg["views"]
            meta["pair_azimuth_deg"] = cfg["pair_azimuth_deg"]
        if cfg.get("orbit"):
            meta["orbit"] = {"instances": cfg["orbit"], "first_instance": ORBIT_FIRST_INSTANCE,
                             "azimuths": cfg["orbit_azimuths"],
                             "elevations_deg": orbit_elevations_deg(cfg["orbit_elevations"]),
                             "frame_order": "instance, elevation, azimuth"}
    atomic_write_bytes(meta_path, json.dumps(meta, indent=1).encode())
    job_path.unlink(missing_ok=True)
    if progress and todo:
        print(f"rendered {len(todo)} views in {elapsed:.1f} s ({len(todo) / max(elapsed, 1e-9):.0f} views/s) -> {out}")
    return out
