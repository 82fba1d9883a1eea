"""SynSin's Table 1 on nvs_jax's `room` data: every variant and baseline, same data, schedule and seeds.

    .venv/bin/python experiments/synsin/run.py --main                 # the main comparison, 3 seeds
    .venv/bin/python experiments/synsin/run.py                        # every model, 3 seeds (overnight)
    .venv/bin/python experiments/synsin/run.py --steps 50 --models synsin,im2im --seeds 0 --out /tmp/quick

Trains each model with the ``cpu`` preset (64², batch 4) once per seed on the train rooms, scores it on
the held-out test rooms with the shared evaluator (PSNR / SSIM on Both, Vis and InVis with masks from
`nvs_jax.render.warp.visibility_mask` and the input's ground-truth depth; depth error of the rendered
target depth) and writes one evaluation record per model and seed (``--out/runs/MODEL/seedS/``:
``metrics.json`` + ``per_example.csv``, the format of ``nvs-jax evaluate``; `nvs_jax.results`). Each
record lands as soon as its run is scored, and a rerun skips what is recorded, so the experiment can
be stopped and resumed per model and seed. The non-learned reference rows are records too
(``references.py`` writes them). From the records it writes ``results.json``, ``results.md`` (mean
± standard deviation across seeds, the paper's Matterport rows beside them), ``findings.md`` / ``.json``
(each of the paper's claims with a paired bootstrap 95 % interval over test pairs and seeds,
`nvs_jax.results.finding`), ``grid.png`` (seed 0) and ``curves.png``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent

# (name in the registry, label in the table, the paper's Matterport row: PSNR Both/InVis/Vis, SSIM Both/InVis/Vis)
MODELS = [
    ("synsin_small_footprint", "SynSin (small ft)", (21.14, 20.19, 21.84, 0.71, 0.70, 0.69)),
    ("synsin_hard_z", "SynSin (hard z)", (21.08, 20.23, 21.70, 0.70, 0.70, 0.67)),
    ("synsin_rgb", "SynSin (rgb)", (20.64, 19.87, 21.21, 0.67, 0.69, 0.65)),
    ("synsin", "SynSin", (20.91, 19.80, 21.62, 0.71, 0.71, 0.70)),
    ("synsin_gt_depth", "SynSin (w/ GT)", (22.65, 19.64, 26.19, 0.78, 0.71, 0.82)),
    ("synsin_depth_supervised", "SynSin (sup. by GT)", (21.59, 20.32, 22.46, 0.72, 0.71, 0.71)),
    ("im2im", "Im2Im (appearance flow)", (15.87, 16.20, 15.97, 0.53, 0.60, 0.48)),
    ("im2im_pixels", "pixel regression (L1)", None),
    ("synsin_vox_unet", "Vox w/ UNet", (18.52, 17.85, 19.05, 0.57, 0.57, 0.57)),
    ("synsin_vox_ours", "Vox w/ ours", (20.62, 19.64, 21.22, 0.70, 0.69, 0.68)),
    ("synsin_released_noise", "SynSin (released noise init)", None),
]
# The non-learned rows (records written by references.py under --out/runs/ref_KIND/seed0).
REFERENCES = [
    ("ref_copy_input", "copy the input"),
    ("ref_mean_colour", "the input's mean colour"),
    ("ref_gt_depth_splat_fill", "GT-depth splat of the input's RGB + mean-colour fill"),
    ("ref_gt_depth_splat_fill_16", "the same splat through a 16² bottleneck (diagnostic)"),
    ("ref_gt_depth_splat_fill_32", "the same splat through a 32² bottleneck (diagnostic)"),
]
LABEL = {m: lab for m, lab, _ in MODELS} | dict(REFERENCES)
PAPER = {m: p for m, _, p in MODELS}

# The main comparison (about an hour for 3 seeds on 2 cores): SynSin against its baseline and its
# ground-truth-depth upper bound; the rest of the table trains overnight.
MAIN = ["synsin", "im2im", "synsin_gt_depth"]
TRAIN_ORDER = MAIN + ["synsin_rgb", "synsin_hard_z", "synsin_small_footprint", "synsin_depth_supervised",
                      "im2im_pixels", "synsin_vox_unet", "synsin_vox_ours", "synsin_released_noise"]

# The paper's claims: (claim, A, B, metrics) — "A is better than B" on each metric.
CLAIMS = [
    ("SynSin beats Im2Im", "synsin", "im2im", ("psnr", "psnr_vis", "psnr_invis", "ssim")),
    ("SynSin beats Vox w/ UNet", "synsin", "synsin_vox_unet", ("psnr", "psnr_vis", "psnr_invis", "ssim")),
    ("SynSin beats Vox w/ ours", "synsin", "synsin_vox_ours", ("psnr", "psnr_vis", "psnr_invis", "ssim")),
    ("the soft renderer beats hard z", "synsin", "synsin_hard_z", ("psnr", "psnr_vis", "psnr_invis", "ssim")),
    ("the soft renderer beats the small footprint", "synsin", "synsin_small_footprint",
     ("psnr", "psnr_vis", "psnr_invis", "ssim")),
    ("features beat rgb", "synsin", "synsin_rgb", ("psnr", "psnr_vis", "psnr_invis", "ssim")),
    ("GT depth is an upper bound", "synsin_gt_depth", "synsin", ("psnr", "psnr_vis", "ssim")),
    ("depth supervision helps", "synsin_depth_supervised", "synsin", ("psnr", "psnr_vis", "ssim")),
    ("SynSin w/ GT beats the GT-depth splat it is given", "synsin_gt_depth", "ref_gt_depth_splat_fill",
     ("psnr", "psnr_vis", "psnr_invis", "ssim")),
    ("the cpu preset's zero noise init beats the released one", "synsin", "synsin_released_noise",
     ("psnr", "psnr_vis", "psnr_invis", "ssim")),
    ("SynSin w/ GT beats its splat through g's 16² bottleneck", "synsin_gt_depth", "ref_gt_depth_splat_fill_16",
     ("psnr", "psnr_vis", "psnr_invis", "ssim")),
    ("SynSin beats copying the input", "synsin", "ref_copy_input", ("psnr", "psnr_vis", "psnr_invis", "ssim")),
    ("SynSin beats the input's mean colour", "synsin", "ref_mean_colour", ("psnr", "psnr_vis", "psnr_invis", "ssim")),
    ("Im2Im beats the input's mean colour", "im2im", "ref_mean_colour", ("psnr", "psnr_vis", "psnr_invis", "ssim")),
    ("Im2Im beats copying the input (its identity flow)", "im2im", "ref_copy_input",
     ("psnr", "psnr_vis", "psnr_invis", "ssim")),
]
METRICS = ["psnr", "psnr_invis", "psnr_vis", "ssim", "ssim_invis", "ssim_vis", "abs_rel"]


def record_dir(out: Path, model: str, seed: int) -> Path:
    return Path(out) / "runs" / model / f"seed{seed}"


def run_model(name, data, workdir, record, steps, seed, progress, batch_size):
    """Train (or resume) one model at one seed, score it on the test split, write its record."""
    from nvs_jax import models, results, train
    from nvs_jax.data import load_dataset

    spec = models.get(name)
    overrides = {"steps": str(steps), "seed": str(seed), "progress": str(progress).lower(),
                 "batch_size": str(batch_size)}
    train_cfg, model_cfg = train.resolve_config(spec, "cpu", overrides)
    t0 = time.perf_counter()
    result = train.fit(spec, load_dataset(data, "train"), workdir, train_cfg, model_cfg,
                       val_ds=load_dataset(data, "val"), preset="cpu", data_path=data)
    train_time = time.perf_counter() - t0
    scored = train.score_run(workdir, data, "test", model=name, checkpoint="latest", keep_predictions=0)
    ev = scored.evaluation
    return results.write_record(record, model=name, per_example=ev.per_example, directions=ev.directions,
                         pairs=scored.dataset.pairs, preset="cpu", step=scored.step, split="test", seed=seed,
                         data=str(Path(data).absolute()), train_time_s=train_time,
                         steps_per_second=float(result.steps_per_second), resumed_from=int(result.start_step),
                         content_loss=bool(getattr(model_cfg, "uses_content_loss", False)))


def _write(path: Path, text: str) -> None:
    from nvs_jax.io import atomic_write_bytes

    atomic_write_bytes(path, text.encode())


def _fmt(x, digits=2):
    return "—" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


def load_records(out: Path, names, steps: int | None = None) -> dict:
    """``{model: [per-example dict of each recorded seed]}`` plus the seeds' metadata."""
    from nvs_jax import results

    found = {}
    for m in names:
        folder = Path(out) / "runs" / m
        recs = []
        for d in sorted(folder.glob("seed*")) if folder.is_dir() else []:
            if (d / "metrics.json").is_file():
                r = results.read_record(d)
                if steps is None or m.startswith("ref_") or r.get("step") == steps:
                    recs.append(r)
        if recs:
            found[m] = recs
    return found


