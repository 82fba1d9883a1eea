"""Test PSNR of one model against training steps and wall-clock: train once with a checkpoint every
``--every`` steps (all kept), then score every checkpoint on the held-out test pairs.

    .venv/bin/python experiments/synsin/curve.py synsin_gt_depth --steps 4000 --out results/curves/gt_depth.json

The question it answers: how long a model must train on this machine before it reaches a level (for
SynSin w/ GT, the non-learned GT-depth splat it is given: ``references.py``).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("model")
    p.add_argument("--data", default="out/data/room_synsin")
    p.add_argument("--workdir", default=None, help="default out/synsin_curves/MODEL")
    p.add_argument("--steps", type=int, default=4000)
    p.add_argument("--every", type=int, default=500)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="JSON: one row per checkpoint")
    p.add_argument("overrides", nargs="*", help="key=value config overrides")
    args = p.parse_args(argv)
    if args.steps < 1 or args.every < 1:
        raise SystemExit("--steps and --every must be >= 1")

    from nvs_jax import models, train
    from nvs_jax.data import load_dataset

    spec = models.get(args.model)
    extra = dict(a.split("=", 1) for a in args.overrides)
    ov = {"steps": str(args.steps), "seed": str(args.seed), "progress": "false", "batch_size": "4",
          "ckpt_every": str(args.every), "eval_every": str(args.every), "keep": str(args.steps // args.every + 1),
          **extra}
    train_cfg, model_cfg = train.resolve_config(spec, "cpu", ov)
    work = Path(args.workdir or f"out/synsin_curves/{args.model}")
    t0 = time.perf_counter()
    res = train.fit(spec, load_dataset(args.data, "train"), work, train_cfg, model_cfg,
                    val_ds=load_dataset(args.data, "val"), preset="cpu", data_path=args.data)
    train_time = time.perf_counter() - t0
    times = {}
    for line in (work / "metrics.jsonl").read_text().splitlines():
        r = json.loads(line)
        times.setdefault(r["step"], r["time"])
    start = min(times.values())
    rows = []
    for s in range(args.every, args.steps + 1, args.every):
        per = train.score_run(work, args.data, "test", model=args.model, checkpoint=s, keep_predictions=0)
        per = per.evaluation.per_example
        rows.append({"step": s, "minutes": (times.get(s, np.nan) - start) / 60,
                     **{k: float(np.nanmean(per[k])) for k in per if k != "index"}})
        print(rows[-1], flush=True)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"model": args.model, "overrides": extra, "train_time_s": train_time,
                               "steps_per_second": res.steps_per_second, "rows": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
