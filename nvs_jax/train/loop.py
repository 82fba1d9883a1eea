"""The jitted functions around a model and the loop that drives them: `fit`, evaluation over a split,
and loading a trained run back (`load_run`, `restore_state`, `score_run`).

What the trainer adds around a model's ``train_step`` is, in order:

1. the step key ``fold_in(state.key, state.step)``, the training fraction ``step / steps`` and the
   step counter (models never touch the counter);
2. a non-finite guard: when a watched metric (``loss``, ``loss/<term>``, ``grad_norm/<net>``) is NaN
   or ±inf, the step is discarded inside the jitted function (the state that comes out is the state
   that went in) and every later step is discarded too, so the host can look up to `GUARD_LAG` steps
   behind without stalling the device and still save exactly the state and batch of the bad step;
3. data parallelism (`nvs_jax.train.sharding`);
4. checkpoints: the last ``keep`` and the best by the evaluator's metric, in its direction;
5. logging (`nvs_jax.train.logging`).

Batches come from the model's batch function with indices from `nvs_jax.data.batch_indices` and a
NumPy generator seeded by (seed, step), and keys from (key, step), so a run resumed from step s
repeats exactly what an uninterrupted run does.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time
from pathlib import Path
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from nvs_jax import models as models_lib
from nvs_jax.data.dataset import Dataset, batch_indices, resize_dataset
from nvs_jax.train.checkpoints import (BATCH_SPEC_FILE, CONFIG_FILE, Checkpoints, CorruptCheckpointError, WorkdirError,
                                       check_workdir, example_batch, prepare_workdir, read_workdir_config,
                                       write_batch_spec, write_data_record)
from nvs_jax.train.config import ConfigError, TrainConfig, config_from_dict
from nvs_jax.train.logging import Logger, image_grid, visual_rows
from nvs_jax.train.sharding import check_batch_size, make_mesh, put_batch, shardings
from nvs_jax.train.state import TrainState, create_state, dtype_policy, root_keys, step_key

__all__ = ["DataFamilyError", "NonFiniteError", "FitResult", "Evaluation", "Scored", "check_data", "fit",
           "check_finite_config", "check_unlocked", "lock_workdir", "check_scene",
           "model_optimizers", "init_state", "step_function", "train_batch", "eval_batch", "strip_inputs", "make_init", "make_train_step",
           "make_eval_step", "make_predict", "padded_batches", "evaluate_dataset", "load_run", "restore_state",
           "score_run", "best_metric", "eval_batch_size", "GUARD_LAG"]

# How many dispatched steps the host may run ahead of its look at the non-finite latch.
GUARD_LAG = 8


class DataFamilyError(ValueError):
    """The data directory holds a dataset the model cannot train on."""


class NonFiniteError(RuntimeError):
    """A loss term or gradient norm became NaN or ±inf; ``step`` and ``term`` name it."""

    def __init__(self, message: str, *, step: int, term: str, debug_dir: Path | None):
        super().__init__(message)
        self.step, self.term, self.debug_dir = step, term, debug_dir


def _spec(model) -> models_lib.ModelSpec:
    return models_lib.get(model) if isinstance(model, str) else model


def check_data(spec: models_lib.ModelSpec, ds: Dataset, where: str = "data", *, batch_size: int | None = None) -> None:
    """`DataFamilyError` unless ``ds`` is a dataset ``spec`` trains on (its family, pairs if it needs them);
    with ``batch_size``, `ConfigError` unless ``ds`` holds at least one batch (the training data)."""
    fam = ds.family
    if fam != spec.family and fam not in spec.other_families and fam != "external":
        raise DataFamilyError(f"{where} holds a {fam!r} dataset; model {spec.name!r} needs a {spec.family!r} dataset "
                              f"(nvs-jax generate {spec.family} DIR)")
    if spec.needs_pairs and ds.pairs is None:
        raise DataFamilyError(f"{where} has no image pairs; model {spec.name!r} trains on (source, target) pairs "
                              f"of a {spec.family!r} dataset")
    if batch_size is not None and batch_size > len(ds):
        raise ConfigError(f"batch_size={batch_size} is larger than the {len(ds)} items of the {where}; lower "
                          "batch_size or generate more data")


def check_finite_config(train_cfg: TrainConfig, model_cfg) -> None:
    """`ConfigError` naming the first field of either config that holds a NaN or ±inf number (a range
    check such as ``lr > 0`` lets NaN through: every comparison with NaN is False)."""

    def bad(v) -> bool:
        if isinstance(v, bool):
            return False
        if isinstance(v, float):
            return not np.isfinite(v)
        if isinstance(v, (tuple, list)):
            return any(bad(x) for x in v)
        if isinstance(v, dict):
            return any(bad(x) for x in v.values())
        return False

    for cfg in (train_cfg, model_cfg):
        if not dataclasses.is_dataclass(cfg):
            continue
        for f in dataclasses.fields(cfg):
            value = getattr(cfg, f.name)
            if bad(value):
                raise ConfigError(f"{f.name}={value}: must be a finite number")


def _describe_scene(scene: dict) -> str:
    if "root" in scene:
        return f"{scene['root']}" + (f" (object {scene['object']!r})" if scene.get("object") else "")
    what = scene.get("object") or scene.get("category")
    return f"the generated {scene.get('family')} scene" + (f" {what!r}" if what else "") + f" of seed {scene.get('seed')}"


def check_scene(spec, workdir, ds: Dataset, where: str) -> None:
    """`DataFamilyError` when a per-scene model (family ``object``: its weights or grid belong to the one
    scene it was trained on) is asked to score another scene than ``data.json`` records. Runs that
    recorded no scene, and datasets whose scene is unknown, pass."""
    from nvs_jax.train.checkpoints import DATA_FILE, scene_of

    spec = _spec(spec)
    if spec.family != "object":
        return
    path = Path(workdir) / DATA_FILE
    try:
        trained = json.loads(path.read_text()).get("scene") if path.is_file() else None
    except (ValueError, AttributeError):
        raise WorkdirError(f"{path}: not valid JSON") from None
    now = scene_of(ds)
    if not trained or now is None or trained == now:
        return
    raise DataFamilyError(f"{where} holds {_describe_scene(now)}, but the {spec.name!r} run in {workdir} was trained on "
                          f"{_describe_scene(trained)}: a per-scene model scores only the scene it was trained on")


def _sized(ds: Dataset | None, image_size: int) -> Dataset | None:
    """``ds`` resized to ``image_size``² (0 or already that size: unchanged)."""
    if ds is None or not image_size or tuple(ds.image_size) == (image_size, image_size):
        return ds
    return resize_dataset(ds, (image_size, image_size))


# --------------------------------------------------------------------------------------------------
# Batches and the model's functions, jitted


@functools.lru_cache(maxsize=64)
def model_optimizers(spec: models_lib.ModelSpec, model_cfg) -> dict:
    """The model's optimizers, built once per (model, config) and shared by init and every step."""
    return dict(spec.optimizers(model_cfg))


