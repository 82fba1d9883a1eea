"""``nvs-jax train / evaluate / render / report``: the shared trainer and scoring from the command line.

    nvs-jax train MODEL --data DIR --workdir W [--preset P] [key=value ...]
    nvs-jax evaluate [MODEL] --workdir W --data DIR [--split test] [--checkpoint best|latest|STEP]
    nvs-jax render [MODEL] --workdir W [--input IMAGE_OR_VIEW] --path spiral|orbit|FILE --out OUT.gif
    nvs-jax report RESULTS... --out report.md

MODEL is optional for evaluate and render: the work dir names the model it holds.

Errors a user can act on (unknown model, preset or config key; data of the wrong family; a work dir
holding another model or config) print one line and return 2. A non-finite loss returns 1 after the
trainer saved what is needed to debug it.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

import numpy as np

from nvs_jax.records_io import DISK_FULL_ERRNOS, write_bytes_atomically
from nvs_jax.visual import image_grid, to_uint8

__all__ = ["register", "train_command", "evaluate_command", "render_command", "report_command",
           "trajectory", "UsageError"]


class UsageError(ValueError):
    """A command-line argument that cannot work (message says which and why)."""


def _user_errors():
    from nvs_jax import models, train
    from nvs_jax.data.dataset import DatasetError

    return (UsageError, DatasetError, models.UnknownModelError, train.ConfigError, train.WorkdirError,
            train.DataFamilyError)


def _guarded(fn):
    """Run a command; a user error prints ``nvs-jax CMD: error: ...`` and returns 2 (no traceback)."""

    def run(args) -> int:
        from nvs_jax import train

        try:
            return int(fn(args) or 0)
        except _user_errors() as e:
            print(f"nvs-jax {args.command}: error: {e}", file=sys.stderr)
            return 2
        except train.NonFiniteError as e:
            print(f"nvs-jax {args.command}: {e}", file=sys.stderr)
            return 1
        except OSError as e:
            if e.errno not in DISK_FULL_ERRNOS:
                raise
            where = f" writing {e.filename}" if e.filename else ""
            print(f"nvs-jax {args.command}: error: {os.strerror(e.errno).lower()}{where}; what was written before "
                  "is kept: free space and run the same command again", file=sys.stderr)
            return 2

    run.__name__ = fn.__name__
    return run


def _splits(data: Path) -> list[str]:
    """The splits of the dataset in ``data`` (any layout `nvs_jax.data.load_dataset` reads)."""
    from nvs_jax.data.dataset import list_splits

    return list_splits(data)


# --------------------------------------------------------------------------------------------------
# train


def _resolve_train_config(spec, args, workdir: Path):
    """(preset, train_cfg, model_cfg) of a ``train`` command: the stored config when resuming (so earlier
    overrides need not be repeated), else the preset's; every value validated."""
    from nvs_jax import train

    overrides = train.parse_overrides(args.overrides)
    stored = train.read_workdir_config(workdir)
    if stored is not None and stored.get("model") != spec.name:
        raise train.WorkdirError(f"{workdir} holds a run of model {stored.get('model')!r}, not {spec.name!r}; "
                                 "use another --workdir")
    if stored is not None and args.preset in (None, stored.get("preset")):
        preset = stored.get("preset")
        train_cfg, model_cfg = train.config_from_dict(spec, stored, str(workdir / train.CONFIG_FILE))
        train_cfg, model_cfg = train.apply_overrides(spec, train_cfg, model_cfg, overrides)
    else:
        preset = args.preset or "cpu"
        train_cfg, model_cfg = train.resolve_config(spec, preset, overrides)
    train.check_finite_config(train_cfg, model_cfg)
    return preset, train_cfg, model_cfg


