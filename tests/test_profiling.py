"""`nvs_jax.profiling`: XLA's counted flops and bytes of a matmul against the closed form, the roofline on
hand-computed numbers (both bounds), the timer and the peak at tiny sizes, and the roofline script of
the cross-model benchmark run end to end at its smoke size."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nvs_jax import profiling

ROOT = Path(__file__).resolve().parents[1]


def _normal(i, shape):
    return jnp.asarray(np.random.default_rng(i).standard_normal(shape), jnp.float32)


# --------------------------------------------------------------------------------------------------
# cost


def test_counted_flops_and_bytes_of_a_matmul():
    m, k, n = 48, 40, 24
    a, b = _normal(0, (m, k)), _normal(1, (k, n))
    c = profiling.cost(jnp.matmul, a, b)
    assert c["flops"] == pytest.approx(2 * m * k * n, rel=0.01)
    assert c["bytes_accessed"] >= 4 * (m * k + k * n + m * n)
    assert c["argument_bytes"] == 4 * (m * k + k * n)
    assert c["output_bytes"] == 4 * m * n
    assert c["while_loops"] == 0
    # shapes alone suffice, and an already-jitted function gives the same count
    spec = [jax.ShapeDtypeStruct(x.shape, x.dtype) for x in (a, b)]
    assert profiling.cost(jax.jit(jnp.matmul), *spec)["flops"] == c["flops"]


def test_cost_with_a_static_argument_and_a_loop():
    def power(x, times):
        return jax.lax.fori_loop(0, times, lambda i, v: v @ x, x)

    x = _normal(0, (16, 16))
    c = profiling.cost(power, x, 5, static_argnums=1)
    # the loop's body is counted once, whatever its trip count: the count says there is a loop
    assert c["while_loops"] == 1
    assert c["flops"] < 5 * 2 * 16**3


class _Compiled:
    """What `compiled_cost` reads of a compiled function, in the forms JAX versions return."""

    def __init__(self, analysis, memory=None, text=None):
        self.analysis, self.memory, self.text = analysis, memory, text

    def cost_analysis(self):
        if isinstance(self.analysis, Exception):
            raise self.analysis
        return self.analysis

    def memory_analysis(self):
        return self.memory

    def as_text(self):
        if self.text is None:
            raise NotImplementedError
        return self.text


def test_compiled_cost_reads_the_list_form_and_missing_keys_as_none():
    listed = profiling.compiled_cost(_Compiled([{"flops": 12.0, "bytes accessed": 34.0}, {"flops": 1.0}]))
    assert listed["flops"] == 12.0 and listed["bytes_accessed"] == 34.0
    bare = profiling.compiled_cost(_Compiled({"utilization0{}": 1.0}))
    assert bare["flops"] is None and bare["bytes_accessed"] is None
    assert bare["temp_bytes"] is None and bare["generated_code_bytes"] is None and bare["while_loops"] is None
    failing = profiling.compiled_cost(_Compiled(NotImplementedError("no cost model")))
    assert failing["flops"] is None
    assert profiling.compiled_cost(_Compiled([]))["flops"] is None


# --------------------------------------------------------------------------------------------------
# roofline


PEAK = {"flops_per_s": 1e11, "bytes_per_s": 2e10}  # ridge: 5 flop / byte


def test_roofline_of_a_compute_bound_function():
    r = profiling.roofline({"flops": 1e9, "bytes_accessed": 1e8}, 0.5, PEAK)
    assert r["flops_per_s"] == pytest.approx(2e9)
    assert r["bytes_per_s"] == pytest.approx(2e8)
    assert r["intensity"] == pytest.approx(10.0)
    assert r["ridge"] == pytest.approx(5.0)
    assert r["compute_share"] == pytest.approx(0.02)
    assert r["bandwidth_share"] == pytest.approx(0.01)
    assert r["bound"] == "compute"


def test_roofline_of_a_memory_bound_function():
    r = profiling.roofline({"flops": 1e9, "bytes_accessed": 1e9}, 0.25, PEAK)
    assert r["intensity"] == pytest.approx(1.0)
    assert r["compute_share"] == pytest.approx(0.04)
    assert r["bandwidth_share"] == pytest.approx(0.2)
    assert r["bound"] == "memory"


def test_roofline_without_counts_and_with_bad_arguments():
    r = profiling.roofline({"flops": None, "bytes_accessed": 8.0}, 1.0, PEAK)
    assert r["flops_per_s"] is None and r["intensity"] is None and r["bound"] is None
    assert r["bytes_per_s"] == 8.0
    with pytest.raises(ValueError, match="seconds"):
        profiling.roofline({"flops": 1.0, "bytes_accessed": 1.0}, 0.0, PEAK)
    with pytest.raises(ValueError, match="peak"):
        profiling.roofline({"flops": 1.0, "bytes_accessed": 1.0}, 1.0, {"flops_per_s": 1.0, "bytes_per_s": math.nan})


# --------------------------------------------------------------------------------------------------
# time_call and machine_peak


def test_time_call_times_every_repeat_after_the_warmup():
    calls = []

    def slow(x):
        calls.append(1)
        time.sleep(0.004)
        return x + 1.0

    t = profiling.time_call(slow, jnp.ones(3), repeats=4, warmup=2)
    assert len(calls) == 6
    assert len(t["times_s"]) == 4 and t["repeats"] == 4 and t["warmup"] == 2
    assert t["median_s"] >= 0.004
    assert t["median_s"] == pytest.approx(float(np.median(t["times_s"])))
    with pytest.raises(ValueError, match="repeats"):
        profiling.time_call(slow, jnp.ones(3), repeats=0)


def test_machine_peak_at_tiny_sizes():
    p = profiling.machine_peak(matmul_n=32, copy_mib=1, repeats=2)
    for k in ("flops_per_s", "bytes_per_s", "fresh_bytes_per_s", "matmul_s", "copy_s"):
        assert np.isfinite(p[k]) and p[k] > 0, k
    assert p["cores"] == sorted(os.sched_getaffinity(0)) and p["threads"] == len(p["cores"])
    assert p["cpu_devices"] == len(jax.devices("cpu"))
    with pytest.raises(ValueError, match="copy_mib"):
        profiling.machine_peak(copy_mib=0)


# --------------------------------------------------------------------------------------------------
# the benchmark script


@pytest.mark.slow
def test_machine_script_smoke(tmp_path):
    # ~70 s of one core, nearly all of it XLA compiling three models' init, train step and predict
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = tmp_path / "machine"
    proc = subprocess.run([sys.executable, str(ROOT / "experiments/compare/machine.py"), "--smoke", "--out", str(out)],
                          env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rec = json.loads((out / "machine.json").read_text())
    assert (out / "machine.png").stat().st_size > 0
    assert rec["cores"] == sorted(os.sched_getaffinity(0))
    assert rec["peak"]["flops_per_s"] > 0 and rec["peak"]["bytes_per_s"] > 0
    rows = {(r["model"], r["kind"]): r for r in rec["rows"]}
    assert set(rows) == {(m, k) for m in ("synsin", "deepvoxels", "rgbdgan_stylegan")
                         for k in ("train_step", "render_view")}
    for r in rows.values():
        assert r["cost"]["flops"] > 0 and r["cost"]["bytes_accessed"] > 0
        assert r["time"]["median_s"] > 0 and r["roofline"]["bound"] in ("compute", "memory")
        assert r["memory"]["peak_bytes"] >= r["memory"]["argument_size_in_bytes"] > 0
    for m in ("synsin", "deepvoxels", "rgbdgan_stylegan"):  # a train step does more than rendering one view
        assert rows[(m, "train_step")]["cost"]["flops"] > rows[(m, "render_view")]["cost"]["flops"]