def train_batch(spec, model_cfg, ds: Dataset, train_cfg: TrainConfig, step: int) -> dict[str, np.ndarray]:
    """The host batch of training step ``step``: a pure function of (seed, step)."""
    idx = batch_indices(len(ds), train_cfg.batch_size, seed=train_cfg.seed, step=step)
    return spec.batch(model_cfg, ds, idx, rng=np.random.default_rng([train_cfg.seed, 0, step]))


def eval_batch(spec, model_cfg, ds: Dataset, indices, seed: int = 0, sources: Dataset | None = None
               ) -> dict[str, np.ndarray]:
    """The host batch of evaluation items ``indices``: a pure function of (seed, first index).

    ``sources``: the training split, for a model whose spec sets ``eval_sources`` (its source views at
    evaluation are training views: ``spec.batch(..., source_ds=sources)``); ignored otherwise."""
    indices = np.asarray(indices, np.int64)
    rng = np.random.default_rng([seed, 1, int(indices[0])])
    if spec.eval_sources:
        if sources is None:
            raise ConfigError(f"model {spec.name!r} takes its source views from the training split at evaluation: "
                              "pass sources= (the training Dataset)")
        return spec.batch(model_cfg, ds, indices, rng=rng, source_ds=sources)
    return spec.batch(model_cfg, ds, indices, rng=rng)