def train_command(args) -> int:
    from nvs_jax import models, train
    from nvs_jax.data import load_dataset

    train.maybe_initialize_distributed()
    spec = models.get(args.model)
    if args.show_config:
        preset = args.preset or "cpu"
        train_cfg, model_cfg = train.resolve_config(spec, preset, train.parse_overrides(args.overrides))
        print(json.dumps(train.config_to_dict(spec, preset, train_cfg, model_cfg), indent=1))
        return 0
    if args.data is None or args.workdir is None:
        raise UsageError("train needs --data DIR and --workdir W (or --show-config)")
    workdir = Path(args.workdir)
    preset, train_cfg, model_cfg = _resolve_train_config(spec, args, workdir)
    train.check_unlocked(workdir)  # another training in this work dir: refused before any work
    size = train_cfg.image_size or None
    data = Path(args.data)
    if args.resume_from is not None and args.resume_from < 0:
        raise UsageError(f"--resume-from must be a step >= 0, got {args.resume_from}")
    splits = _splits(data)
    if args.val_split is not None and args.val_split not in splits:
        raise UsageError(f"--val-split {args.val_split!r}: {data} has no such split; it has {splits}")
    train_ds = load_dataset(data, "train", image_size=size)
    # fit checks this too; checked here so that a refusal comes before the banner, as one line
    train.check_data(spec, train_ds, f"training data {data}", batch_size=train_cfg.batch_size)
    val_split = args.val_split or "val"
    val_ds = load_dataset(data, val_split, image_size=size) if val_split in splits else None
    if jax_process_index() == 0:
        print(f"training {spec.name} ({preset}) on {data} ({len(train_ds)} items"
              f"{', validation on ' + val_split if val_ds is not None else ', no validation split'}) "
              f"into {workdir}", file=sys.stderr)
    result = train.fit(spec, train_ds, workdir, train_cfg, model_cfg, val_ds=val_ds, preset=preset, data_path=data,
                       resume_from=args.resume_from)
    step = int(result.state.step)
    if result.start_step >= train_cfg.steps:
        if jax_process_index() == 0:
            print(f"nothing to do: {workdir} is at step {step} and steps={train_cfg.steps}; the run and its "
                  f"{train.CONFIG_FILE} are left as they were (give steps > {step} to train on)", file=sys.stderr)
        return 0
    if jax_process_index() == 0:
        verb = "resumed at step %d, " % result.start_step if result.start_step else ""
        print(f"{verb}finished at step {step} ({result.steps_per_second:.2f} steps/s); checkpoints in "
              f"{workdir / 'checkpoints'}", file=sys.stderr)
    return 0


def jax_process_index() -> int:
    import jax

    return jax.process_index()


# --------------------------------------------------------------------------------------------------
# evaluate

def evaluate_command(args) -> int:
    from nvs_jax import train

    if args.limit is not None and args.limit < 1:
        raise UsageError(f"--limit must be >= 1, got {args.limit}")
    which = args.checkpoint if args.checkpoint in ("best", "latest") else _int_arg(args.checkpoint, "--checkpoint")
    out = Path(args.out) if args.out else Path(args.workdir) / f"eval_{args.split}"
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} is a file, not a directory")
    scored = train.score_run(args.workdir, args.data, args.split, model=args.model, checkpoint=which,
                             limit=args.limit, keep_predictions=8, progress=True)
    ev, spec, ds, stored = scored.evaluation, scored.spec, scored.dataset, scored.stored
    from nvs_jax import results

    import imageio.v3 as iio

    per = ev.per_example
    summary_only = {k: v for k, v in ev.summary.items() if k not in per}
    samples = iio.imwrite("<bytes>", to_uint8(image_grid(train.visual_rows(ev.batch, ev.predictions))), extension=".png")
    # metrics.json, per_example.csv and samples.png replace the old record together (a kill or a full
    # disk leaves the old one whole)
    summary = results.write_record(
        out, model=spec.name, per_example=per, directions=ev.directions, summary=summary_only, pairs=ds.pairs,
        preset=stored.get("preset"), step=scored.step, checkpoint=str(which), split=args.split,
        data=str(Path(args.data).absolute()), family=ds.family, workdir=str(Path(args.workdir).absolute()),
        samples="samples.png", model_config=stored.get("model_config"), train=stored.get("train"),
        files={"samples.png": samples})
    order = list(summary["metrics"])
    means = ", ".join(f"{k} {summary['metrics'][k]['mean']:.4g}" for k in order[:6]
                      if summary["metrics"][k]["mean"] is not None)
    print(f"{spec.name} step {summary['step']} on {args.split} ({summary['num_examples']} examples): {means}")
    print(f"wrote {out / 'metrics.json'} and {out / 'per_example.csv'}")
    return 0


