"""Which poses does a DeepVoxels model trained on noisy poses prefer? The cheap probe behind the pose
rows of `sparse_ablations.py`.

    PYOPENGL_PLATFORM=egl .venv/bin/python experiments/deepvoxels/pose_probe.py      # ≈ 1 min, after the rows

For every trained run of its rows ``deepvoxels_noise5`` and ``deepvoxels_noise5_joint`` (the work dirs
under ``out/deepvoxels_sparse_ablations_runs``), the model's render of each of its 10 training views,
from its grid alone, scored by the training loss's L1 (the border left out) against the training image
at three poses: the noisy pose it was trained with, the clean (true) pose, and for the joint row the
pose it refined. A model that explains its views better at the noisy poses than at the true ones has
absorbed the noise: refinement that descends that loss is then not pulled toward the truth.

Writes ``results/sparse_ablations/pose_probe/`` probe.json (per run and view) and findings.json
(paired over the views and seeds of the three objects, `nvs_jax.results.finding`).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
ROWS = ("deepvoxels_noise5", "deepvoxels_noise5_joint")


def main(argv=None) -> int:
    import jax
    import jax.numpy as jnp

    from nvs_jax import deepvoxels as dv
    from nvs_jax import experiment as ex
    from nvs_jax import pose_tools, results, train
    from nvs_jax.io import atomic_write_bytes

    spec_file = ex.load(HERE / "sparse_ablations.py")
    runs = ROOT / spec_file.workdirs
    out = Path(spec_file.out) / "pose_probe"
    rec, rows = {"runs": {}}, {r: {"noisy": [], "clean": [], "refined": []} for r in ROWS}
    prepare = {r.name: r.prepare for r in spec_file.rows if r.name in ROWS}  # the noise the runs trained with
    renderers = {}  # one compiled render per model config

    def render_of(mc):
        if mc not in renderers:
            renderers[mc] = jax.jit(lambda st, c2w, k: dv.predict(mc, st, {"tgt_c2w": c2w, "intrinsics": k})["image"])
        return renderers[mc]

    for task in spec_file.tasks:
        clean = task.dataset("train", 64)
        for row in ROWS:
            noisy = prepare[row](clean)
            for seed in spec_file.seeds:
                wd = runs / task.name / row / f"seed{seed}"
                if not (wd / "checkpoints").is_dir():
                    print(f"{wd}: not trained, left out", flush=True)
                    continue
                spec, tc, mc, _ = train.load_run(wd)
                state = train.restore_state(spec, tc, mc, wd, None, train.make_mesh(1), "latest")
                if tc.steps != int(state.step):
                    print(f"{wd}: at step {int(state.step)} of {tc.steps}, left out", flush=True)
                    continue
                border = dv.border_pixels(mc.image_size)
                render = render_of(mc)
                k = jnp.asarray(clean.intrinsics)
                poses = {"noisy": jnp.asarray(noisy.c2w), "clean": jnp.asarray(clean.c2w)}
                if "pose" in state.params:
                    poses["refined"] = jax.vmap(pose_tools.turn_camera)(poses["noisy"], state.params["pose"])
                img = dv.crop(jnp.asarray(clean.images), border)
                l1 = {name: np.asarray(jnp.mean(jnp.abs(dv.crop(render(state, c2w, k), border) - img), axis=(1, 2, 3)))
                      for name, c2w in poses.items()}
                rec["runs"][f"{task.name}/{row}/seed{seed}"] = {n: v.tolist() for n, v in l1.items()}
                for n, v in l1.items():
                    rows[row][n].append((seed, task.name, v))
                print(f"{task.name} {row} seed {seed}: " + ", ".join(f"L1 at {n} {v.mean():.4f}" for n, v in l1.items()),
                      flush=True)

    def stack(row, name):
        """[seeds, objects · views] of the runs present for every object, seeds in order."""
        got = rows[row][name]
        seeds = sorted({s for s, _, _ in got})
        by = {(s, t): v for s, t, v in got}
        tasks = [t.name for t in spec_file.tasks]
        seeds = [s for s in seeds if all((s, t) in by for t in tasks)]
        return np.stack([np.concatenate([by[(s, t)] for t in tasks]) for s in seeds]) if seeds else None

    found = []
    for row in ROWS:
        a, b = stack(row, "noisy"), stack(row, "clean")
        if a is not None:
            found.append(results.finding(f"{row}: the noisy poses explain its training views better than the clean",
                                         a, b, direction="min"))
    a, b = stack("deepvoxels_noise5_joint", "refined"), stack("deepvoxels_noise5_joint", "noisy")
    if a is not None:
        found.append(results.finding("deepvoxels_noise5_joint: its refined poses explain its views better than the "
                                     "noisy ones", a, b, direction="min"))
    found = results.adjust(found)
    rec["findings"] = found
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out / "probe.json", json.dumps(rec, indent=1).encode())
    atomic_write_bytes(out / "findings.json", json.dumps(found, indent=1).encode())
    for f in found:
        print(f"{f['claim']}: {f['mean']:+.3g} [{f['lo']:+.3g}, {f['hi']:+.3g}] {f['verdict']} (Holm: {f['holm_verdict']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