def strip_inputs(spec: models_lib.ModelSpec, batch: Mapping) -> dict:
    """The part of ``batch`` that ``predict`` may see: the keys the model declares as its inputs."""
    return {k: batch[k] for k in spec.inputs if k in batch}


def _abstract_state(spec, model_cfg, batch, key, mesh) -> TrainState:
    """Shapes and dtypes of the initial state (by `jax.eval_shape`, nothing computed), replicated."""
    repl, _ = shardings(mesh)
    shapes = jax.eval_shape(lambda b, k: init_state(spec, model_cfg, b, k), batch, key)
    return jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=repl), shapes)


def init_state(spec, model_cfg, batch, key) -> TrainState:
    """The model's initial `TrainState` (step 0, placeholder loop key), not jitted: ``init`` under the
    dtype policy and the optimizer states of `model_optimizers`."""
    with dtype_policy():
        params, collections = spec.init(model_cfg, batch, key=key)
    return create_state(params, model_optimizers(spec, model_cfg), collections=collections)



def step_function(spec, model_cfg):
    """``step(state, batch, key, fraction=0.0) -> (state, metrics)``: the model's bare train step, not
    jitted, with the trainer's optimizers and dtype policy but no guard, counter or sharding — for
    benchmarks and tests that time or drive one step."""
    optimizers = model_optimizers(spec, model_cfg)

    def step(state, batch, key, fraction=0.0):
        with dtype_policy():
            return spec.train_step(model_cfg, state, batch, key=key, fraction=jnp.asarray(fraction, jnp.float32),
                                   optimizers=optimizers)

    return step


@functools.lru_cache(maxsize=16)
def make_init(spec: models_lib.ModelSpec, model_cfg, mesh):
    """``init(batch, init_key, loop_key_data) -> TrainState``, jitted, the state replicated over ``mesh``."""
    repl, _ = shardings(mesh)
    return jax.jit(lambda b, k, lk: init_state(spec, model_cfg, b, k).replace(key=lk), out_shardings=repl)


def _watched(name: str) -> bool:
    return name == "loss" or name.startswith("loss/") or name.startswith("grad_norm/")


def compiled_memory(compiled) -> dict | None:
    """XLA's buffer assignment of a compiled function (``jax.jit(f).lower(...).compile()``): its temporary,
    argument, output and aliased bytes; ``peak_bytes`` = temporaries + arguments + outputs, an upper
    bound, and ``live_bytes`` = ``peak_bytes`` − aliased bytes, the same without counting twice an output
    written into a donated argument's buffer. None when the backend does not report it. What every
    benchmark records as a step's memory."""
    try:
        m = compiled.memory_analysis()
    except Exception:  # not every backend reports it
        return None
    if m is None:
        return None
    out = {k: int(getattr(m, k)) for k in ("temp_size_in_bytes", "argument_size_in_bytes",
                                           "output_size_in_bytes", "alias_size_in_bytes")}
    out["peak_bytes"] = out["temp_size_in_bytes"] + out["argument_size_in_bytes"] + out["output_size_in_bytes"]
    out["live_bytes"] = out["peak_bytes"] - out["alias_size_in_bytes"]
    return out


@functools.lru_cache(maxsize=16)
def make_train_step(spec: models_lib.ModelSpec, model_cfg, mesh, *, nan_guard: bool = True):
    """``step(state, halted, batch, steps) -> (state, halted, metrics)``, jitted, the state buffers donated.

    ``steps`` ([] int32) is the schedule's length, so the model's ``fraction`` is ``state.step / steps``
    without a recompile when a resumed run is given more steps. Cached per (spec, config, mesh,
    guard), so a second `fit` in the same process does not recompile.

    ``halted`` ([] bool) is the guard's latch: once a watched metric is non-finite it stays True and
    every step returns its input state unchanged. The metrics of the step are returned either way.
    """
    repl, data_sh = shardings(mesh)
    optimizers = model_optimizers(spec, model_cfg)

    def step(state: TrainState, halted, batch, steps):
        fraction = state.step.astype(jnp.float32) / steps.astype(jnp.float32)
        with dtype_policy():
            new_state, metrics = spec.train_step(model_cfg, state, batch, key=step_key(state), fraction=fraction,
                                                 optimizers=optimizers)
        new_state = new_state.replace(step=state.step + 1)
        if nan_guard:
            watched = [jnp.all(jnp.isfinite(v)) for k, v in metrics.items() if _watched(k)]
            finite = jnp.stack(watched).all() if watched else jnp.asarray(True)
            halted = halted | ~finite
            new_state = jax.tree.map(lambda old, new: jnp.where(halted, old, new), state, new_state)
        return new_state, halted, metrics

    # The latch is not donated: the host reads it one step late.
    return jax.jit(step, donate_argnums=0, in_shardings=(repl, repl, data_sh, repl),
                   out_shardings=(repl, repl, repl))


