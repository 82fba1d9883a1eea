"""The train state: one pytree holding everything a run changes, and the keys and dtype policy under
which every model function is traced."""

from __future__ import annotations

from typing import Mapping

import flax
import jax
import jax.numpy as jnp
import optax

__all__ = ["TrainState", "create_state", "apply_gradients", "root_keys", "step_key", "dtype_policy", "KEY_IMPL",
           "DTYPE_PROMOTION"]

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


def root_keys(seed: int):
    """``(init_key, loop_key data)`` of a run: one root key split once (typed `KEY_IMPL` key, [4] uint32)."""
    init_key, loop_key = jax.random.split(jax.random.key(seed, impl=KEY_IMPL))
    return init_key, jax.random.key_data(loop_key)


def step_key(state: TrainState):
    """The typed key of the step ``state`` is about to take: ``fold_in(loop key, state.step)``."""
    return jax.random.fold_in(jax.random.wrap_key_data(state.key, impl=KEY_IMPL), state.step)

