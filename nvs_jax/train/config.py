"""How a run is configured: `TrainConfig` (shared by every model), ``key=value`` overrides from the command
line, and the JSON form written to ``config.json``. The shared schedules the presets take are part of the
model interface (`nvs_jax.model_interface.SCHEDULES`).

A run's config is the pair (`TrainConfig`, the model's frozen config dataclass). Both are validated
completely by `resolve_config` / `apply_overrides` — before anything is written — so a bad value
never reaches a work dir.
"""

from __future__ import annotations

import ast
import collections.abc
import dataclasses
import typing
from typing import Any, Mapping, Sequence

from nvs_jax import model_interface as interface
from nvs_jax.checks import to_tuple
from nvs_jax.model_interface import SCHEDULES, ConfigError, schedule  # noqa: F401  (re-exported)

__all__ = ["TrainConfig", "ConfigError", "SCHEDULES", "schedule", "parse_overrides", "apply_overrides",
           "resolve_config", "config_to_dict", "config_from_dict", "config_keys", "RESUMABLE_KEYS", "SHARED_KEYS",
           "shared_fields"]

# Fields that a model config may hold too, as the same fact: the train config's value is the model's.
SHARED_KEYS = ("image_size",)
# Train fields a resumed run may change: they decide how long and how loudly it runs, not what it computes.
RESUMABLE_KEYS = frozenset({"steps", "log_every", "image_every", "ckpt_every", "eval_every", "eval_batches",
                            "train_eval", "keep", "progress", "tensorboard"})


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """How a model is trained, shared by every model. Model hyperparameters live in the model's config.

    Attributes:
      steps: total optimisation steps.           batch_size: global batch B (divisible by the devices).
      seed: root seed, split once into init and loop keys; also seeds the data order.
      image_size: resize the data to this side on load (0 = keep the dataset's size). For a model whose
        config has an ``image_size`` (a model built for one size), this is that field: one fact that
        `resolve_config` copies from the model config and a ``key=value`` override sets in both.
      log_every / image_every / ckpt_every / eval_every: intervals in steps (0 = never; a checkpoint is
        always written at the end).
      eval_batches: validation batches per evaluation (the first ones of the val split, in order;
        0 = the whole split).
      train_eval: at each validation also score the first ``eval_batches`` batches of the training split,
        logged as ``train/<metric>`` beside ``val/<metric>`` (the gap is the overfitting). A model whose
        source for a target is its nearest training view is given the target itself there.
      keep: how many of the latest checkpoints to keep (the best one is kept apart).
      best_metric: validation metric that picks the best checkpoint, in the direction the model's
        evaluator declares for it ("" = the evaluator's primary metric).
      num_devices: devices of the data-parallel mesh (0 = all of ``jax.devices()``).
      nan_guard: discard and stop at the first non-finite loss or gradient.
      progress: show progress bars.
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
    train_eval: bool = False
    keep: int = 3
    best_metric: str = ""
    num_devices: int = 0
    nan_guard: bool = True
    progress: bool = True
    tensorboard: bool = True

    def __post_init__(self):
        for name in ("steps", "batch_size"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"{name} must be positive, got {getattr(self, name)}")
        for name in ("seed", "image_size", "log_every", "image_every", "ckpt_every", "eval_every", "eval_batches",
                     "num_devices"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.image_size > 4096:
            raise ConfigError(f"image_size must be at most 4096, got {self.image_size}")
        if self.keep < 1:
            raise ConfigError(f"keep must be >= 1, got {self.keep}")


def _field_types(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _parse_value(text: str, typ, key: str):
    """Parse an override value by the field's type: bool, int, float, str, or a (nested) tuple written
    as a Python literal (``features=8``, ``features=(4, 8)``, ``f_blocks=((16, 'id'), (32, 'down'))``)."""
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
        if typ is tuple or origin in (tuple, collections.abc.Sequence):  # a Sequence field is set as a tuple
            value = ast.literal_eval(text.strip()) if text.strip() else ()
            value = to_tuple(value if isinstance(value, (list, tuple)) else (value,))
            args = typing.get_args(typ)
            if origin is collections.abc.Sequence and args:
                args = (args[0], Ellipsis)
            if len(args) == 2 and args[1] is Ellipsis and args[0] in (int, float):
                if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
                    raise ValueError(text)
                value = tuple(args[0](v) for v in value)
            return value
    except (ValueError, SyntaxError, TypeError):
        raise ConfigError(f"{key}={text!r}: expected {getattr(typ, '__name__', typ)}") from None
    raise ConfigError(f"{key}: cannot set a field of type {typ} from the command line")


def _coerce(value, typ):
    """A JSON value back to the field's type (lists to tuples)."""
    if typ is tuple or typing.get_origin(typ) in (tuple, collections.abc.Sequence):
        return to_tuple(value)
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