@functools.lru_cache(maxsize=16)
@functools.lru_cache(maxsize=16)
def make_predict(spec: models_lib.ModelSpec, model_cfg, mesh):
    """``predict(state, batch) -> prediction``, jitted (state replicated, batch sharded along B, output
    replicated). Only the model's declared inputs of ``batch`` reach it. Cached like `make_eval_step`, so
    that predicting run after run of one config (a model fitted per scene) compiles once."""
    repl, data_sh = shardings(mesh)

    def predict(state, batch):
        with dtype_policy():
            return spec.predict(model_cfg, state, strip_inputs(spec, batch))

    return jax.jit(predict, in_shardings=(repl, data_sh), out_shardings=repl)


@functools.lru_cache(maxsize=16)
def make_eval_step(spec: models_lib.ModelSpec, model_cfg, mesh):
    """``eval(state, batch) -> (prediction, evaluator outputs)``, jitted. ``predict`` sees only the
    model's inputs; the evaluator's ``per_batch`` sees the whole batch, targets included."""
    repl, data_sh = shardings(mesh)
    evaluator = spec.evaluator(model_cfg)

    def evaluate(state, batch):
        with dtype_policy():
            pred = spec.predict(model_cfg, state, strip_inputs(spec, batch))
            return pred, evaluator.per_batch(batch, pred)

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


@dataclasses.dataclass
class Evaluation:
    """What `evaluate_dataset` returns: the evaluator's ``summary`` ({name: float}) and ``per_example``
    ({name: [N]}, with ``index``: the items scored), and the first ``keep_predictions`` predictions with
    their host batch (for sample grids)."""

    summary: dict
    per_example: dict
    predictions: dict | None
    batch: dict | None
    directions: dict


def evaluate_dataset(spec, model_cfg, state, ds: Dataset, batch_size: int, mesh, *, seed: int = 0,
                     limit: int | None = None, keep_predictions: int = 0, progress: bool = False,
                     sources: Dataset | None = None) -> Evaluation:
    """Score ``state`` on ``ds`` in order with the model's evaluator (``limit``: the first items only;
    ``sources``: the training split, see `eval_batch`)."""
    spec = _spec(spec)
    evaluator = spec.evaluator(model_cfg)
    eval_fn = make_eval_step(spec, model_cfg, mesh)
    acc = evaluator.init()
    index, kept_pred, kept_batch = [], None, None
    n = len(ds) if limit is None else min(len(ds), limit)
    bar = None
    if progress and jax.process_index() == 0:
        from tqdm.auto import tqdm

        bar = tqdm(total=n, unit="item", desc="evaluate", dynamic_ncols=True)
    for idx, count in padded_batches(len(ds), batch_size, limit):
        host = eval_batch(spec, model_cfg, ds, idx, seed, sources)
        pred, outputs = eval_fn(state, put_batch(host, mesh))
        outputs = {k: np.asarray(jax.device_get(v))[:count] for k, v in outputs.items()}
        acc = evaluator.update(acc, outputs, {k: v[:count] for k, v in host.items()})
        index.append(idx[:count])
        if keep_predictions and kept_pred is None:
            kept_pred = {k: np.asarray(jax.device_get(v))[:keep_predictions] for k, v in pred.items()}
            kept_batch = {k: v[:keep_predictions] for k, v in host.items()}
        if bar is not None:
            bar.update(count)
    if bar is not None:
        bar.close()
    summary, per = evaluator.result(acc)
    per = {"index": np.concatenate(index) if index else np.zeros(0, np.int64), **per}
    directions = {k: evaluator.directions[k] for k in summary if k in evaluator.directions}
    return Evaluation(dict(summary), per, kept_pred, kept_batch, directions)


