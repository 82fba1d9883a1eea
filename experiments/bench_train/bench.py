"""Overhead of the shared trainer (`nvs_jax.train.fit`) over a bare jitted step of the same model.

    nice -n 10 .venv/bin/python experiments/bench_train/bench.py [--quick] [--only smoke|cpu] [--repeats N]

For each setting, the same Im2Im train step runs (a) bare: ``jax.jit(train_step, donate_argnums=0)`` on
one device-resident batch, looped N times and blocked once; (b) inside `fit` on a 1-device mesh, with
the dataset feeding batches (host gather + transfer every step), the non-finite guard (latch looked at
every `GUARD_LAG` steps), logging every 50 steps, tensorboard and the progress bar off; the one final
checkpoint is timed apart and subtracted, and its cost reported on its own; (c) `fit` without the
guard; (d) `fit` logging every step; (e) `fit` on a 2-device mesh. Compilation is excluded (the
jitted functions are cached and warmed first). Times are medians over repeats, the variants
interleaved within each repeat so that changing machine load hits all of them. Writes results.json
and overhead.png beside this file.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")

import jax  # noqa: E402
import numpy as np  # noqa: E402

from nvs_jax import camera, models, train  # noqa: E402
from nvs_jax.results import machine_info  # noqa: E402
from nvs_jax.data import Dataset, get_batch  # noqa: E402

HERE = Path(__file__).parent


def room(size: int, pairs: int, seed: int = 0) -> Dataset:
    rng = np.random.default_rng(seed)
    v = 2 * pairs
    images = rng.random((v, size, size, 3), dtype=np.float32)
    k = np.repeat(camera.intrinsics_from_fov(60.0, (size, size))[None], v, 0).astype(np.float32)
    c2w = np.stack([camera.perturb_pose(np.eye(4), rng=rng) for _ in range(v)]).astype(np.float32)
    p = np.stack([np.arange(0, v, 2), np.arange(1, v, 2)], -1).astype(np.int32)
    return Dataset(images, None, k, c2w, np.zeros(v, np.int32), p, {"family": "room", "split": "train"})


def bare_loop(spec, mc, state, batch, n):
    step = bare_step(spec, mc)
    key = jax.random.key(0, impl=train.KEY_IMPL)
    t = time.perf_counter()
    for _ in range(n):
        state, metrics = step(state, batch, key)
    jax.block_until_ready(state)
    return (time.perf_counter() - t) / n, state


_BARE = {}


def bare_step(spec, mc):
    if (spec, mc) not in _BARE:
        _BARE[(spec, mc)] = jax.jit(train.step_function(spec, mc), donate_argnums=0)
    return _BARE[(spec, mc)]


def fit_loop(spec, tc, mc, ds, n, root):
    work = Path(tempfile.mkdtemp(dir=root))
    t = time.perf_counter()
    r = train.fit(spec, ds, work, tc, mc)
    wall = time.perf_counter() - t
    shutil.rmtree(work)
    # Per step without the one final checkpoint (measured on its own below).
    return (r.seconds["loop"] - r.seconds["checkpoint"]) / n, wall


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--only", choices=["smoke", "cpu"], default=None, help="run one setting, keep the other's "
                    "earlier results in results.json")
    ap.add_argument("--repeats", type=int, default=None)
    args = ap.parse_args()
    spec = models.get("im2im_pixels")
    settings = [("smoke 16px B2 (8,16)", 16, "smoke", {"features": "8,16", "pose_features": "8", "batch_size": "2"}),
                ("cpu 64px B8 (16,32,64)", 64, "cpu", {})]
    if args.only:
        settings = [s for s in settings if s[2] == args.only]
    n, repeats = (60, 3) if args.quick else (200, 5)
    repeats = args.repeats or repeats
    root = Path(tempfile.mkdtemp())
    results = {"jax": jax.__version__, "devices": [str(d) for d in jax.devices()], "steps_per_run": n,
               "repeats": repeats, "cpu_count": os.cpu_count(), "machine": machine_info(),
               "load_avg_start": os.getloadavg(), "settings": []}
    for name, size, preset, over in settings:
        base = {**over, "steps": str(n), "progress": "false", "tensorboard": "false", "image_every": "0",
                "eval_every": "0", "ckpt_every": "0", "log_every": "50", "num_devices": "1"}
        variants = {
            "fit": train.resolve_config(spec, preset, base),
            "fit_no_guard": train.resolve_config(spec, preset, {**base, "nan_guard": "false"}),
            "fit_log_every_step": train.resolve_config(spec, preset, {**base, "log_every": "1"}),
            "fit_2_devices": train.resolve_config(spec, preset, {**base, "num_devices": "2"}),
        }
        tc, mc = variants["fit"]
        ds = room(size, 32)
        mesh = train.make_mesh(1)
        host = get_batch(ds, train.batch_indices(len(ds), tc.batch_size, seed=0, step=0))
        batch = jax.device_put(host, jax.devices()[0])
        init_key, loop_key = train.root_keys(0)
        state = jax.device_put(jax.jit(lambda b, k: train.init_state(spec, mc, b, k))(batch, init_key), jax.devices()[0])
        _, state = bare_loop(spec, mc, state, batch, 3)  # compile
        for v, (vtc, vmc) in variants.items():  # compile and warm every trainer variant
            fit_loop(spec, train.TrainConfig(**{**vtc.__dict__, "steps": 2}), vmc, ds, 2, root)
        times = {"bare": [], **{v: [] for v in variants}}
        walls = {v: [] for v in variants}
        for _ in range(repeats):
            t, state = bare_loop(spec, mc, state, batch, n)
            times["bare"].append(t)
            for v, (vtc, vmc) in variants.items():
                t, wall = fit_loop(spec, vtc, vmc, ds, n, root)
                times[v].append(t)
                walls[v].append(wall)
        # The trainer's per-step host work, timed on its own: gathering a batch and sending it to the mesh.
        gather, send = [], []
        for i in range(100):
            t = time.perf_counter()
            h = get_batch(ds, train.batch_indices(len(ds), tc.batch_size, seed=0, step=i))
            t1 = time.perf_counter()
            jax.block_until_ready(train.put_batch(h, mesh))
            gather.append(t1 - t)
            send.append(time.perf_counter() - t1)
        ck = train.Checkpoints(root / "ck", keep=2)
        save = []
        for i in range(5):
            s = state.replace(step=jax.numpy.asarray(i + 1, jax.numpy.int32)) if hasattr(state, "replace") else state
            t = time.perf_counter()
            ck.save(jax.device_put(s, train.shardings(mesh)[0]))
            save.append(time.perf_counter() - t)
        ck.close()
        med = {k: float(np.median(v)) for k, v in times.items()}
        row = {"setting": name, "image_size": size, "batch_size": tc.batch_size, "features": list(mc.features),
               "median_step_s": med, "all_step_s": times,
               "overhead_ratio": {k: med[k] / med["bare"] for k in variants},
               # per repeat, each variant against the bare loop run just before it, then the median
               "paired_ratio_median": {k: float(np.median(np.array(times[k]) / np.array(times["bare"])))
                                       for k in variants},
               "overhead_ms_per_step": {k: 1e3 * (med[k] - med["bare"]) for k in variants},
               "median_fit_call_wall_s": {k: float(np.median(v)) for k, v in walls.items()},
               "checkpoint_save_median_s": float(np.median(save)),
               "host_batch_gather_median_ms": 1e3 * float(np.median(gather)),
               "put_batch_median_ms": 1e3 * float(np.median(send))}
        row.update(steps_per_run=n, repeats=repeats, load_avg_start=results["load_avg_start"],
                   load_avg_end=os.getloadavg())
        results["settings"].append(row)
        print(json.dumps({k: row[k] for k in ("setting", "median_step_s", "overhead_ratio", "paired_ratio_median",
                                               "checkpoint_save_median_s", "host_batch_gather_median_ms",
                                               "put_batch_median_ms")}, indent=1), flush=True)
    results["load_avg_end"] = os.getloadavg()
    out = HERE / "results.json"
    if args.only and out.exists():  # keep the other setting's rows from an earlier run
        old = json.loads(out.read_text())
        keep = [r for r in old.get("settings", []) if r["setting"] not in {r2["setting"] for r2 in results["settings"]}]
        for r in keep:
            r.setdefault("steps_per_run", old.get("steps_per_run"))
            r.setdefault("repeats", old.get("repeats"))
            r.setdefault("load_avg_start", old.get("load_avg_start"))
            r.setdefault("load_avg_end", old.get("load_avg_end"))
        results["settings"] = sorted(keep + results["settings"], key=lambda r: r["image_size"])
    out.write_text(json.dumps(results, indent=1) + "\n")
    plot(results)
    shutil.rmtree(root, ignore_errors=True)


def plot(results):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = results["settings"]
    keys = ["bare", "fit", "fit_no_guard", "fit_log_every_step", "fit_2_devices"]
    fig, axes = plt.subplots(1, len(rows), figsize=(5 * len(rows), 3.5), squeeze=False)
    for ax, r in zip(axes[0], rows):
        vals = [1e3 * r["median_step_s"][k] for k in keys]
        ax.bar(range(len(keys)), vals, color=["tab:gray"] + ["tab:blue"] * (len(keys) - 1))
        ax.set_xticks(range(len(keys)), [k.replace("fit_", "fit\n") for k in keys], fontsize=8)
        ax.set_ylabel("ms / step (median)")
        ax.set_title(r["setting"], fontsize=9)
    fig.tight_layout()
    fig.savefig(HERE / "overhead.png", dpi=100)


if __name__ == "__main__":
    main()
