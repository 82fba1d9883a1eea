"""The trainer's side of the train state: a fresh state and the run's keys. The state pytree itself
(`TrainState`), `apply_gradients`, `KEY_IMPL` and the dtype policy belong to the model interface
(`nvs_jax.model_interface`), which a model builds its step from."""

from __future__ import annotations

from typing import Mapping

import jax
import jax.numpy as jnp
import optax

from nvs_jax.model_interface import DTYPE_PROMOTION, KEY_IMPL, TrainState, apply_gradients, dtype_policy  # noqa: F401

__all__ = ["TrainState", "create_state", "apply_gradients", "root_keys", "step_key", "dtype_policy", "KEY_IMPL",
           "DTYPE_PROMOTION"]


def create_state(params: Mapping, optimizers: Mapping[str, optax.GradientTransformation], *,
                 collections: Mapping | None = None) -> TrainState:
    """A fresh `TrainState` at step 0. ``optimizers`` names a subset of ``params``' networks.

    ``key`` is a placeholder that the trainer replaces by the run's loop key.
    """
    missing = set(optimizers) - set(params)
    if missing:
        raise ValueError(f"optimizers for networks {sorted(missing)} that have no parameters "
                         f"(networks: {sorted(params)})")
    with dtype_policy():  # optax mixes Python floats with its int32 step count
        opt_state = {n: optimizers[n].init(params[n]) for n in optimizers}
    return TrainState(step=jnp.zeros((), jnp.int32), key=jnp.zeros((4,), jnp.uint32), params=dict(params),
                      opt_state=opt_state, collections={n: dict(c) for n, c in (collections or {}).items()})


def root_keys(seed: int):
    """``(init_key, loop_key data)`` of a run: one root key split once (typed `KEY_IMPL` key, [4] uint32)."""
    init_key, loop_key = jax.random.split(jax.random.key(seed, impl=KEY_IMPL))
    return init_key, jax.random.key_data(loop_key)


def step_key(state: TrainState):
    """The typed key of the step ``state`` is about to take: ``fold_in(loop key, state.step)``."""
    return jax.random.fold_in(jax.random.wrap_key_data(state.key, impl=KEY_IMPL), state.step)

