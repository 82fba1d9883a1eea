"""The work dir and its checkpoints.

A work dir holds ``config.json`` (the resolved config), ``data.json`` (what the training data was),
``checkpoints/`` (the last ``keep``), ``best/`` (the best by validation), ``metrics.jsonl``, ``tb/``,
``images/``, after a non-finite step ``debug/step_<s>/``, while a training runs ``.lock`` (whose
process holds it, `nvs_jax.records_io.WorkdirLock`), and after a resume past corrupt checkpoints
``corrupt/checkpoint_<s>/``. Orbax writes each checkpoint to a temporary directory and renames it when
complete, so a run killed while saving keeps the earlier ones; files cut short after that (a full disk,
a copy) are reported as `CorruptCheckpointError`.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
from pathlib import Path
from typing import Mapping

import jax
import numpy as np

from nvs_jax import models as models_lib
from nvs_jax.data.dataset import Dataset
from nvs_jax.io import atomic_write_bytes
from nvs_jax.train.config import RESUMABLE_KEYS, TrainConfig, config_to_dict
from nvs_jax.train.state import TrainState

__all__ = ["Checkpoints", "WorkdirError", "CorruptCheckpointError", "CONFIG_FILE", "DATA_FILE", "BATCH_SPEC_FILE", "read_workdir_config",
           "check_workdir", "prepare_workdir", "write_data_record", "write_batch_spec", "example_batch"]

CONFIG_FILE = "config.json"
DATA_FILE = "data.json"
# Shapes and dtypes of one training batch: what a checkpoint's abstract state is traced from when no
# data is at hand (a render from a camera path alone).
BATCH_SPEC_FILE = "batch_spec.json"


class WorkdirError(ValueError):
    """The work dir is not a directory, holds another model's run, or a checkpoint of a different config."""


class CorruptCheckpointError(WorkdirError):
    """A checkpoint whose files cannot be read back (cut short by a kill or a full disk); ``step`` names it."""

    def __init__(self, message: str, step: int):
        super().__init__(message)
        self.step = step


class _DropReadOnlyNotices(logging.Filter):
    """Orbax logs warnings for every read-only manager it opens ('... is read only', 'read_only=True,
    setting ...'); evaluating or rendering a run opens them on purpose, so the notices are noise."""

    def filter(self, record):
        msg = record.getMessage()
        return "read only" not in msg and "read_only=True" not in msg


logging.getLogger("absl").addFilter(_DropReadOnlyNotices())


def read_workdir_config(workdir) -> dict | None:
    """The work dir's ``config.json`` (None when it has none); `WorkdirError` when it is unreadable."""
    path = Path(workdir) / CONFIG_FILE
    if Path(workdir).exists() and not Path(workdir).is_dir():
        raise WorkdirError(f"--workdir {workdir} is a file, not a directory")
    if not path.exists():
        return None
    try:
        d = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise WorkdirError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(d, dict) or not isinstance(d.get("model"), str):
        raise WorkdirError(f"{path}: not an nvs-jax run config (expected a JSON object naming its 'model'); "
                           "restore it or use another --workdir")
    for section in ("train", "model_config"):
        if not isinstance(d.get(section, {}), dict):
            raise WorkdirError(f"{path}: {section!r} must be a JSON object, got {json.dumps(d[section])[:40]}")
    return d


def _field_default(cls, name: str):
    """The default of dataclass field ``name`` of ``cls`` as config.json stores it (None if it has none)."""
    for f in dataclasses.fields(cls):
        if f.name == name:
            if f.default is not dataclasses.MISSING:
                return json.loads(json.dumps(f.default))
            if f.default_factory is not dataclasses.MISSING:
                return json.loads(json.dumps(f.default_factory()))
    return None