def _int_arg(text: str, name: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise UsageError(f"{name} must be best, latest or a step number, got {text!r}") from None


# --------------------------------------------------------------------------------------------------
# render


def trajectory(kind: str, frames: int, *, radius: float, focus: float, max_angle_deg: float) -> np.ndarray:
    """``[frames, 4, 4]`` target-from-source transforms of a camera path around the input view (OpenCV).

    ``spiral``: the camera sways left-right by ±``radius`` and up-down by ±``radius / 2`` (a figure of
    eight) while moving forward by up to ``radius``, always looking at the point ``focus`` ahead of the
    input camera (the swaying trajectories of SynSin's "animating still images"). ``orbit``: the camera
    swings left and right by up to ``max_angle_deg`` on a circle around that point (a turntable-like
    novel-view sequence). Both start at the input view (identity) and loop back to it.
    """
    from nvs_jax import camera

    if frames < 1:
        raise UsageError(f"--frames must be >= 1, got {frames}")
    if focus <= 0:
        raise UsageError(f"--focus must be positive, got {focus}")
    t = np.arange(frames) / frames
    target = np.array([0.0, 0.0, focus])
    up = np.array([0.0, -1.0, 0.0])  # OpenCV: image up is -y
    poses = []
    for ti in t:
        if kind == "spiral":
            w = 2 * np.pi * ti
            eye = radius * np.array([np.sin(w), 0.5 * np.sin(2 * w), 0.5 * (1 - np.cos(w))])
        elif kind == "orbit":
            a = np.deg2rad(max_angle_deg) * np.sin(2 * np.pi * ti)
            eye = target + focus * np.array([-np.sin(a), 0.0, -np.cos(a)])
        else:
            raise UsageError(f"--path must be spiral, orbit or a file, got {kind!r}")
        c2w = camera.look_at(eye, target, up)  # this camera in the input camera's frame
        poses.append(camera.invert_pose(c2w))
    return np.stack(poses).astype(np.float32)


def _read_path_file(path: Path, key: str = "tgt_from_src") -> np.ndarray:
    """``--path FILE``: ``[N, 4, 4]`` rigid transforms, ``key`` naming what they are (``tgt_from_src`` for
    view-conditioned models, ``c2w`` for models that render a camera alone; also the .json key read)."""
    from nvs_jax import camera

    what = {"tgt_from_src": "tgt_from_src transforms", "c2w": "camera-to-world poses (OpenCV, world frame)"}[key]
    try:
        if path.suffix == ".npy":
            arr = np.load(path, allow_pickle=False)
        else:
            raw = json.loads(path.read_text())
            arr = np.asarray(raw[key] if isinstance(raw, dict) else raw, dtype=np.float64)
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise UsageError(f"--path {path}: expected [N, 4, 4] {what} (.npy, or .json with a list or "
                         f"a {key!r} key): {type(e).__name__}: {e}") from None
    if arr.ndim != 3 or arr.shape[1:] != (4, 4) or arr.shape[0] < 1 or not np.issubdtype(arr.dtype, np.number):
        raise UsageError(f"--path {path}: expected [N, 4, 4] {what}, got shape {arr.shape}")
    for i, m in enumerate(arr):
        try:
            camera.check_pose(m, f"--path {path}: matrix {i}")
        except ValueError as e:  # the rigid-pose check the data loader applies
            raise UsageError(f"{e} (expected rigid {what})") from None
    return arr.astype(np.float32)


def _read_input_image(path: Path, image_size) -> np.ndarray:
    """``--input`` image file -> [H, W, 3] float in [0, 1] at the run's size; an image of another aspect
    ratio is centre-cropped to the run's aspect first (and the crop is reported), never squashed."""
    import imageio.v3 as iio
    from PIL import Image

    try:
        img = np.asarray(iio.imread(path))
    except Exception as e:  # imageio raises many types for a file that is not an image
        raise UsageError(f"--input {path}: not a readable image ({type(e).__name__})") from None
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, -1)
    if img.ndim != 3 or img.shape[-1] < 3 or min(img.shape[:2]) < 1:
        raise UsageError(f"--input {path}: expected an RGB(A) or grey image, got an array of shape {img.shape}")
    img = img[..., :3]
    if img.dtype != np.uint8:
        img = np.clip(img.astype(np.float64) / max(float(img.max()), 1.0) * 255.0, 0, 255).astype(np.uint8)
    h, w = image_size
    ih, iw = img.shape[:2]
    if ih * w != iw * h:  # centre crop to the run's aspect ratio
        ch, cw = (ih, max(1, round(ih * w / h))) if iw * h > ih * w else (max(1, round(iw * h / w)), iw)
        y0, x0 = (ih - ch) // 2, (iw - cw) // 2
        img = img[y0:y0 + ch, x0:x0 + cw]
        print(f"render: --input is {iw}x{ih}, the model's views are {w}x{h}: centre-cropped to {cw}x{ch}",
              file=sys.stderr)
    img = np.asarray(Image.fromarray(img).resize((w, h), Image.BICUBIC), np.float32) / 255.0
    return np.clip(img, 0, 1)


