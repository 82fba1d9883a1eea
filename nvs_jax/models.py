"""The model registry and the interface between a model and the shared trainer.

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
`get` imports the known model modules on first use, so ``get("synsin")`` works without importing
`nvs_jax.synsin` first. ``docs/architecture.md`` shows how to add a model.
"""

from __future__ import annotations

import dataclasses
import importlib
from typing import Any, Callable, Mapping

__all__ = ["ModelSpec", "UnknownModelError", "register", "get", "names", "default_batch", "default_evaluator",
           "MODEL_MODULES"]

# Modules that define models, imported by `get` / `names` (a module that does not exist yet is skipped).
MODEL_MODULES = ("nvs_jax.baselines", "nvs_jax.synsin", "nvs_jax.deepvoxels", "nvs_jax.deepvoxels_baselines",
                 "nvs_jax.rgbdgan")

_REGISTRY: dict[str, "ModelSpec"] = {}


class UnknownModelError(ValueError):
    """A model name that no module registers. The message lists the registered names."""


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


def register(spec: ModelSpec, *, replace: bool = False) -> ModelSpec:
    """Add ``spec`` to the registry under ``spec.name``; registering a taken name needs ``replace=True``."""
    if not isinstance(spec, ModelSpec):
        raise ValueError(f"spec must be a ModelSpec, got {type(spec).__name__}")
    if spec.name in _REGISTRY and not replace and _REGISTRY[spec.name] is not spec:
        raise ValueError(f"a model named {spec.name!r} is already registered")
    _REGISTRY[spec.name] = spec
    return spec


def _import_models(until: str | None = None) -> None:
    """Import the model modules in order (all of them, or until ``until`` is registered)."""
    for mod in MODEL_MODULES:
        if until is not None and until in _REGISTRY:
            return
        try:
            importlib.import_module(mod)
        except ModuleNotFoundError as e:  # a paper model not written yet; any other missing import is a bug
            if e.name != mod:
                raise


def names() -> list[str]:
    """Sorted names of every registered model."""
    _import_models()
    return sorted(_REGISTRY)


def get(name: str) -> ModelSpec:
    """The `ModelSpec` registered as ``name``; `UnknownModelError` lists the known names otherwise."""
    if name not in _REGISTRY:
        _import_models(until=name)
    if name not in _REGISTRY:
        raise UnknownModelError(f"unknown model {name!r}; known models: {', '.join(sorted(_REGISTRY)) or 'none'}")
    return _REGISTRY[name]
