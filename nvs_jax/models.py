"""The model registry: what the shared trainer, `nvs-jax evaluate` and `nvs-jax render` need of a model.

A model is a `ModelSpec` — a handful of pure functions and a config dataclass — registered under a
name. There is no base class and there are no hooks: the trainer calls exactly these functions,

* ``init(config, batch, *, key) -> TrainState``             (`nvs_jax.train.create_state` builds it)
* ``train_step(config, state, batch, *, key) -> (state, metrics)``
* ``predict(config, state, batch) -> {"image": [B, H, W, 3], "depth": [B, H, W] (optional)}``

all batched over the leading batch axis B of ``batch`` (the dicts of `nvs_jax.data.get_batch`), all
traceable by `jax.jit`. ``config`` is the model's frozen config dataclass (hashable, so the trainer
passes it as a static argument). The trainer owns the step counter and the keys: ``key`` is
``fold_in(state.key, state.step)``, and ``state.step`` is advanced by the trainer, not by
``train_step``. ``metrics`` maps names to scalars; the names ``loss``, ``loss/<term>`` and
``grad_norm/<network>`` are watched by the non-finite guard.

The paper models register themselves when their module is imported; `get` imports the known model
modules on first use, so ``get("synsin")`` works without importing `nvs_jax.synsin` first.
"""

from __future__ import annotations

import dataclasses
import importlib
from typing import Any, Callable, Mapping

__all__ = ["ModelSpec", "UnknownModelError", "register", "get", "names", "MODEL_MODULES"]

# Modules that define models, imported by `get` / `names` (a module that does not exist yet is skipped).
MODEL_MODULES = ("nvs_jax.baselines", "nvs_jax.synsin", "nvs_jax.deepvoxels", "nvs_jax.rgbdgan")

_REGISTRY: dict[str, "ModelSpec"] = {}


class UnknownModelError(ValueError):
    """A model name that no module registers. The message lists the registered names."""


@dataclasses.dataclass(frozen=True, eq=False)  # hashed by identity: the trainer caches jitted steps per spec
class ModelSpec:
    """Everything the shared machinery needs to train, score and render one model.

    Attributes:
      name:        registry name (``nvs-jax train NAME``).
      family:      data family it trains on: ``"room"`` (pairs), ``"object"`` (posed views of one
                   scene) or ``"category"`` (single views of many instances).
      config:      the frozen dataclass of its hyperparameters.
      presets:     ``{"smoke" | "cpu" | "paper" | ...: (train overrides dict, model config)}`` — the
                   dict holds `nvs_jax.train.TrainConfig` fields that differ from its defaults.
      init, train_step, predict: see the module docstring.
      needs_pairs: the model reads pair batches (``src_*``, ``tgt_*``, ``tgt_from_src``).
      description: one line for ``nvs-jax train --help`` and reports.
    """

    name: str
    family: str
    config: type
    presets: Mapping[str, tuple[Mapping[str, Any], Any]]
    init: Callable
    train_step: Callable
    predict: Callable
    needs_pairs: bool = False
    description: str = ""

    def __post_init__(self):
        if not dataclasses.is_dataclass(self.config):
            raise ValueError(f"config of model {self.name!r} must be a dataclass, got {self.config!r}")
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
