"""Compare two sets of evaluation records (each a folder of ``seedS/`` records, as run.py and ``nvs-jax
evaluate --out DIR/seedS`` write them): the mean ± across-seed std of each, and the claim "A beats B"
on each metric with a two-level paired bootstrap 95 % interval (`nvs_jax.results.finding`).

    .venv/bin/python experiments/synsin/compare.py results/explore/gt_depth_g32 results/runs/synsin_gt_depth
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

METRICS = ["psnr", "psnr_vis", "psnr_invis", "ssim", "ssim_vis", "ssim_invis"]


def load(folder: Path) -> list[dict]:
    from nvs_jax import results

    recs = [results.read_record(p) for p in sorted(Path(folder).glob("seed*")) if (p / "metrics.json").exists()]
    if not recs:
        raise SystemExit(f"{folder}: no seed*/metrics.json records")
    return recs


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("a", help="folder of records of model A")
    p.add_argument("b", help="folder of records of model B")
    p.add_argument("--metrics", default=",".join(METRICS))
    p.add_argument("--json", default="", help="also write the table and findings here")
    args = p.parse_args(argv)
    from nvs_jax import results

    metrics = args.metrics.split(",")
    recs = {"A": load(Path(args.a)), "B": load(Path(args.b))}
    out = {"a": args.a, "b": args.b, "seeds": {k: [r.get("seed") for r in v] for k, v in recs.items()},
           "tables": {}, "findings": []}
    for name, rs in recs.items():
        table = results.seed_table([r["per_example_values"] for r in rs], metrics)
        out["tables"][name] = table
        print(name, f"({len(rs)} seeds):", ", ".join(
            f"{m} {table[m]['mean']:.3f} ± {table[m]['std_seeds']:.3f}" for m in metrics))
    for m in metrics:
        va, vb = (results.stack_seeds([r["per_example_values"] for r in recs[k]], m) for k in "AB")
        f = results.finding(f"A beats B on {m}", va, vb)
        out["findings"].append({"metric": m, **f})
        print(f"{m}: A - B = {f['mean']:+.3f} [{f['lo']:+.3f}, {f['hi']:+.3f}] -> {f['verdict']}")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1, default=float) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