def config_keys(spec: interface.ModelSpec) -> list[str]:
    """Every key ``key=value`` may set for ``spec``: the train keys, then the model's own."""
    train_types, model_types = _field_types(TrainConfig), _field_types(spec.config)
    return sorted(train_types) + [k for k in sorted(model_types) if k not in train_types]


def apply_overrides(spec: interface.ModelSpec, train_cfg: TrainConfig, model_cfg, overrides: Mapping[str, str]):
    """``(train_cfg, model_cfg)`` with ``key=value`` ``overrides`` (values as text) applied and validated.

    A key names a `TrainConfig` field or a field of the model's config; ``train.KEY`` / ``model.KEY``
    say which when both have it. ``image_size`` (`SHARED_KEYS`) is one fact: written bare or scoped, it
    sets both configs. An unknown key raises `ConfigError` listing every valid key; a value the config
    rejects raises `ConfigError` with its message.
    """
    train_types, model_types = _field_types(TrainConfig), _field_types(spec.config)
    train_kw, model_kw = {}, {}
    for key, text in overrides.items():
        scope, _, name = key.rpartition(".")
        in_train = name in train_types and scope in ("", "train")
        in_model = name in model_types and scope in ("", "model")
        if scope not in ("", "train", "model") or not (in_train or in_model):
            raise ConfigError(f"unknown config key {key!r} for model {spec.name!r}; "
                              f"valid keys: {', '.join(config_keys(spec))}")
        if name in SHARED_KEYS and name in train_types and name in model_types:
            train_kw[name] = model_kw[name] = _parse_value(text, train_types[name], key)
            continue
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


def resolve_config(spec: interface.ModelSpec, preset: str, overrides: Mapping[str, str] | None = None):
    """(TrainConfig, model config) of ``preset`` with ``overrides`` applied (see `apply_overrides`)."""
    if preset not in spec.presets:
        raise ConfigError(f"unknown preset {preset!r} for model {spec.name!r}; presets: {', '.join(spec.presets)}")
    train_over, model_cfg = spec.presets[preset]
    bad = set(train_over) - set(_field_types(TrainConfig))
    if bad:
        raise ConfigError(f"preset {preset!r} of {spec.name!r} sets unknown train keys {sorted(bad)}")
    train_over = {**train_over, **shared_fields(model_cfg)}
    return apply_overrides(spec, TrainConfig(**train_over), model_cfg, overrides or {})


def shared_fields(model_cfg) -> dict[str, Any]:
    """The `SHARED_KEYS` that ``model_cfg`` has, with its values (the train config takes them from it)."""
    names = {f.name for f in dataclasses.fields(model_cfg)}
    return {k: getattr(model_cfg, k) for k in SHARED_KEYS if k in names}


def config_to_dict(spec: interface.ModelSpec, preset: str | None, train_cfg: TrainConfig, model_cfg) -> dict:
    """The resolved config as written to ``config.json``."""
    from nvs_jax import __version__

    return {"model": spec.name, "preset": preset, "train": dataclasses.asdict(train_cfg),
            "model_config": dataclasses.asdict(model_cfg), "nvs_jax_version": __version__}


def config_from_dict(spec: interface.ModelSpec, d: Mapping, where: str = "config.json") -> tuple[TrainConfig, Any]:
    """Inverse of `config_to_dict` (for ``spec``); unknown fields or invalid values raise `ConfigError`."""
    out = []
    for cls, key in ((TrainConfig, "train"), (spec.config, "model_config")):
        types = _field_types(cls)
        values = d.get(key, {})
        bad = set(values) - set(types)
        if bad:
            raise ConfigError(f"{where}: unknown {key} keys {sorted(bad)} for model {spec.name!r}")
        try:
            out.append(cls(**{k: _coerce(v, types[k]) for k, v in values.items()}))
        except (TypeError, ValueError) as e:
            raise ConfigError(f"{where}: {e}") from None
    return out[0], out[1]