def predict_dataset(workdir, ds: Dataset, *, checkpoint: str | int = "latest", sources: Dataset | None = None,
                    mesh=None) -> tuple[dict[str, np.ndarray], dict]:
    """Every prediction of the run in ``workdir`` on the items of ``ds`` (at the run's image size), in
    order, on the host: ``({"image": [N, H, W, 3], "depth": [N, H, W], ...}, info)`` with ``info``
    ``{"step", "seconds_per_item"}`` — the median wall time of a batch after the first (which compiles),
    divided by the batch size (the first batch's when there is only one). ``sources``: as in `score_run`."""
    import time

    spec, train_cfg, model_cfg, _ = load_run(workdir)
    ds = _sized(ds, train_cfg.image_size)
    check_data(spec, ds, "the data to predict")
    check_scene(spec, workdir, ds, "the data to predict")
    if spec.eval_sources:
        if sources is None:
            raise ConfigError(f"model {spec.name!r} takes its source views from the training split: pass sources=")
        sources = _sized(sources, train_cfg.image_size)
    mesh = make_mesh(0) if mesh is None else mesh
    bs = eval_batch_size(train_cfg, mesh)
    example = eval_batch(spec, model_cfg, ds, np.zeros(bs, np.int64), train_cfg.seed, sources)
    state = restore_state(spec, train_cfg, model_cfg, workdir, example, mesh, checkpoint)
    predict = make_predict(spec, model_cfg, mesh)
    parts, times = [], []
    for idx, count in padded_batches(len(ds), bs):
        host = eval_batch(spec, model_cfg, ds, idx, train_cfg.seed, sources)
        t0 = time.perf_counter()
        pred = jax.block_until_ready(predict(state, put_batch(host, mesh)))
        times.append((time.perf_counter() - t0) / bs)
        parts.append({k: np.asarray(jax.device_get(v))[:count] for k, v in pred.items()})
    out = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    per = float(np.median(times[1:] if len(times) > 1 else times))
    return out, {"step": int(jax.device_get(state.step)), "seconds_per_item": per}


