"""How close the cross-model benchmark's models run to this machine: XLA's counted flops and bytes of one
train step and of rendering one view for each model, their measured times, and the machine's float32
peak measured in the same process, pinned to the same cores.

    PYTHONPATH=. taskset -c 0 .venv/bin/python experiments/compare/machine.py [--cores 0] [--smoke] [--out DIR]

Models and configs (the benchmark's, at 32²): ``synsin`` preset cpu at image_size=32 with the benchmark's
overrides (`ROWS`), trained on pairs of the ``category`` data; ``deepvoxels`` preset cpu with
image_size=32, feature_size=16, grid_side=0.8, fitted to three views of one car of the held-out orbit
split; ``rgbdgan_stylegan`` preset cpu, trained on single images: the GAN's batch refuses a split of
pairs, so it gets the first view of every training instance (a split of single views, as data
generated with views=1 would be). The data is
generated into a temporary directory (``generate('category', size=32, seed=0, scenes=20, views=2,
pair_azimuth=45, orbit=2)``) unless ``--data`` names one.

Each model's state is the trainer's (`nvs_jax.train.make_init` on the trainer's step-0 batch,
`nvs_jax.train.train_batch`); the train step is the trainer's bare step (`nvs_jax.train.step_function`:
the model's step with the trainer's optimizers and dtype policy, without the non-finite guard and the
state donation of `make_train_step`, which a timer calling the step twice on the same state cannot
use), given the step key and a training fraction of 0.5 (every loss term on); rendering one view is
the trainer's `make_predict` on a batch of one evaluation item. Each is compiled once, its cost read
from the compiled program (`nvs_jax.profiling.compiled_cost`) and the same compiled program timed.

The peak is measured before and after the models; the record keeps both and rates each model against
the larger of the two (the less disturbed measurement of what the cores can do). Cost: ~11 min on one
busy core, ~7 of them compiling; ``--smoke`` (smoke presets, 16² data, tiny peak sizes, XLA's backend
optimisation off, so its times are not the machine's) ~70–100 s of one core, nearly all compiling.
Writes ``machine.json`` and ``machine.png`` (the roofline) into ``--out`` (default
``results/machine/`` beside this file).
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent

# (model, preset, overrides) of the full run; --smoke uses each model's smoke preset and no overrides.
# SynSin's cpu preset has a six-level depth U-Net (64-divisible images): at 32² the benchmark drops a level,
# and sets the depth range of the cars and the splat footprint it chose for 32².
ROWS = (("synsin", "cpu", {"image_size": "32", "min_depth": "0.5", "max_depth": "1.5",
                           "depth_features": "16,32,64,128,128", "radius_px": "1.5"}),
        ("deepvoxels", "cpu", {"image_size": "32", "feature_size": "16", "grid_side": "0.8", "blocks": "compact",
                               "gru_candidate": "relu"}),
        ("rgbdgan_stylegan", "cpu", {}))
DATA = dict(size=32, seed=0, scenes=20, views=2, pair_azimuth=45, orbit=2)
SMOKE_DATA = dict(size=16, seed=0, scenes=8, views=2, pair_azimuth=45, orbit=1)
FRACTION = 0.5
# XLA's backend optimisation off: the counted flops and bytes are those of the optimised HLO either way.
SMOKE_XLA_FLAGS = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cores", default=None, help="comma-separated cores to pin the process to (default: its "
                    "current affinity)")
    ap.add_argument("--smoke", action="store_true", help="smoke presets, 16² data, tiny peak sizes")
    ap.add_argument("--out", type=Path, default=HERE / "results" / "machine")
    ap.add_argument("--data", type=Path, default=None, help="a category dataset directory (default: generated "
                    "into a temporary directory)")
    ap.add_argument("--repeats", type=int, default=None, help="timed calls per function (default 7; smoke 2)")
    return ap.parse_args(argv)


def first_views(ds):
    """The single-view split of ``ds``: the first frame of every instance, without pairs."""
    import numpy as np

    from nvs_jax.data import Dataset

    _, first = np.unique(ds.scene, return_index=True)
    f = np.sort(first)
    return Dataset(ds.images[f], None if ds.depths is None else ds.depths[f], ds.intrinsics[f], ds.c2w[f],
                   ds.scene[f], None, dict(ds.meta))


def one_instance(ds, frames=(0, 4, 8)):
    """Frames ``frames`` of the first instance of ``ds`` (a DeepVoxels step's shapes, and so its cost, do
    not depend on which views it is given)."""
    import numpy as np

    from nvs_jax.data import Dataset

    keep = np.flatnonzero(ds.scene == ds.scene[0])[list(frames)]
    meta = {**ds.meta, "instance": int(ds.scene[0]), "frames": list(frames)}
    return Dataset(ds.images[keep], None if ds.depths is None else ds.depths[keep], ds.intrinsics[keep], ds.c2w[keep],
                   ds.scene[keep], None, meta)


def splits(model: str, data: Path):
    """(train split, render split, how they were drawn) of ``model`` on the category data ``data``."""
    from nvs_jax.data import load_dataset

    if model == "synsin":
        return load_dataset(data, "train"), load_dataset(data, "test"), "train pairs; render: test pair 0"
    if model == "deepvoxels":
        inst = one_instance(load_dataset(data, "orbit"))
        return inst, inst, (f"orbit instance {inst.meta['instance']}, its frames {inst.meta['frames']} (the "
                            "benchmark's 3-source fit); render: the first one's camera")
    return (first_views(load_dataset(data, "train")), load_dataset(data, "orbit"),
            "the first view of each train instance (the GAN's batch refuses pairs); render: orbit view 0")


def _sized(ds, size):
    from nvs_jax.data import resize_dataset

    return ds if not size or tuple(ds.image_size) == (size, size) else resize_dataset(ds, (size, size))


def measure(model, preset, overrides, data, repeats):
    """The model's two rows (train step, render one view): config, cost, time, compile seconds."""
    import jax
    import jax.numpy as jnp

    from nvs_jax import models, profiling, train

    spec = models.get(model)
    train_cfg, model_cfg = train.resolve_config(spec, preset, overrides)
    train_ds, render_ds, drawn = splits(model, data)
    train_ds, render_ds = _sized(train_ds, train_cfg.image_size), _sized(render_ds, train_cfg.image_size)
    if spec.configure is not None:  # what the data states about the model, as `fit` applies it
        model_cfg = spec.configure(model_cfg, train_ds)
    mesh = train.make_mesh(1)
    batch = train.put_batch(train.train_batch(spec, model_cfg, train_ds, train_cfg, 0), mesh)
    init_key, loop_key = train.root_keys(train_cfg.seed)
    t = time.perf_counter()
    state = jax.block_until_ready(train.make_init(spec, model_cfg, mesh)(batch, init_key, loop_key))
    init_s = time.perf_counter() - t
    key, fraction = train.step_key(state), jnp.asarray(FRACTION, jnp.float32)
    render_batch = train.put_batch(train.eval_batch(spec, model_cfg, render_ds, [0]), mesh)
    base = {"model": model, "preset": preset, "overrides": dict(overrides), "data": drawn,
            "image_size": int(train_ds.image_size[0]), "init_s": init_s}
    rows = []
    for kind, fn, args, b in (("train_step", jax.jit(train.step_function(spec, model_cfg)),
                               (state, batch, key, fraction), train_cfg.batch_size),
                              ("render_view", train.make_predict(spec, model_cfg, mesh), (state, render_batch), 1)):
        t = time.perf_counter()
        compiled = fn.lower(*args).compile()
        compile_s = time.perf_counter() - t
        cost = profiling.compiled_cost(compiled)
        timed = profiling.time_call(compiled, *args, repeats=repeats, warmup=1)
        memory = train.compiled_memory(compiled)  # XLA's buffer plan: arguments, outputs, temporaries, peak
        rows.append({**base, "kind": kind, "batch_size": int(b), "cost": cost, "time": timed, "compile_s": compile_s,
                     "memory": memory})
        print(f"{model:18s} {kind:12s} {cost['flops'] / 1e9:9.3f} GFLOP {cost['bytes_accessed'] / 1e6:9.1f} MB "
              f"{1e3 * timed['median_s']:9.2f} ms  (compile {compile_s:.1f} s)", flush=True)
    return rows


