"""Strict JAX for every test: rank promotion raises, dtype promotion is strict, and two host CPU
devices exist so that sharded code paths run."""

import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
_flags = os.environ.get("XLA_FLAGS", "")
if "xla_force_host_platform_device_count" not in _flags:
    os.environ["XLA_FLAGS"] = (_flags + " --xla_force_host_platform_device_count=2").strip()

import jax  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_numpy_dtype_promotion", "strict")
jax.config.update("jax_platforms", "cpu")
