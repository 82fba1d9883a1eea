"""How many steps DeepVoxels needs at the cpu preset: continue a finished run of ``run.py`` to more steps
and score the test views at each, against nearest neighbour.

    PYOPENGL_PLATFORM=egl python experiments/deepvoxels/longer.py [--object pedestal] [--seed 0]
        [--targets 4000,6000,8000]

The run's work dir (``--workdirs/OBJECT/deepvoxels/seedS``, trained by ``run.py`` to ``--base`` steps) is
copied once to ``--longdirs/OBJECT/seedS`` and continued there with the same schedule (Adam at a constant
learning rate, so continuing is training longer); the original stays as ``run.py`` left it. At each target
the test views are scored (`nvs_jax.train.score_run`, last step) into an evaluation record
``--out/runs/OBJECT/deepvoxels_T/seedS``; ``--out/steps.md`` / ``steps.json`` / ``steps.png`` give test
PSNR and SSIM against steps and wall-clock minutes, nearest neighbour's record beside them, and a paired
bootstrap interval of DeepVoxels − nearest neighbour at each target (`nvs_jax.results.finding`).
Resumable: a recorded target is skipped, an interrupted one continues from its latest checkpoint.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--object", default="pedestal")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--base", type=int, default=2000, help="steps of the run.py run that is continued")
    p.add_argument("--targets", default="4000,6000,8000", help="comma-separated step counts, increasing")
    p.add_argument("--data", default="out/data/deepvoxels")
    p.add_argument("--workdirs", default="out/deepvoxels_runs")
    p.add_argument("--longdirs", default="out/deepvoxels_longer")
    p.add_argument("--runs-out", default=str(HERE / "results"), help="run.py's --out (nearest neighbour's record)")
    p.add_argument("--out", default=str(HERE / "results" / "explore" / "longer"))
    args = p.parse_args(argv)

    from nvs_jax import models, results, train
    from nvs_jax.data import load_dataset
    from nvs_jax.data.dataset import atomic_write_bytes

    try:
        targets = [int(t) for t in args.targets.split(",") if t]
    except ValueError:
        raise SystemExit(f"--targets must be comma-separated integers, got {args.targets!r}") from None
    if not targets or targets != sorted(targets) or targets[0] <= args.base:
        raise SystemExit(f"--targets must increase and exceed --base {args.base}, got {targets}")
    data = Path(args.data) / args.object
    src = Path(args.workdirs) / args.object / "deepvoxels" / f"seed{args.seed}"
    base_rec = Path(args.runs_out) / "runs" / args.object / "deepvoxels" / f"seed{args.seed}"
    nn_rec = Path(args.runs_out) / "runs" / args.object / "ref_nn" / "seed0"
    for need, what in ((src / "config.json", "the run.py work dir"), (base_rec / "metrics.json", "its record"),
                       (nn_rec / "metrics.json", "nearest neighbour's record")):
        if not need.is_file():
            raise SystemExit(f"{need}: {what} is missing; run experiments/deepvoxels/run.py first")
    base = results.read_record(base_rec)
    if base.get("step") != args.base:
        raise SystemExit(f"{base_rec}: recorded at step {base.get('step')}, not --base {args.base}")
    work = Path(args.longdirs) / args.object / f"seed{args.seed}"
    if not (work / "config.json").is_file():
        work.parent.mkdir(parents=True, exist_ok=True)
        tmp = work.with_name(work.name + ".copying")
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.copytree(src, tmp)
        tmp.rename(work)
    out = Path(args.out)
    spec = models.get("deepvoxels")
    tr, va = (load_dataset(data, s, image_size=64) for s in ("train", "val"))
    for t in targets:
        rec = out / "runs" / args.object / f"deepvoxels_{t}" / f"seed{args.seed}"
        if (rec / "metrics.json").is_file():
            print(f"== {t} steps: recorded", flush=True)
            continue
        print(f"== {t} steps", flush=True)
        tc, mc = train.resolve_config(spec, "cpu", {"steps": str(t), "seed": str(args.seed), "progress": "false",
                                                    "tensorboard": "false", "num_devices": "1"})
        t0 = time.perf_counter()
        fit = train.fit(spec, tr, work, tc, mc, val_ds=va, preset="cpu", data_path=data)
        added = time.perf_counter() - t0
        scored = train.score_run(work, data, "test", checkpoint="latest", keep_predictions=0, mesh=train.make_mesh(1))
        ev = scored.evaluation
        prev = [results.read_record(d) for d in sorted((out / "runs" / args.object).glob(f"deepvoxels_*/seed{args.seed}"))
                if (d / "metrics.json").is_file()]
        before = max([r for r in prev if r["step"] < t], key=lambda r: r["step"], default=base)
        total = float(before.get("train_time_s", 0.0)) + added
        results.write_record(rec, model=f"deepvoxels_{t}", per_example=ev.per_example, directions=ev.directions,
                             preset="cpu", step=scored.step, split="test", seed=args.seed, object=args.object,
                             data=str(data.absolute()), train_time_s=total, continued_from=int(fit.start_step),
                             steps_per_second=float(fit.steps_per_second))
        print(f"   psnr {ev.summary['psnr']:.2f} ssim {ev.summary['ssim']:.3f} ({total / 60:.1f} min in all)", flush=True)

    # the report: every recorded step count of this object and seed, with nearest neighbour
    nn = results.read_record(nn_rec)
    recs = [base] + sorted([results.read_record(d) for d in (out / "runs" / args.object).glob(f"deepvoxels_*/seed{args.seed}")
                            if (d / "metrics.json").is_file()], key=lambda r: r["step"])
    rows = []
    for r in recs:
        row = {"step": r["step"], "train_time_s": r.get("train_time_s")}
        for m in ("psnr", "ssim"):
            a = results.stack_seeds([r["per_example_values"]], m)
            b = results.stack_seeds([nn["per_example_values"]], m)
            row[m] = float(np.nanmean(a))
            row[f"{m}_vs_nn"] = results.finding("DeepVoxels beats nearest neighbour", a, b)
        rows.append(row)
    lines = [f"DeepVoxels on `{args.object}`, seed {args.seed}, cpu preset continued past {args.base} steps; "
             f"nearest neighbour: PSNR {nn['metrics']['psnr']['mean']:.2f}, SSIM {nn['metrics']['ssim']['mean']:.3f}.",
             "", "| steps | train time | PSNR | SSIM | PSNR − NN [95 %] | SSIM − NN [95 %] |", "|---|---|---|---|---|---|"]
    for r in rows:
        tt = "—" if r["train_time_s"] is None else f"{r['train_time_s'] / 60:.1f} min"
        cells = [f"{r[m + '_vs_nn']['mean']:+.3f} [{r[m + '_vs_nn']['lo']:+.3f}, {r[m + '_vs_nn']['hi']:+.3f}] "
                 f"{r[m + '_vs_nn']['verdict']}" for m in ("psnr", "ssim")]
        lines.append(f"| {r['step']} | {tt} | {r['psnr']:.2f} | {r['ssim']:.3f} | {cells[0]} | {cells[1]} |")
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out / f"steps_{args.object}_seed{args.seed}.md", ("\n".join(lines) + "\n").encode())
    atomic_write_bytes(out / f"steps_{args.object}_seed{args.seed}.json", json.dumps(rows, indent=1).encode())
    print("\n".join(lines))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for ax, m, name in zip(axes, ("psnr", "ssim"), ("PSNR (dB)", "SSIM")):
        ax.plot([r["step"] for r in rows], [r[m] for r in rows], "o-", label="DeepVoxels")
        ax.axhline(nn["metrics"][m]["mean"], color="k", ls="--", lw=1, label="nearest neighbour")
        ax.set(xlabel="steps", ylabel=f"test {name}", title=f"{args.object}, seed {args.seed}")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    tmp = out / ".steps.tmp.png"
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    tmp.replace(out / f"steps_{args.object}_seed{args.seed}.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
