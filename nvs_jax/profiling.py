"""How close a jitted function runs to the machine: XLA's own count of its work, its measured time, the
machine's measured peak, and the roofline that relates them.

* `cost` — the floating-point operations and bytes XLA counts in the optimised program
  (``compiled.cost_analysis()``) and the buffer sizes it assigns (``compiled.memory_analysis()``).
* `time_call` — wall-clock seconds of calls to an already-jitted function, blocking on its outputs.
* `machine_peak` — this process's float32 peak: FLOP/s of a large matmul, bytes/s of a large elementwise
  pass (read + write), on the cores the process may run on.
* `roofline` — achieved rates, arithmetic intensity, the peak's ridge point, the shares of peak compute
  and bandwidth, and which of the two bounds the function.

XLA's counts are of the program after fusion: ``bytes accessed`` counts each fused kernel's operands and
results once, not its reads of cache; a ``while`` loop's body is counted once whatever its trip count
(`cost` reports how many loops the program has, so a count that is a lower bound says so).
Only jax, numpy and the standard library.
"""

from __future__ import annotations

import os
import re
import time
from typing import Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["cost", "compiled_cost", "time_call", "machine_peak", "roofline", "visible_cpus"]

_MEMORY_FIELDS = {"argument_bytes": "argument_size_in_bytes", "output_bytes": "output_size_in_bytes",
                  "temp_bytes": "temp_size_in_bytes", "alias_bytes": "alias_size_in_bytes",
                  "generated_code_bytes": "generated_code_size_in_bytes"}


def _number(d: Mapping | None, key: str) -> float | None:
    if not d or key not in d or d[key] is None:
        return None
    v = float(d[key])
    return v if np.isfinite(v) else None


def compiled_cost(compiled) -> dict:
    """`cost` of an already compiled function (``jax.jit(f).lower(...).compile()``).

    Returns ``{"flops", "bytes_accessed"}`` (floats, None where XLA does not count them),
    ``{"argument_bytes", "output_bytes", "temp_bytes", "alias_bytes", "generated_code_bytes"}`` (ints,
    None where the backend does not report its buffer assignment) and ``while_loops``, the number of
    ``while`` ops in the optimised program (None when its text is unavailable): each one's body is
    counted once.
    """
    try:
        analysis = compiled.cost_analysis()
    except Exception:  # a backend without a cost model
        analysis = None
    if isinstance(analysis, (list, tuple)):  # older JAX: one dict per program, the first is the entry
        analysis = analysis[0] if analysis else None
    out = {"flops": _number(analysis, "flops"), "bytes_accessed": _number(analysis, "bytes accessed")}
    try:
        memory = compiled.memory_analysis()
    except Exception:  # not every backend reports it
        memory = None
    for name, field in _MEMORY_FIELDS.items():
        v = getattr(memory, field, None) if memory is not None else None
        out[name] = int(v) if v is not None else None
    try:
        text = compiled.as_text()
    except Exception:
        text = None
    out["while_loops"] = len(re.findall(r"\bwhile\(", text)) if text else None
    return out


def cost(fn: Callable, *args, static_argnums=()) -> dict:
    """XLA's counted work of ``jax.jit(fn, static_argnums=...)`` on ``args`` (arrays or
    `jax.ShapeDtypeStruct` s; nothing is run): lowered and compiled, then `compiled_cost`.
    An already-jitted ``fn`` is lowered as it is (its shardings and donations kept)."""
    jitted = fn if hasattr(fn, "lower") and not static_argnums else jax.jit(fn, static_argnums=static_argnums)
    return compiled_cost(jitted.lower(*args).compile())


def time_call(fn: Callable, *args, repeats: int = 7, warmup: int = 1) -> dict:
    """Seconds per call of ``fn(*args)`` (an already-jitted or compiled function: compilation belongs in
    ``warmup``), each call timed until its outputs are ready (`jax.block_until_ready`).

    Returns ``{"median_s", "times_s" [repeats], "repeats", "warmup"}``. ``fn`` must not donate ``args``:
    the same arguments are passed to every call.
    """
    if isinstance(repeats, bool) or not isinstance(repeats, (int, np.integer)) or repeats < 1:
        raise ValueError(f"repeats must be an int >= 1, got {repeats!r}")
    if isinstance(warmup, bool) or not isinstance(warmup, (int, np.integer)) or warmup < 0:
        raise ValueError(f"warmup must be an int >= 0, got {warmup!r}")
    for _ in range(warmup):
        jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t)
    return {"median_s": float(np.median(times)), "times_s": [float(t) for t in times], "repeats": int(repeats),
            "warmup": int(warmup)}


def visible_cpus() -> list[int]:
    """The CPU cores this process may run on (its affinity; all cores where the OS does not say)."""
    if hasattr(os, "sched_getaffinity"):
        return sorted(os.sched_getaffinity(0))
    return list(range(os.cpu_count() or 1))


