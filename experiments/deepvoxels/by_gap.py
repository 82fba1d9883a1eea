"""DeepVoxels and its baselines by angular gap: PSNR of every committed row against each test view's angle to the
nearest training view, binned, with intervals, and the break-even gap of each learned row against nearest neighbour.

    python experiments/deepvoxels/by_gap.py                                           # the 2,000-step records
    python experiments/deepvoxels/by_gap.py --records experiments/deepvoxels/results/steps6000 --steps 6000
    python experiments/deepvoxels/by_gap.py --spec experiments/deepvoxels/sparse.py   # 10 views, six objects

Reads only committed evaluation records, through the spec (`experiment.py`: `nvs_jax.experiment.load_records`
and its pooled tables; per-view PSNR on the ``spiral`` split) and recomputes the cameras from the data generator's
plan, which is a function of its seed and view count (seed 0, ``--views`` 48 at generation, as the spec generates
its data): no model is trained or run, no image is rendered. A row's training views are those its record states
(``training_views``), taken as the spec takes them (`nvs_jax.pose_tools.view_subset_indices`); the gap of a spiral
view is its angle to the nearest of them by viewing direction (`nvs_jax.angular`). Pose-noise rows are placed by
their clean cameras.

Intervals (95 %) are the spec's scheme: a bin's value is `nvs_jax.results.compare` over the views in it, the
spiral views clustered in the spec's blocks of 4 consecutive views and the objects fixed strata, seeds paired as
the spec pairs them (a learned row against nearest neighbour, a single non-learned reading, is unpaired: the
learned row's seed variance counts; a PSNR level is compared with zero). A bin in which some object has views
from fewer than two blocks has no interval. The break-even gap of a learned row is where the least-squares line
of its per-view PSNR − nearest neighbour's (the mean over seeds, the NN of the same training views) against the
gap crosses zero, −intercept / slope; its interval is the percentile interval of that statistic over
`nvs_jax.results.draws` (objects fixed, blocks drawn within each object, seeds drawn, with the n − 1 of n rule
that makes the draws' variance of a mean `compare`'s), refitted per draw (draws whose slope is not positive have
no crossing: their share is reported). Break-even gaps outside the observed gaps are extrapolations and say so.

Writes ``RECORDS/by_gap.json``, ``RECORDS/by_gap.png`` and the findings the README quotes,
``RECORDS/by_gap/findings.json`` / ``findings.md`` (each learned row against nearest neighbour per bin, with a
Holm-adjusted p over that table's claims; the break-even gaps as estimates, no verdict).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
EDGES = (0.0, 5.0, 10.0, 15.0, 20.0, 30.0, float("inf"))
METRIC = "psnr"


def spec(path=HERE / "experiment.py"):
    """The DeepVoxels experiment (default `experiment.py`; `sparse.py` for the sparse-view table): its rows,
    labels, clusters, strata and records."""
    from nvs_jax import experiment as ex

    return ex.load(Path(path))


def plan_poses(views: int, seed: int = 0) -> dict[str, np.ndarray]:
    """{split: [V, 4, 4]} cameras of the spec's object datasets (the same for every object)."""
    from nvs_jax.data import generation

    cfg = {**generation.DEFAULTS["object"], "views": views}
    frames = generation.plan("object", seed=seed, **cfg)["frames"]
    return {s: np.stack([f.c2w for f in fr]) for s, fr in frames.items()}


def training_views(recs) -> int:
    tv = {r.get("training_views") for r in recs}
    if len(tv) != 1 or None in tv:
        raise SystemExit(f"{recs[0].get('_dir', '?')}: seeds or objects state different training views {sorted(map(str, tv))}")
    return int(tv.pop())


