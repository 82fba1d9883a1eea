"""The shared trainer: train state, one jitted step per model, sharding, checkpoints, logging.

Every model trains through `fit`, so a difference in a results table is a difference between models.
What a model provides is a `nvs_jax.models.ModelSpec`; what the trainer adds around its
``train_step`` is, in order:

1. the step key ``fold_in(state.key, state.step)`` and the step counter (models never touch either);
2. a non-finite guard: when a watched metric (``loss``, ``loss/<term>``, ``grad_norm/<net>``) is NaN
   or ±inf, the step is discarded inside the jitted function (the state that comes out is the state
   that went in) and every later step is discarded too, so the host can look up to `GUARD_LAG` steps
   behind without stalling the device and still save exactly the state and batch of the bad step;
3. data parallelism: a 1-D mesh over ``jax.devices()`` (axis ``"data"``), the batch sharded along B,
   the state replicated; XLA inserts the gradient all-reduce. Multi-host runs call
   `jax.distributed.initialize` when the usual environment variables are set, and each process feeds
   its own rows of the global batch;
4. orbax checkpoints (atomic: written to a temporary directory, then renamed): the last
   ``keep`` in ``workdir/checkpoints`` and the best by validation ``best_metric`` in
   ``workdir/best``. Batches are a pure function of (seed, step) (`nvs_jax.data.batch_indices`) and
   keys of (key, step), so a run resumed from step s repeats exactly what an uninterrupted run does;
5. logging: a tqdm bar (step rate, ETA), ``metrics.jsonl``, TensorBoard event files (tensorboardX) and
   PNG image grids (input / prediction / target / depth) in ``workdir/images``.

The work dir holds ``config.json`` (the resolved config), ``data.json`` (what the training data was),
``checkpoints/``, ``best/``, ``metrics.jsonl``, ``tb/``, ``images/`` and, after a non-finite step,
``debug/step_<s>/`` (state before the step, the batch, the offending values).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import time
import typing
from pathlib import Path
from typing import Any, Mapping, Sequence

import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax

from nvs_jax import models as models_lib
from nvs_jax.data.dataset import Dataset, atomic_write_bytes, batch_indices, get_batch

__all__ = [
    "TrainConfig", "TrainState", "ConfigError", "WorkdirError", "DataFamilyError", "NonFiniteError",
    "create_state", "apply_gradients", "resolve_config", "apply_overrides", "parse_overrides", "config_to_dict",
    "config_from_dict", "check_data", "make_mesh", "put_batch", "make_train_step", "make_eval_step",
    "Checkpoints", "fit", "FitResult", "load_run", "restore_state", "image_grid", "maybe_initialize_distributed",
]

CONFIG_FILE = "config.json"
DATA_FILE = "data.json"
PRESETS = ("smoke", "cpu", "paper")
# XLA's RngBitGenerator: initialising a small network with it compiles ~8x faster on CPU than with
# threefry (6.5 s vs 50.7 s for the smoke Im2Im on a loaded 2-core machine). Its stream is fixed for a
# given backend, which is all exact resumption needs; it may differ between backends.
KEY_IMPL = "rbg"
# How many dispatched steps the host may run ahead of its look at the non-finite latch.
GUARD_LAG = 8
# Train fields a resumed run may change: they decide how long and how loudly it runs, not what it computes.
RESUMABLE_KEYS = frozenset({"steps", "log_every", "image_every", "ckpt_every", "eval_every", "eval_batches",
                            "keep", "progress", "tensorboard"})


class ConfigError(ValueError):
    """An unknown preset, an unknown config key or a value that does not parse."""


class WorkdirError(ValueError):
    """The work dir holds another model's run, or a checkpoint of a different config."""


class DataFamilyError(ValueError):
    """The data directory holds a dataset the model cannot train on."""


class NonFiniteError(RuntimeError):
    """A loss term or gradient norm became NaN or ±inf; ``step`` and ``term`` name it."""

    def __init__(self, message: str, *, step: int, term: str, debug_dir: Path | None):
        super().__init__(message)
        self.step, self.term, self.debug_dir = step, term, debug_dir


