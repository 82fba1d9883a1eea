"""The interface between a model and the shared trainer: what a model module imports to build itself.

A model is a `ModelSpec` — a handful of pure functions and a frozen config dataclass — registered under
a name. There is no base class and there are no hooks: the trainer (`nvs_jax.train`), ``nvs-jax
evaluate`` and ``nvs-jax render`` call exactly these functions, all traceable by `jax.jit` and batched
over the leading batch axis B:

* ``batch(config, dataset, indices [B], *, rng) -> {name: [B, ...] NumPy array}`` — host side. Builds
  the batch of items ``indices`` of a `nvs_jax.data.Dataset`; ``rng`` (a NumPy generator) is a pure
  function of (seed, step) in training and of (seed, first index) in evaluation, so batches are
  reproducible and a resumed run sees what an uninterrupted one saw. Default: `nvs_jax.data.get_batch`
  (pairs for pair datasets, frames otherwise).
* ``init(config, batch, *, key) -> (params, collections)`` — ``params`` is ``{network: parameters}``
  (networks without an optimizer too: an EMA copy, a frozen net), ``collections`` is
  ``{network: {collection: pytree}}`` (batch statistics, a persistent voxel grid).
* ``optimizers(config) -> {network: optax transformation}`` — declared once; the trainer builds the
  optimizer states from it and hands the same mapping to every step.
* ``train_step(config, state, batch, *, key, fraction, optimizers) -> (state, metrics)`` — ``key`` is
  ``fold_in(run key, step)``; ``fraction`` ([] float32) is the share of the schedule done before this
  step (``step / steps``), for warm-ups; ``state.step`` is advanced by the trainer. ``metrics`` maps
  names to scalars; ``loss``, ``loss/<term>`` and ``grad_norm/<network>`` are watched by the
  non-finite guard.
* ``predict(config, state, inputs) -> {"image": [B, H, W, 3], "depth": [B, H, W] (optional)}`` —
  ``inputs`` holds only the batch keys listed in ``inputs``: the evaluator and the renderer strip
  everything else (the targets above all), so a model cannot read the answer.
* ``evaluator(config) -> nvs_jax.evaluation.Evaluator`` — what is measured on a split, accumulated
  over it, with each metric's direction (the best checkpoint honours it).

The trainer traces every one of these under one dtype-promotion policy (`nvs_jax.train.dtype_policy`);
models do not set their own. The paper models register themselves when their module is imported;
the registry (`nvs_jax.models`) imports the known model modules on first use. Beside the spec this
module holds what a model needs to write its step: the state pytree (`TrainState`), `apply_gradients`,
the shared schedules its presets take (`schedule`), the key implementation (`KEY_IMPL`) and the dtype
policy. A model module imports this module, never `nvs_jax.train` nor `nvs_jax.models`: the trainer
sits above the models and the arrows point one way (``tests/test_layers.py``). ``docs/architecture.md``
shows how to add a model.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Mapping

import flax
import jax
import optax

__all__ = ["ModelSpec", "register", "TrainState", "apply_gradients", "schedule", "SCHEDULES", "KEY_IMPL",
           "DTYPE_PROMOTION", "dtype_policy", "ConfigError", "default_batch", "default_evaluator"]

# name -> spec, filled by `register` when a model module is imported; `nvs_jax.models` looks names up.
REGISTRY: dict[str, "ModelSpec"] = {}


class ConfigError(ValueError):
    """An unknown preset, an unknown config key or a value that does not parse or is out of range."""


# XLA's RngBitGenerator: initialising a small network with it compiles ~8x faster on CPU than with
# threefry (6.5 s vs 50.7 s for the smoke Im2Im on a loaded 2-core machine). Its stream is fixed for a
# given backend, which is all exact resumption needs; it may differ between backends.
KEY_IMPL = "rbg"
# The dtype-promotion rules every model function is traced under (`dtype_policy`). Models do not set
# their own: flax and optax mix Python scalars, int32 step counts and float32 arrays in ways JAX's
# "strict" mode (which the test suite turns on globally to catch silent promotion in the shared ops)
# rejects.
DTYPE_PROMOTION = "standard"


def dtype_policy():
    """The context under which the trainer traces ``init``, ``train_step``, ``predict`` and evaluators."""
    return jax.numpy_dtype_promotion(DTYPE_PROMOTION)


@flax.struct.dataclass
class TrainState:
    """The whole of a run's mutable state, one pytree (checkpointed as it is).

    step:        [] int32, steps completed.
    key:         [4] uint32 data of the run's loop key (`KEY_IMPL`); the key of step s is
                 ``fold_in(key, s)`` (`step_key`).
    params:      {network name: parameters}. A network may have no optimizer: an EMA copy of a
                 generator, a frozen feature network.
    opt_state:   {network name: optax state} for the networks that have an optimizer (a GAN has two).
    collections: {network name: {collection name: pytree}} — everything else a model carries from step
                 to step: flax mutable collections (``batch_stats``, spectral-norm vectors), a
                 persistent voxel grid. Not touched by any optimizer.
    """

    step: jax.Array
    key: jax.Array
    params: dict
    opt_state: dict
    collections: dict


def apply_gradients(state: TrainState, grads: Mapping, optimizers: Mapping[str, optax.GradientTransformation],
                    *, collections: Mapping | None = None) -> tuple[TrainState, dict]:
    """Update the networks named in ``grads`` with their optimizers; replace the collections named in
    ``collections`` (``{network: {collection: pytree}}``, merged per network).

    Returns the new state and ``{"grad_norm/<net>": global norm}`` for the non-finite guard and logs.
    Networks missing from ``grads`` are left as they are (a GAN updates D and G in separate calls).
    """
    params, opt_state, norms = dict(state.params), dict(state.opt_state), {}
    for name, g in grads.items():
        if name not in optimizers:
            raise ValueError(f"gradients for network {name!r}, which has no optimizer (optimizers: {sorted(optimizers)})")
        with dtype_policy():
            updates, opt_state[name] = optimizers[name].update(g, state.opt_state[name], state.params[name])
        params[name] = optax.apply_updates(state.params[name], updates)
        norms[f"grad_norm/{name}"] = optax.tree.norm(g)
    new_cols = {n: dict(c) for n, c in state.collections.items()}
    for net, cols in (collections or {}).items():
        new_cols.setdefault(net, {}).update(cols)
    return state.replace(params=params, opt_state=opt_state, collections=new_cols), norms


# One schedule per preset and data family: every model compared in one table trains with the same
# batch size, step count and intervals (a table that departs from this says so). ``paper`` is each
# paper's own schedule (SynSin: batch 32, 50k iterations at 256²).
SCHEDULES: dict[str, dict[str, dict[str, Any]]] = {
    "room": {
        "smoke": dict(steps=3, batch_size=2, log_every=1, image_every=2, ckpt_every=2, eval_every=2,
                      eval_batches=1, keep=2),
        # 1,000 steps at 64², batch 4 (SynSin: about 0.5 s a step on an idle 2-core machine)
        "cpu": dict(steps=1000, batch_size=4, log_every=25, image_every=250, ckpt_every=250, eval_every=250,
                    eval_batches=4),
        "paper": dict(steps=50000, batch_size=32, image_size=256, log_every=100, image_every=2000,
                      ckpt_every=2000, eval_every=2000, eval_batches=16),
        # one GPU: the paper's resolution, a quarter of its batch, a fifth of its steps
        "gpu": dict(steps=10000, batch_size=8, image_size=256, log_every=100, image_every=1000, ckpt_every=1000,
                    eval_every=1000, eval_batches=8),
    },
    # DeepVoxels and its baselines: one model per scene, batch 1 (the official code). Their networks are
    # built for one image size, so it is a field of their configs (16², 64², the paper's 512²), not of
    # the schedule: the trainer takes it from there.
    "object": {
        "smoke": dict(steps=3, batch_size=1, log_every=1, image_every=2, ckpt_every=2, eval_every=2, eval_batches=2,
                      keep=2),
        "cpu": dict(steps=2000, batch_size=1, log_every=50, image_every=500, ckpt_every=500, eval_every=500,
                    eval_batches=8),
        "paper": dict(steps=190000, batch_size=1, log_every=100, image_every=5000, ckpt_every=5000, eval_every=5000,
                      eval_batches=16),
    },
    # RGBD-GAN: unconditional generation of one category, batch 32 in the paper; the image size is a field
    # of its config (16², 32², the paper's 128²).
    "category": {
        "smoke": dict(steps=3, batch_size=4, log_every=1, image_every=2, ckpt_every=2, eval_every=2, eval_batches=1,
                      keep=2),
        "cpu": dict(steps=3000, batch_size=16, log_every=50, image_every=500, ckpt_every=500, eval_every=500,
                    eval_batches=4),
        "paper": dict(steps=300000, batch_size=32, log_every=100, image_every=5000, ckpt_every=5000, eval_every=5000,
                      eval_batches=16),
    },
}


def schedule(family: str, preset: str) -> dict[str, Any]:
    """A copy of the shared schedule (`TrainConfig` overrides) of ``preset`` for models of ``family``."""
    try:
        return dict(SCHEDULES[family][preset])
    except KeyError:
        raise ConfigError(f"no shared schedule for preset {preset!r} of family {family!r}") from None


def default_batch(config, ds, indices, *, rng):
    """Today's pairs / frames (`nvs_jax.data.get_batch`); ``config`` and ``rng`` are not used."""
    from nvs_jax.data.dataset import get_batch

    del config, rng
    return get_batch(ds, indices)