def binned(values, gaps, clusters, strata, edges, ref=None) -> list[dict]:
    """Per gap bin, `results.compare` of ``values`` [S, N] against ``ref`` [S', N] (None: zero) over the
    views in it, with the spec's clusters and strata."""
    from nvs_jax import angular, results

    bins = angular.gap_bins(gaps, edges)
    ref = np.zeros((1, values.shape[1])) if ref is None else ref
    out = []
    for b in range(len(edges) - 1):
        sel = bins == b
        if not sel.any():
            continue
        e = {"bin": angular.bin_labels(edges)[b], "lo_deg": edges[b], "hi_deg": edges[b + 1], "views": int(sel.sum()),
             "gap_mean_deg": float(gaps[sel].mean()), "objects": int(np.unique(strata[sel]).size),
             "blocks": int(np.unique(np.stack([strata[sel], clusters[sel]]), axis=1).shape[1])}
        try:
            r = results.compare(values[:, sel], ref[:, sel], clusters=clusters[sel], strata=strata[sel])
        except ValueError as err:  # an object with views from one block only
            r = {"mean": float(values[:, sel].mean() - ref[:, sel].mean()), "lo": float("nan"), "hi": float("nan"),
                 "p": float("nan"), "no_interval": str(err)}
        out.append(e | r)
    return out


def _fit(g, d):
    """Least-squares (intercept, slope) of d against g."""
    gm, dm = g.mean(), d.mean()
    var = np.sum((g - gm) ** 2)
    slope = np.sum((g - gm) * (d - dm)) / var if var > 0 else np.nan
    return dm - slope * gm, slope


def break_even(values, ref, gaps, clusters, strata, *, num_samples: int = 2000, seed: int = 0) -> dict:
    """Gap where the line of per-view (mean over seeds of ``values`` [S, N]) − (mean of ``ref`` [S', N])
    against ``gaps`` [N] crosses 0, with the percentile interval over `results.draws`."""
    from nvs_jax import results

    d = values.mean(0) - ref.mean(0)
    a, b = _fit(gaps, d)
    ge, slopes = [], []
    for ia, ib, ex in results.draws(clusters, strata, seeds_a=values.shape[0], seeds_b=ref.shape[0],
                                    samples=num_samples, seed=seed):
        ia_, sb = _fit(gaps[ex], values[ia][:, ex].mean(0) - ref[ib][:, ex].mean(0))
        slopes.append(sb)
        ge.append(-ia_ / sb if sb > 0 else np.nan)
    ge, slopes = np.asarray(ge), np.asarray(slopes)
    crossing = np.isfinite(ge)
    point = -a / b if b > 0 else float("nan")
    r = float(np.corrcoef(gaps, d)[0, 1]) if gaps.std() > 0 and d.std() > 0 else float("nan")
    per_obj = {}
    for h in np.unique(strata):
        sel = strata == h
        per_obj[int(h)] = (float(_fit(gaps[sel], values[:, sel].mean(0))[1]), float(_fit(gaps[sel], ref[:, sel].mean(0))[1]))
    return {"break_even_deg": float(point),
            "lo": float(np.percentile(ge[crossing], 2.5)) if crossing.any() else float("nan"),
            "hi": float(np.percentile(ge[crossing], 97.5)) if crossing.any() else float("nan"),
            "share_with_crossing": float(crossing.mean()),
            "extrapolated": bool(not (np.isfinite(point) and gaps.min() <= point <= gaps.max())),
            "intercept_db": float(a), "slope_db_per_deg": float(b),
            "slope_lo": float(np.percentile(slopes, 2.5)), "slope_hi": float(np.percentile(slopes, 97.5)),
            "correlation": r, "views": int(gaps.size), "gap_range_deg": [float(gaps.min()), float(gaps.max())],
            "slopes_by_stratum": per_obj}


def _err(bins):
    """Error bars of bins (none where a bin has no interval)."""
    return [[b["mean"] - b["lo"] if np.isfinite(b["lo"]) else 0.0 for b in bins],
            [b["hi"] - b["mean"] if np.isfinite(b["hi"]) else 0.0 for b in bins]]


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
        err = _err(entry["psnr_by_bin"])
        ls = "--" if entry["training_views"] < res["views"] else "-"
        line = ax.errorbar(x, y, yerr=err, fmt="o" + ls, ms=3, lw=1.2, capsize=2,
                           label=f"{res['labels'][row]} ({entry['training_views']} views)")
        colours[row] = line[0].get_color()
        if "diff_by_bin" in entry:
            xd = [b["gap_mean_deg"] + 0.2 * (k - 3) for b in entry["diff_by_bin"]]
            bx.errorbar(xd, [b["mean"] for b in entry["diff_by_bin"]],
                        yerr=_err(entry["diff_by_bin"]),
                        fmt="o" + ls, ms=3, lw=1.2, capsize=2, color=colours[row],
                        label=f"{res['labels'][row]} − NN ({entry['training_views']} views)")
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