def _input_view(args, stored_data: dict, image_size):
    """(image [H, W, 3], intrinsics [3, 3], c2w [4, 4], median depth or None) of ``--input``."""
    from nvs_jax.data import load_dataset

    src = args.input
    if Path(src).is_file():
        img = _read_input_image(Path(src), image_size)
        k = np.asarray(stored_data["intrinsics"], np.float32)
        return img, k, np.eye(4, dtype=np.float32), stored_data.get("median_depth")
    split, _, idx = src.rpartition(":")
    split = split or "test"
    try:
        frame = int(idx)
    except ValueError:
        raise UsageError(f"--input {src!r} is neither an image file nor a view SPLIT:INDEX") from None
    if args.data is None:
        raise UsageError("--input SPLIT:INDEX needs --data DIR")
    ds = load_dataset(args.data, split, image_size=image_size)
    if not 0 <= frame < ds.images.shape[0]:
        raise UsageError(f"--input {src!r}: split {split!r} has frames 0..{ds.images.shape[0] - 1}")
    med = None
    if ds.depths is not None and np.any(ds.depths[frame] > 0):
        med = float(np.median(ds.depths[frame][ds.depths[frame] > 0]))
    return ds.images[frame], ds.intrinsics[frame], ds.c2w[frame], med


def render_command(args) -> int:
    from nvs_jax import train
    from nvs_jax.data.dataset import read_json

    # every argument is checked before any work
    if not args.fps > 0 or not math.isfinite(args.fps):
        raise UsageError(f"--fps must be positive, got {args.fps}")
    if args.frames < 1:
        raise UsageError(f"--frames must be >= 1, got {args.frames}")
    out = Path(args.out)
    if out.suffix.lower() not in (".gif", ".mp4"):
        raise UsageError(f"--out must end in .gif or .mp4, got {out.name!r}")
    if out.is_dir():
        raise UsageError(f"--out {out} is a directory")
    if out.suffix.lower() == ".mp4":
        try:
            import imageio_ffmpeg  # noqa: F401
        except ImportError:
            raise UsageError("writing .mp4 needs the imageio-ffmpeg package; write a .gif instead") from None
    for name, value in (("--focus", args.focus), ("--distance", args.distance)):
        if value is not None and not (math.isfinite(value) and value > 0):
            raise UsageError(f"{name} must be a positive distance, got {value} (leave it out for the default)")
    if not math.isfinite(args.radius) or args.radius < 0:
        raise UsageError(f"--radius must be >= 0, got {args.radius}")
    if not 0 <= args.seed < 2 ** 31:
        raise UsageError(f"--seed must be an integer in [0, 2^31), got {args.seed}")
    spec, train_cfg, model_cfg, stored = train.load_run(args.workdir, args.model)
    data = read_json(Path(args.workdir) / train.DATA_FILE)
    size = tuple(data["image_size"])
    if "src_image" not in spec.inputs:
        return _render_from_poses(args, spec, train_cfg, model_cfg, data, out)
    if args.input is None:
        raise UsageError(f"{spec.name!r} renders from one input view: give --input IMAGE or SPLIT:INDEX")
    image, k, c2w_src, med = _input_view(args, data, size)
    focus = args.focus if args.focus is not None else (med or data.get("median_depth") or 2.0)
    if Path(args.path).suffix in (".npy", ".json"):
        tgt_from_src = _read_path_file(Path(args.path))
    else:
        tgt_from_src = trajectory(args.path, args.frames, radius=args.radius, focus=focus,
                                  max_angle_deg=args.max_angle)
    n = tgt_from_src.shape[0]
    mesh = train.make_mesh(0)
    bs = train.eval_batch_size(train_cfg, mesh)
    c2w_tgt = (c2w_src.astype(np.float64) @ np.linalg.inv(tgt_from_src.astype(np.float64))).astype(np.float32)

    def batch_of(idx):
        m = idx.size
        return {"src_image": np.repeat(image[None], m, 0).astype(np.float32),
                "intrinsics": np.repeat(k[None], m, 0).astype(np.float32),
                "src_c2w": np.repeat(c2w_src[None], m, 0).astype(np.float32),
                "tgt_c2w": c2w_tgt[idx], "tgt_from_src": tgt_from_src[idx], "index": idx.astype(np.int32)}

    _write_video(args, out, _predict_frames(args, spec, train_cfg, model_cfg, batch_of, n, mesh, bs,
                                            example=batch_of(np.zeros(bs, np.int64))))
    return 0


