"""Argument checks shared by the library's functions: each raises a `ValueError` that names the
argument and quotes the expected and the actual shape or value. NumPy and jax only; run on concrete
shapes and dtypes, so they cost nothing under `jax.jit`."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

__all__ = ["check_last", "check_ndim", "float_dtype", "positive_int", "to_tuple"]


def check_last(x, size: int, name: str) -> None:
    """``x`` has shape ``[..., size]``."""
    shape = np.shape(x)
    if len(shape) < 1 or shape[-1] != size:
        raise ValueError(f"{name} must have shape [..., {size}], got {shape}")


def float_dtype(x, name: str):
    """The dtype of ``x``, which must be floating point."""
    dtype = x.dtype if hasattr(x, "dtype") else np.asarray(x).dtype
    if not jnp.issubdtype(dtype, jnp.floating):
        raise ValueError(f"{name} must be a floating-point array, got dtype {dtype}")
    return dtype


def check_ndim(x, ndim: int, name: str, letters: str) -> tuple[int, ...]:
    """``x`` is a floating-point array of rank ``ndim`` (its axes spelled ``letters``); returns its shape."""
    shape = np.shape(x)
    if len(shape) != ndim:
        raise ValueError(f"{name} must have shape [{letters}], got {shape}")
    float_dtype(x, name)
    return shape


def positive_int(x, name: str) -> int:
    """``x`` is an int ≥ 1 (not a bool); returns it as a Python int."""
    if isinstance(x, (bool, np.bool_)) or not isinstance(x, (int, np.integer)) or x < 1:
        raise ValueError(f"{name} must be a positive int, got {x!r}")
    return int(x)


def to_tuple(value):
    """Lists (and tuples) as tuples, nested: configs read back from JSON carry lists, and a frozen config
    must stay hashable (it is a static argument of jitted functions)."""
    return tuple(to_tuple(v) for v in value) if isinstance(value, (list, tuple)) else value