def findings(res: dict) -> list[dict]:
    """The by-gap table's findings: each learned row against its nearest neighbour in each bin (a
    `results.finding`, Holm-adjusted over them), then each break-even gap as an estimate (no verdict)."""
    from nvs_jax import results

    claims, estimates = [], []
    for group, table in [("all", res["pooled"])] + list(res["per_object"].items()):
        for row, e in table.items():
            if "diff_by_bin" not in e:
                continue
            names = {"group": group, "a": row, "b": e["nn_row"], "metric": METRIC, "metric_a": METRIC, "metric_b": METRIC}
            label = res["labels"][row]
            for b in e["diff_by_bin"]:
                if not np.isfinite(b["lo"]):
                    continue
                f = {k: b[k] for k in ("mean", "lo", "hi", "se", "df", "p", "n", "clusters", "seeds_a", "seeds_b",
                                       "paired_seeds")}
                claims.append(names | {"claim": f"{label} beats nearest neighbour at a gap of {b['bin']}",
                                       "direction": "max", "bin": b["bin"]} | f | {"verdict": results.verdict(f, "max")})
            be = e["break_even"]
            estimates.append(names | {"claim": f"break-even gap of {label} against nearest neighbour (degrees)",
                                      "estimate": "break_even_deg", "mean": be["break_even_deg"], "lo": be["lo"],
                                      "hi": be["hi"], "share_with_crossing": be["share_with_crossing"],
                                      "extrapolated": be["extrapolated"]})
    return results.adjust(claims) + estimates