def world_path(kind: str, frames: int, *, distance: float, elevation_deg: float) -> np.ndarray:
    """``[frames, 4, 4]`` camera-to-world poses (OpenCV, z-up world) looking at the origin from
    ``distance``: ``spiral`` (two turns over the northern hemisphere, `camera.spiral_path`) or
    ``orbit`` (a turntable: one full azimuth turn at ``elevation_deg``)."""
    from nvs_jax import camera

    if distance <= 0 or not math.isfinite(distance):
        raise UsageError(f"camera distance must be positive, got {distance}")
    if kind == "spiral":
        return camera.spiral_path(frames, radius=distance).astype(np.float32)
    if kind == "orbit":
        az = 2 * np.pi * np.arange(frames) / frames
        el = np.deg2rad(elevation_deg)
        return np.stack([camera.spherical_pose(a, el, distance) for a in az]).astype(np.float32)
    raise UsageError(f"--path must be spiral, orbit or a file, got {kind!r}")


def _render_from_poses(args, spec, train_cfg, model_cfg, data: dict, out: Path) -> int:
    """A model that renders a camera alone (DeepVoxels' persistent grid, RGBD-GAN's latent): batches of
    ``tgt_c2w`` [B, 4, 4] (OpenCV camera-to-world), ``intrinsics`` and ``seed`` (``--seed``, one latent
    for the whole path) along a world camera path."""
    from nvs_jax import train

    if args.input is not None:
        raise UsageError(f"{spec.name!r} renders from a camera path alone; drop --input")
    if Path(args.path).suffix in (".npy", ".json"):
        c2w = _read_path_file(Path(args.path), "c2w")  # here: world camera-to-world poses
    else:
        distance = args.distance if args.distance is not None else (data.get("camera_distance") or 1.0)
        c2w = world_path(args.path, args.frames, distance=distance, elevation_deg=args.elevation)
    n = c2w.shape[0]
    k = np.asarray(data["intrinsics"], np.float32)
    mesh = train.make_mesh(0)
    bs = train.eval_batch_size(train_cfg, mesh)

    def batch_of(idx):
        return {"tgt_c2w": c2w[idx], "intrinsics": np.repeat(k[None], idx.size, 0),
                "seed": np.full(idx.size, args.seed, np.int32)}

    _write_video(args, out, _predict_frames(args, spec, train_cfg, model_cfg, batch_of, n, mesh, bs))
    return 0


def _predict_frames(args, spec, train_cfg, model_cfg, batch_of, n: int, mesh, bs: int,
                    example=None) -> np.ndarray:
    """[n, H, W, 3] uint8: the model's prediction for each batch of the path (only its inputs reach it).
    The state's shapes come from ``example`` (a host batch) or, when None, the run's recorded batch."""
    import jax

    from nvs_jax import train

    which = args.checkpoint if args.checkpoint in ("best", "latest") else _int_arg(args.checkpoint, "--checkpoint")
    state = train.restore_state(spec, train_cfg, model_cfg, args.workdir, example, mesh, which)
    predict = train.make_predict(spec, model_cfg, mesh)
    frames = []
    from tqdm.auto import tqdm

    with tqdm(total=n, unit="frame", desc="render", dynamic_ncols=True) as bar:
        for idx, count in train.padded_batches(n, bs):
            pred = predict(state, train.put_batch(batch_of(idx), mesh))
            frames.append(np.asarray(jax.device_get(pred["image"]))[:count])
            bar.update(count)
    return to_uint8(np.concatenate(frames))