def check_workdir(workdir: Path, spec, preset, train_cfg: TrainConfig, model_cfg) -> dict:
    """Refuse a work dir that is a file, of another model or with a checkpoint of a different config.

    Writes nothing; returns the ``config.json`` content the run will write (`prepare_workdir`).
    """
    new = config_to_dict(spec, preset, train_cfg, model_cfg)
    old = read_workdir_config(workdir)
    ckdir = workdir / "checkpoints"
    has_ckpt = ckdir.is_dir() and any(p.name.isdigit() for p in ckdir.iterdir())
    if old is not None:
        if old.get("model") != spec.name:
            raise WorkdirError(f"{workdir} holds a run of model {old.get('model')!r}, not {spec.name!r}; "
                               "use another --workdir")
        if has_ckpt:
            # A key the stored config lacks (a field added since) reads as that field's default.
            def stored(section: str, cls, key: str):
                values = old.get(section, {})
                return values[key] if key in values else _field_default(cls, key)

            diff = [f"model.{k}" for k in sorted(set(new["model_config"]) | set(old.get("model_config", {})))
                    if json.dumps(new["model_config"].get(k)) != json.dumps(stored("model_config", spec.config, k))]
            diff += [f"train.{k}" for k in sorted(set(new["train"]) | set(old.get("train", {})))
                     if k not in RESUMABLE_KEYS
                     and json.dumps(new["train"].get(k)) != json.dumps(stored("train", TrainConfig, k))]
            if diff:
                raise WorkdirError(f"{workdir} holds a checkpoint of a different config ({', '.join(diff)} differ); "
                                   "resume with the same config or use another --workdir")
    elif has_ckpt:
        raise WorkdirError(f"{workdir}/checkpoints exists but {CONFIG_FILE} does not; refusing to overwrite it")
    return new


def prepare_workdir(workdir: Path, spec, preset, train_cfg: TrainConfig, model_cfg) -> None:
    """`check_workdir`, then create the work dir and write ``config.json``."""
    new = check_workdir(workdir, spec, preset, train_cfg, model_cfg)
    workdir.mkdir(parents=True, exist_ok=True)
    if jax.process_index() == 0:
        atomic_write_bytes(workdir / CONFIG_FILE, (json.dumps(new, indent=1) + "\n").encode())


def scene_of(ds: Dataset) -> dict | None:
    """What identifies the scene(s) of a dataset across its splits, from its ``meta``: for a dataset
    `nvs_jax.data.generate` wrote, its family, object or category and seed (a copy elsewhere is the same
    scene); for a foreign dataset, its root directory (and the DeepVoxels object). None when unknown
    (an in-memory dataset)."""
    m = ds.meta
    if m.get("generator") == "nvs_jax.data.generate":
        return {"family": m.get("family"), "object": m.get("object"), "category": m.get("category"),
                "seed": m.get("seed")}
    if m.get("dataset_root"):
        return {"root": m["dataset_root"], "object": m.get("object")}
    return None


def write_data_record(workdir: Path, ds: Dataset, data_path) -> None:
    """``data.json``: where the training data came from, which scene it shows (`scene_of`), its size,
    intrinsics and median depth."""
    rec = {"path": None if data_path is None else str(Path(data_path).absolute()), "scene": scene_of(ds),
           "family": ds.family,
           "split": ds.meta.get("split"), "items": len(ds), "image_size": list(ds.image_size),
           "intrinsics": np.asarray(ds.intrinsics[0], np.float64).tolist(),
           "median_depth": (float(np.median(ds.depths[ds.depths > 0]))
                            if ds.depths is not None and np.any(ds.depths > 0) else None),
           # how far the training cameras are from the world origin (pose-driven renders orbit at it)
           "camera_distance": float(np.median(np.linalg.norm(np.asarray(ds.c2w)[:, :3, 3], axis=-1)))}
    if jax.process_index() == 0:
        atomic_write_bytes(workdir / DATA_FILE, (json.dumps(rec, indent=1) + "\n").encode())


def write_batch_spec(workdir: Path, batch) -> None:
    """``batch_spec.json``: ``{key: {"shape": [...], "dtype": str}}`` of a host batch."""
    spec = {k: {"shape": list(np.shape(v)), "dtype": str(np.asarray(v).dtype)} for k, v in batch.items()}
    if jax.process_index() == 0:
        atomic_write_bytes(workdir / BATCH_SPEC_FILE, (json.dumps(spec, indent=1) + "\n").encode())


