"""Strict JAX for every test: rank promotion raises, dtype promotion is strict, and two host CPU
devices exist so that sharded code paths run."""

import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
_flags = os.environ.get("XLA_FLAGS", "")
if "xla_force_host_platform_device_count" not in _flags:
    _flags += " --xla_force_host_platform_device_count=2"
# Compiling is most of the suite's time (smoke-sized models, compiled once or twice each): tests compile
# without LLVM's expensive passes, 1.6x faster on tests/test_rgbdgan_breaks.py. The library, its
# benchmarks and experiments compile at XLA's defaults. Subprocesses started by tests inherit the flags.
if "xla_backend_optimization_level" not in _flags:
    _flags += " --xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
os.environ["XLA_FLAGS"] = _flags.strip()
# Several files compile the same smoke programs (each worker its own, and a fresh jit of one step in a
# resumed fit): JAX's persistent compilation cache, shared by the workers and the subprocesses tests start,
# serves the repeats (-16 % on the three DeepVoxels files from cold). It is kept between runs in
# out/jax_cache/tests (a fresh clone starts cold); NVS_TEST_JAX_CACHE names another folder, "" turns it off.
_cache = os.environ.get("NVS_TEST_JAX_CACHE",
                        os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "out", "jax_cache",
                                     "tests"))
if _cache:
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", _cache)
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.3")

import jax  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_numpy_dtype_promotion", "strict")
jax.config.update("jax_platforms", "cpu")