def _write_video(args, out: Path, video: np.ndarray) -> None:
    import imageio.v3 as iio

    out.parent.mkdir(parents=True, exist_ok=True)
    if out.suffix.lower() == ".gif":
        write_bytes_atomically(out, iio.imwrite("<bytes>", video, extension=".gif", duration=1000.0 / args.fps,
                                                loop=0))
    else:  # ffmpeg writes a file: into a temporary one beside OUT, renamed when whole, removed on failure
        tmp = out.with_name(f".{out.stem}.tmp{os.getpid()}{out.suffix}")
        try:
            iio.imwrite(tmp, video, fps=args.fps)
            os.replace(tmp, out)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
    print(f"wrote {video.shape[0]} frames to {out}")


# --------------------------------------------------------------------------------------------------
# report


def _load_result(path: Path) -> tuple[dict, Path]:
    f = path / "metrics.json" if path.is_dir() else path
    if not f.is_file():
        raise UsageError(f"{path}: no metrics.json (run nvs-jax evaluate first)")
    try:
        d = json.loads(f.read_text())
    except json.JSONDecodeError as e:
        raise UsageError(f"{f}: not valid JSON ({e})") from None
    if not isinstance(d, dict) or "metrics" not in d or "model" not in d:
        raise UsageError(f"{f}: not an nvs-jax evaluate result (needs 'model' and 'metrics')")
    if not isinstance(d["metrics"], dict):
        raise UsageError(f"{f}: 'metrics' must be an object {{name: {{mean, std, ...}}}}, got a "
                         f"{type(d['metrics']).__name__}")
    for name, m in d["metrics"].items():
        if not isinstance(m, dict):
            raise UsageError(f"{f}: metric {name!r} must be an object {{mean, std, ...}}, got {json.dumps(m)[:40]}")
        for key in ("mean", "std"):
            v = m.get(key)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float))):
                raise UsageError(f"{f}: metric {name!r}: {key} must be a number or null, got {json.dumps(v)[:40]}")
    if not isinstance(d.get("directions", {}), dict):
        raise UsageError(f"{f}: 'directions' must be an object {{metric: max|min}}")
    return d, f.parent


