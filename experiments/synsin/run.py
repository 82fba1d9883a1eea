"""SynSin's Table 1 on nvs_jax's `room` data: every variant and baseline, same data, seeds and schedule.

    .venv/bin/python experiments/synsin/run.py                  # cpu preset, all models (see --help)
    .venv/bin/python experiments/synsin/run.py --steps 50 --models synsin,im2im --out /tmp/quick

Trains each model with the ``cpu`` preset (64², batch 4) on the train rooms, scores it on the held-out
test rooms with the shared metric code (PSNR / SSIM on Both, Vis, InVis with masks from
`nvs_jax.render.warp.visibility_mask` and the input's ground-truth depth; depth error of the rendered
target depth), and writes ``results.json``, ``results.md`` (with the paper's Matterport rows beside
ours) and ``grid.png`` (input, target, every model) into ``--out``. Work directories go under
``--workdirs`` (checkpoints; a rerun resumes them and skips finished models).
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
    ("im2im", "Im2Im", (15.87, 16.20, 15.97, 0.53, 0.60, 0.48)),
    ("synsin_vox_unet", "Vox w/ UNet", (18.52, 17.85, 19.05, 0.57, 0.57, 0.57)),
    ("synsin_vox_ours", "Vox w/ ours", (20.62, 19.64, 21.22, 0.70, 0.69, 0.68)),
]


TRAIN_ORDER = ["synsin", "im2im", "synsin_rgb", "synsin_hard_z", "synsin_small_footprint", "synsin_gt_depth",
               "synsin_depth_supervised", "synsin_vox_unet", "synsin_vox_ours"]


def _mean(per: dict, key: str):
    from nvs_jax.evaluation import finite_mean

    v = per.get(key)
    m = float("nan") if v is None else finite_mean(v)
    return m if np.isfinite(m) else None


def run_model(name, data, workdir, steps, seed, progress, batch_size):
    from nvs_jax import models, train
    from nvs_jax.data import load_dataset

    spec = models.get(name)
    overrides = {"steps": str(steps), "seed": str(seed), "progress": str(progress).lower(),
                 "batch_size": str(batch_size)}
    train_cfg, model_cfg = train.resolve_config(spec, "cpu", overrides)
    train_ds = load_dataset(data, "train")
    val_ds = load_dataset(data, "val")
    t0 = time.perf_counter()
    result = train.fit(spec, train_ds, workdir, train_cfg, model_cfg, val_ds=val_ds, preset="cpu", data_path=data)
    train_time = time.perf_counter() - t0
    scored = train.score_run(workdir, data, "test", model=name, checkpoint="latest", keep_predictions=4)
    per, pred, batch = scored.evaluation.per_example, scored.evaluation.predictions, scored.evaluation.batch
    test_ds = scored.dataset
    out = {k: _mean(per, k) for k in per if k != "index"}
    out.update(model=name, steps=int(steps), train_time_s=train_time, resumed_from=int(result.start_step),
               steps_per_second=float(result.steps_per_second), test_pairs=int(len(test_ds)),
               content_loss=bool(getattr(model_cfg, "uses_content_loss", False)))
    return out, pred["image"], batch


def _write(path: Path, text: str) -> None:
    from nvs_jax.data.dataset import atomic_write_bytes

    atomic_write_bytes(path, text.encode())


def _fmt(x, digits=2):
    return "—" if x is None else f"{x:.{digits}f}"


def write_report(out_dir: Path, rows: list[dict], images: dict, batch, args) -> None:
    from nvs_jax.visual import save_png

    out_dir.mkdir(parents=True, exist_ok=True)
    _write(out_dir / "results.json", json.dumps({"args": vars(args), "results": rows}, indent=1))
    lines = [
        "| model | PSNR Both | PSNR InVis | PSNR Vis | SSIM Both | SSIM InVis | SSIM Vis | depth AbsRel | "
        "train time | step time | paper (Matterport) PSNR B/I/V, SSIM B/I/V |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    paper = {m: (label, p) for m, label, p in MODELS}
    for r in rows:
        label, p = paper[r["model"]]
        step = 1.0 / r["steps_per_second"] if r.get("steps_per_second") else None
        lines.append(
            f"| {label} | {_fmt(r.get('psnr'))} | {_fmt(r.get('psnr_invis'))} | {_fmt(r.get('psnr_vis'))} | "
            f"{_fmt(r.get('ssim'), 3)} | {_fmt(r.get('ssim_invis'), 3)} | {_fmt(r.get('ssim_vis'), 3)} | "
            f"{_fmt(r.get('abs_rel'), 3)} | {r['train_time_s'] / 60:.1f} min | {_fmt(step, 3)} s | "
            f"{p[0]:.2f} / {p[1]:.2f} / {p[2]:.2f}, {p[3]:.2f} / {p[4]:.2f} / {p[5]:.2f} |")
    _write(out_dir / "results.md", "\n".join(lines) + "\n")
    # grid: columns = test pairs; rows = input, target, each model
    from nvs_jax.visual import image_grid

    names = [r["model"] for r in rows if r["model"] in images]
    grid = image_grid({"input": batch["src_image"], "target": batch["tgt_image"], **{n: images[n] for n in names}})
    save_png(out_dir / "grid.png", np.repeat(np.repeat(grid, 2, 0), 2, 1))
    _write(out_dir / "grid_rows.txt", "input, target, " + ", ".join(paper[m][0] for m in names) + "\n")
    print("\n".join(lines))


def plot_curves(workdirs: Path, models: list[str], out: Path) -> None:
    """``curves.png``: train L1 loss and validation PSNR against step, one line per model, read from
    each work dir's ``metrics.jsonl``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    label = {m: lab for m, lab, _ in MODELS}
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2))
    for m in models:
        path = Path(workdirs) / m / "metrics.jsonl"
        if not path.exists():
            continue
        rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
        train = [(r["step"], r["loss/l1"]) for r in rows if "loss/l1" in r]
        val = [(r["step"], r["val/psnr"]) for r in rows if "val/psnr" in r]
        style = "--" if m in ("im2im", "synsin_vox_unet", "synsin_vox_ours") else "-"
        if len(train) >= 5:  # a running mean over 5 logged values (125 steps): single batches are noisy
            steps, loss = np.array(train).T
            axes[0].plot(steps[4:], np.convolve(loss, np.ones(5) / 5, mode="valid"), style, lw=1.2, label=label[m])
        if val:
            axes[1].plot(*zip(*val), style + "o", lw=1.2, ms=3, label=label[m])
    axes[0].set(xlabel="step", ylabel="train L1, running mean of 5 logs (125 steps)", yscale="log",
                title="training loss")
    axes[1].set(xlabel="step", ylabel="PSNR (dB), validation rooms", title="validation PSNR (Both)")
    for ax in axes:
        ax.grid(True, alpha=0.3)
    axes[1].legend(fontsize=7, ncol=2)
    fig.tight_layout()
    tmp = out / ".curves.tmp.png"
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    tmp.replace(out / "curves.png")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default="out/data/room_synsin", help="room dataset (generated when missing)")
    p.add_argument("--scenes", type=int, default=40, help="rooms to generate when --data is missing")
    p.add_argument("--views", type=int, default=8, help="pairs per room to generate when --data is missing")
    p.add_argument("--out", default=str(HERE / "results"), help="where results.json / .md / grid.png go")
    p.add_argument("--workdirs", default="out/synsin_runs", help="one work dir per model (checkpoints)")
    p.add_argument("--steps", type=int, default=1000, help="steps per model (the cpu preset's 1,000)")
    p.add_argument("--batch-size", type=int, default=4, help="the same batch for every model")
    p.add_argument("--seed", type=int, default=0)
    # trained in this order (the main comparison first), reported in the table's
    p.add_argument("--models", default=",".join(TRAIN_ORDER))
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)

    from nvs_jax.data import generate

    data = Path(args.data)
    if not (data / "meta.json").exists():
        generate("room", data, size=64, scenes=args.scenes, views=args.views, seed=args.seed,
                 progress=not args.no_progress)
    known = {m for m, _, _ in MODELS}
    chosen = [m for m in args.models.split(",") if m]
    for m in chosen:
        if m not in known:
            raise SystemExit(f"unknown model {m!r}; choose from {sorted(known)}")
    out_dir = Path(args.out)
    partial = out_dir / "partial.json"
    done = json.loads(partial.read_text()) if partial.exists() else {}
    rows, images, batch = [], {}, None
    for m in chosen:
        print(f"== {m}", flush=True)
        row, img, batch = run_model(m, data, Path(args.workdirs) / m, args.steps, args.seed, not args.no_progress,
                                  args.batch_size)
        prev = done.get(m)
        if row["resumed_from"] >= args.steps and prev and prev.get("steps") == args.steps:
            # nothing was left to train (a rerun to re-score): keep the timing of the run that trained it
            for k in ("train_time_s", "steps_per_second", "resumed_from"):
                row[k] = prev[k]
        done[m] = row
        images[m] = img
        out_dir.mkdir(parents=True, exist_ok=True)
        _write(partial, json.dumps(done, indent=1))
        rows.append(row)
    table_order = [m for m, _, _ in MODELS]
    rows.sort(key=lambda r: table_order.index(r["model"]))
    write_report(out_dir, rows, images, batch, args)
    plot_curves(Path(args.workdirs), [r["model"] for r in rows], out_dir)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
