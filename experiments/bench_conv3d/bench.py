"""Benchmark of `nvs_jax.nets.conv3d` on CPU: XLA's 3D convolutions against the depth-sliced 2D ones.

    nice -n 10 .venv/bin/python experiments/bench_conv3d/bench.py                # ~1-2 min on 2 busy cores
    .venv/bin/python experiments/bench_conv3d/bench.py --smoke --out /tmp/x      # seconds, a check
    .venv/bin/python experiments/bench_conv3d/bench.py --replot                  # plot + table from results.json

Shapes are DeepVoxels' (batch 1, grids 32³ and 16³), with channel counts that span its 3D layers:
3x3x3 stride-1 convs that are thin (17→4, 4→8) or as wide as its 64-channel grid (64→64); a 4x4x4
stride-2 conv 32³ → 16³, 16→32 (a 3D U-Net down step); and a 4x4x4 stride-2 transposed conv
16³ → 32³, 32→16 (an up step). Each is timed forward,
and forward + backward (gradients with respect to the input and the kernel of <y, cotangent>), as one
jitted function per implementation. The two implementations alternate call by call so that both
see the same load; each time is the median of the timed calls after a compiling and a warm-up call.
The XLA path of the slowest configurations gets fewer calls (``--max-time``). Also recorded: the
largest absolute difference between the two implementations' outputs and gradients, and that
difference relative to the largest magnitude of the XLA result.

Writes ``results.json`` and ``times.png`` next to this file (or to ``--out``).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import time
from pathlib import Path

import jax

jax.config.update("jax_platforms", "cpu")  # this compares the two CPU paths

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from nvs_jax import results  # noqa: E402
from nvs_jax.nets.conv3d import conv3d, conv3d_transpose  # noqa: E402

HERE = Path(__file__).resolve().parent

# name, op, grid side R of the input, Cin, Cout, kernel size, stride
CONFIGS = [
    ("k3s1 32³ 17→4", "conv", 32, 17, 4, 3, 1),
    ("k3s1 32³ 64→64", "conv", 32, 64, 64, 3, 1),
    ("k3s1 32³ 4→8", "conv", 32, 4, 8, 3, 1),
    ("k3s1 16³ 17→4", "conv", 16, 17, 4, 3, 1),
    ("k3s1 16³ 64→64", "conv", 16, 64, 64, 3, 1),
    ("k3s1 16³ 4→8", "conv", 16, 4, 8, 3, 1),
    ("k4s2 32³→16³ 16→32", "conv", 32, 16, 32, 4, 2),
    ("T k4s2 16³→32³ 32→16", "transpose", 16, 32, 16, 4, 2),
]
SMOKE = [("k3s1 8³ 3→2", "conv", 8, 3, 2, 3, 1), ("k4s2 8³ 3→2", "conv", 8, 3, 2, 4, 2),
         ("T k4s2 4³ 3→2", "transpose", 4, 3, 2, 4, 2)]
IMPLS = ("xla", "sliced")


def make_fns(op: str, stride: int, impl: str):
    f = conv3d if op == "conv" else conv3d_transpose
    fwd = jax.jit(lambda x, k: f(x, k, stride=stride, impl=impl))

    @jax.jit
    def fwd_bwd(x, k, cot):
        y, vjp = jax.vjp(lambda x, k: f(x, k, stride=stride, impl=impl), x, k)
        return (y,) + vjp(cot)

    return fwd, fwd_bwd


def time_alternating(calls: dict, repeats: int, max_time: float) -> dict:
    """Median seconds per named zero-argument call. Each is called once to compile and once to warm
    up; then the calls alternate. A call stops being repeated after 3 timings once it has spent
    ``max_time`` (so slow XLA cases get fewer repeats)."""
    compile_s = {}
    for name, c in calls.items():
        t0 = time.perf_counter()
        jax.block_until_ready(c())
        compile_s[name] = time.perf_counter() - t0
        jax.block_until_ready(c())
    times = {name: [] for name in calls}
    for _ in range(repeats):
        for name, c in calls.items():
            if len(times[name]) >= 3 and sum(times[name]) > max_time:
                continue
            t0 = time.perf_counter()
            jax.block_until_ready(c())
            times[name].append(time.perf_counter() - t0)
    return {name: dict(median_s=float(np.median(t)), runs=len(t), first_call_s=compile_s[name],
                       all_s=[float(v) for v in t]) for name, t in times.items()}


def run(configs, repeats: int, max_time: float) -> list[dict]:
    rows = []
    rng = np.random.default_rng(0)
    for name, op, r, cin, cout, ksize, stride in configs:
        x = jnp.asarray(rng.normal(size=(1, r, r, r, cin)), jnp.float32)
        k = jnp.asarray(rng.normal(size=(ksize,) * 3 + (cin, cout)) / np.sqrt(ksize ** 3 * cin), jnp.float32)
        fns = {impl: make_fns(op, stride, impl) for impl in IMPLS}
        y_shape = jax.eval_shape(fns["xla"][0], x, k).shape
        cot = jnp.asarray(rng.normal(size=y_shape), jnp.float32)
        outs = {impl: [np.asarray(a) for a in fns[impl][1](x, k, cot)] for impl in IMPLS}
        diffs = {}
        for label, a, b in zip(("y", "dx", "dkernel"), outs["sliced"], outs["xla"]):
            d = float(np.max(np.abs(a - b)))
            diffs[label] = dict(max_abs=d, rel_to_max=d / max(float(np.max(np.abs(b))), 1e-30))
        t_fwd = time_alternating({impl: (lambda f=fns[impl][0]: f(x, k)) for impl in IMPLS}, repeats, max_time)
        t_fb = time_alternating({impl: (lambda f=fns[impl][1]: f(x, k, cot)) for impl in IMPLS}, repeats, max_time)
        row = dict(name=name, op=op, grid=r, cin=cin, cout=cout, kernel=ksize, stride=stride,
                   input_shape=list(x.shape), output_shape=list(y_shape), forward=t_fwd, forward_backward=t_fb,
                   speedup_forward=t_fwd["xla"]["median_s"] / t_fwd["sliced"]["median_s"],
                   speedup_forward_backward=t_fb["xla"]["median_s"] / t_fb["sliced"]["median_s"],
                   difference=diffs)
        rows.append(row)
        print(f"{name:24s} fwd+bwd xla {1e3 * t_fb['xla']['median_s']:8.1f} ms  sliced "
              f"{1e3 * t_fb['sliced']['median_s']:7.1f} ms  x{row['speedup_forward_backward']:5.1f}   "
              f"fwd x{row['speedup_forward']:5.1f}   max|Δy| {diffs['y']['max_abs']:.1e}", flush=True)
    return rows


def table(rows) -> str:
    lines = ["| configuration | xla fwd [ms] | sliced fwd [ms] | fwd ratio | xla fwd+bwd [ms] | "
             "sliced fwd+bwd [ms] | fwd+bwd ratio | max abs diff y / dx / dkernel | same, relative to max abs |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        f, fb, d = r["forward"], r["forward_backward"], r["difference"]
        lines.append(f"| {r['name']} | {1e3 * f['xla']['median_s']:.1f} | {1e3 * f['sliced']['median_s']:.1f} | "
                     f"{r['speedup_forward']:.1f}× | {1e3 * fb['xla']['median_s']:.1f} "
                     f"({fb['xla']['runs']} runs) | {1e3 * fb['sliced']['median_s']:.1f} | "
                     f"**{r['speedup_forward_backward']:.1f}×** | {d['y']['max_abs']:.1e} / "
                     f"{d['dx']['max_abs']:.1e} / {d['dkernel']['max_abs']:.1e} | "
                     + " / ".join(f"{d[q]['rel_to_max']:.0e}" for q in ("y", "dx", "dkernel")) + " |")
    return "\n".join(lines)


def plot(rows, path: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [r["name"] for r in rows]
    pos = np.arange(len(rows))
    fig, ax = plt.subplots(figsize=(9, 4.2))
    for i, (impl, colour) in enumerate((("xla", "#c0504d"), ("sliced", "#4f81bd"))):
        ms = [1e3 * r["forward_backward"][impl]["median_s"] for r in rows]
        ax.bar(pos + (i - 0.5) * 0.38, ms, 0.38, label=impl, color=colour)
    for p, r in zip(pos, rows):
        top = 1e3 * max(r["forward_backward"][i]["median_s"] for i in IMPLS)
        v = r["speedup_forward_backward"]
        ax.text(p, top * 1.15, f"{v:.1f}×" if v < 10 else f"{v:.0f}×", ha="center", fontsize=8)
    ax.set_yscale("log")
    ax.set_ylabel("forward + backward, median [ms]")
    ax.set_xticks(pos, names, rotation=25, ha="right", fontsize=8)
    ax.set_title("3D convolutions on CPU, batch 1: XLA vs depth-sliced 2D convs (ratio above)", fontsize=10)
    ax.legend()
    ax.set_ylim(top=ax.get_ylim()[1] * 2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", type=Path, default=HERE)
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--max-time", type=float, default=6.0, help="seconds of timed calls per implementation "
                   "and configuration after which no more than 3 calls are made")
    p.add_argument("--smoke", action="store_true", help="tiny shapes, 2 repeats: checks the script")
    p.add_argument("--replot", action="store_true", help="redraw the plot and reprint the table from "
                   "OUT/results.json without timing anything")
    args = p.parse_args()
    if args.replot:
        rows = json.loads((args.out / "results.json").read_text())["configs"]
        plot(rows, args.out / "times.png")
        print(table(rows))
        return
    configs, repeats = (SMOKE, 2) if args.smoke else (CONFIGS, args.repeats)
    t0 = time.time()
    load0 = os.getloadavg()
    rows = run(configs, repeats, args.max_time)
    result = dict(
        date=datetime.datetime.now().isoformat(timespec="seconds"), jax=jax.__version__,
        backend=jax.default_backend(), cpu_count=os.cpu_count(), machine=results.machine_info(),
        python=platform.python_version(), load_average_start=load0, load_average_end=os.getloadavg(),
        wall_s=time.time() - t0, repeats=repeats, max_time_s=args.max_time, configs=rows)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(result, indent=1, ensure_ascii=False) + "\n")
    plot(rows, args.out / "times.png")
    print(table(rows))
    print(f"load average {load0[0]:.1f} → {result['load_average_end'][0]:.1f}, {result['wall_s']:.0f} s; "
          f"wrote {args.out / 'results.json'} and {args.out / 'times.png'}")


if __name__ == "__main__":
    main()