def report_command(args) -> int:
    out = Path(args.out)
    if out.suffix.lower() != ".md":
        raise UsageError(f"--out must be a .md file, got {out.name!r}")
    results = [_load_result(Path(p)) for p in args.results]
    from nvs_jax.evaluation import IMAGE_DIRECTIONS

    directions = dict(IMAGE_DIRECTIONS)
    for d, _ in results:  # an evaluation states the direction of each of its metrics
        directions.update(d.get("directions", {}))
    columns = [k for k in IMAGE_DIRECTIONS if any(k in d["metrics"] for d, _ in results)]
    columns += [k for d, _ in results for k in d["metrics"] if k not in IMAGE_DIRECTIONS]
    columns = list(dict.fromkeys(columns))
    rows = []
    for d, folder in results:
        # the task a row answers: its dataset and split; rows are ranked only against rows of the same task
        task = f"{Path(str(d.get('data') or 'unknown data')).name}, {d.get('split') or 'unknown split'}"
        row = {"model": d["model"], "preset": d.get("preset"), "step": d.get("step"), "split": d.get("split"),
               "examples": d.get("num_examples"), "result": str(folder), "task": task}
        for c in columns:
            m = d["metrics"].get(c)
            row[c] = None if m is None else m.get("mean")
            row[c + "_std"] = None if m is None else m.get("std")
        rows.append(row)
    out.parent.mkdir(parents=True, exist_ok=True)
    higher = {c for c in columns if directions.get(c) == "max"}
    lower = {c for c in columns if directions.get(c) == "min"}
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    lines = ["# nvs-jax results", "",
             "Mean ± standard deviation over the examples of each split (a metric of the whole split, such as "
             "SWD, has no ±). Rows are grouped by task (dataset and split); the best value of each column is "
             "bold within its task (↑ higher is better, ↓ lower is better).", ""]
    for task in tasks:
        group = [r for r in rows if r["task"] == task]
        best = {}
        for c in columns:
            vals = [r[c] for r in group if r[c] is not None]
            if vals and (c in higher or c in lower):
                best[c] = max(vals) if c in higher else min(vals)
        shown = [c for c in columns if any(r[c] is not None for r in group)]
        lines += [f"## {task}", "",
                  "| model | preset | step | split | n | " + " | ".join(
                      c + (" ↑" if c in higher else " ↓" if c in lower else "") for c in shown) + " |",
                  "|" + "---|" * (5 + len(shown))]
        for r in group:
            cells = []
            for c in shown:
                if r[c] is None:
                    cells.append("–")
                    continue
                cell = f"{r[c]:.4g}" if r[c + "_std"] is None else f"{r[c]:.4g} ± {r[c + '_std']:.2g}"
                cells.append(f"**{cell}**" if c in best and math.isclose(r[c], best[c]) else cell)
            lines.append(f"| {r['model']} | {r['preset']} | {r['step']} | {r['split']} | {r['examples']} | "
                         + " | ".join(cells) + " |")
        lines.append("")
    lines.pop()
    plot = out.with_name(out.stem + "_metrics.png")
    _plot(rows, [c for c in ("psnr", "ssim") if c in columns], plot)
    lines += ["", f"![metrics]({plot.name})", "", "## Samples", ""]
    for r, (d, folder) in zip(rows, results):
        sample = folder / d.get("samples", "samples.png")
        if sample.is_file():
            rel = os.path.relpath(sample, out.parent)
            lines += [f"### {r['model']} ({r['preset']}, step {r['step']}, {r['split']})", "",
                      "Rows: input / prediction / target (/ depth).", "", f"![{r['model']}]({rel})", ""]
    out.write_text("\n".join(lines) + "\n")
    table = {"columns": columns, "rows": rows, "tasks": tasks, "higher_is_better": sorted(higher & set(columns))}
    out.with_suffix(".json").write_text(json.dumps(table, indent=1) + "\n")
    print(f"wrote {out}, {out.with_suffix('.json')} and {plot}")
    return 0


def _plot(rows, metrics, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, max(len(metrics), 1), figsize=(4 * max(len(metrics), 1), 3), squeeze=False)
    labels = [f"{r['model']}\n{r['preset']}" for r in rows]
    for ax, m in zip(axes[0], metrics):
        vals = [np.nan if r[m] is None else r[m] for r in rows]
        errs = [0 if r[m + "_std"] is None else r[m + "_std"] for r in rows]
        ax.bar(range(len(rows)), vals, yerr=errs, color="tab:blue", capsize=3)
        ax.set_xticks(range(len(rows)), labels, fontsize=8)
        ax.set_title(m)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# --------------------------------------------------------------------------------------------------
# argparse


def _collect_overrides(parser) -> None:
    """Let ``key=value`` overrides come after options too (``train M --preset smoke steps=10``).

    argparse binds positionals in the first run of them only and reports later ones as unrecognised; this
    parser moves every leftover ``key=value`` into ``overrides``.
    """
    parse = parser.parse_known_args

    def parse_known_args(args=None, namespace=None):
        ns, extras = parse(args, namespace)
        late = [a for a in extras if "=" in a and not a.startswith("-")]
        ns.overrides = list(getattr(ns, "overrides", None) or []) + late
        return ns, [a for a in extras if a not in late]

    parser.parse_known_args = parse_known_args


def _train_epilog() -> str:
    """Models and train config keys for ``nvs-jax train --help``."""
    from nvs_jax import models, train

    lines = ["models:"]
    for name in models.names():
        lines.append(f"  {name:26s} {models.get(name).description}")
    lines += ["", "train config keys (every model): " + ", ".join(sorted(train.TrainConfig.__dataclass_fields__)),
              "model config keys: nvs-jax train MODEL --show-config [--preset P] [key=value ...]"]
    return "\n".join(lines)


