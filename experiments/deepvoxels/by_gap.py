"""DeepVoxels and its baselines by angular gap: PSNR of every committed row against each test view's angle to the
nearest training view, binned, with intervals, and the break-even gap of each learned row against nearest neighbour.

    python experiments/deepvoxels/by_gap.py                                           # the 2,000-step records
    python experiments/deepvoxels/by_gap.py --records experiments/deepvoxels/results/steps6000

Reads only committed evaluation records (``RECORDS/runs/OBJECT/ROW/seedS/``: per-view PSNR on the ``spiral`` split)
and recomputes the cameras from the data generator's plan, which is a function of its seed and view count (seed 0,
``--views`` 48 at generation, as `run.py` generates its data): no model is trained or run, no image is rendered.
A row's training views are those its record states (``training_views``), evenly spaced in the data's view order
as `run.py` takes its subsets; the gap of a spiral view is its angle to the nearest of them by viewing direction
(`nvs_jax.angular`). Pose-noise rows are placed by their clean cameras.

Intervals (95 %): views come in *blocks* of ``--block`` consecutive spiral views per object (neighbouring views on
the path share their nearest training view, so they are not independent). A bin's value for a row is the mean over
the blocks that have views in it of the block's mean over those views (each block weighs the same), and its
interval is `nvs_jax.results.bootstrap_difference` over those blocks and the row's seeds (against zero for a PSNR,
paired against the row's nearest neighbour for a difference) — blocks of every object are drawn together, so
objects are resampled only through their blocks. The break-even gap of a learned row is where the least-squares
line of its per-view PSNR − nearest neighbour's (the mean over seeds, the NN of the same training views) against
the gap crosses zero, -intercept / slope; its interval is a bootstrap that draws objects, then blocks within each
drawn object, then seeds, all with replacement, and refits (replicates whose slope is not positive have no
crossing: their share is reported). Break-even gaps outside the observed gaps are extrapolations and say so.

Writes ``RECORDS/by_gap.json`` and ``RECORDS/by_gap.png``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
EDGES = (0.0, 5.0, 10.0, 15.0, 20.0, 30.0, float("inf"))
LABEL = {"deepvoxels": "DeepVoxels", "dv_tatarchenko": "Tatarchenko et al.", "dv_worrall": "Worrall et al.",
         "dv_pix2pix": "Pix2Pix", "ref_nn": "nearest neighbour", "ref_mean_colour": "mean colour",
         "ref_nn_views40": "nearest neighbour, ~40 % of the views",
         "ref_nn_views20": "nearest neighbour, ~20 % of the views",
         "deepvoxels_views40": "DeepVoxels, ~40 % of the views", "deepvoxels_views20": "DeepVoxels, ~20 % of the views"}


def evenly_spaced(views: int, kept: int) -> np.ndarray:
    """Indices of ``kept`` of ``views`` training views, evenly spaced in view order (`run.py`'s subsets)."""
    if kept >= views:
        return np.arange(views)
    return np.unique(np.round(np.linspace(0, views - 1, max(1, kept))).astype(np.int64))


def plan_poses(views: int, seed: int = 0) -> dict[str, np.ndarray]:
    """{split: [V, 4, 4]} cameras of `run.py`'s object datasets (the same for every object)."""
    from nvs_jax.data import generation

    cfg = {**generation.DEFAULTS["object"], "views": views}
    frames = generation.plan("object", seed=seed, **cfg)["frames"]
    return {s: np.stack([f.c2w for f in fr]) for s, fr in frames.items()}


def load(records: Path, split: str, steps: int | None) -> tuple[dict, int]:
    """``{(object, row): {"psnr": [S, N] by seed and view index, "training_views": n, "seeds": [..]}}`` and
    the learned rows' step (``steps``, or the most common step among them)."""
    from nvs_jax import results

    found = {}
    for mj in sorted(Path(records).glob("runs/*/*/seed*/metrics.json")):
        r = results.read_record(mj.parent)
        if r.get("split") != split or "psnr" not in r["per_example_values"]:
            continue
        obj, row = mj.parts[-4], mj.parts[-3]
        found.setdefault((obj, row), []).append(r)
    learned_steps = [r.get("step") for (o, row), rs in found.items() if not row.startswith("ref_") for r in rs]
    if steps is None:
        vals, counts = np.unique(np.asarray(learned_steps), return_counts=True)
        steps = int(vals[np.argmax(counts)]) if len(vals) else 0
    out = {}
    for (obj, row), rs in found.items():
        rs = [r for r in rs if row.startswith("ref_") or r.get("step") == steps]
        if not rs:
            continue
        rs = sorted(rs, key=lambda r: r.get("seed", 0))
        tv = {r.get("training_views") for r in rs}
        if len(tv) != 1:
            raise SystemExit(f"{records}/runs/{obj}/{row}: seeds trained on different view counts {sorted(tv)}")
        out[(obj, row)] = {"psnr": results.stack_seeds([r["per_example_values"] for r in rs], "psnr"),
                           "index": np.sort(np.asarray(rs[0]["per_example_values"]["index"], np.int64)),
                           "training_views": int(tv.pop()), "seeds": [int(r.get("seed", 0)) for r in rs]}
    return out, steps


def nn_row(rows: dict, obj: str, n_views: int) -> str | None:
    """The nearest-neighbour reference row of ``obj`` trained on ``n_views`` views."""
    for row, v in rows.items():
        if row[0] == obj and row[1].startswith("ref_nn") and v["training_views"] == n_views:
            return row[1]
    return None


def block_ids(index, block: int) -> np.ndarray:
    return np.asarray(index) // block


def binned(values: dict, gaps: dict, blocks: dict, edges, ref: dict | None = None, **boot) -> list[dict]:
    """Per gap bin, the block-weighted mean of ``values`` (object -> [S, N]) with its bootstrap interval (or,
    with ``ref`` (object -> [S', N]), of values − ref, paired)."""
    from nvs_jax import angular, results

    out = []
    for b in range(len(edges) - 1):
        cols_a, cols_r, n_views, gap_sum = [], [], 0, 0.0
        for obj in values:
            in_bin = angular.gap_bins(gaps[obj], edges) == b
            n_views += int(in_bin.sum())
            gap_sum += float(gaps[obj][in_bin].sum())
            for blk in np.unique(blocks[obj][in_bin]):
                sel = in_bin & (blocks[obj] == blk)
                cols_a.append(values[obj][:, sel].mean(axis=1))
                cols_r.append(ref[obj][:, sel].mean(axis=1) if ref is not None else np.zeros(1))
        if not cols_a:
            continue
        a, r = np.stack(cols_a, axis=1), np.stack(cols_r, axis=1)
        bd = results.bootstrap_difference(a, r, **boot)
        out.append({"bin": angular.bin_labels(edges)[b], "lo_deg": edges[b], "hi_deg": edges[b + 1],
                    "views": n_views, "gap_mean_deg": gap_sum / n_views,
                    "blocks": int(a.shape[1]), "mean": bd["mean"], "lo": bd["lo"], "hi": bd["hi"]})
    return out


def _fit(g, d):
    """Least-squares (intercept, slope) of d against g."""
    gm, dm = g.mean(), d.mean()
    var = np.sum((g - gm) ** 2)
    slope = np.sum((g - gm) * (d - dm)) / var if var > 0 else np.nan
    return dm - slope * gm, slope


def break_even(values: dict, ref: dict, gaps: dict, blocks: dict, *, num_samples: int = 2000, seed: int = 0) -> dict:
    """Gap where the line of per-view (mean over seeds of ``values``) − (mean of ``ref``) against the gap crosses 0,
    with a bootstrap over objects, blocks within objects and seeds."""
    objs = list(values)
    d_obj = {o: values[o].mean(0) - ref[o].mean(0) for o in objs}
    g_all = np.concatenate([gaps[o] for o in objs])
    d_all = np.concatenate([d_obj[o] for o in objs])
    a, b = _fit(g_all, d_all)
    fit_a = {o: _fit(gaps[o], values[o].mean(0)) for o in objs}
    fit_r = {o: _fit(gaps[o], ref[o].mean(0)) for o in objs}
    rng = np.random.default_rng(seed)
    ge, slopes = [], []
    for _ in range(num_samples):
        gs, ds = [], []
        for o in rng.choice(len(objs), len(objs)) if len(objs) > 1 else [0]:
            o = objs[o]
            ub = np.unique(blocks[o])
            va = values[o][rng.integers(0, values[o].shape[0], values[o].shape[0])].mean(0)
            vr = ref[o][rng.integers(0, ref[o].shape[0], ref[o].shape[0])].mean(0)
            for blk in rng.choice(ub, len(ub)):
                sel = blocks[o] == blk
                gs.append(gaps[o][sel])
                ds.append(va[sel] - vr[sel])
        ia, sb = _fit(np.concatenate(gs), np.concatenate(ds))
        slopes.append(sb)
        ge.append(-ia / sb if sb > 0 else np.nan)
    ge, slopes = np.asarray(ge), np.asarray(slopes)
    crossing = np.isfinite(ge)
    point = -a / b if b > 0 else float("nan")
    r = float(np.corrcoef(g_all, d_all)[0, 1]) if g_all.std() > 0 and d_all.std() > 0 else float("nan")
    return {"break_even_deg": float(point),
            "lo": float(np.percentile(ge[crossing], 2.5)) if crossing.any() else float("nan"),
            "hi": float(np.percentile(ge[crossing], 97.5)) if crossing.any() else float("nan"),
            "share_with_crossing": float(crossing.mean()),
            "extrapolated": bool(not (np.isfinite(point) and g_all.min() <= point <= g_all.max())),
            "intercept_db": float(a), "slope_db_per_deg": float(b),
            "slope_lo": float(np.percentile(slopes, 2.5)), "slope_hi": float(np.percentile(slopes, 97.5)),
            "correlation": r, "views": int(g_all.size), "gap_range_deg": [float(g_all.min()), float(g_all.max())],
            "slope_row_db_per_deg": {o: float(fit_a[o][1]) for o in objs},
            "slope_nn_db_per_deg": {o: float(fit_r[o][1]) for o in objs}}


def plot(path: Path, res: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from nvs_jax.visual import save_figure

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    ax, bx = axes
    pooled = res["pooled"]
    colours = {}
    for k, (row, entry) in enumerate(pooled.items()):
        if row == "ref_mean_colour":
            continue
        x = [b["gap_mean_deg"] + 0.2 * (k - 3) for b in entry["psnr_by_bin"]]  # at the bin's mean gap, spread
        y = [b["mean"] for b in entry["psnr_by_bin"]]
        err = [[b["mean"] - b["lo"] for b in entry["psnr_by_bin"]], [b["hi"] - b["mean"] for b in entry["psnr_by_bin"]]]
        ls = "--" if entry["training_views"] < res["views"] else "-"
        line = ax.errorbar(x, y, yerr=err, fmt="o" + ls, ms=3, lw=1.2, capsize=2,
                           label=f"{LABEL.get(row, row)} ({entry['training_views']} views)")
        colours[row] = line[0].get_color()
        if "diff_by_bin" in entry:
            xd = [b["gap_mean_deg"] + 0.2 * (k - 3) for b in entry["diff_by_bin"]]
            bx.errorbar(xd, [b["mean"] for b in entry["diff_by_bin"]],
                        yerr=[[b["mean"] - b["lo"] for b in entry["diff_by_bin"]],
                              [b["hi"] - b["mean"] for b in entry["diff_by_bin"]]],
                        fmt="o" + ls, ms=3, lw=1.2, capsize=2, color=colours[row],
                        label=f"{LABEL.get(row, row)} − NN ({entry['training_views']} views)")
            be = entry["break_even"]
            if np.isfinite(be["break_even_deg"]) and not be["extrapolated"]:
                bx.axvline(be["break_even_deg"], color=colours[row], ls=":", lw=1)
    ticks = [e for e in res["edges"] if np.isfinite(e)]
    for a in axes:
        a.set_xticks(ticks)
        a.grid(True, alpha=0.3)
        a.set_xlabel("gap to the nearest training view (°); bins " + ", ".join(res["bin_labels"]) + ", at their mean gap")
    ax.set(ylabel=f"PSNR (dB), {res['split']} views",
           title=f"PSNR by gap, pooled over {', '.join(res['objects'])} ({res['steps']} steps)")
    bx.axhline(0, color="k", lw=0.8)
    bx.set(ylabel="PSNR − nearest neighbour (dB)", title="learned rows − NN of the same views (dotted: break-even)")
    for a in axes:
        a.xaxis.label.set_fontsize(7)
    ax.legend(fontsize=7)
    bx.legend(fontsize=7)
    save_figure(fig, path)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--records", default=str(HERE / "results"), help="a results folder with runs/OBJECT/ROW/seedS")
    p.add_argument("--split", default="spiral")
    p.add_argument("--views", type=int, default=48, help="training views the datasets were generated with")
    p.add_argument("--steps", type=int, default=None, help="learned rows' step (default: the most common)")
    p.add_argument("--block", type=int, default=4, help="consecutive spiral views per bootstrap block")
    p.add_argument("--samples", type=int, default=2000, help="bootstrap replicates")
    args = p.parse_args(argv)
    if args.block < 1 or args.samples < 100:
        raise SystemExit("--block must be >= 1 and --samples >= 100")

    from nvs_jax import angular

    records = Path(args.records)
    rows, steps = load(records, args.split, args.steps)
    if not rows:
        raise SystemExit(f"{records}: no records of split {args.split!r} under runs/")
    poses = plan_poses(args.views)
    test = poses[args.split]
    objects = sorted({o for o, _ in rows})
    names = sorted({r for _, r in rows}, key=lambda r: (r.startswith("ref_"), r))
    boot = {"num_samples": args.samples}

    def gaps_of(n_views):
        return angular.angular_gap(test, poses["train"][evenly_spaced(args.views, n_views)])[0]

    res = {"records": str(records), "split": args.split, "views": args.views, "steps": steps, "block": args.block,
           "edges": list(EDGES), "bin_labels": angular.bin_labels(EDGES), "objects": objects,
           "gaps": {}, "pooled": {}, "per_object": {}}
    for row in names:
        objs = [o for o in objects if (o, row) in rows]
        nv = {rows[(o, row)]["training_views"] for o in objs}
        if len(nv) != 1:
            raise SystemExit(f"row {row}: objects trained on different view counts {sorted(nv)}")
        n_views = nv.pop()
        gap_full = gaps_of(n_views)
        res["gaps"][str(n_views)] = {"median": float(np.median(gap_full)), "max": float(np.max(gap_full)),
                                     "per_view": [float(g) for g in gap_full]}
        vals = {o: rows[(o, row)]["psnr"] for o in objs}
        gaps = {o: gap_full[rows[(o, row)]["index"]] for o in objs}
        blocks = {o: block_ids(rows[(o, row)]["index"], args.block) for o in objs}
        ref_name = nn_row(rows, objs[0], n_views) if not row.startswith("ref_") else None
        ref = None
        if ref_name is not None and all((o, ref_name) in rows for o in objs):
            ref = {o: rows[(o, ref_name)]["psnr"] for o in objs}
            for o in objs:
                if not np.array_equal(rows[(o, ref_name)]["index"], rows[(o, row)]["index"]):
                    raise SystemExit(f"{o}: {row} and {ref_name} scored different views")

        def entry(os_):
            e = {"training_views": n_views, "objects": os_, "seeds": len(rows[(os_[0], row)]["seeds"]),
                 "psnr_by_bin": binned({o: vals[o] for o in os_}, gaps, blocks, EDGES, **boot)}
            if ref is not None:
                e["nn_row"] = ref_name
                e["diff_by_bin"] = binned({o: vals[o] for o in os_}, gaps, blocks, EDGES,
                                          ref={o: ref[o] for o in os_}, **boot)
                e["break_even"] = break_even({o: vals[o] for o in os_}, {o: ref[o] for o in os_}, gaps, blocks,
                                             num_samples=args.samples)
            return e

        if objs == objects and len(objects) > 1:
            res["pooled"][row] = entry(objs)
        for o in objs:
            res["per_object"].setdefault(o, {})[row] = entry([o])

    (records / "by_gap.json").write_text(json.dumps(res, indent=1) + "\n")
    plot(records / "by_gap.png", res)
    for scope, table in [("pooled", res["pooled"])] + [(o, t) for o, t in res["per_object"].items()]:
        for row, e in table.items():
            be = e.get("break_even")
            if be is None:
                continue
            flag = " (extrapolated)" if be["extrapolated"] else ""
            print(f"{scope:9s} {row:22s} {e['training_views']:2d} views: break-even {be['break_even_deg']:5.1f}° "
                  f"[{be['lo']:5.1f}, {be['hi']:5.1f}]{flag}, crossing in {100 * be['share_with_crossing']:.0f} % "
                  f"of replicates; slope {be['slope_db_per_deg']:+.3f} dB/° [{be['slope_lo']:+.3f}, "
                  f"{be['slope_hi']:+.3f}], r {be['correlation']:+.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
