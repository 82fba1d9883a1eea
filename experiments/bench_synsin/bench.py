"""Cost of one SynSin train step per variant, and the renderer's share of it.

    nice -n 5 .venv/bin/python experiments/bench_synsin/bench.py             # all variants + paper config
    nice -n 5 .venv/bin/python experiments/bench_synsin/bench.py --quick     # two variants, 1 repeat
    .venv/bin/python experiments/bench_synsin/bench.py --out DIR             # write elsewhere

For every SynSin variant registered in `nvs_jax.models` (``synsin``, ``synsin_<variant>``) and the
``im2im`` baseline, at the ``cpu`` preset (64², batch 4), on one batch of ``room`` pairs:

* ``step``: the jitted train step (generator and discriminator Adam steps, fwd + bwd), compiled once
  with ``jax.jit(...).lower(...).compile()``; median seconds of repeated calls after one warm-up call.
* ``memory``: XLA's buffer assignment for the compiled step (``compiled.memory_analysis()``):
  arguments, outputs and temporaries, their sum the peak estimate (not the process RSS).
* ``renderer``: the renderer alone, forward + backward, on the shapes the model gives it, with a
  gradient where the model takes one: `nvs_jax.synsin.render_points` (the batch's source depth
  unprojected, moved by ``tgt_from_src`` and splatted with `splat_points` vmapped over the batch),
  the function the model calls, with gradients to the features (unless the ``rgb`` ablation splats
  input colours) and to the depth (unless it is the ground truth); for the voxel variants
  `nvs_jax.synsin.render_voxels` (`voxels.lift` + `sample_frustum` + `composite_depth`) with the
  occlusion network's logits as an input (the network itself counts as model, not renderer) and
  gradients to the features and the logits. ``share`` = renderer fwd+bwd time / step time.

Each repeat runs every variant's step and renderer back to back, so that changes in machine load hit
all of them alike; medians over repeats are reported. Then SynSin's paper configuration
(`variant_config("synsin", "paper")`, 256², batch 1) is measured the same way. Writes
``results.json`` and ``step_time.png`` into the output folder (default: this folder).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from nvs_jax import camera, models, results, synsin, train
from nvs_jax.data import Dataset, get_batch, load_dataset

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent
DATA = ROOT / "out" / "data" / "room_synsin"
VARIANTS = ["synsin", "synsin_small_footprint", "synsin_hard_z", "synsin_rgb", "synsin_gt_depth",
            "synsin_depth_supervised", "synsin_vox_ours", "synsin_vox_unet", "im2im"]
QUICK = ["synsin", "synsin_vox_ours"]
OVERRIDES = {"tensorboard": "false"}


# --------------------------------------------------------------------------------------------------
# Inputs


def room(size: int, pairs: int, seed: int = 0) -> Dataset:
    """A fake ``room`` split: random images, depths in [1, 6] m, perturbed poses around the identity."""
    rng = np.random.default_rng(seed)
    v = 2 * pairs
    images = rng.random((v, size, size, 3), dtype=np.float32)
    depths = rng.uniform(1.0, 6.0, (v, size, size)).astype(np.float32)
    k = np.repeat(camera.intrinsics_from_fov(60.0, (size, size))[None], v, 0).astype(np.float32)
    c2w = np.stack([camera.perturb_pose(np.eye(4), rng=rng) for _ in range(v)]).astype(np.float32)
    p = np.stack([np.arange(0, v, 2), np.arange(1, v, 2)], -1).astype(np.int32)
    return Dataset(images, depths, k, c2w, np.zeros(v, np.int32), p, {"family": "room", "split": "train"})


def load_batch(size: int, batch: int):
    """The first ``batch`` pairs of ``out/data/room_synsin`` (resized to ``size``), else a fake room."""
    if (DATA / "meta.json").exists():
        ds = load_dataset(DATA, "train", image_size=size)
        source = f"{DATA.relative_to(ROOT)} train, pairs 0..{batch - 1}, at {size}²"
    else:
        ds = room(size, batch)
        source = f"synthetic room (random images and depths), {size}²"
    return {k: jnp.asarray(v) for k, v in get_batch(ds, np.arange(batch)).items()}, source


# --------------------------------------------------------------------------------------------------
# Measurement helpers


def block(x):
    return jax.block_until_ready(x)


def timed(fn, *args) -> float:
    t = time.perf_counter()
    block(fn(*args))
    return time.perf_counter() - t


def compile_fn(fn, *args):
    """(compiled executable, compile seconds, memory dict) of ``jax.jit(fn)`` for ``args``."""
    t = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    seconds = time.perf_counter() - t
    return compiled, seconds, train.compiled_memory(compiled)


# --------------------------------------------------------------------------------------------------
# The renderer alone, as the model calls it


def renderer_case(cfg, batch):
    """(fwd+bwd function, its args, description) of the variant's renderer, or None (no renderer)."""
    rng = np.random.default_rng(0)
    b, h, w, _ = batch["src_image"].shape
    pose, kmat = batch["tgt_from_src"], batch["intrinsics"]
    if cfg.renderer == "points":
        depth = jnp.clip(batch["src_depth"], cfg.min_depth, cfg.max_depth)
        c = cfg.feature_dim if cfg.use_features else 3
        feats = jnp.asarray(rng.uniform(-1, 1, (b, h, w, c)).astype(np.float32))
        cot = jnp.asarray(rng.standard_normal((b, h, w, c)).astype(np.float32))
        wrt = tuple(i for i, on in ((0, cfg.use_features), (1, cfg.depth_source == "predicted")) if on)

        def loss(f, d):
            return jnp.vdot(synsin.render_points(cfg, f, d, pose, kmat)[0], cot)

        desc = dict(kind="points", n=h * w, c=c, image=[h, w], radius=cfg.splat_radius(h),
                    k=cfg.points_per_pixel, gamma=cfg.gamma, compositor=cfg.compositor,
                    grad_wrt=[["features", "depth"][i] for i in wrt])
        return jax.value_and_grad(loss, argnums=wrt), (feats, depth), desc
    hl, wl = h // cfg.voxel_scale, w // cfg.voxel_scale
    feats = jnp.asarray(rng.uniform(-1, 1, (b, hl, wl, cfg.feature_dim)).astype(np.float32))
    logits = jnp.asarray(rng.standard_normal((b, cfg.voxel_planes, hl, wl)).astype(np.float32))
    cot = jnp.asarray(rng.standard_normal((b, hl, wl, cfg.feature_dim)).astype(np.float32))

    def loss(f, lg):
        return jnp.vdot(synsin.render_voxels(cfg, f, pose, kmat, lambda fr: lg)[0], cot)

    desc = dict(kind="voxels", grid=cfg.voxel_resolution, planes=cfg.voxel_planes, c=cfg.feature_dim,
                image=[hl, wl], grad_wrt=["features", "logits"])
    return jax.value_and_grad(loss, argnums=(0, 1)), (feats, logits), desc


