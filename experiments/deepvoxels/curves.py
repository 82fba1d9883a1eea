"""DeepVoxels' learning curves at the 10-view regime of `sparse.py`: val PSNR (and the PSNR of 4 of its
training views) every 500 steps up to 4,000 steps, beside nearest neighbour's val PSNR on the same 8
views, per object, so that a reader sees where, and whether, each object's curve crosses it.

    PYOPENGL_PLATFORM=egl .venv/bin/python experiments/deepvoxels/sparse.py run --rows deepvoxels_relu --seeds 0 \\
        --steps 4000 --out experiments/deepvoxels/results/sparse_steps4000            # ≈ 1 h on one core
    .venv/bin/python experiments/deepvoxels/curves.py

The 4,000-step runs (twice the table's budget) continue `sparse.py`'s 2,000-step ones (the same work
dirs; Adam at a constant rate, so a continued run is one long run). Reads only records: each run's ``curve.csv`` (``val/psnr``,
``train/psnr``, written by the trainer at every validation) under ``RECORDS/runs/OBJECT/ROW/seedS``, and
nearest neighbour's val PSNR at 10 views from ``results/view_rule.json`` (the rule's own scores: the same
objects, cameras, 8 val views and evaluator, `deepvoxels.evaluator`). The compact nets' seed-0 curve to
2,000 steps (``results/sparse``) is drawn beside the official blocks' where its records hold one.

Everything here is on val: no test view is scored. "Crossing" is the first validation at which the
curve is at or above nearest neighbour's level; the curve is one seed's mean over 8 views, so it is a
description, with no interval; the pooled claims with intervals are `sparse.py`'s (spiral, 2,000 steps).

Writes ``RECORDS/curves.json``, ``RECORDS/curves.md`` and ``RECORDS/curves.png``.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
OBJECTS = ("cube", "sphere", "vase", "chair", "pedestal", "mug")
VIEWS = 10
MARKS = (1000, 2000, 3000, 4000)


def read_curve(path: Path) -> dict[str, list[float]]:
    """{column: values} of a record's ``curve.csv`` at each validation step (the trainer writes a step's
    val and training-view scores on rows of their own; they are merged by step, NaN where absent)."""
    by_step: dict[int, dict[str, float]] = {}
    with open(path, newline="") as f:
        for r in csv.DictReader(f):
            for k in ("val/psnr", "train/psnr"):
                if r.get(k):
                    d = by_step.setdefault(int(r["step"]), {})
                    d[k] = float(r[k])
                    d["minutes"] = max(d.get("minutes", 0.0), float(r["minutes"]))
    steps = sorted(s for s, d in by_step.items() if "val/psnr" in d)
    if not steps:
        raise SystemExit(f"{path}: no val/psnr in the curve")
    return {"step": [float(s) for s in steps], **{k: [by_step[s].get(k, math.nan) for s in steps]
                                                   for k in ("minutes", "val/psnr", "train/psnr")}}


def nn_levels(view_rule: Path, views: int = VIEWS) -> dict[str, float]:
    """Nearest neighbour's mean val PSNR per object at ``views`` training views (`view_rule.py`'s record)."""
    d = json.loads(view_rule.read_text())
    per = d["per_object"]
    return {o: float(per[o][str(views)]["val_psnr_mean"]) for o in per}


def summarise(curve: dict[str, list[float]], nn: float) -> dict:
    """The curve's values at `MARKS`, its best, the first step at or above ``nn`` and the overfitting
    (training − val PSNR) at its last validation."""
    steps, val, tr = curve["step"], curve["val/psnr"], curve["train/psnr"]
    at = {int(s): v for s, v in zip(steps, val)}
    best = max(range(len(val)), key=lambda i: val[i])
    cross = next((int(s) for s, v in zip(steps, val) if v >= nn), None)
    # minutes since the run's first log: a continued run's include the pause before it was continued
    return {"last_step": int(steps[-1]), "minutes_since_first_log": curve["minutes"][-1],
            "val_psnr_at": {str(m): at.get(m) for m in MARKS}, "best_step": int(steps[best]),
            "best_val_psnr": val[best], "nn_val_psnr": nn, "first_step_at_or_above_nn": cross,
            "last_minus_nn": val[-1] - nn,
            "train_minus_val_last": (tr[-1] - val[-1]) if not math.isnan(tr[-1]) else None}


def plot(path: Path, curves: dict, compact: dict, nn: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    objs = [o for o in OBJECTS if o in curves or o in nn]
    cols = 3
    fig, axes = plt.subplots(math.ceil(len(objs) / cols), cols, figsize=(4.2 * cols, 3.2 * math.ceil(len(objs) / cols)),
                             squeeze=False, sharex=True)
    for ax, o in zip(axes.flat, objs):
        if o not in curves:  # e.g. a run that diverged: the harness records none (its results.md names it)
            ax.text(0.5, 0.85, "no record of this run", ha="center", va="center", transform=ax.transAxes)
        for i, (seed, c) in enumerate(sorted(curves.get(o, {}).items())):
            ax.plot(c["step"], c["val/psnr"], "-o", ms=3, color=f"C{i}", label=f"val, official blocks, seed {seed}")
            ax.plot(c["step"], c["train/psnr"], "--", color=f"C{i}", alpha=0.6, label=f"4 training views, seed {seed}")
        for seed, c in sorted(compact.get(o, {}).items()):
            ax.plot(c["step"], c["val/psnr"], ":s", ms=3, color="k", alpha=0.7, label=f"val, compact nets, seed {seed}")
        ax.axhline(nn[o], color="C3", lw=1.5, label="nearest neighbour, val")
        ax.set_title(o)
        ax.set_ylabel("PSNR (dB)")
        ax.grid(alpha=0.3)
    for ax in axes.flat[len(objs):]:
        ax.set_visible(False)
    for ax in axes[-1]:
        ax.set_xlabel("step")
    next(ax for ax, o in zip(axes.flat, objs) if o in curves).legend(fontsize=7)
    fig.suptitle(f"DeepVoxels at {VIEWS} training views: val PSNR against nearest neighbour's (64², cpu preset)")
    from nvs_jax.visual import save_figure

    save_figure(fig, path, dpi=110)


def table(summary: dict) -> str:
    fmt = lambda v, p=2: "—" if v is None else f"{v:.{p}f}"  # noqa: E731
    lines = ["| object | NN val | " + " | ".join(f"step {m}" for m in MARKS)
             + " | best (step) | first step ≥ NN | last − NN | train − val (last) |",
             "|---" * (6 + len(MARKS)) + "|"]
    for o, s in summary.items():
        lines.append(f"| {o} | {fmt(s['nn_val_psnr'])} | " + " | ".join(fmt(s["val_psnr_at"][str(m)]) for m in MARKS)
                     + f" | {fmt(s['best_val_psnr'])} ({s['best_step']}) | {s['first_step_at_or_above_nn'] or 'never'}"
                     + f" | {s['last_minus_nn']:+.2f} | {fmt(s['train_minus_val_last'])} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--records", type=Path, default=HERE / "results" / "sparse_steps4000",
                    help="a results folder with runs/OBJECT/ROW/seedS/curve.csv")
    ap.add_argument("--row", default="deepvoxels_relu", help="the row (the official blocks with ReLU: its seed-0 "
                    "runs, one of which diverged, motivated the tanh candidate)")
    ap.add_argument("--compact", type=Path, default=HERE / "results" / "sparse",
                    help="records holding the compact row's curves (deepvoxels_compact), drawn beside")
    ap.add_argument("--view-rule", type=Path, default=HERE / "results" / "view_rule.json")
    args = ap.parse_args(argv)
    if not args.view_rule.is_file():
        raise SystemExit(f"--view-rule {args.view_rule}: missing; run experiments/deepvoxels/view_rule.py")
    nn = nn_levels(args.view_rule)
    curves, compact = {}, {}
    for o in OBJECTS:
        for seed_dir in sorted((args.records / "runs" / o / args.row).glob("seed*")):
            if (seed_dir / "curve.csv").is_file():
                curves.setdefault(o, {})[int(seed_dir.name[4:])] = read_curve(seed_dir / "curve.csv")
        f = args.compact / "runs" / o / "deepvoxels_compact" / "seed0" / "curve.csv"
        if o in curves and f.is_file():
            compact[o] = {0: read_curve(f)}
    if not curves:
        raise SystemExit(f"--records {args.records}: no runs/OBJECT/{args.row}/seedS/curve.csv")
    summary = {o: {f"seed{s}": summarise(c, nn[o]) for s, c in sorted(cs.items())} for o, cs in curves.items()}
    first = {o: next(iter(v.values())) for o, v in summary.items()}
    from nvs_jax.io import atomic_write_bytes

    write = lambda path, text: atomic_write_bytes(path, text.encode())  # noqa: E731
    write(args.records / "curves.json", json.dumps(
        {"views": VIEWS, "row": args.row, "nn": "view_rule.json per_object[10].val_psnr_mean",
         "per_object": summary}, indent=1) + "\n")
    write(args.records / "curves.md",
                      f"# DeepVoxels' val PSNR by step at {VIEWS} views (the first seed of each object)\n\n"
                      + table(first) + "".join(f"| {o} | no record |\n" for o in OBJECTS if o in nn and o not in curves))
    plot(args.records / "curves.png", curves, compact, nn)
    missing = [o for o in OBJECTS if o in nn and o not in curves]
    if missing:
        print("no record:", ", ".join(missing))
    print(table(first))
    return 0


if __name__ == "__main__":
    sys.exit(main())