# --------------------------------------------------------------------------------------------------
# Config


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """How a model is trained, shared by every model. Model hyperparameters live in the model's config.

    Attributes:
      steps: total optimisation steps.           batch_size: global batch B (divisible by the devices).
      seed: root seed, split once into init and loop keys; also seeds the data order.
      image_size: resize the data to this side on load (0 = keep the dataset's size).
      log_every / image_every / ckpt_every / eval_every: intervals in steps (0 = never; a checkpoint is
        always written at the end).
      eval_batches: validation batches per evaluation (the first ones of the val split, in order).
      keep: how many of the latest checkpoints to keep (the best one is kept apart).
      best_metric: validation metric that picks the best checkpoint (maximised): psnr or ssim.
      num_devices: devices of the data-parallel mesh (0 = all of ``jax.devices()``).
      nan_guard: discard and stop at the first non-finite loss or gradient.
      progress: show the progress bar.
      tensorboard: write TensorBoard event files (tensorboardX imports torch when it is installed, which
        adds seconds to start-up; metrics.jsonl is written either way).
    """

    steps: int = 1000
    batch_size: int = 8
    seed: int = 0
    image_size: int = 0
    log_every: int = 50
    image_every: int = 500
    ckpt_every: int = 500
    eval_every: int = 500
    eval_batches: int = 4
    keep: int = 3
    best_metric: str = "psnr"
    num_devices: int = 0
    nan_guard: bool = True
    progress: bool = True
    tensorboard: bool = True

    def __post_init__(self):
        for name in ("steps", "batch_size"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"{name} must be positive, got {getattr(self, name)}")
        for name in ("image_size", "log_every", "image_every", "ckpt_every", "eval_every", "eval_batches",
                     "num_devices"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.keep < 1:
            raise ConfigError(f"keep must be >= 1, got {self.keep}")
        if self.best_metric not in ("psnr", "ssim"):
            raise ConfigError(f"best_metric must be 'psnr' or 'ssim', got {self.best_metric!r}")


def _field_types(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _parse_value(text: str, typ, key: str):
    """Parse an override value by the field's type: bool, int, float, str or tuple[int | float, ...]."""
    origin = typing.get_origin(typ)
    try:
        if typ is bool:
            low = text.strip().lower()
            if low in ("1", "true", "yes", "on"):
                return True
            if low in ("0", "false", "no", "off"):
                return False
            raise ValueError(text)
        if typ is int:
            return int(text)
        if typ is float:
            return float(text)
        if typ is str:
            return text
        if origin is tuple:
            elem = typing.get_args(typ)[0]
            parts = [p for p in text.replace("(", "").replace(")", "").split(",") if p.strip()]
            return tuple(_parse_value(p.strip(), elem, key) for p in parts)
    except ValueError:
        raise ConfigError(f"{key}={text!r}: expected {getattr(typ, '__name__', typ)}") from None
    raise ConfigError(f"{key}: cannot set a field of type {typ} from the command line")


def _coerce(value, typ):
    """A JSON value back to the field's type (lists to tuples)."""
    if typing.get_origin(typ) is tuple:
        return tuple(_coerce(v, typing.get_args(typ)[0]) for v in value)
    if typ is float and isinstance(value, int):
        return float(value)
    return value


def parse_overrides(items: Sequence[str]) -> dict[str, str]:
    """``["steps=10", "model.lr=1e-3"]`` -> ``{"steps": "10", "model.lr": "1e-3"}`` (values still text)."""
    out = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"override {item!r} is not key=value")
        k, v = item.split("=", 1)
        k = k.strip()
        if not k:
            raise ConfigError(f"override {item!r} has an empty key")
        out[k] = v
    return out


def apply_overrides(spec: models_lib.ModelSpec, train_cfg: "TrainConfig", model_cfg, overrides: Mapping[str, str]):
    """``(train_cfg, model_cfg)`` with ``key=value`` ``overrides`` (values as text) applied.

    A key names a `TrainConfig` field or a field of the model's config; ``train.KEY`` / ``model.KEY``
    say which when both have it. An unknown key raises `ConfigError` listing every valid key.
    """
    train_types, model_types = _field_types(TrainConfig), _field_types(spec.config)
    train_kw, model_kw = {}, {}
    for key, text in overrides.items():
        scope, _, name = key.rpartition(".")
        in_train = name in train_types and scope in ("", "train")
        in_model = name in model_types and scope in ("", "model")
        if scope not in ("", "train", "model") or not (in_train or in_model):
            valid = sorted(train_types) + [k for k in sorted(model_types) if k not in train_types]
            raise ConfigError(f"unknown config key {key!r} for model {spec.name!r}; valid keys: {', '.join(valid)}")
        if in_train and in_model:
            raise ConfigError(f"config key {name!r} exists in the train and the model config; "
                              f"write train.{name}= or model.{name}=")
        if in_train:
            train_kw[name] = _parse_value(text, train_types[name], key)
        else:
            model_kw[name] = _parse_value(text, model_types[name], key)
    try:
        return dataclasses.replace(train_cfg, **train_kw), dataclasses.replace(model_cfg, **model_kw)
    except (TypeError, ValueError) as e:
        raise ConfigError(str(e)) from None


def resolve_config(spec: models_lib.ModelSpec, preset: str, overrides: Mapping[str, str] | None = None):
    """(TrainConfig, model config) of ``preset`` with ``overrides`` applied (see `apply_overrides`)."""
    if preset not in spec.presets:
        raise ConfigError(f"unknown preset {preset!r} for model {spec.name!r}; presets: {', '.join(spec.presets)}")
    train_over, model_cfg = spec.presets[preset]
    bad = set(train_over) - set(_field_types(TrainConfig))
    if bad:
        raise ConfigError(f"preset {preset!r} of {spec.name!r} sets unknown train keys {sorted(bad)}")
    return apply_overrides(spec, TrainConfig(**train_over), model_cfg, overrides or {})


def config_to_dict(spec: models_lib.ModelSpec, preset: str | None, train_cfg: TrainConfig, model_cfg) -> dict:
    """The resolved config as written to ``config.json``."""
    from nvs_jax import __version__

    return {"model": spec.name, "preset": preset, "train": dataclasses.asdict(train_cfg),
            "model_config": dataclasses.asdict(model_cfg), "nvs_jax_version": __version__}


def config_from_dict(spec: models_lib.ModelSpec, d: Mapping) -> tuple[TrainConfig, Any]:
    """Inverse of `config_to_dict` (for ``spec``); unknown fields raise `ConfigError`."""
    out = []
    for cls, key in ((TrainConfig, "train"), (spec.config, "model_config")):
        types = _field_types(cls)
        values = d.get(key, {})
        bad = set(values) - set(types)
        if bad:
            raise ConfigError(f"{CONFIG_FILE}: unknown {key} keys {sorted(bad)} for model {spec.name!r}")
        out.append(cls(**{k: _coerce(v, types[k]) for k, v in values.items()}))
    return out[0], out[1]


def read_workdir_config(workdir) -> dict | None:
    path = Path(workdir) / CONFIG_FILE
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise WorkdirError(f"{path}: not valid JSON ({e})") from None


def check_data(spec: models_lib.ModelSpec, ds: Dataset, where: str = "data") -> None:
    """`DataFamilyError` unless ``ds`` is a dataset ``spec`` trains on (its family, pairs if it needs them)."""
    fam = ds.family
    if fam != spec.family and fam != "external":
        raise DataFamilyError(f"{where} holds a {fam!r} dataset; model {spec.name!r} needs a {spec.family!r} dataset "
                              f"(nvs-jax generate {spec.family} DIR)")
    if spec.needs_pairs and ds.pairs is None:
        raise DataFamilyError(f"{where} has no image pairs; model {spec.name!r} trains on (source, target) pairs "
                              f"of a {spec.family!r} dataset")


# --------------------------------------------------------------------------------------------------
# Train state


@flax.struct.dataclass
class TrainState:
    """The whole of a run's mutable state, one pytree (checkpointed as it is).

    step:        [] int32, steps completed.
    key:         [4] uint32 data of the run's loop key (`KEY_IMPL`); the key of step s is
                 ``fold_in(key, s)`` (`step_key`).
    params:      {network name: parameters}.
    opt_state:   {network name: optax state} — one optimizer per network (a GAN has two).
    batch_stats: {network name: batch statistics}; empty when no network has any.
    """

    step: jax.Array
    key: jax.Array
    params: dict
    opt_state: dict
    batch_stats: dict


def create_state(params: Mapping, optimizers: Mapping[str, optax.GradientTransformation], *,
                 batch_stats: Mapping | None = None) -> TrainState:
    """A fresh `TrainState` at step 0; ``params`` and ``optimizers`` are keyed by network name.

    ``key`` is a placeholder that the trainer replaces by the run's loop key.
    """
    if set(params) != set(optimizers):
        raise ValueError(f"optimizers must have one entry per network {sorted(params)}, got {sorted(optimizers)}")
    with jax.numpy_dtype_promotion("standard"):  # see apply_gradients
        opt_state = {n: optimizers[n].init(params[n]) for n in params}
    return TrainState(step=jnp.zeros((), jnp.int32), key=jnp.zeros((4,), jnp.uint32), params=dict(params),
                      opt_state=opt_state,
                      batch_stats=dict(batch_stats or {}))


def apply_gradients(state: TrainState, grads: Mapping, optimizers: Mapping[str, optax.GradientTransformation],
                    *, batch_stats: Mapping | None = None) -> tuple[TrainState, dict]:
    """Update the networks named in ``grads`` with their optimizers.

    Returns the new state and ``{"grad_norm/<net>": global norm}`` for the non-finite guard and logs.
    Networks missing from ``grads`` are left as they are (a GAN updates D and G in separate calls).
    """
    params, opt_state, norms = dict(state.params), dict(state.opt_state), {}
    for name, g in grads.items():
        # optax mixes Python floats with its int32 step count (Adam's bias correction), which strict
        # dtype promotion rejects; its own arithmetic runs under the standard rules.
        with jax.numpy_dtype_promotion("standard"):
            updates, opt_state[name] = optimizers[name].update(g, state.opt_state[name], state.params[name])
        params[name] = optax.apply_updates(state.params[name], updates)
        norms[f"grad_norm/{name}"] = optax.tree.norm(g)
    new_bs = dict(state.batch_stats)
    new_bs.update(batch_stats or {})
    return state.replace(params=params, opt_state=opt_state, batch_stats=new_bs), norms


# --------------------------------------------------------------------------------------------------
# Devices and sharding


def maybe_initialize_distributed() -> bool:
    """Call `jax.distributed.initialize` when a multi-process launch is visible in the environment.

    ``JAX_COORDINATOR_ADDRESS`` + ``JAX_NUM_PROCESSES`` + ``JAX_PROCESS_ID`` are passed explicitly; a
    Slurm or Open MPI launch with more than one task is detected by JAX itself. Returns whether the
    distributed system is (now) initialised. Must run before any other JAX computation.
    """
    if jax.distributed.is_initialized():
        return True
    env = os.environ
    if "JAX_COORDINATOR_ADDRESS" in env and "JAX_NUM_PROCESSES" in env and "JAX_PROCESS_ID" in env:
        jax.distributed.initialize(coordinator_address=env["JAX_COORDINATOR_ADDRESS"],
                                   num_processes=int(env["JAX_NUM_PROCESSES"]),
                                   process_id=int(env["JAX_PROCESS_ID"]))
        return True
    if int(env.get("SLURM_NTASKS", "1")) > 1 or int(env.get("OMPI_COMM_WORLD_SIZE", "1")) > 1:
        jax.distributed.initialize()
        return True
    return False


def make_mesh(num_devices: int = 0) -> jax.sharding.Mesh:
    """1-D data-parallel mesh (axis ``"data"``) over the first ``num_devices`` devices (0 = all)."""
    devices = jax.devices()
    if num_devices:
        if num_devices > len(devices):
            raise ConfigError(f"num_devices={num_devices}, but only {len(devices)} devices exist")
        if jax.process_count() > 1 and num_devices != len(devices):
            raise ConfigError("a multi-process run uses every device; leave num_devices=0")
        devices = devices[:num_devices]
    return jax.sharding.Mesh(np.asarray(devices), ("data",))


def _shardings(mesh):
    P = jax.sharding.PartitionSpec
    return jax.sharding.NamedSharding(mesh, P()), jax.sharding.NamedSharding(mesh, P("data"))


def put_batch(batch: Mapping[str, np.ndarray], mesh) -> dict[str, jax.Array]:
    """Host batch (every leaf [B, ...], the global batch) -> arrays sharded along B over ``mesh``.

    With several processes, each one contributes the rows of its own devices.
    """
    _, data_sh = _shardings(mesh)
    if jax.process_count() == 1:
        return jax.device_put(dict(batch), data_sh)
    n, i = jax.process_count(), jax.process_index()
    out = {}
    for k, v in batch.items():
        rows = v.shape[0] // n
        out[k] = jax.make_array_from_process_local_data(data_sh, v[i * rows:(i + 1) * rows], v.shape)
    return out


def _check_batch_size(batch_size: int, mesh) -> None:
    if batch_size % mesh.size:
        raise ConfigError(f"batch_size={batch_size} must be divisible by the {mesh.size} devices of the mesh "
                          f"(or set num_devices=)")


# --------------------------------------------------------------------------------------------------
# The jitted step


def _watched(name: str) -> bool:
    return name == "loss" or name.startswith("loss/") or name.startswith("grad_norm/")


@functools.lru_cache(maxsize=16)
def make_train_step(spec: models_lib.ModelSpec, model_cfg, mesh, *, nan_guard: bool = True):
    """``step(state, halted, batch) -> (state, halted, metrics)``, jitted, the state buffers donated.

    Cached per (spec, config, mesh, guard), so a second `fit` in the same process does not recompile.

    ``halted`` ([] bool) is the guard's latch: once a watched metric is non-finite it stays True and
    every step returns its input state unchanged. The metrics of the step are returned either way.
    """
    repl, data_sh = _shardings(mesh)

    def step(state: TrainState, halted, batch):
        new_state, metrics = spec.train_step(model_cfg, state, batch, key=step_key(state))
        new_state = new_state.replace(step=state.step + 1)
        if nan_guard:
            watched = [jnp.all(jnp.isfinite(v)) for k, v in metrics.items() if _watched(k)]
            finite = jnp.stack(watched).all() if watched else jnp.asarray(True)
            halted = halted | ~finite
            new_state = jax.tree.map(lambda old, new: jnp.where(halted, old, new), state, new_state)
        return new_state, halted, metrics

    # The latch is not donated: the host reads it one step late.
    return jax.jit(step, donate_argnums=0, in_shardings=(repl, repl, data_sh),
                   out_shardings=(repl, repl, repl))


@functools.lru_cache(maxsize=16)
def make_eval_step(spec: models_lib.ModelSpec, model_cfg, mesh, *, with_vis_mask: bool = True):
    """``eval(state, batch) -> (prediction, per-example metrics)``, jitted; every metric is [B].

    Metrics: ``psnr, ssim`` against the target image (``tgt_image`` or ``image``); with a source depth
    and `nvs_jax.render.warp.visibility_mask`, SynSin's Vis / InVis variants; with a predicted and a
    ground-truth target depth, depth errors raw and after median scaling.
    """
    from nvs_jax import metrics as M

    repl, data_sh = _shardings(mesh)
    try:
        from nvs_jax.render.warp import visibility_mask
    except ImportError:  # the warp module is optional for models that need no Vis / InVis split
        visibility_mask = None

    def evaluate(state, batch):
        pred = spec.predict(model_cfg, state, batch)
        target = batch["tgt_image"] if "tgt_image" in batch else batch["image"]
        image = jnp.clip(pred["image"], 0.0, 1.0)
        vis = None
        if with_vis_mask and visibility_mask is not None and "src_depth" in batch and "tgt_from_src" in batch:
            size = target.shape[1:3]
            vis = jax.vmap(lambda d, k, t: visibility_mask(d, k, t, size))(
                batch["src_depth"], batch["intrinsics"], batch["tgt_from_src"])
        out = dict(M.image_metrics(image, target, vis))
        gt_depth = batch.get("tgt_depth", batch.get("depth"))
        if "depth" in pred and gt_depth is not None:
            for suffix, med in (("", False), ("_med", True)):
                e = M.depth_errors(pred["depth"], gt_depth, median_scaling=med)
                out.update({f"abs_rel{suffix}": e.abs_rel, f"rmse{suffix}": e.rmse, f"delta1{suffix}": e.delta1})
        return pred, out

    # Outputs replicated: every process of a multi-host run can read the whole batch's results.
    return jax.jit(evaluate, in_shardings=(repl, data_sh), out_shardings=(repl, repl))


def padded_batches(num_items: int, batch_size: int, limit: int | None = None):
    """Yield ``(indices [batch_size], count)`` covering items 0..n-1 in order; the last batch repeats its
    last item to keep shapes static (``count`` says how many rows are real)."""
    n = num_items if limit is None else min(num_items, limit)
    for start in range(0, n, batch_size):
        idx = np.arange(start, min(start + batch_size, n))
        count = idx.size
        yield np.concatenate([idx, np.full(batch_size - count, idx[-1])]), count


def evaluate_dataset(eval_fn, state, ds: Dataset, batch_size: int, mesh, *, limit: int | None = None,
                     keep_predictions: int = 0):
    """Run ``eval_fn`` over ``ds`` in order: ``(per-example {name: [N] float64}, first predictions, batch)``."""
    per: dict[str, list] = {"index": []}
    kept_pred, kept_batch = None, None
    for idx, count in padded_batches(len(ds), batch_size, limit):
        host = get_batch(ds, idx)
        pred, m = eval_fn(state, put_batch(host, mesh))
        per["index"].append(idx[:count])
        for k, v in m.items():
            per.setdefault(k, []).append(np.asarray(jax.device_get(v), np.float64)[:count])
        if keep_predictions and kept_pred is None:
            kept_pred = {k: np.asarray(jax.device_get(v))[:keep_predictions] for k, v in pred.items()}
            kept_batch = {k: v[:keep_predictions] for k, v in host.items()}
    return {k: np.concatenate(v) for k, v in per.items()}, kept_pred, kept_batch


# --------------------------------------------------------------------------------------------------
# Checkpoints


class Checkpoints:
    """The last ``keep`` checkpoints (``workdir/checkpoints``) and the best one (``workdir/best``).

    Orbax writes each step to a temporary directory and renames it when complete, so a run killed while
    saving leaves the previous checkpoints intact; a step that already exists is never overwritten.
    """

    def __init__(self, workdir, keep: int, *, read_only: bool = False):
        import orbax.checkpoint as ocp

        self._ocp = ocp
        root = Path(workdir).absolute()
        common = dict(enable_async_checkpointing=False, read_only=read_only, create=not read_only,
                      cleanup_tmp_directories=not read_only)
        self.last = ocp.CheckpointManager(root / "checkpoints",
                                          options=ocp.CheckpointManagerOptions(max_to_keep=keep, **common))
        self.best = ocp.CheckpointManager(root / "best", options=ocp.CheckpointManagerOptions(
            max_to_keep=1, best_fn=lambda m: m["value"], best_mode="max", **common))

    def latest_step(self) -> int | None:
        return self.last.latest_step()

    def save(self, state: TrainState) -> bool:
        step = int(jax.device_get(state.step))
        if step in self.last.all_steps():
            return False
        return self.last.save(step, args=self._ocp.args.StandardSave(state), force=True)

    def save_best(self, state: TrainState, value: float) -> bool:
        step = int(jax.device_get(state.step))
        if not math.isfinite(value) or step in self.best.all_steps():
            return False
        return self.best.save(step, args=self._ocp.args.StandardSave(state), metrics={"value": float(value)},
                              force=True)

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
        return mgr.restore(step, args=self._ocp.args.StandardRestore(abstract))

    def close(self):
        self.last.close()
        self.best.close()


@functools.lru_cache(maxsize=16)
def make_init(spec: models_lib.ModelSpec, model_cfg, mesh):
    """``init(batch, init_key, loop_key_data) -> TrainState``, jitted, the state replicated over ``mesh``."""
    repl, _ = _shardings(mesh)
    return jax.jit(lambda b, k, lk: spec.init(model_cfg, b, key=k).replace(key=lk), out_shardings=repl)


@functools.lru_cache(maxsize=16)
def make_predict(spec: models_lib.ModelSpec, model_cfg, mesh):
    """``predict(state, batch) -> prediction``, jitted (state replicated, batch sharded along B, output
    replicated)."""
    repl, data_sh = _shardings(mesh)
    return jax.jit(lambda s, b: spec.predict(model_cfg, s, b), in_shardings=(repl, data_sh), out_shardings=repl)


def _abstract_state(spec, model_cfg, batch, key, mesh) -> TrainState:
    """Shapes and dtypes of ``spec.init`` (by `jax.eval_shape`, nothing computed) with replicated shardings."""
    repl, _ = _shardings(mesh)
    shapes = jax.eval_shape(lambda b, k: spec.init(model_cfg, b, key=k), batch, key)
    return jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=repl), shapes)