def example_batch(workdir: Path, batch_size: int) -> dict[str, np.ndarray]:
    """Zeros shaped like the run's training batch (``batch_spec.json``), with ``batch_size`` rows."""
    path = Path(workdir) / BATCH_SPEC_FILE
    if not path.is_file():
        raise WorkdirError(f"{path} is missing (the run's batch shapes, recorded since); run its training command "
                           "once more (nvs-jax train ... --workdir with the same data: it trains nothing and writes it)")
    try:
        spec = json.loads(path.read_text())
        return {k: np.zeros([batch_size] + list(v["shape"][1:]), v["dtype"]) for k, v in spec.items()}
    except (ValueError, TypeError, KeyError, AttributeError) as e:
        raise WorkdirError(f"{path}: not a batch record ({type(e).__name__}: {e})") from None


class Checkpoints:
    """The last ``keep`` checkpoints (``workdir/checkpoints``) and the best one (``workdir/best``).

    The best is kept by a score where higher is better: `save_best` takes the metric's value and its
    direction ("max" or "min") and stores the signed score beside the raw value.
    """

    def __init__(self, workdir, keep: int, *, read_only: bool = False):
        import orbax.checkpoint as ocp

        self._ocp = ocp
        root = Path(workdir).absolute()
        self.workdir, self.keep = Path(workdir), keep
        common = dict(enable_async_checkpointing=False, read_only=read_only, create=not read_only,
                      cleanup_tmp_directories=not read_only)
        self.last = ocp.CheckpointManager(root / "checkpoints",
                                          options=ocp.CheckpointManagerOptions(max_to_keep=keep, **common))
        self.best = ocp.CheckpointManager(root / "best", options=ocp.CheckpointManagerOptions(
            max_to_keep=1, best_fn=lambda m: m["score"], best_mode="max", **common))

    def latest_step(self) -> int | None:
        return self.last.latest_step()

    def save(self, state: TrainState) -> bool:
        step = int(jax.device_get(state.step))
        if step in self.last.all_steps():
            return False
        return self.last.save(step, args=self._ocp.args.StandardSave(state), force=True)

    def save_best(self, state: TrainState, value: float, direction: str = "max") -> bool:
        if direction not in ("max", "min"):
            raise ValueError(f"direction must be 'max' or 'min', got {direction!r}")
        step = int(jax.device_get(state.step))
        if not math.isfinite(value) or step in self.best.all_steps():
            return False
        score = float(value) if direction == "max" else -float(value)
        return self.best.save(step, args=self._ocp.args.StandardSave(state),
                              metrics={"score": score, "value": float(value)}, force=True)

    def restore(self, abstract: TrainState, which: str | int = "latest") -> TrainState:
        """Restore into the shapes and shardings of ``abstract``: ``"latest"``, ``"best"`` or a step."""
        if which == "best":
            mgr, step = self.best, self.best.best_step()
        elif which == "latest":
            mgr, step = self.last, self.last.latest_step()
        else:
            mgr, step = self.last, int(which)
            if step not in mgr.all_steps():
                raise WorkdirError(f"no checkpoint at step {step}; saved steps: {mgr.all_steps()}")
        if step is None:
            raise WorkdirError(f"no {which} checkpoint in {mgr.directory}")
        absl = logging.getLogger("absl")
        level = absl.level
        absl.setLevel(logging.CRITICAL)  # orbax logs each unreadable file; the error below names the checkpoint
        try:
            return mgr.restore(step, args=self._ocp.args.StandardRestore(abstract))
        except Exception as e:  # orbax and tensorstore raise many types for files cut short
            why = (str(e).strip().splitlines() or [type(e).__name__])[0][:200]
            raise CorruptCheckpointError(f"checkpoint {step} in {mgr.directory} is corrupt or unreadable "
                                         f"({type(e).__name__}: {why})", step) from None
        finally:
            absl.setLevel(level)

    def close(self):
        self.last.close()
        self.best.close()
