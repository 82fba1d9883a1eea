"""How many steps DeepVoxels needs at the cpu preset: continue a finished run of ``run.py`` to more steps
and score the test views at each, against nearest neighbour.

    PYOPENGL_PLATFORM=egl python experiments/deepvoxels/longer.py [--object pedestal] [--seed 0]
        [--targets 4000,6000,8000]

The run's work dir (``--workdirs/OBJECT/deepvoxels/seedS``, trained by ``run.py`` to ``--base`` steps) is
copied once to ``--longdirs/OBJECT/seedS`` and continued there with the same schedule (Adam at a constant
learning rate, so continuing is training longer); the original stays as ``run.py`` left it. At each target
both held-out splits (``spiral`` and ``test``) are scored (`nvs_jax.train.score_run`, last step) into
evaluation records ``--out/runs/SPLIT/OBJECT/deepvoxels_T/seedS`` (the base run too, from the copy before
it continues, and nearest neighbour as ``ref_nn``); ``--out/steps_OBJECT_seedS.md`` / ``.json`` /
``.png`` give PSNR and SSIM against steps and training minutes, nearest neighbour beside them, and a
paired bootstrap interval of DeepVoxels − nearest neighbour at each step count
(`nvs_jax.results.finding`).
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
SPLITS = ("spiral", "test")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--object", default="pedestal")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--base", type=int, default=2000, help="steps of the run.py run that is continued")
    p.add_argument("--targets", default="4000,6000,8000", help="comma-separated step counts, increasing")
    p.add_argument("--data", default="out/data/deepvoxels")
    p.add_argument("--workdirs", default="out/deepvoxels_runs")
    p.add_argument("--longdirs", default="out/deepvoxels_longer")
    p.add_argument("--runs-out", default=str(HERE / "results"), help="run.py's --out (the base run's train time)")
    p.add_argument("--out", default=str(HERE / "results" / "explore" / "longer"))
    args = p.parse_args(argv)

    from nvs_jax import deepvoxels as dv
    from nvs_jax import deepvoxels_baselines as dvb
    from nvs_jax import evaluation, models, results, train
    from nvs_jax.data import load_dataset
    from nvs_jax.io import atomic_write_bytes

    try:
        targets = [int(t) for t in args.targets.split(",") if t]
    except ValueError:
        raise SystemExit(f"--targets must be comma-separated integers, got {args.targets!r}") from None
    if not targets or targets != sorted(targets) or targets[0] <= args.base:
        raise SystemExit(f"--targets must increase and exceed --base {args.base}, got {targets}")
    data = Path(args.data) / args.object
    src = Path(args.workdirs) / args.object / "deepvoxels" / f"seed{args.seed}"
    if not (src / "config.json").is_file():
        raise SystemExit(f"{src}: the run.py work dir is missing; run experiments/deepvoxels/run.py first")
    out = Path(args.out)
    work = Path(args.longdirs) / args.object / f"seed{args.seed}"
    if not (work / "config.json").is_file():
        work.parent.mkdir(parents=True, exist_ok=True)
        tmp = work.with_name(work.name + ".copying")
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.copytree(src, tmp)
        tmp.rename(work)
    spec = models.get("deepvoxels")
    tr, va = (load_dataset(data, s, image_size=64) for s in ("train", "val"))
    base_time = json.loads((Path(args.runs_out) / "runs" / args.object / "deepvoxels" / f"seed{args.seed}" /
                            "metrics.json").read_text()).get("train_time_s") \
        if (Path(args.runs_out) / "runs" / args.object / "deepvoxels" / f"seed{args.seed}" / "metrics.json").is_file() \
        else None

    def rec_dir(split, row):
        return out / "runs" / split / args.object / row / f"seed{args.seed}"

    def score(row, total_time, extra):
        for split in SPLITS:
            sc = train.score_run(work, data, split, checkpoint="latest", keep_predictions=0, mesh=train.make_mesh(1))
            ev = sc.evaluation
            results.write_record(rec_dir(split, row), model=row, per_example=ev.per_example, directions=ev.directions,
                                 preset="cpu", step=sc.step, split=split, seed=args.seed, object=args.object,
                                 data=str(data.absolute()), train_time_s=total_time, **extra)
            print(f"   {split}: psnr {ev.summary['psnr']:.2f} ssim {ev.summary['ssim']:.3f}", flush=True)

    # nearest neighbour and the base run, on both splits
    ev_nn = evaluation.view_synthesis_evaluator(vis_masks=False, border=dv.border_pixels(64))
    for split in SPLITS:
        te = load_dataset(data, split, image_size=64)
        b = {"tgt_image": te.images, "tgt_depth": te.depths}
        outs = {k: np.asarray(v) for k, v in ev_nn.per_batch(b, {"image": dvb.nearest_neighbour(tr.c2w, tr.images,
                                                                                                   te.c2w)}).items()}
        _, per = ev_nn.result(ev_nn.update(ev_nn.init(), outs, b))
        results.write_record(rec_dir(split, "ref_nn"), model="ref_nn", per_example={"index": np.arange(len(te.images)),
                                                                                     **per},
                             directions={k: ev_nn.directions[k] for k in per if k in ev_nn.directions},
                             preset="cpu", step=0, split=split, seed=0, object=args.object, data=str(data.absolute()))
    if not (rec_dir(SPLITS[0], f"deepvoxels_{args.base}") / "metrics.json").is_file():
        print(f"== {args.base} steps (the run.py run)", flush=True)
        score(f"deepvoxels_{args.base}", base_time, {})
    total = base_time
    for t in targets:
        if all((rec_dir(split, f"deepvoxels_{t}") / "metrics.json").is_file() for split in SPLITS):
            total = results.read_record(rec_dir(SPLITS[0], f"deepvoxels_{t}")).get("train_time_s")
            print(f"== {t} steps: recorded", flush=True)
            continue
        print(f"== {t} steps", flush=True)
        tc, mc = train.resolve_config(spec, "cpu", {"steps": str(t), "seed": str(args.seed), "progress": "false",
                                                    "tensorboard": "false", "num_devices": "1"})
        t0 = time.perf_counter()
        fit = train.fit(spec, tr, work, tc, mc, val_ds=va, preset="cpu", data_path=data)
        total = (total or 0.0) + time.perf_counter() - t0
        score(f"deepvoxels_{t}", total, {"continued_from": int(fit.start_step),
                                         "steps_per_second": float(fit.steps_per_second)})

    # the report: every recorded step count of this object and seed, with nearest neighbour
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lines = [f"DeepVoxels on `{args.object}`, seed {args.seed}: the cpu preset's run continued past {args.base} "
             "steps (train time: minutes of training on the shared 2-core machine, compilation included).", ""]
    report = {}
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for split, ax in zip(SPLITS, axes):
        nn = results.read_record(rec_dir(split, "ref_nn"))
        recs = sorted([results.read_record(d.parent) for d in (out / "runs" / split / args.object).glob(
            f"deepvoxels_*/seed{args.seed}/metrics.json")], key=lambda r: r["step"])
        rows = []
        for r in recs:
            row = {"step": r["step"], "train_time_s": r.get("train_time_s")}
            for m in ("psnr", "ssim"):
                a = results.stack_seeds([r["per_example_values"]], m)
                b = results.stack_seeds([nn["per_example_values"]], m)
                row[m] = float(np.nanmean(a))
                row[f"{m}_vs_nn"] = results.finding("DeepVoxels beats nearest neighbour", a, b)
            rows.append(row)
        report[split] = {"nearest_neighbour": {m: nn["metrics"][m]["mean"] for m in ("psnr", "ssim")}, "rows": rows}
        lines += [f"**{split}** split ({nn['num_examples']} views); nearest neighbour: PSNR "
                  f"{nn['metrics']['psnr']['mean']:.2f}, SSIM {nn['metrics']['ssim']['mean']:.3f}", "",
                  "| steps | train time | PSNR | SSIM | PSNR − NN [95 %] | SSIM − NN [95 %] |", "|---|---|---|---|---|---|"]
        for r in rows:
            tt = "—" if r["train_time_s"] is None else f"{r['train_time_s'] / 60:.1f} min"
            cells = [f"{r[m + '_vs_nn']['mean']:+.3f} [{r[m + '_vs_nn']['lo']:+.3f}, {r[m + '_vs_nn']['hi']:+.3f}] "
                     f"{r[m + '_vs_nn']['verdict']}" for m in ("psnr", "ssim")]
            lines.append(f"| {r['step']} | {tt} | {r['psnr']:.2f} | {r['ssim']:.3f} | {cells[0]} | {cells[1]} |")
        lines.append("")
        ax.plot([r["step"] for r in rows], [r["psnr"] for r in rows], "o-", label="DeepVoxels")
        ax.axhline(nn["metrics"]["psnr"]["mean"], color="k", ls="--", lw=1, label="nearest neighbour")
        ax.set(xlabel="steps", ylabel="PSNR (dB)", title=f"{args.object}, seed {args.seed}, {split} split")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    out.mkdir(parents=True, exist_ok=True)
    stem = f"steps_{args.object}_seed{args.seed}"
    atomic_write_bytes(out / f"{stem}.md", ("\n".join(lines) + "\n").encode())
    atomic_write_bytes(out / f"{stem}.json", json.dumps(report, indent=1).encode())
    from nvs_jax.visual import save_figure

    save_figure(fig, out / f"{stem}.png")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