def root_keys(seed: int):
    """``(init_key, loop_key data)`` of a run: one root key split once (typed `KEY_IMPL` key, [4] uint32)."""
    init_key, loop_key = jax.random.split(jax.random.key(seed, impl=KEY_IMPL))
    return init_key, jax.random.key_data(loop_key)


def step_key(state: TrainState):
    """The typed key of the step ``state`` is about to take: ``fold_in(loop key, state.step)``."""
    return jax.random.fold_in(jax.random.wrap_key_data(state.key, impl=KEY_IMPL), state.step)


# --------------------------------------------------------------------------------------------------
# Logging


def _depth_to_rgb(depth: np.ndarray) -> np.ndarray:
    """[B, H, W] depth -> [B, H, W, 3] viridis image, each map normalised over its own surface pixels."""
    from matplotlib import colormaps

    out = []
    for d in depth:
        valid = d > 0
        lo, hi = (float(d[valid].min()), float(d[valid].max())) if valid.any() else (0.0, 1.0)
        t = np.clip((d - lo) / max(hi - lo, 1e-8), 0, 1)
        rgb = colormaps["viridis"](t)[..., :3]
        out.append(np.where(valid[..., None], rgb, 0.0))
    return np.stack(out).astype(np.float32)


def image_grid(rows: Mapping[str, np.ndarray], pad: int = 2) -> np.ndarray:
    """Rows of ``[B, H, W, 3]`` images in [0, 1] (one row per entry, in order) -> one [rows·H, B·W, 3] uint8."""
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
    return (grid * 255 + 0.5).astype(np.uint8)