# --------------------------------------------------------------------------------------------------
# One model: compile the step (and its renderer), then time calls


class Case:
    def __init__(self, name: str, preset: str, batch_size: int, batch):
        self.name = name
        spec = models.get(name)
        _, self.cfg = train.resolve_config(spec, preset, {**OVERRIDES, "batch_size": str(batch_size)})
        init_key, loop_key = jax.random.split(jax.random.key(0, impl=train.KEY_IMPL))
        t = time.perf_counter()
        self.state = block(jax.jit(lambda b, k: train.init_state(spec, self.cfg, b, k))(batch, init_key))
        self.init_s = time.perf_counter() - t
        self.args = (self.state, batch, loop_key)
        self.step, self.compile_s, self.memory = compile_fn(
            train.step_function(spec, self.cfg), *self.args)
        self.warmup_s = timed(self.step, *self.args)
        self.step_s = []
        self.render = None
        case = renderer_case(self.cfg, batch) if hasattr(self.cfg, "renderer") else None
        if case is not None:
            fn, rargs, self.render_desc = case
            self.render, self.render_compile_s, self.render_memory = compile_fn(fn, *rargs)
            self.render_args = rargs
            self.render_warmup_s = timed(self.render, *rargs)
            self.render_s = []

    def run_once(self):
        self.step_s.append(timed(self.step, *self.args))
        if self.render is not None:
            self.render_s.append(timed(self.render, *self.render_args))

    def row(self) -> dict:
        step = float(np.median(self.step_s))
        r = dict(name=self.name, step_s=step, step_all_s=self.step_s, compile_s=self.compile_s,
                 warmup_s=self.warmup_s, init_s=self.init_s, memory=self.memory, config=config_summary(self.cfg))
        if self.render is not None:
            rend = float(np.median(self.render_s))
            r.update(renderer=self.render_desc, renderer_fwdbwd_s=rend, renderer_all_s=self.render_s,
                     renderer_compile_s=self.render_compile_s, renderer_memory=self.render_memory,
                     renderer_share=rend / step,
                     renderer_share_paired=float(np.median(np.array(self.render_s) / np.array(self.step_s))))
        return r


