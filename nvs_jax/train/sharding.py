"""Data parallelism: a 1-D mesh over ``jax.devices()`` (axis ``"data"``), the batch sharded along B,
the state replicated; XLA inserts the gradient all-reduce. Multi-host runs call
`jax.distributed.initialize` when the usual environment variables are set, and each process feeds its
own rows of the global batch."""

from __future__ import annotations

import os
from typing import Mapping

import jax
import numpy as np

from nvs_jax.train.config import ConfigError

__all__ = ["maybe_initialize_distributed", "make_mesh", "put_batch", "shardings", "check_batch_size"]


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


def shardings(mesh):
    """``(replicated, sharded along B)`` named shardings of ``mesh``."""
    P = jax.sharding.PartitionSpec
    return jax.sharding.NamedSharding(mesh, P()), jax.sharding.NamedSharding(mesh, P("data"))


def put_batch(batch: Mapping[str, np.ndarray], mesh) -> dict[str, jax.Array]:
    """Host batch (every leaf [B, ...], the global batch) -> arrays sharded along B over ``mesh``.

    With several processes, each one contributes the rows of its own devices.
    """
    _, data_sh = shardings(mesh)
    if jax.process_count() == 1:
        return jax.device_put(dict(batch), data_sh)
    n, i = jax.process_count(), jax.process_index()
    out = {}
    for k, v in batch.items():
        rows = v.shape[0] // n
        out[k] = jax.make_array_from_process_local_data(data_sh, v[i * rows:(i + 1) * rows], v.shape)
    return out


def check_batch_size(batch_size: int, mesh) -> None:
    if batch_size % mesh.size:
        raise ConfigError(f"batch_size={batch_size} must be divisible by the {mesh.size} devices of the mesh "
                          f"(or set num_devices=)")