def main(argv=None):
    args = parse_args(argv)
    if args.cores is not None:  # before jax starts its thread pool, which is sized by the affinity
        os.sched_setaffinity(0, {int(c) for c in args.cores.split(",")})
    if args.smoke:  # compile time is most of a smoke run; its times say nothing about the machine anyway
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + SMOKE_XLA_FLAGS).strip()

    import json

    from nvs_jax import profiling, results
    from nvs_jax.data import generate
    from nvs_jax.io import atomic_write_bytes

    repeats = args.repeats or (2 if args.smoke else 7)
    peak_sizes = (dict(matmul_n=64, copy_mib=2, repeats=2) if args.smoke
                  else dict(matmul_n=2048, copy_mib=256, repeats=5))
    rows = [(m, "smoke", {}) for m, _, _ in ROWS] if args.smoke else list(ROWS)
    data_args = SMOKE_DATA if args.smoke else DATA
    tmp = None
    if args.data is None:
        tmp = Path(tempfile.mkdtemp(prefix="nvs_machine_"))
        data = generate("category", tmp / "category", **data_args, progress=False)
    else:
        data = args.data
    load_start = os.getloadavg()
    t0 = time.perf_counter()
    try:
        peak_before = profiling.machine_peak(**peak_sizes)
        measured = []
        for model, preset, overrides in rows:
            measured += measure(model, preset, overrides, data, repeats)
        peak_after = profiling.machine_peak(**peak_sizes)
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    peak = {**peak_before,
            "flops_per_s": max(peak_before["flops_per_s"], peak_after["flops_per_s"]),
            "bytes_per_s": max(peak_before["bytes_per_s"], peak_after["bytes_per_s"]),
            "fresh_bytes_per_s": max(peak_before["fresh_bytes_per_s"], peak_after["fresh_bytes_per_s"])}
    for r in measured:
        r["roofline"] = profiling.roofline(r["cost"], r["time"]["median_s"], peak)
    record = {"what": "XLA-counted cost, measured time and roofline of each model's train step and one rendered view",
              "cores": profiling.visible_cpus(), "smoke": bool(args.smoke), "repeats": repeats,
              "fraction": FRACTION, "data": {"family": "category", **data_args} if args.data is None else str(data),
              "peak": peak, "peak_before": peak_before, "peak_after": peak_after,
              "rows": measured, "machine": results.machine_info(), "load_avg_start": load_start,
              "load_avg_end": os.getloadavg(), "wall_s": time.perf_counter() - t0, "command": " ".join(sys.argv),
              "xla_flags": os.environ.get("XLA_FLAGS", "")}
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(args.out / "machine.json", (json.dumps(record, indent=1) + "\n").encode())
    plot(record, args.out / "machine.png")
    print(table(record))