def register(subparsers) -> None:
    """Add ``train``, ``evaluate``, ``render`` and ``report`` to an argparse ``subparsers`` object."""
    t = subparsers.add_parser("train", help="train a model (resumes from the work dir's latest checkpoint)",
                              description="Train MODEL on the train split of DIR (validation on its val split "
                              "picks the best checkpoint). key=value overrides set fields of the train or "
                              "model config; an unknown key lists the valid ones, and --show-config prints "
                              "every key of MODEL with its value.",
                              epilog=_train_epilog(), formatter_class=argparse.RawDescriptionHelpFormatter)
    t.add_argument("model", help="registered model name (listed below)")
    t.add_argument("--data", default=None, help="dataset directory (required unless --show-config)")
    t.add_argument("--workdir", default=None, help="checkpoints, logs and the resolved config go here")
    t.add_argument("--preset", default=None, help="smoke, cpu, paper, or another the model names (SynSin: released, gpu; --show-config lists a preset's values; default: the work dir's, else cpu)")
    t.add_argument("--val-split", default=None, help="split used for validation (default: val, if present; a "
                   "split named here must exist)")
    t.add_argument("--resume-from", type=int, default=None, metavar="STEP",
                   help="resume from checkpoint STEP rather than the latest (when a later one is corrupt: the later "
                   "ones are moved to WORKDIR/corrupt/)")
    t.add_argument("--show-config", action="store_true",
                   help="print MODEL's resolved config (preset + overrides: every key and value) and exit")
    t.add_argument("overrides", nargs="*", metavar="key=value")
    t.set_defaults(func=_guarded(train_command))
    _collect_overrides(t)

    e = subparsers.add_parser("evaluate", help="score a trained model: metrics JSON + per-example CSV")
    e.add_argument("model", nargs="?", default=None, help="registered model name (default: the work dir's)")
    e.add_argument("--workdir", required=True)
    e.add_argument("--data", required=True)
    e.add_argument("--split", default="test")
    e.add_argument("--checkpoint", default="best", help="best (default; latest if none), latest or a step")
    e.add_argument("--limit", type=int, default=None, help="score only the first N examples")
    e.add_argument("--out", default=None, help="output directory (default WORKDIR/eval_SPLIT)")
    e.set_defaults(func=_guarded(evaluate_command))

    r = subparsers.add_parser("render", help="animate a camera path from one input view (GIF or MP4)")
    r.add_argument("model", nargs="?", default=None, help="registered model name (default: the work dir's)")
    r.add_argument("--workdir", required=True)
    r.add_argument("--input", default=None, help="an image file, or SPLIT:INDEX of a frame of --data (models "
                   "conditioned on one view; models that render a camera alone take none)")
    r.add_argument("--data", default=None, help="dataset directory (for --input SPLIT:INDEX)")
    r.add_argument("--path", default="spiral", help="spiral, orbit, or a .npy/.json file of [N, 4, 4] "
                   "transforms (OpenCV): tgt_from_src for view-conditioned models, world camera-to-world "
                   "poses for models that render a camera alone")
    r.add_argument("--out", required=True, help="OUT.gif or OUT.mp4 (mp4 needs imageio-ffmpeg)")
    r.add_argument("--frames", type=int, default=30)
    r.add_argument("--fps", type=float, default=10.0)
    r.add_argument("--radius", type=float, default=0.15, help="spiral radius in scene units")
    r.add_argument("--max-angle", type=float, default=15.0, help="orbit half-angle in degrees")
    r.add_argument("--focus", type=float, default=None,
                   help="distance of the point the camera looks at (default: the median depth)")
    r.add_argument("--distance", type=float, default=None,
                   help="camera-alone models: distance of the path from the origin (default: the training cameras')")
    r.add_argument("--elevation", type=float, default=0.0, help="camera-alone models: orbit elevation in degrees")
    r.add_argument("--seed", type=int, default=0, help="camera-alone generative models: which latent to render "
                   "(0 to 2^31 - 1)")
    r.add_argument("--checkpoint", default="best")
    r.set_defaults(func=_guarded(render_command))

    p = subparsers.add_parser("report", help="one comparison table (markdown + JSON) across evaluations")
    p.add_argument("results", nargs="+", help="metrics.json files of nvs-jax evaluate, or their directories")
    p.add_argument("--out", required=True, help="report.md (report.json and report_metrics.png beside it)")
    p.set_defaults(func=_guarded(report_command))

