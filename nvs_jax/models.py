"""The model registry: every model by name.

A model is a `nvs_jax.model_interface.ModelSpec` that its module registers when it is imported
(`nvs_jax.model_interface.register`); the interface's functions and their signatures are documented
there. `get` and `names` import the known model modules (`MODEL_MODULES`) on first use, so
``get("synsin")`` works without importing `nvs_jax.synsin` first. The trainer, the command line and the
experiments look models up here; model modules never import this module (they sit below it).
"""

from __future__ import annotations

import importlib

from nvs_jax.model_interface import REGISTRY as _REGISTRY
from nvs_jax.model_interface import ModelSpec, default_batch, default_evaluator, register  # noqa: F401

__all__ = ["ModelSpec", "UnknownModelError", "register", "get", "names", "default_batch", "default_evaluator",
           "MODEL_MODULES"]

# Modules that define models, imported by `get` / `names` (a module that does not exist yet is skipped).
MODEL_MODULES = ("nvs_jax.synsin_baselines", "nvs_jax.synsin", "nvs_jax.deepvoxels", "nvs_jax.deepvoxels_baselines",
                 "nvs_jax.rgbdgan")


class UnknownModelError(ValueError):
    """A model name that no module registers. The message lists the registered names."""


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
