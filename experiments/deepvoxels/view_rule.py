"""The training-view count of DeepVoxels' sparse-view table, chosen on the val split with nearest neighbour alone.

    PYOPENGL_PLATFORM=egl python experiments/deepvoxels/view_rule.py      # ~15 min on one shared core (rendering)
        [--objects cube,sphere,vase,chair,pedestal,mug] [--views 8,10,12,16,24,48] [--data out/data/view_rule]

DeepVoxels' 479 views at 512² leave a test view ~3° from the nearest training view, but a degree there moves 8×
the pixels it moves at 64², and the paper's nearest neighbour scores 17.5–18.0 dB (supplement Table 1). The
rule, fixed here before any learned model is scored: **the training-view count at which nearest neighbour's val
PSNR, pooled over the objects, sits nearest the paper's NN level** (distance to the band [17.5, 18.0] dB, 0
inside it; ties to the band's middle, then to the fewer views). Only nearest neighbour — a non-learned row — is
scored, and only on val.

Data: one ``object`` dataset per (object, count) at 64², seed 0 (`nvs_jax.data.generate`), every count with the
same 8 val views (``val_views=8``: val has a random stream of its own, so its cameras do not change with the
count). NN is `nvs_jax.deepvoxels_baselines.nearest_neighbour`, scored by DeepVoxels' evaluator (PSNR with the
1-px border left out at 64²), as the committed ``ref_nn`` records are. The test and spiral splits are not
rendered for scoring here: at each count the script states only their angular gaps to the training views
(`nvs_jax.angular`), from the generator's plan (the cameras are a function of the seed and the count).

Writes ``results/view_rule.json`` (per object and count: val PSNR per view, mean; pooled means; the rule's
choice; gaps of val / test / spiral views) and ``results/view_rule.png``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
OBJECTS = ("cube", "sphere", "vase", "chair", "pedestal", "mug")
VIEWS = (8, 10, 12, 16, 24, 48)
PAPER_NN_BAND = (17.5, 18.0)  # supplement Table 1, nearest neighbour PSNR
VAL_VIEWS = 8
SEED = 0
SIZE = 64


def choose(pooled: dict[int, float], band=PAPER_NN_BAND) -> int:
    """The count whose pooled PSNR is nearest ``band`` (0 inside it); ties: nearest the middle, then fewer views."""
    lo, hi = band
    mid = 0.5 * (lo + hi)

    def key(n):
        p = pooled[n]
        return (max(lo - p, 0.0, p - hi), abs(p - mid), n)

    return min(pooled, key=key)


def split_poses(views: int) -> dict[str, np.ndarray]:
    """{split: [V, 4, 4]} cameras of the object dataset with ``views`` training views (seed 0, 8 val views)."""
    from nvs_jax.data import generation

    cfg = {**generation.DEFAULTS["object"], "views": views, "val_views": VAL_VIEWS}
    frames = generation.plan("object", seed=SEED, **cfg)["frames"]
    return {s: np.stack([f.c2w for f in fr]) for s, fr in frames.items()}


def gap_stats(gap) -> dict:
    g = np.asarray(gap, np.float64)
    return {"median": float(np.median(g)), "mean": float(np.mean(g)), "max": float(np.max(g)),
            "min": float(np.min(g)), "n": int(g.size)}


def score_nn(path: Path) -> np.ndarray:
    """Per-view val PSNR of nearest neighbour on the dataset at ``path``."""
    from nvs_jax import deepvoxels as dv
    from nvs_jax import deepvoxels_baselines as dvb
    from nvs_jax import evaluation
    from nvs_jax.data import load_dataset

    tr, val = load_dataset(path, "train", image_size=SIZE), load_dataset(path, "val", image_size=SIZE)
    ev = evaluation.view_synthesis_evaluator(vis_masks=False, border=dv.border_pixels(SIZE))
    pred = dvb.nearest_neighbour(tr.c2w, tr.images, val.c2w)
    b = {"tgt_image": val.images, "tgt_depth": val.depths}
    outputs = {k: np.asarray(v) for k, v in ev.per_batch(b, {"image": pred}).items()}
    _, per = ev.result(ev.update(ev.init(), outputs, b))
    return np.asarray(per["psnr"], np.float64)


def plot(out: Path, res: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from nvs_jax.visual import save_figure

    counts = res["views"]
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10, 4))
    for obj in res["objects"]:
        ax.plot(counts, [res["per_object"][obj][str(n)]["val_psnr_mean"] for n in counts], "o-", lw=1, ms=3,
                alpha=0.6, label=obj)
    ci = np.asarray([res["pooled_interval"][str(n)] for n in counts]).T
    mean = np.asarray([res["pooled"][str(n)] for n in counts])
    ax.errorbar(counts, mean, yerr=[mean - ci[0], ci[1] - mean], fmt="ks-", lw=2, capsize=3, label="pooled (95 %)")
    ax.axhspan(*PAPER_NN_BAND, color="tab:red", alpha=0.15, label="paper's NN (17.5–18.0 dB)")
    ax.axvline(res["chosen_views"], color="k", ls=":", lw=1)
    ax.set(xscale="log", xlabel="training views", ylabel="nearest neighbour, val PSNR (dB)",
           title=f"view-count rule on val: {res['chosen_views']} views")
    ax.minorticks_off()
    ax.set_xticks(counts, [str(n) for n in counts])
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    for split, mk in (("val", "o"), ("test", "s"), ("spiral", "^")):
        bx.plot(counts, [res["gaps"][str(n)][split]["median"] for n in counts], mk + "-", label=f"{split}, median")
        bx.plot(counts, [res["gaps"][str(n)][split]["max"] for n in counts], mk + "--", alpha=0.5,
                label=f"{split}, max")
    bx.set(xscale="log", xlabel="training views", ylabel="gap to the nearest training view (°)",
           title="angular gap of held-out views")
    bx.minorticks_off()
    bx.set_xticks(counts, [str(n) for n in counts])
    bx.grid(True, alpha=0.3)
    bx.legend(fontsize=7)
    save_figure(fig, out)


def pooled_intervals(per_object: dict, objects, counts) -> dict[str, list[float]]:
    """95 % interval of each pooled NN val PSNR: `nvs_jax.results.compare` against zero, the objects
    fixed strata and the val views (random, not along a path) independent within them."""
    from nvs_jax import results

    out = {}
    for n in counts:
        v = np.concatenate([per_object[o][str(n)]["val_psnr"] for o in objects])
        strata = np.concatenate([np.full(len(per_object[o][str(n)]["val_psnr"]), j) for j, o in enumerate(objects)])
        r = results.compare(v[None], np.zeros((1, v.size)), strata=strata)
        out[str(n)] = [r["lo"], r["hi"]]
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default="out/data/view_rule", help="datasets OBJECT_vN (generated when missing)")
    p.add_argument("--objects", default=",".join(OBJECTS))
    p.add_argument("--views", default=",".join(map(str, VIEWS)), help="comma-separated training-view counts")
    p.add_argument("--out", default=str(HERE / "results"))
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)

    from nvs_jax import angular, results
    from nvs_jax.data import generate
    from nvs_jax.data.scenes import OBJECTS as KNOWN
    from nvs_jax.visual import save_figure  # noqa: F401  (fail before rendering if plotting cannot work)

    objects = results.parse_names(args.objects, KNOWN, "--objects")
    try:
        counts = sorted({int(x) for x in args.views.split(",") if x.strip()})
    except ValueError:
        counts = []
    if not counts or min(counts) < 1:
        raise SystemExit(f"--views must be comma-separated positive counts, got {args.views!r}")
    per_object: dict = {o: {} for o in objects}
    gaps: dict = {}
    for n in counts:
        poses = split_poses(n)
        gaps[str(n)] = {s: gap_stats(angular.angular_gap(poses[s], poses["train"])[0])
                        for s in ("val", "test", "spiral")}
        for obj in objects:
            path = generate("object", Path(args.data) / f"{obj}_v{n}", size=SIZE, views=n, seed=SEED,
                            object_name=obj, val_views=VAL_VIEWS, progress=not args.no_progress)
            psnr = score_nn(path)
            per_object[obj][str(n)] = {"val_psnr": [float(x) for x in psnr], "val_psnr_mean": float(psnr.mean())}
            print(f"{obj:9s} {n:3d} views: NN val PSNR {psnr.mean():.2f} dB", flush=True)
    pooled = {str(n): float(np.mean([v for o in objects for v in per_object[o][str(n)]["val_psnr"]]))
              for n in counts}
    pooled_ci = pooled_intervals(per_object, objects, counts)
    chosen = choose({n: pooled[str(n)] for n in counts})
    res = {"rule": "the training-view count whose nearest-neighbour val PSNR pooled over the objects is nearest "
                   f"the paper's NN band {list(PAPER_NN_BAND)} dB (0 inside; ties: the band's middle, then fewer views)",
           "objects": list(objects), "views": counts, "val_views": VAL_VIEWS, "image_size": SIZE, "seed": SEED,
           "pooled": pooled, "pooled_interval": pooled_ci, "chosen_views": chosen, "gaps": gaps, "per_object": per_object,
           "chosen_gaps": gaps[str(chosen)]}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "view_rule.json").write_text(json.dumps(res, indent=1) + "\n")
    plot(out / "view_rule.png", res)
    for n in counts:
        g = gaps[str(n)]
        print(f"{n:3d} views: pooled NN val {pooled[str(n)]:.2f} dB [{pooled_ci[str(n)][0]:.2f}, "
              f"{pooled_ci[str(n)][1]:.2f}]; gap median/max val {g['val']['median']:.1f}/"
              f"{g['val']['max']:.1f}°, test {g['test']['median']:.1f}/{g['test']['max']:.1f}°, spiral "
              f"{g['spiral']['median']:.1f}/{g['spiral']['max']:.1f}°")
    print(f"chosen: {chosen} views")
    return 0


if __name__ == "__main__":
    sys.exit(main())
