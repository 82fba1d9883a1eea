"""The step time of DeepVoxels at each feature resolution of `features.py`, measured in one process on one
core (the compiled train steps alternate on the same batches), so `features.py` can give each row the
same wall time: its steps = 2,000 × (the cpu preset's step time / the row's).

    PYOPENGL_PLATFORM=egl .venv/bin/python experiments/deepvoxels/feature_steps.py [--repeats 15]

Cost: a few minutes, most of it compiling. Writes results/features/step_time.json.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
OUT = HERE / "results" / "features" / "step_time.json"
FEATURES = (16, 32)  # the cpu preset's ¼ of a 64² image, and ½


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--data", type=Path, default=Path("out/data/deepvoxels_sparse/chair"))
    args = ap.parse_args(argv)
    if args.repeats < 3:
        ap.error("--repeats must be >= 3")
    if not (args.data / "meta.json").is_file():
        ap.error(f"--data {args.data}: no dataset there (run experiments/deepvoxels/sparse.py run first, or "
                 "generate an object dataset)")
    cpus = sorted(os.sched_getaffinity(0))
    os.sched_setaffinity(0, cpus[:1])

    import jax

    from nvs_jax import models, train
    from nvs_jax.data import load_dataset
    from nvs_jax.io import atomic_write_bytes

    spec = models.get("deepvoxels")
    steps, batches = {}, None
    for f in FEATURES:
        # the compact nets and ReLU, those of features.py's rows (measured before the preset took the official blocks)
        tc, mc = train.resolve_config(spec, "cpu", {"num_devices": "1", "feature_size": str(f), "blocks": "compact",
                                                    "gru_candidate": "relu"})
        ds = load_dataset(args.data, "train", image_size=tc.image_size)
        if batches is None:
            batches = [train.train_batch(spec, mc, ds, tc, i) for i in range(args.repeats + 1)]
        state = train.init_state(spec, mc, batches[0], jax.random.key(0, impl="rbg"))
        key = jax.random.key(1, impl="rbg")
        t = time.perf_counter()
        compiled = jax.jit(train.step_function(spec, mc)).lower(state, batches[0], key).compile()
        steps[f] = {"compiled": compiled, "state": state, "key": key, "compile_s": time.perf_counter() - t,
                    "times": []}
    for b in batches:  # the first step of each is a warm-up
        for f in FEATURES:
            s = steps[f]
            t = time.perf_counter()
            s["state"], _ = s["compiled"](s["state"], b, s["key"])
            jax.block_until_ready(s["state"])
            s["times"].append(time.perf_counter() - t)
    res = {"features": {str(f): {"step_s": float(np.median(steps[f]["times"][1:])), "step_times_s": steps[f]["times"],
                                 "compile_s": steps[f]["compile_s"]} for f in FEATURES},
           "repeats": args.repeats, "data": str(args.data), "loadavg": list(os.getloadavg()),
           "note": "one process pinned to one core; the steps alternate between the feature sizes on the same batches"}
    base = res["features"][str(FEATURES[0])]["step_s"]
    for f in FEATURES:
        res["features"][str(f)]["ratio_to_16"] = res["features"][str(f)]["step_s"] / base
    OUT.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(OUT, json.dumps(res, indent=1).encode())
    print(json.dumps({f: {k: v for k, v in d.items() if k != "step_times_s"} for f, d in res["features"].items()},
                     indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