def table(record) -> str:
    """The record's rows as a Markdown table, and its peak."""
    p = record["peak"]
    lines = [f"peak: {p['flops_per_s'] / 1e9:.1f} GFLOP/s (float32 matmul n={p['matmul_n']}), "
             f"{p['bytes_per_s'] / 1e9:.1f} GB/s (x + 1 over {p['copy_mib']} MiB, in place; "
             f"{p['fresh_bytes_per_s'] / 1e9:.1f} GB/s into a new array); "
             f"ridge {p['flops_per_s'] / p['bytes_per_s']:.1f} flop/B; cores {record['cores']}",
             "", "| model | kind | GFLOP | MB | ms | GFLOP/s | % peak compute | % peak bandwidth | bound | peak memory |",
             "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | --- | ---: |"]
    for r in record["rows"]:
        c, t, f = r["cost"], r["time"], r["roofline"]
        lines.append(f"| {r['model']} | {r['kind']} | {c['flops'] / 1e9:.3f} | {c['bytes_accessed'] / 1e6:.1f} | "
                     f"{1e3 * t['median_s']:.2f} | {f['flops_per_s'] / 1e9:.2f} | {100 * f['compute_share']:.2f} | "
                     f"{100 * f['bandwidth_share']:.2f} | {f['bound']} | "
                     + (f"{r['memory']['peak_bytes'] / 2**20:.1f} MiB |" if r.get("memory") else "— |"))
    return "\n".join(lines)


def plot(record, path):
    """Log-log roofline: achieved FLOP/s against arithmetic intensity, the measured roofs, one marker per
    model and step kind."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from nvs_jax.visual import save_figure

    p = record["peak"]
    pf, pb = p["flops_per_s"], p["bytes_per_s"]
    pts = [r for r in record["rows"] if r["roofline"]["intensity"] is not None]
    xs = [r["roofline"]["intensity"] for r in pts] + [pf / pb]
    lo, hi = min(xs) / 4, max(xs) * 4
    grid = np.geomspace(lo, hi, 200)
    fig, ax = plt.subplots(figsize=(7, 4.6))
    ax.loglog(grid, np.minimum(pf, pb * grid), color="black", lw=1.5,
              label=f"peak: {pf / 1e9:.0f} GFLOP/s, {pb / 1e9:.0f} GB/s")
    ax.loglog(grid, p["fresh_bytes_per_s"] * grid, color="gray", lw=1, ls=":",
              label=f"bandwidth into new pages: {p['fresh_bytes_per_s'] / 1e9:.1f} GB/s")
    ax.axvline(pf / pb, color="gray", lw=0.5, ls="--")
    colours = {m: f"C{i}" for i, m in enumerate(dict.fromkeys(r["model"] for r in pts))}
    markers = {"train_step": "o", "render_view": "s"}
    for r in pts:
        x, y = r["roofline"]["intensity"], r["roofline"]["flops_per_s"]
        ax.loglog([x], [y], marker=markers[r["kind"]], color=colours[r["model"]], ls="none", ms=8)
        ax.annotate(f"{r['model']} {r['kind'].replace('_', ' ')}", (x, y), textcoords="offset points",
                    xytext=(7, 3) if r["kind"] == "train_step" else (7, -9), fontsize=7)
    ax.set_xlabel("arithmetic intensity (XLA-counted flop / byte)")
    ax.set_ylabel("achieved FLOP/s")
    ax.set_xlim(lo, hi)
    ys = [r["roofline"]["flops_per_s"] for r in pts]
    ax.set_ylim(min(ys + [pb * lo]) / 3, pf * 3)
    ax.set_title(f"{'smoke: ' if record['smoke'] else ''}float32 roofline on cores {record['cores']} "
                 f"({record['machine']['cpu']})", fontsize=9)
    ax.legend(fontsize=7, loc="lower right")
    ax.grid(True, which="both", lw=0.3, alpha=0.5)
    save_figure(fig, path)


if __name__ == "__main__":
    main()