def best_metric(spec, model_cfg, train_cfg: TrainConfig) -> tuple[str, str]:
    """(metric, direction) that picks the best checkpoint; `ConfigError` for a metric the model does not report."""
    evaluator = spec.evaluator(model_cfg)
    name = train_cfg.best_metric or evaluator.primary
    if name not in evaluator.directions:
        raise ConfigError(f"best_metric={name!r} is not a metric of model {spec.name!r}; "
                          f"choose from {', '.join(evaluator.directions)}")
    return name, evaluator.directions[name]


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
        preset: str | None = None, data_path=None, mesh=None, resume_from: int | None = None) -> FitResult:
    """Train ``model`` (a name or `ModelSpec`) on ``train_ds`` into ``workdir``, resuming from its latest
    checkpoint (or from checkpoint ``resume_from``, when the later ones are corrupt: they are moved to
    ``workdir/corrupt/``). Validation on ``val_ds`` (when given) picks the best checkpoint by the
    model's evaluator. Both datasets are resized to ``train_cfg.image_size`` when it is set.

    Everything is validated before the work dir is touched: every number of both configs is finite,
    the data's family, the batch size against the mesh and the data, the best metric, the work dir
    itself and the model's config against the data (the model's ``init`` is traced abstractly).
    Raises `WorkdirError`, `DataFamilyError`, `ConfigError` for those, and `NonFiniteError` (after
    saving ``workdir/debug/step_<s>``) when a loss term or gradient becomes non-finite.

    One training at a time per work dir: a second `fit` into a work dir whose lock a live process holds
    raises `WorkdirError` before writing anything. A run already at ``train_cfg.steps`` or beyond is
    returned as it is, its ``config.json`` unchanged (``FitResult.start_step >= steps``).
    """
    spec = _spec(model)
    workdir = Path(workdir)
    cfg = train_cfg
    check_finite_config(cfg, model_cfg)
    check_unlocked(workdir)
    check_data(spec, train_ds, f"training data {data_path}" if data_path is not None else "training data",
               batch_size=cfg.batch_size)
    if val_ds is not None:
        check_data(spec, val_ds, "validation data")
    train_ds, val_ds = _sized(train_ds, cfg.image_size), _sized(val_ds, cfg.image_size)
    if spec.configure is not None:  # what the data states about the model
        model_cfg = spec.configure(model_cfg, train_ds)
    mesh = make_mesh(cfg.num_devices) if mesh is None else mesh
    check_batch_size(cfg.batch_size, mesh)
    metric, direction = best_metric(spec, model_cfg, cfg)
    check_workdir(workdir, spec, preset, cfg, model_cfg)

    def host_batch(step):
        return train_batch(spec, model_cfg, train_ds, cfg, step)

    init_key, loop_key = root_keys(cfg.seed)
    first_host = host_batch(0)
    first = put_batch(first_host, mesh)
    try:  # traces the model on the data: a config the data cannot satisfy fails here, before any write
        abstract = _abstract_state(spec, model_cfg, first, init_key, mesh)
    except ValueError as e:
        raise ConfigError(f"model {spec.name!r}: {e}") from None
    lock = lock_workdir(workdir)  # one training per work dir, from here to the end of the run
    try:
        saved = _saved_steps(workdir)
        if saved and max(saved) >= cfg.steps and resume_from is None:
            # Nothing to train: the run is left exactly as it is (config.json included).
            ckpt = Checkpoints(workdir, cfg.keep)
            try:
                state = _restore_for_resume(ckpt, abstract, workdir, None)
            finally:
                ckpt.close()
            if not (workdir / BATCH_SPEC_FILE).is_file() and jax.process_index() == 0:
                write_batch_spec(workdir, first_host)  # a run from before it was recorded
            return FitResult(state, workdir, int(jax.device_get(state.step)), 0.0)
        prepare_workdir(workdir, spec, preset, cfg, model_cfg)
        write_data_record(workdir, train_ds, data_path)
        write_batch_spec(workdir, first_host)
        del first_host
        ckpt = Checkpoints(workdir, cfg.keep)
        if ckpt.latest_step() is not None:
            ckpt, state = _restore_for_resume(ckpt, abstract, workdir, resume_from, reopen=True)
        elif resume_from is not None:
            ckpt.close()
            raise WorkdirError(f"resume_from={resume_from}: {workdir} has no checkpoint to resume from")
        else:
            state = make_init(spec, model_cfg, mesh)(first, init_key, loop_key)
            ckpt.save(state)
        del first
        return _loop(spec, model_cfg, cfg, state, ckpt, workdir, mesh, train_ds, val_ds, host_batch, metric,
                     direction)
    finally:
        lock.release()


def lock_workdir(workdir: Path):
    """The work dir's lock (`nvs_jax.records_io.WorkdirLock`), taken on process 0; `WorkdirError` when
    another live training holds it. Taking over the lock of a process that died is said on stderr."""
    import sys

    from nvs_jax.records_io import LockedError, WorkdirLock

    lock = WorkdirLock(workdir)
    if jax.process_index() != 0:
        return lock  # unlocked: release() is a no-op
    try:
        lock.acquire()
    except LockedError as e:
        raise WorkdirError(str(e)) from None
    if lock.taken_over is not None:
        print(f"{workdir}: took over the lock of process {lock.taken_over.get('pid', '?')}, which is no longer "
              "running (a training that was killed)", file=sys.stderr)
    return lock


def check_unlocked(workdir) -> None:
    """`WorkdirError` when a live training holds the work dir's lock (nothing is created or taken)."""
    from nvs_jax.records_io import LockedError, WorkdirLock

    if jax.process_index() != 0 or not Path(workdir).is_dir():
        return
    try:
        WorkdirLock(workdir).check()
    except LockedError as e:
        raise WorkdirError(str(e)) from None


def _saved_steps(workdir: Path) -> list[int]:
    """The steps of the finished checkpoints in ``workdir/checkpoints`` (orbax renames each when complete)."""
    d = workdir / "checkpoints"
    return sorted(int(p.name) for p in d.iterdir() if p.name.isdigit() and p.is_dir()) if d.is_dir() else []


CORRUPT_DIR = "corrupt"