def summarise(records: dict) -> tuple[list[dict], list[dict]]:
    """Rows of the table (one per model: mean and across-seed std per metric) and the findings."""
    from nvs_jax import results

    rows = []
    for m in [m for m, _, _ in MODELS] + [m for m, _ in REFERENCES]:
        if m not in records:
            continue
        recs = records[m]
        table = results.seed_table([r["per_example_values"] for r in recs], METRICS)
        sps = [r.get("steps_per_second") for r in recs if r.get("steps_per_second")]
        tts = [r.get("train_time_s") for r in recs if r.get("train_time_s")]
        rows.append({"model": m, "label": LABEL[m], "seeds": [r.get("seed") for r in recs],
                     "step": recs[0].get("step"), "metrics": table,
                     "step_time_s": float(np.median([1.0 / s for s in sps])) if sps else None,
                     "train_time_s": float(np.median(tts)) if tts else None, "paper": PAPER.get(m)})
    claims = [(claim, a, m, b, m, "min" if m == "abs_rel" else "max") for claim, a, b, ms in CLAIMS for m in ms]
    per_seed = {m: [r["per_example_values"] for r in recs] for m, recs in records.items()}
    return rows, results.claim_findings(claims, per_seed)


def write_report(out_dir: Path, rows: list[dict], found: list[dict], args) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    _write(out_dir / "results.json", json.dumps({"args": vars(args), "rows": rows, "findings": found}, indent=1))
    lines = [
        "| model | seeds | PSNR Both | PSNR InVis | PSNR Vis | SSIM Both | SSIM InVis | SSIM Vis | depth AbsRel | "
        "step time | paper (Matterport) PSNR B/I/V, SSIM B/I/V |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        cells = []
        for k, digits in zip(METRICS, (2, 2, 2, 3, 3, 3, 3)):
            t = r["metrics"].get(k)
            if t is None:
                cells.append("—")
            elif len(r["seeds"]) > 1:
                cells.append(f"{_fmt(t['mean'], digits)} ± {_fmt(t['std_seeds'], digits)}")
            else:
                cells.append(_fmt(t["mean"], digits))
        p = r["paper"]
        paper = "—" if p is None else f"{p[0]:.2f} / {p[1]:.2f} / {p[2]:.2f}, {p[3]:.2f} / {p[4]:.2f} / {p[5]:.2f}"
        step = "—" if r["step_time_s"] is None else f"{r['step_time_s']:.3f} s"
        seeds = "—" if r["model"].startswith("ref_") else str(len(r["seeds"]))
        lines.append(f"| {r['label']} | {seeds} | " + " | ".join(cells) + f" | {step} | {paper} |")
    _write(out_dir / "results.md", "\n".join(lines) + "\n")
    flines = ["| claim | metric | A − B | 95 % interval | n pairs | seeds A / B | verdict |",
              "|---|---|---|---|---|---|---|"]
    for f in found:
        flines.append(f"| {f['claim']} ({LABEL[f['a']]} vs {LABEL[f['b']]}) | {f['metric']} | {f['mean']:+.3f} | "
                      f"[{f['lo']:+.3f}, {f['hi']:+.3f}] | {f['n']} | {f['seeds_a']} / {f['seeds_b']} | "
                      f"**{f['verdict']}** |")
    _write(out_dir / "findings.md", "\n".join(flines) + "\n")
    _write(out_dir / "findings.json", json.dumps(found, indent=1))
    print("\n".join(lines))
    print("\n".join(flines))


def write_grid(out_dir: Path, workdirs: Path, models: list[str], data, seed: int) -> None:
    """``grid.png``: input, target and every model's prediction (seed ``seed``) on four test pairs."""
    from nvs_jax import train
    from nvs_jax.visual import image_grid, save_png

    images, batch = {}, None
    for m in models:
        work = Path(workdirs) / m / f"seed{seed}"
        if not (work / "config.json").is_file():
            continue
        scored = train.score_run(work, data, "test", model=m, checkpoint="latest", limit=4, keep_predictions=4)
        images[m], batch = scored.evaluation.predictions.get("image"), scored.evaluation.batch
    if batch is None:
        return
    names = [m for m, _, _ in MODELS if m in images and images[m] is not None]
    grid = image_grid({"input": batch["src_image"], "target": batch["tgt_image"], **{n: images[n] for n in names}})
    save_png(out_dir / "grid.png", np.repeat(np.repeat(grid, 2, 0), 2, 1))
    _write(out_dir / "grid_rows.txt", "input, target, " + ", ".join(LABEL[m] for m in names) + "\n")


def plot_curves(workdirs: Path, models: list[str], out: Path, seeds: list[int]) -> None:
    """``curves.png``: train L1 and validation PSNR against wall-clock time, one line per model and seed,
    read from each work dir's ``metrics.jsonl``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from nvs_jax.visual import save_figure

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2))
    colours = {}
    for m in models:
        for s in seeds:
            path = Path(workdirs) / m / f"seed{s}" / "metrics.jsonl"
            if not path.exists():
                continue
            rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
            if not rows:
                continue
            t0 = rows[0]["time"]
            train = [((r["time"] - t0) / 60, r["loss/l1"]) for r in rows if "loss/l1" in r]
            val = [((r["time"] - t0) / 60, r["val/psnr"]) for r in rows if "val/psnr" in r]
            style = "--" if m.startswith(("im2im", "synsin_vox")) else "-"
            kw = {"color": colours[m]} if m in colours else {"label": LABEL[m]}
            if len(train) >= 5:
                t, loss = np.array(train).T
                (line,) = axes[0].plot(t[4:], np.convolve(loss, np.ones(5) / 5, mode="valid"), style, lw=1.0, **kw)
                colours.setdefault(m, line.get_color())
            if val:
                axes[1].plot(*zip(*val), style + "o", lw=1.0, ms=3, color=colours.get(m))
    axes[0].set(xlabel="wall-clock minutes (2 cores)", ylabel="train L1, running mean of 5 logs", yscale="log",
                title="training loss (one line per seed)")
    axes[1].set(xlabel="wall-clock minutes (2 cores)", ylabel="PSNR (dB), validation rooms",
                title="validation PSNR (Both)")
    for ax in axes:
        ax.grid(True, alpha=0.3)
    if axes[0].get_legend_handles_labels()[0]:
        axes[0].legend(fontsize=7, ncol=2)
    save_figure(fig, out / "curves.png")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default="out/data/room_synsin", help="room dataset (generated when missing)")
    p.add_argument("--scenes", type=int, default=40, help="rooms to generate when --data is missing")
    p.add_argument("--views", type=int, default=8, help="pairs per room to generate when --data is missing")
    p.add_argument("--out", default=str(HERE / "results"), help="records, tables, findings and figures")
    p.add_argument("--workdirs", default="out/synsin_runs", help="one work dir per model and seed (checkpoints)")
    p.add_argument("--steps", type=int, default=1000, help="steps per model (the cpu preset's 1,000)")
    p.add_argument("--batch-size", type=int, default=4, help="the same batch for every model")
    p.add_argument("--seeds", default="0,1,2", help="comma-separated training seeds")
    p.add_argument("--data-seed", type=int, default=0, help="seed of the generated rooms")
    p.add_argument("--models", default=",".join(TRAIN_ORDER), help="trained in this order")
    p.add_argument("--main", action="store_true", help="only the main comparison: " + ", ".join(MAIN))
    p.add_argument("--report-only", action="store_true", help="tables and findings from the records; no training")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)

    from nvs_jax.data import generate

    from nvs_jax import results

    chosen = MAIN if args.main else results.parse_names(args.models, {m for m, _, _ in MODELS}, "--models")
    seeds = results.parse_seeds(args.seeds)
    if args.steps < 1:
        raise SystemExit(f"--steps must be >= 1, got {args.steps}")
    data = Path(args.data)
    out_dir = Path(args.out)
    if not args.report_only:
        if not (data / "meta.json").exists():
            generate("room", data, size=64, scenes=args.scenes, views=args.views, seed=args.data_seed,
                     progress=not args.no_progress)
        for seed in seeds:  # seed-major: a stopped run leaves complete seeds of the main comparison
            for m in chosen:
                rec = record_dir(out_dir, m, seed)
                old = (json.loads((rec / "metrics.json").read_text()) if (rec / "metrics.json").is_file() else {})
                if old.get("step") == args.steps:
                    print(f"== {m} seed {seed}: recorded", flush=True)
                    continue
                print(f"== {m} seed {seed}", flush=True)
                run_model(m, data, Path(args.workdirs) / m / f"seed{seed}", rec, args.steps, seed,
                          not args.no_progress, args.batch_size)
    records = load_records(out_dir, [m for m, _, _ in MODELS] + [m for m, _ in REFERENCES], steps=args.steps)
    rows, found = summarise(records)
    write_report(out_dir, rows, found, args)
    if data.is_dir():
        write_grid(out_dir, Path(args.workdirs), [r["model"] for r in rows if not r["model"].startswith("ref_")],
                   data, seeds[0])
    plot_curves(Path(args.workdirs), [r["model"] for r in rows], out_dir, seeds)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