def machine_peak(*, matmul_n: int = 2048, copy_mib: int = 256, repeats: int = 5) -> dict:
    """This process's measured float32 peak on the default device.

    Compute: a jitted ``[n, n] @ [n, n]`` float32 matmul, 2·n³ flops per call. Bandwidth: a jitted
    ``x + 1`` over a float32 array of ``copy_mib`` MiB, 2 × its bytes per call (each element read and
    written; ``x + 0`` or a copy could be folded away or forwarded without a pass over memory), its
    input donated and each result fed to the next call, so that the pass writes into memory already
    mapped. ``fresh_bytes_per_s`` is the same pass writing a new result each call, as a function that
    returns a large new array does: the OS maps and zeroes the new pages on first touch, which on a
    virtual machine can cost more than the pass itself. Medians over ``repeats`` calls after one
    warm-up.

    Returns ``{"flops_per_s", "bytes_per_s", "fresh_bytes_per_s", "matmul_n", "matmul_s", "copy_mib",
    "copy_s", "fresh_copy_s", "repeats", "cpu_devices", "cores", "threads", "device"}``: ``cores`` the
    affinity, ``threads`` its size (XLA's CPU thread pool is sized by it).
    """
    for name, v in (("matmul_n", matmul_n), ("copy_mib", copy_mib), ("repeats", repeats)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"{name} must be an int >= 1, got {v!r}")
    rng = np.random.default_rng(0)
    a = jnp.asarray(rng.standard_normal((matmul_n, matmul_n), dtype=np.float32))
    b = jnp.asarray(rng.standard_normal((matmul_n, matmul_n), dtype=np.float32))
    t_mm = time_call(jax.jit(jnp.matmul), a, b, repeats=repeats, warmup=1)["median_s"]
    del a, b
    n_elems = copy_mib * 2**20 // 4

    def add_one(v):
        return v + jnp.float32(1.0)

    x = jnp.zeros((n_elems,), jnp.float32)
    t_fresh = time_call(jax.jit(add_one), x, repeats=repeats, warmup=1)["median_s"]
    chained, times = jax.jit(add_one, donate_argnums=0), []
    for i in range(repeats + 1):  # the first call compiles
        t = time.perf_counter()
        x = jax.block_until_ready(chained(x))
        if i:
            times.append(time.perf_counter() - t)
    del x
    t_copy = float(np.median(times))
    moved = 2.0 * 4 * n_elems
    cores = visible_cpus()
    return {"flops_per_s": 2.0 * matmul_n**3 / t_mm, "bytes_per_s": moved / t_copy,
            "fresh_bytes_per_s": moved / t_fresh,
            "matmul_n": int(matmul_n), "matmul_s": t_mm, "copy_mib": int(copy_mib), "copy_s": t_copy,
            "fresh_copy_s": t_fresh, "repeats": int(repeats), "cpu_devices": len(jax.devices("cpu")), "cores": cores,
            "threads": len(cores), "device": str(jax.devices()[0])}


def roofline(cost: Mapping, seconds: float, peak: Mapping) -> dict:
    """Where a function of ``cost`` (``flops``, ``bytes_accessed``: `cost`) taking ``seconds`` per call sits
    against ``peak`` (``flops_per_s``, ``bytes_per_s``: `machine_peak`).

    Returns ``flops_per_s`` and ``bytes_per_s`` achieved, ``intensity`` = flops / bytes (flop per byte),
    ``ridge`` = peak flops / peak bytes (the intensity at which the two roofs meet), ``compute_share`` and
    ``bandwidth_share`` (achieved / peak, as fractions), and ``bound``: "compute" when the intensity lies
    above the ridge, else "memory". Entries that need a count XLA did not give are None.
    """
    seconds = float(seconds)
    if not (np.isfinite(seconds) and seconds > 0):
        raise ValueError(f"seconds must be a finite number > 0, got {seconds!r}")
    peak_f, peak_b = float(peak["flops_per_s"]), float(peak["bytes_per_s"])
    if not (np.isfinite(peak_f) and peak_f > 0 and np.isfinite(peak_b) and peak_b > 0):
        raise ValueError(f"peak flops_per_s and bytes_per_s must be finite and > 0, got {peak_f!r}, {peak_b!r}")
    flops, nbytes = cost.get("flops"), cost.get("bytes_accessed")
    fps = None if flops is None else float(flops) / seconds
    bps = None if nbytes is None else float(nbytes) / seconds
    intensity = float(flops) / float(nbytes) if flops is not None and nbytes else None
    ridge = peak_f / peak_b
    return {"flops_per_s": fps, "bytes_per_s": bps, "intensity": intensity, "ridge": ridge,
            "compute_share": None if fps is None else fps / peak_f,
            "bandwidth_share": None if bps is None else bps / peak_b,
            "bound": None if intensity is None else ("compute" if intensity > ridge else "memory")}