def _restore_for_resume(ckpt: Checkpoints, abstract, workdir: Path, resume_from: int | None, *, reopen=False):
    """The state to resume from: the latest checkpoint, or ``resume_from``.

    A latest checkpoint that cannot be read (files a kill or a full disk cut short) raises `WorkdirError`
    naming it and the newest intact one. ``resume_from=S`` restores checkpoint S and moves the later
    ones to ``workdir/corrupt/`` (kept, out of the run's way), so the run saves its steps anew. With
    ``reopen``, returns ``(ckpt, state)``: the manager reopened when checkpoints were moved.
    """
    steps = sorted(ckpt.last.all_steps())
    where = workdir / "checkpoints"
    if resume_from is not None:
        if resume_from not in steps:
            ckpt.close()
            raise WorkdirError(f"resume_from={resume_from}: no checkpoint at that step in {where}; saved: {steps}")
        try:
            state = ckpt.restore(abstract, resume_from)
        except CorruptCheckpointError:
            ckpt.close()
            raise
        later = [s for s in steps if s > resume_from]
        if later:
            ckpt.close()
            aside = workdir / CORRUPT_DIR
            aside.mkdir(exist_ok=True)
            for s in later:
                dst, n = aside / f"checkpoint_{s}", 1
                while dst.exists():
                    dst, n = aside / f"checkpoint_{s}-{n}", n + 1
                (where / str(s)).rename(dst)
            import sys

            print(f"resuming from checkpoint {resume_from}; moved checkpoint(s) {later} to {aside}", file=sys.stderr)
            ckpt = Checkpoints(workdir, ckpt.keep)
        return (ckpt, state) if reopen else state
    try:
        state = ckpt.restore(abstract, "latest")
    except CorruptCheckpointError as e:
        intact = None
        for s in reversed(steps[:-1]):
            try:
                ckpt.restore(abstract, s)
            except CorruptCheckpointError:
                continue
            intact = s
            break
        ckpt.close()
        hint = (f"checkpoint {intact} is intact: resume from it with --resume-from {intact} (resume_from={intact}; "
                f"the later checkpoints are then moved to {workdir / CORRUPT_DIR})") if intact is not None else \
            "no earlier checkpoint is intact"
        raise WorkdirError(f"{e}; {hint}") from None
    return (ckpt, state) if reopen else state


def _loop(spec, model_cfg, cfg: TrainConfig, state, ckpt: Checkpoints, workdir: Path, mesh, train_ds, val_ds,
          host_batch, metric: str, direction: str) -> FitResult:
    """The training loop of `fit` from ``state`` to ``cfg.steps`` (the work dir locked and prepared)."""
    repl, _ = shardings(mesh)
    start = int(jax.device_get(state.step))
    if start >= cfg.steps:
        ckpt.close()
        return FitResult(state, workdir, start, 0.0)

    step_fn = make_train_step(spec, model_cfg, mesh, nan_guard=cfg.nan_guard)
    steps = jax.device_put(jnp.asarray(cfg.steps, jnp.int32), repl)
    vis_ds = val_ds if val_ds is not None else train_ds
    try:
        log = Logger(workdir, start, cfg.steps, cfg.progress, cfg.tensorboard)
    except BaseException:
        ckpt.close()
        raise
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
            state, halted, metrics = step_fn(state, halted, put_batch(host_batch(s), mesh), steps)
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
                ev = evaluate_dataset(spec, model_cfg, state, val_ds, cfg.batch_size, mesh, seed=cfg.seed,
                                      limit=cfg.eval_batches * cfg.batch_size or None, sources=train_ds)
                log.scalars(n, {f"val/{k}": v for k, v in ev.summary.items()})
                ckpt.save_best(state, ev.summary.get(metric, float("nan")), direction)
                if cfg.train_eval:
                    ev = evaluate_dataset(spec, model_cfg, state, train_ds, cfg.batch_size, mesh, seed=cfg.seed,
                                          limit=cfg.eval_batches * cfg.batch_size or None, sources=train_ds)
                    log.scalars(n, {f"train/{k}": v for k, v in ev.summary.items()})
                spent["validation"] += time.perf_counter() - t
            if cfg.image_every and (due(cfg.image_every) or n == cfg.steps):
                check()
                t = time.perf_counter()
                ev = evaluate_dataset(spec, model_cfg, state, vis_ds, cfg.batch_size, mesh, seed=cfg.seed,
                                      limit=cfg.batch_size, keep_predictions=min(cfg.batch_size, 4), sources=train_ds)
                log.images(n, image_grid(visual_rows(ev.batch, ev.predictions)))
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
    train_cfg, model_cfg = config_from_dict(spec, d, str(workdir / CONFIG_FILE))
    return spec, train_cfg, model_cfg, d


