"""Would the work-skipping ops pay in DeepVoxels? Its share of the train step that samples the frustum, and
how much of that sampling reads exact zeros, at the benchmark's DeepVoxels configuration.

    PYTHONPATH=. taskset -c 0 .venv/bin/python experiments/compare/skipping.py [--repeats 7] [--out DIR]

`render.voxels` can skip work a scene does not need: ``clip_to_grid`` spreads each ray's D samples over
the part of [near, far] inside the grid's support (it moves samples, it does not drop them), and an
``occupancy`` mask with ``max_samples`` gathers only samples that touch an occupied voxel (exact only
where the volume is zero off the mask). DeepVoxels samples its inpainted grid on D = 2R planes one voxel
apart from the front of the grid's circumscribed sphere. This measures, in one process and on the same
core, at the benchmark's configuration (`machine.py`'s DeepVoxels row: cpu preset, 32², features 16²,
R = 16, C = 16, D = 32, fitted to three views of one car):

* the median time of the model's train step (the trainer's bare step, as `machine.py` times it) and of
  the frustum sampling alone with its gradient (`sample_frustum` of a [R, R, R, C] volume for the
  step's cameras, forward and backward through the volume): the share of the step it could save at most;
* the share of the frustum's samples that lie outside the grid's support (their 8 trilinear taps read
  zero padding), over every camera of the benchmark's orbit: what clipping would stop spending.

Writes ``skipping.json`` into ``--out`` (default ``results/machine/`` beside this file). ~2 min.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--out", type=Path, default=HERE / "results" / "machine")
    ap.add_argument("--data", type=Path, default=None, help="a category dataset (default: generated, as machine.py)")
    args = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp
    import numpy as np

    import machine
    from nvs_jax import camera, deepvoxels, models, profiling, results, train
    from nvs_jax.data import generate, load_dataset
    from nvs_jax.io import atomic_write_bytes
    from nvs_jax.render import voxels

    t0 = time.perf_counter()
    data = args.data or generate("category", Path(tempfile.mkdtemp(prefix="nvs_skip_")) / "category",
                                 **machine.DATA, progress=False)
    model, preset, overrides = machine.ROWS[1]
    spec = models.get(model)
    train_cfg, cfg = train.resolve_config(spec, preset, overrides)
    train_ds, _, drawn = machine.splits(model, data)
    train_ds = machine._sized(train_ds, train_cfg.image_size)
    cfg = spec.configure(cfg, train_ds)
    mesh = train.make_mesh(1)
    batch = train.put_batch(train.train_batch(spec, cfg, train_ds, train_cfg, 0), mesh)
    init_key, loop_key = train.root_keys(train_cfg.seed)
    state = train.make_init(spec, cfg, mesh)(batch, init_key, loop_key)
    step = jax.jit(train.step_function(spec, cfg)).lower(
        state, batch, train.step_key(state), jnp.asarray(machine.FRACTION, jnp.float32)).compile()
    step_args = (state, batch, train.step_key(state), jnp.asarray(machine.FRACTION, jnp.float32))

    # the frustum sampling of the step, alone: the step's target cameras, a volume of the grid's shape
    s, r, c = cfg.feature_size, cfg.grid_resolution, cfg.grid_features
    k = jax.vmap(lambda m: camera.scale_intrinsics(m, s / cfg.image_size))(jnp.asarray(batch["intrinsics"]))
    poses = jnp.asarray(batch["tgt_c2w"])
    depths = jax.vmap(lambda p: deepvoxels.plane_depths(cfg, p))(poses)
    volume = jax.random.normal(jax.random.key(0), (r, r, r, c), jnp.float32)

    def sampled(v):
        fr = jax.vmap(lambda kk, p, z: voxels.sample_frustum(v, cfg.grid, kk, p, image_size=(s, s),
                                                               num_depth=cfg.depth_planes, near=z[0],
                                                               far=z[-1])[0])(k, poses, depths)
        return jnp.sum(fr * fr)

    frustum = jax.jit(jax.value_and_grad(sampled)).lower(volume).compile()
    times = {"train_step": profiling.time_call(step, *step_args, repeats=args.repeats),
             "frustum_fwd_bwd": profiling.time_call(frustum, volume, repeats=args.repeats)}
    # alternate the two once more, so a load change on the shared core shows as a spread, not a bias
    times["train_step_again"] = profiling.time_call(step, *step_args, repeats=args.repeats)

    # samples outside the grid's support, over every camera of the orbit split (exact zeros)
    orbit = load_dataset(data, "orbit")
    outside = []
    for kk, pose in zip(np.asarray(orbit.intrinsics), np.asarray(orbit.c2w)):
        kk = camera.scale_intrinsics(jnp.asarray(kk), s / orbit.image_size[0])
        z = deepvoxels.plane_depths(cfg, jnp.asarray(pose))
        lo, hi, hit = voxels.ray_grid_bounds(cfg.grid, kk, jnp.asarray(pose), image_size=(s, s),
                                             near=float(z[0]), far=float(z[-1]))
        inside = (z[:, None, None] > lo[None]) & (z[:, None, None] < hi[None]) & hit[None]
        outside.append(1.0 - float(jnp.mean(inside)))
    step_s = float(np.median(times["train_step"]["times_s"] + times["train_step_again"]["times_s"]))
    share = times["frustum_fwd_bwd"]["median_s"] / step_s
    record = {"what": "DeepVoxels' frustum sampling (forward + backward) against its train step, and the share of "
                      "its samples outside the grid's support", "data": drawn, "config": {
                          "image_size": cfg.image_size, "feature_size": s, "grid_resolution": r, "grid_features": c,
                          "depth_planes": cfg.depth_planes, "batch_size": int(poses.shape[0])},
              "times": times, "train_step_median_s": step_s, "frustum_share_of_step": share,
              "samples_outside_support": {"mean": float(np.mean(outside)), "min": float(np.min(outside)),
                                          "max": float(np.max(outside)), "cameras": len(outside)},
              "saving_bound": share * float(np.mean(outside)), "cores": profiling.visible_cpus(),
              "machine": results.machine_info(), "wall_s": time.perf_counter() - t0}
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(args.out / "skipping.json", (json.dumps(record, indent=1) + "\n").encode())
    print(f"train step {1e3 * step_s:.1f} ms, frustum fwd+bwd {1e3 * times['frustum_fwd_bwd']['median_s']:.2f} ms "
          f"({100 * share:.1f} % of the step); samples outside the support {100 * np.mean(outside):.1f} % "
          f"(cameras {len(outside)}); at most {100 * record['saving_bound']:.2f} % of the step to save")


if __name__ == "__main__":
    main()