def config_summary(cfg) -> dict:
    keys = ("renderer", "nets", "use_features", "feature_dim", "depth_source", "depth_supervision",
            "radius_256", "points_per_pixel", "gamma", "compositor", "voxel_resolution", "voxel_planes",
            "features", "pose_features")
    return {k: getattr(cfg, k) for k in keys if hasattr(cfg, k)}


def progress(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')} load {os.getloadavg()[0]:.2f}] {msg}", flush=True)


def mb(x) -> str:
    return "n/a" if x is None else f"{x / 2 ** 20:.1f} MB"


def build(name, preset, batch_size, batch) -> Case:
    c = Case(name, preset, batch_size, batch)
    msg = (f"{name}: compiled step in {c.compile_s:.1f} s, warm-up {c.warmup_s:.3f} s, "
           f"peak {mb(c.memory and c.memory['peak_bytes'])}")
    if c.render is not None:
        msg += f"; renderer compiled in {c.render_compile_s:.1f} s, warm-up {c.render_warmup_s:.3f} s"
    progress(msg)
    return c


def run_repeats(cases, repeats: int) -> list:
    loads = []
    for i in range(repeats):
        for c in cases:
            c.run_once()
            rend = f", renderer {c.render_s[-1]:.3f} s" if c.render is not None else ""
            progress(f"repeat {i + 1}/{repeats} {c.name}: step {c.step_s[-1]:.3f} s{rend}")
        loads.append(list(os.getloadavg()))
    return loads


# --------------------------------------------------------------------------------------------------
# Output


def write_json(path: Path, obj) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(obj, f, indent=1)
        f.write("\n")
    os.replace(tmp, path)


def plot(res, out_dir: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = res["cpu"]["rows"]
    paper = res.get("paper", {}).get("row")
    fig, axes = plt.subplots(1, 3 if paper else 2, figsize=(15 if paper else 11, 4.2),
                             gridspec_kw={"width_ratios": [3, 2, 1] if paper else [3, 2]})
    names = [r["name"].replace("synsin_", "") for r in rows]
    y = np.arange(len(rows))[::-1]
    step = np.array([r["step_s"] for r in rows]) * 1e3
    rend = np.array([r.get("renderer_fwdbwd_s", 0.0) for r in rows]) * 1e3
    ax = axes[0]
    ax.barh(y, np.minimum(rend, step), color="tab:orange", label="renderer fwd+bwd (timed alone)")
    ax.barh(y, step - np.minimum(rend, step), left=np.minimum(rend, step), color="tab:blue",
            label="rest of the step")
    for yi, r, s in zip(y, rows, step):
        if "renderer_share" in r:
            ax.text(s, yi, f" {100 * r['renderer_share']:.0f} %", va="center", fontsize=8)
    ax.set_yticks(y, names, fontsize=8)
    ax.set_xlabel("ms per train step (median)")
    ax.set_title(f"cpu preset, {rows[0]['image'][0]}², batch {res['cpu']['batch_size']}", fontsize=9)
    ax.legend(fontsize=7, loc="best")
    ax = axes[1]
    peak = [(r["memory"] or {}).get("peak_bytes", 0) / 2 ** 20 for r in rows]
    ax.barh(y, peak, color="tab:gray")
    ax.set_yticks(y, names, fontsize=8)
    ax.set_xlabel("peak MB (XLA buffer assignment)")
    ax.set_title("compiled step memory", fontsize=9)
    if paper:
        ax = axes[2]
        s, r = paper["step_s"], paper.get("renderer_fwdbwd_s", 0.0)
        ax.bar([0], [min(r, s)], color="tab:orange")
        ax.bar([0], [s - min(r, s)], bottom=[min(r, s)], color="tab:blue")
        ax.text(0, s, f"{100 * r / s:.0f} %", ha="center", va="bottom", fontsize=8)
        ax.set_xticks([0], ["synsin\npaper"], fontsize=8)
        ax.set_ylabel("s per train step (median)")
        ax.set_title(f"paper config, 256², batch {res['paper']['batch_size']}", fontsize=9)
    fig.suptitle(f"SynSin train step on {res['device']} ({res['cpu_count']} cores, shared)", fontsize=10)
    fig.tight_layout()
    fig.savefig(out_dir / "step_time.png", dpi=110)
    plt.close(fig)


# --------------------------------------------------------------------------------------------------


def section(names, preset, size, batch_size, repeats) -> dict:
    batch, source = load_batch(size, batch_size)
    progress(f"== {preset}: {len(names)} models at {size}², batch {batch_size} ({source})")
    cases = [build(n, preset, batch_size, batch) for n in names]
    loads = run_repeats(cases, repeats)
    rows = [dict(c.row(), image=[size, size]) for c in cases]
    for c in cases:
        del c.state, c.args  # free the states before the next section
    return dict(preset=preset, image_size=size, batch_size=batch_size, repeats=repeats, data=source,
                load_avg_after_repeat=loads, rows=rows)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help=f"only {', '.join(QUICK)}, 1 repeat, no paper config")
    ap.add_argument("--repeats", type=int, default=None, help="repeats of the cpu section (default 5)")
    ap.add_argument("--paper-repeats", type=int, default=2, help="repeats of the paper config (default 2)")
    ap.add_argument("--no-paper", action="store_true", help="skip the paper configuration")
    ap.add_argument("--out", type=Path, default=HERE, help="output folder (default: this folder)")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    dev = jax.devices()[0]
    res = dict(device=f"{dev.platform}:{getattr(dev, 'device_kind', '')}", jax=jax.__version__,
               cpu_count=os.cpu_count(), machine=results.machine_info(), quick=args.quick,
               load_avg_start=list(os.getloadavg()),
               started=time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()))
    t0 = time.perf_counter()
    repeats = 1 if args.quick else (args.repeats or 5)
    res["cpu"] = section(QUICK if args.quick else VARIANTS, "cpu", 64, 4, repeats)
    write_json(args.out / "results.json", res)
    if not (args.quick or args.no_paper):
        paper = section(["synsin"], "paper", 256, 1, args.paper_repeats)
        paper["row"] = paper.pop("rows")[0]
        paper["note"] = "the paper trains with batch 32 on GPUs; batch 1 on this CPU"
        res["paper"] = paper
    res["load_avg_end"] = list(os.getloadavg())
    res["wall_s"] = time.perf_counter() - t0
    write_json(args.out / "results.json", res)
    plot(res, args.out)
    progress(f"done in {res['wall_s']:.0f} s -> {args.out}")


if __name__ == "__main__":
    main()