def restore_state(spec, train_cfg: TrainConfig, model_cfg, workdir, example: Mapping[str, np.ndarray] | None, mesh,
                  which: str | int = "best") -> TrainState:
    """The state of a checkpoint (``"best"`` falls back to ``"latest"`` when no best one was saved).

    ``example`` is a host batch the model's ``init`` is traced on for the state's shapes (nothing is
    computed); None takes zeros shaped like the run's own training batch (``batch_spec.json``).
    """
    spec = _spec(spec)
    init_key, _ = root_keys(train_cfg.seed)
    if example is None:
        example = example_batch(workdir, eval_batch_size(train_cfg, mesh))
    abstract = _abstract_state(spec, model_cfg, put_batch(example, mesh), init_key, mesh)
    ckpt = Checkpoints(workdir, train_cfg.keep, read_only=True)
    try:
        if which == "best" and ckpt.best.best_step() is None:
            which = "latest"
        return ckpt.restore(abstract, which)
    finally:
        ckpt.close()


@dataclasses.dataclass
class Scored:
    """What `score_run` returns: the `Evaluation`, the step and checkpoint scored, and the run."""

    evaluation: Evaluation
    step: int
    checkpoint: str
    spec: Any
    train_cfg: TrainConfig
    model_cfg: Any
    stored: dict
    dataset: Dataset
    state: TrainState


def eval_batch_size(train_cfg: TrainConfig, mesh) -> int:
    """The run's batch size rounded up to a multiple of the mesh (evaluation pads the last batch)."""
    return -(-train_cfg.batch_size // mesh.size) * mesh.size


def score_run(workdir, data, split: str = "test", *, model: str | None = None, checkpoint: str | int = "best",
              limit: int | None = None, keep_predictions: int = 8, progress: bool = False, mesh=None,
              sources: Dataset | None = None) -> Scored:
    """Load the run in ``workdir``, restore a checkpoint (``"best"``, ``"latest"`` or a step) and score it
    on ``split`` of ``data`` (a dataset directory, or a `Dataset`) at the run's image size.

    A model whose spec sets ``eval_sources`` takes its source views from the training split: ``sources``
    (a `Dataset`), by default the ``train`` split of ``data`` when ``data`` is a directory.

    The one path from a work dir to numbers: ``nvs-jax evaluate``, the experiments and the tests use it.
    """
    from nvs_jax.data import load_dataset

    spec, train_cfg, model_cfg, stored = load_run(workdir, model)
    if isinstance(data, Dataset):
        ds = _sized(data, train_cfg.image_size)
        where = f"the {split} data"
    else:
        ds = load_dataset(data, split, image_size=train_cfg.image_size or None)
        where = str(data)
    check_data(spec, ds, where)
    check_scene(spec, workdir, ds, where)
    if limit is not None and limit < 1:
        raise ConfigError(f"limit must be >= 1, got {limit}")
    if spec.eval_sources:
        if sources is None and isinstance(data, Dataset):
            raise ConfigError(f"model {spec.name!r} takes its source views from the training split: pass sources= "
                              "with data given as a Dataset")
        sources = _sized(sources, train_cfg.image_size) if sources is not None else \
            load_dataset(data, "train", image_size=train_cfg.image_size or None)
    else:
        sources = None
    mesh = make_mesh(0) if mesh is None else mesh
    bs = eval_batch_size(train_cfg, mesh)
    example = eval_batch(spec, model_cfg, ds, np.zeros(bs, np.int64), train_cfg.seed, sources)
    state = restore_state(spec, train_cfg, model_cfg, workdir, example, mesh, checkpoint)
    ev = evaluate_dataset(spec, model_cfg, state, ds, bs, mesh, seed=train_cfg.seed, limit=limit,
                          keep_predictions=keep_predictions, progress=progress, sources=sources)
    return Scored(ev, int(jax.device_get(state.step)), str(checkpoint), spec, train_cfg, model_cfg, stored, ds, state)