def findings_markdown(found: list[dict], res: dict) -> list[str]:
    n = sum("verdict" in f for f in found)
    lines = [f"Results by angular gap ({res['steps']} steps, {res['split']} views): {n} claims (each learned row "
             "against the nearest neighbour of its training views, per gap bin, every group); p_Holm is Holm's "
             "adjustment over them. Intervals: `nvs_jax.results.compare` with the spec's blocks and strata; the "
             "break-even gaps are estimates with percentile intervals over `nvs_jax.results.draws`.", "",
             "| group | claim | A − B | 95 % interval | p | p_Holm | n / clusters | seeds A / B | verdict | after Holm |",
             "|" + "---|" * 10]
    for f in found:
        if "verdict" in f:
            lines.append(f"| {f['group']} | {f['claim']} | {f['mean']:+.3g} | [{f['lo']:+.3g}, {f['hi']:+.3g}] | "
                         f"{f['p']:.2g} | {f['p_holm']:.2g} | {f['n']} / {f['clusters']} | {f['seeds_a']} / "
                         f"{f['seeds_b']} | **{f['verdict']}** | {f['holm_verdict']} |")
    lines += ["", "| group | break-even gap against nearest neighbour | degrees | 95 % interval | draws with a crossing |",
              "|---|---|---|---|---|"]
    for f in found:
        if "estimate" in f:
            lines.append(f"| {f['group']} | {res['labels'][f['a']]} | {f['mean']:+.3g}"
                         f"{' (extrapolated)' if f['extrapolated'] else ''} | [{f['lo']:+.3g}, {f['hi']:+.3g}] | "
                         f"{100 * f['share_with_crossing']:.0f} % |")
    return lines


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--spec", default=str(HERE / "experiment.py"), help="the experiment spec whose records these are")
    p.add_argument("--records", default=None, help="a results folder with runs/OBJECT/ROW/seedS (default: the spec's)")
    p.add_argument("--views", type=int, default=None,
                   help="training views the datasets were generated with (default: the spec's tasks')")
    p.add_argument("--steps", type=int, default=None, help="learned rows' step (default: the spec's)")
    p.add_argument("--samples", type=int, default=2000, help="resampling draws of the break-even gap")
    args = p.parse_args(argv)
    if args.samples < 100:
        raise SystemExit("--samples must be >= 100")

    from nvs_jax import angular, pose_tools, results
    from nvs_jax import experiment as ex

    exp = spec(args.spec)
    records = Path(args.records or exp.out)
    if args.views is None:
        generated = {t.generate.get("views") for t in exp.tasks}
        if len(generated) != 1 or None in generated:
            raise SystemExit(f"{args.spec}: its tasks generate different view counts {sorted(map(str, generated))}: "
                             "pass --views")
        args.views = int(generated.pop())
    steps = exp.steps if args.steps is None else args.steps
    recs = ex.load_records(exp, records, steps)
    if not recs:
        raise SystemExit(f"{records}: no records of split {exp.split!r} at {steps} steps under runs/")
    poses = plan_poses(args.views)
    test = poses[exp.split]
    learned = {r.name for r in exp.rows}
    gap_of = {}

    def gaps_for(n_views):
        if n_views not in gap_of:
            kept = pose_tools.view_subset_indices(args.views, n_views / args.views)
            if kept.size != n_views:
                raise SystemExit(f"{n_views} training views are no subset the spec takes of {args.views}")
            gap_of[n_views] = angular.angular_gap(test, poses["train"][kept])[0]
        return gap_of[n_views]

    res = {"records": str(records), "split": exp.split, "views": args.views, "steps": steps,
           "scheme": "the spec's clusters (blocks of spiral views) and strata (objects), experiment.py",
           "edges": list(EDGES), "bin_labels": angular.bin_labels(EDGES),
           "objects": [t.name for t in exp.tasks if any(k[0] == t.name for k in recs)],
           "labels": exp.labels, "gaps": {}, "pooled": {}, "per_object": {}}
    for group, per, grecs in ex.groups(exp, recs):
        tv = {row: training_views(rs) for row, rs in grecs.items()}
        nn = {v: row for row, v in sorted(tv.items()) if row.startswith("ref_nn")}
        for row in sorted(per, key=lambda r: (r not in learned, r)):
            n_views = tv[row]
            gap_full = gaps_for(n_views)
            res["gaps"][str(n_views)] = {"median": float(np.median(gap_full)), "max": float(np.max(gap_full)),
                                         "per_view": [float(g) for g in gap_full]}
            vals = results.stack_seeds(per[row], METRIC)
            index = np.sort(np.asarray(per[row][0]["index"], np.int64))
            gaps = gap_full[index % ex.POOL]
            clusters, strata = exp.clusters(index), exp.strata(index)
            e = {"training_views": n_views, "objects": sorted({r.get("object", group) for r in grecs[row]}),
                 "seeds": int(vals.shape[0]), "psnr_by_bin": binned(vals, gaps, clusters, strata, EDGES)}
            ref_name = nn.get(n_views) if row in learned else None
            if ref_name is not None:
                ref = results.stack_seeds(per[ref_name], METRIC)
                if not np.array_equal(np.sort(np.asarray(per[ref_name][0]["index"])), index):
                    raise SystemExit(f"{group}: {row} and {ref_name} scored different views")
                e["nn_row"] = ref_name
                e["diff_by_bin"] = binned(vals, gaps, clusters, strata, EDGES, ref=ref)
                e["break_even"] = break_even(vals, ref, gaps, clusters, strata, num_samples=args.samples)
            if group == "all":
                res["pooled"][row] = e
            else:
                res["per_object"].setdefault(group, {})[row] = e

    found = findings(res)
    (records / "by_gap.json").write_text(json.dumps(res, indent=1) + "\n")
    (records / "by_gap").mkdir(exist_ok=True)
    (records / "by_gap" / "findings.json").write_text(json.dumps(found, indent=1) + "\n")
    (records / "by_gap" / "findings.md").write_text("\n".join(findings_markdown(found, res)) + "\n")
    plot(records / "by_gap.png", res)
    for scope, table in [("pooled", res["pooled"])] + [(o, t) for o, t in res["per_object"].items()]:
        for row, e in table.items():
            be = e.get("break_even")
            if be is None:
                continue
            flag = " (extrapolated)" if be["extrapolated"] else ""
            print(f"{scope:9s} {row:22s} {e['training_views']:2d} views: break-even {be['break_even_deg']:5.1f}° "
                  f"[{be['lo']:5.1f}, {be['hi']:5.1f}]{flag}, crossing in {100 * be['share_with_crossing']:.0f} % "
                  f"of draws; slope {be['slope_db_per_deg']:+.3f} dB/° [{be['slope_lo']:+.3f}, "
                  f"{be['slope_hi']:+.3f}], r {be['correlation']:+.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