def visual_rows(batch: Mapping[str, np.ndarray], pred: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The rows of a sample grid: input / prediction / target / depth (those that exist)."""
    rows = {}
    if "src_image" in batch:
        rows["input"] = batch["src_image"]
    rows["prediction"] = pred["image"]
    rows["target"] = batch["tgt_image"] if "tgt_image" in batch else batch["image"]
    if "depth" in pred:
        rows["depth"] = _depth_to_rgb(np.asarray(pred["depth"]))
    gt = batch.get("tgt_depth", batch.get("depth"))
    if gt is not None and "depth" in pred:
        rows["gt depth"] = _depth_to_rgb(np.asarray(gt))
    return rows


def save_png(path: Path, image: np.ndarray) -> None:
    import imageio.v3 as iio

    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, iio.imwrite("<bytes>", image, extension=".png"))


class _Logger:
    """metrics.jsonl + TensorBoard + tqdm, on process 0 only."""

    def __init__(self, workdir: Path, start: int, total: int, progress: bool, tensorboard: bool):
        self.active = jax.process_index() == 0
        self.workdir = workdir
        if not self.active:
            return
        from tqdm.auto import tqdm

        path = workdir / "metrics.jsonl"
        if path.exists():  # drop what a killed run logged after its last checkpoint: it will be redone
            kept = [ln for ln in path.read_text().splitlines() if ln.strip() and json.loads(ln)["step"] <= start]
            atomic_write_bytes(path, ("".join(ln + "\n" for ln in kept)).encode())
        self.jsonl = open(path, "a")
        self.tb = None
        if tensorboard:
            from tensorboardX import SummaryWriter

            self.tb = SummaryWriter(str(workdir / "tb"), purge_step=start if start else None)
        self.bar = tqdm(total=total, initial=start, unit="step", dynamic_ncols=True, disable=not progress,
                        desc="train")

    def scalars(self, step: int, values: Mapping[str, float]):
        if not self.active:
            return
        rec = {"step": step, "time": time.time(), **{k: float(v) for k, v in values.items()}}
        self.jsonl.write(json.dumps(rec) + "\n")
        self.jsonl.flush()
        for k, v in values.items() if self.tb is not None else ():
            self.tb.add_scalar(k, float(v), step)
        if "loss" in values:
            self.bar.set_postfix(loss=f"{float(values['loss']):.4g}", refresh=False)

    def images(self, step: int, grid: np.ndarray):
        if not self.active:
            return
        save_png(self.workdir / "images" / f"step_{step:07d}.png", grid)
        if self.tb is not None:
            self.tb.add_image("samples", grid, step, dataformats="HWC")

    def advance(self):
        if self.active:
            self.bar.update(1)

    def close(self):
        if self.active:
            self.bar.close()
            self.jsonl.close()
            if self.tb is not None:
                self.tb.close()


# --------------------------------------------------------------------------------------------------
# Work dir


def prepare_workdir(workdir: Path, spec, preset, train_cfg: TrainConfig, model_cfg) -> None:
    """Refuse a work dir of another model or of a different config; write ``config.json`` otherwise."""
    workdir.mkdir(parents=True, exist_ok=True)
    new = config_to_dict(spec, preset, train_cfg, model_cfg)
    old = read_workdir_config(workdir)
    has_ckpt = (workdir / "checkpoints").exists() and any((workdir / "checkpoints").iterdir())
    if old is not None:
        if old.get("model") != spec.name:
            raise WorkdirError(f"{workdir} holds a run of model {old.get('model')!r}, not {spec.name!r}; "
                               "use another --workdir")
        if has_ckpt:
            diff = [f"model.{k}" for k in sorted(set(new["model_config"]) | set(old.get("model_config", {})))
                    if json.dumps(new["model_config"].get(k)) != json.dumps(old.get("model_config", {}).get(k))]
            diff += [f"train.{k}" for k in sorted(set(new["train"]) | set(old.get("train", {})))
                     if k not in RESUMABLE_KEYS
                     and json.dumps(new["train"].get(k)) != json.dumps(old.get("train", {}).get(k))]
            if diff:
                raise WorkdirError(f"{workdir} holds a checkpoint of a different config ({', '.join(diff)} differ); "
                                   "resume with the same config or use another --workdir")
    elif has_ckpt:
        raise WorkdirError(f"{workdir}/checkpoints exists but {CONFIG_FILE} does not; refusing to overwrite it")
    if jax.process_index() == 0:
        atomic_write_bytes(workdir / CONFIG_FILE, (json.dumps(new, indent=1) + "\n").encode())


def _data_record(ds: Dataset, data_path) -> dict:
    return {"path": None if data_path is None else str(Path(data_path).absolute()), "family": ds.family,
            "split": ds.meta.get("split"), "items": len(ds), "image_size": list(ds.image_size),
            "intrinsics": np.asarray(ds.intrinsics[0], np.float64).tolist(),
            "median_depth": (float(np.median(ds.depths[ds.depths > 0]))
                             if ds.depths is not None and np.any(ds.depths > 0) else None)}


# --------------------------------------------------------------------------------------------------
# fit


@dataclasses.dataclass
class FitResult:
    """What `fit` returns. ``seconds`` splits the loop's wall time: ``loop`` (all of it), and the parts
    spent in ``checkpoint`` saves, ``validation`` and ``images``."""

    state: TrainState
    workdir: Path
    start_step: int
    steps_per_second: float
    seconds: dict = dataclasses.field(default_factory=dict)


def fit(model, train_ds: Dataset, workdir, train_cfg: TrainConfig, model_cfg, *, val_ds: Dataset | None = None,
        preset: str | None = None, data_path=None, mesh=None) -> FitResult:
    """Train ``model`` (a name or `ModelSpec`) on ``train_ds`` into ``workdir``, resuming from its latest
    checkpoint. Validation on ``val_ds`` (when given) picks the best checkpoint.

    Raises `WorkdirError` for a work dir of another model or config, `DataFamilyError` for data the
    model cannot use, `ConfigError` for a batch size the mesh cannot split, and `NonFiniteError` (after
    saving ``workdir/debug/step_<s>``) when a loss term or gradient becomes non-finite.
    """
    spec = models_lib.get(model) if isinstance(model, str) else model
    workdir = Path(workdir)
    check_data(spec, train_ds, "training data")
    if val_ds is not None:
        check_data(spec, val_ds, "validation data")
    cfg = train_cfg
    mesh = make_mesh(cfg.num_devices) if mesh is None else mesh
    _check_batch_size(cfg.batch_size, mesh)
    prepare_workdir(workdir, spec, preset, cfg, model_cfg)
    if jax.process_index() == 0:
        atomic_write_bytes(workdir / DATA_FILE, (json.dumps(_data_record(train_ds, data_path), indent=1) + "\n")
                           .encode())

    def host_batch(step):
        return get_batch(train_ds, batch_indices(len(train_ds), cfg.batch_size, seed=cfg.seed, step=step))

    init_key, loop_key = root_keys(cfg.seed)
    first = put_batch(host_batch(0), mesh)
    abstract = _abstract_state(spec, model_cfg, first, init_key, mesh)
    ckpt = Checkpoints(workdir, cfg.keep)
    repl, _ = _shardings(mesh)
    if ckpt.latest_step() is not None:
        state = ckpt.restore(abstract)
    else:
        state = make_init(spec, model_cfg, mesh)(first, init_key, loop_key)
        ckpt.save(state)
    del first
    start = int(jax.device_get(state.step))
    if start >= cfg.steps:
        ckpt.close()
        return FitResult(state, workdir, start, 0.0)

    step_fn = make_train_step(spec, model_cfg, mesh, nan_guard=cfg.nan_guard)
    eval_fn = make_eval_step(spec, model_cfg, mesh) if (val_ds is not None or cfg.image_every) else None
    vis_ds = val_ds if val_ds is not None else train_ds
    log = _Logger(workdir, start, cfg.steps, cfg.progress, cfg.tensorboard)
    halted = jax.device_put(jnp.asarray(False), repl)
    pending = []  # (step, halted, metrics) of the steps dispatched since the last look at the latch
    t0, done = time.perf_counter(), 0
    spent = {"checkpoint": 0.0, "validation": 0.0, "images": 0.0}

    def check():
        # The latch keeps the state at the one before the first bad step, so looking late loses nothing;
        # that step's batch is gathered again (a pure function of the step).
        flags = jax.device_get([p[1] for p in pending])
        for (s, _, metrics), flag in zip(pending, flags):
            if bool(flag):
                _halt(workdir, spec, state, s, metrics, host_batch(s), ckpt, log)
        pending.clear()

    try:
        for s in range(start, cfg.steps):
            state, halted, metrics = step_fn(state, halted, put_batch(host_batch(s), mesh))
            pending.append((s, halted, metrics))
            if len(pending) > GUARD_LAG:
                check()
            n = s + 1
            log.advance()
            done += 1
            due = lambda every: every and n % every == 0  # noqa: E731
            if due(cfg.log_every) or n == cfg.steps:
                check()
                log.scalars(n, {k: v for k, v in jax.device_get(metrics).items() if np.ndim(v) == 0})
            if val_ds is not None and (due(cfg.eval_every) or n == cfg.steps):
                check()
                t = time.perf_counter()
                per, _, _ = evaluate_dataset(eval_fn, state, val_ds, cfg.batch_size, mesh,
                                             limit=cfg.eval_batches * cfg.batch_size or None)
                val = {f"val/{k}": _finite_mean(v) for k, v in per.items() if k != "index"}
                log.scalars(n, val)
                ckpt.save_best(state, val[f"val/{cfg.best_metric}"])
                spent["validation"] += time.perf_counter() - t
            if eval_fn is not None and (due(cfg.image_every) or (n == cfg.steps and cfg.image_every)):
                check()
                t = time.perf_counter()
                _, pred, batch = evaluate_dataset(eval_fn, state, vis_ds, cfg.batch_size, mesh,
                                                  limit=cfg.batch_size, keep_predictions=min(cfg.batch_size, 4))
                log.images(n, image_grid(visual_rows(batch, pred)))
                spent["images"] += time.perf_counter() - t
            if due(cfg.ckpt_every) or n == cfg.steps:
                check()
                t = time.perf_counter()
                ckpt.save(state)
                spent["checkpoint"] += time.perf_counter() - t
        check()
        jax.block_until_ready(state)
    finally:
        log.close()
        ckpt.close()
    loop = time.perf_counter() - t0
    return FitResult(state, workdir, start, done / max(loop, 1e-9), {"loop": loop, **spent})


def _finite_mean(v: np.ndarray) -> float:
    """Mean over the finite entries (NaN marks an empty mask, +inf a perfect PSNR); NaN if none."""
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else float("nan")


def _halt(workdir: Path, spec, state: TrainState, step: int, metrics, batch, ckpt: Checkpoints, log) -> None:
    """Save ``debug/step_<s>`` (the state before step s, its batch and metrics) and raise `NonFiniteError`."""
    import orbax.checkpoint as ocp

    values = {k: np.asarray(v).tolist() for k, v in jax.device_get(metrics).items()}
    bad = [k for k in values if _watched(k) and not np.all(np.isfinite(values[k]))]
    # Name the loss term first: a NaN gradient usually follows from it.
    term = next((k for k in bad if k.startswith("loss/")), None) or next(iter(bad), "loss")
    debug = workdir / "debug" / f"step_{step}"
    n = 1
    while debug.exists():
        debug, n = workdir / "debug" / f"step_{step}-{n}", n + 1
    if jax.process_index() == 0:
        debug.mkdir(parents=True)
        np.savez(debug / "batch.npz", **batch)
        (debug / "report.json").write_text(json.dumps(
            {"step": step, "term": term, "non_finite": bad, "metrics": values, "model": spec.name,
             "note": "state/ is the state before this step; rerun the step on batch.npz to reproduce"}, indent=1,
            default=str))
    ckptr = ocp.StandardCheckpointer()
    ckptr.save((debug / "state").absolute(), state)
    ckptr.wait_until_finished()
    value = values.get(term)
    raise NonFiniteError(f"non-finite {term} = {value} at step {step}; training stopped. The state before the step "
                         f"and its batch are in {debug}; checkpoints up to step {ckpt.latest_step()} are kept",
                         step=step, term=term, debug_dir=debug)


# --------------------------------------------------------------------------------------------------
# Loading a trained run


def load_run(workdir, model: str | None = None):
    """``(spec, train_cfg, model_cfg, config dict)`` of a work dir; `WorkdirError` when it has no run of
    ``model`` (when given)."""
    workdir = Path(workdir)
    d = read_workdir_config(workdir)
    if d is None:
        raise WorkdirError(f"{workdir}: no {CONFIG_FILE}; train a model there first (nvs-jax train)")
    if model is not None and d.get("model") != model:
        raise WorkdirError(f"{workdir} holds a run of model {d.get('model')!r}, not {model!r}")
    spec = models_lib.get(d["model"])
    train_cfg, model_cfg = config_from_dict(spec, d)
    return spec, train_cfg, model_cfg, d


def restore_state(spec, train_cfg: TrainConfig, model_cfg, workdir, example_batch: Mapping[str, np.ndarray], mesh,
                  which: str | int = "best") -> TrainState:
    """The state of a checkpoint (``"best"`` falls back to ``"latest"`` when no best one was saved)."""
    init_key, _ = root_keys(train_cfg.seed)
    abstract = _abstract_state(spec, model_cfg, put_batch(example_batch, mesh), init_key, mesh)
    ckpt = Checkpoints(workdir, train_cfg.keep, read_only=True)
    try:
        if which == "best" and ckpt.best.best_step() is None:
            which = "latest"
        return ckpt.restore(abstract, which)
    finally:
        ckpt.close()