def default_evaluator(config):
    """PSNR / SSIM against the target and depth errors where the model predicts depth."""
    from nvs_jax import evaluation

    del config
    return evaluation.view_synthesis_evaluator(vis_masks=False)


@dataclasses.dataclass(frozen=True, eq=False)  # hashed by identity: the trainer caches jitted steps per spec
class ModelSpec:
    """Everything the shared machinery needs to train, score and render one model (see the module
    docstring for the functions' signatures).

    Attributes:
      name:        registry name (``nvs-jax train NAME``).
      family:      data family it trains on: ``"room"`` (pairs), ``"object"`` (posed views of one
                   scene) or ``"category"`` (single views of many instances).
      other_families: further families whose data it reads as it reads its own (SynSin: a ``category``
                   dataset generated with several views per instance holds pairs of one car, as a
                   ``room`` dataset holds pairs of one room).
      config:      the frozen dataclass of its hyperparameters.
      presets:     ``{"smoke" | "cpu" | "paper" | ...: (train overrides dict, model config)}`` — the
                   dict holds `nvs_jax.train.TrainConfig` fields that differ from its defaults.
      init, optimizers, train_step, predict: see the module docstring.
      inputs:      the batch keys ``predict`` may see.
      batch:       the batch function (default `default_batch`).
      evaluator:   ``config -> Evaluator`` (default `default_evaluator`).
      needs_pairs: the model reads pair batches (``src_*``, ``tgt_*``, ``tgt_from_src``).
      configure:   ``(config, train_ds) -> config``, applied by `nvs_jax.train.fit` before anything else:
                   what the training data states about the model (DeepVoxels: the grid of an
                   official-layout dataset); the run's config.json holds the result.
      eval_sources: at evaluation the model's source views come from the *training* split (a per-scene
                   model conditioned on a nearby known view): ``batch`` is then called with
                   ``source_ds=`` the training split (`nvs_jax.train.eval_batch`).
      description: one line for ``nvs-jax train --help`` and reports.
    """

    name: str
    family: str
    config: type
    presets: Mapping[str, tuple[Mapping[str, Any], Any]]
    init: Callable
    train_step: Callable
    predict: Callable
    optimizers: Callable = lambda config: {}
    inputs: tuple[str, ...] = ()
    batch: Callable = default_batch
    evaluator: Callable = default_evaluator
    needs_pairs: bool = False
    other_families: tuple[str, ...] = ()
    eval_sources: bool = False
    configure: Callable | None = None
    description: str = ""

    def __post_init__(self):
        if not dataclasses.is_dataclass(self.config):
            raise ValueError(f"config of model {self.name!r} must be a dataclass, got {self.config!r}")
        if isinstance(self.inputs, str) or not all(isinstance(k, str) for k in self.inputs):
            raise ValueError(f"inputs of model {self.name!r} must be a tuple of batch keys, got {self.inputs!r}")
        object.__setattr__(self, "inputs", tuple(self.inputs))
        for preset, (overrides, cfg) in self.presets.items():
            if not isinstance(cfg, self.config):
                raise ValueError(f"preset {preset!r} of model {self.name!r} is a {type(cfg).__name__}, "
                                 f"not a {self.config.__name__}")
            if not isinstance(overrides, Mapping):
                raise ValueError(f"preset {preset!r} of model {self.name!r}: train overrides must be a mapping")
            if "image_size" in overrides and hasattr(cfg, "image_size"):  # one fact, held by the model config
                raise ValueError(f"preset {preset!r} of model {self.name!r}: image_size is a field of "
                                 f"{self.config.__name__}; the train overrides must not set it again")


def register(spec: ModelSpec, *, replace: bool = False) -> ModelSpec:
    """Add ``spec`` to the registry under ``spec.name``; registering a taken name needs ``replace=True``."""
    if not isinstance(spec, ModelSpec):
        raise ValueError(f"spec must be a ModelSpec, got {type(spec).__name__}")
    if spec.name in REGISTRY and not replace and REGISTRY[spec.name] is not spec:
        raise ValueError(f"a model named {spec.name!r} is already registered")
    REGISTRY[spec.name] = spec
    return spec
