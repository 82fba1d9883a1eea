"""DeepVoxels-generator runs continued to more steps against their own earlier records, paired over the 48
objects and pooled over the seeds both folders hold (two-level bootstrap, `nvs_jax.results.finding`).
Writes LATER/longer_vs_EARLIER-name.json: per variant, each measure's (earlier, later) mean over those seeds,
the per-seed values, and the findings "later is better" and "later beats its own chance level"; also for the
mod-180 error under its own front/back-blind fit where `remeasure_pose.py` has read both folders.

    python experiments/rgbdgan/compare_steps.py                                   # 4,500 vs 3,000
    python experiments/rgbdgan/compare_steps.py --later explore/deepvoxels_steps5500 \\
        --earlier explore/deepvoxels_steps4500                                    # 5,500 vs 4,500
"""
import argparse
import json
from pathlib import Path

import numpy as np

from nvs_jax import results
from nvs_jax.io import atomic_write_bytes

R = Path("experiments/rgbdgan/results")
MEASURES = ["swd", "az_err_mod180", "az_err_mod180_shuffled", "el_err", "cons_gap", "valid_fwd", "pose_rec_err",
            "depth_std_per_image", "fg_depth_median", "bg_nearer"]
p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
p.add_argument("--later", default="explore/deepvoxels_steps4500", help="records folder under results/")
p.add_argument("--earlier", default=".", help="records folder under results/ (default: the table's)")
p.add_argument("--seeds", default=None, help="comma-separated seeds (default: every seed both folders hold)")
args = p.parse_args()


def seeds_in(folder: Path) -> set[int]:
    return {int(d.name.removeprefix("seed")) for d in folder.glob("seed*") if (d / "metrics.json").is_file()}


rows = []
for v in ["rgbdgan_deepvoxels", "rgbdgan_deepvoxels_no3d"]:
    la, lb = R / args.later / "runs" / v, R / args.earlier / "runs" / v
    seeds = sorted(results.parse_seeds(args.seeds) if args.seeds else seeds_in(la) & seeds_in(lb))
    if not seeds:
        raise SystemExit(f"{v}: no seed is recorded in both {la} and {lb}")
    A = [results.read_record(la / f"seed{s}") for s in seeds]
    B = [results.read_record(lb / f"seed{s}") for s in seeds]
    for s, a, b in zip(seeds, A, B):
        if not (a["per_example_values"]["index"] == b["per_example_values"]["index"]).all():
            raise SystemExit(f"{v} seed {s}: the two records score different objects")
    pa = {m: np.stack([a["per_example_values"][m] for a in A]) for m in ("az_err_mod180", "az_err_mod180_shuffled",
                                                                           "pose_rec_err", "cons_gap")}
    pb = {m: np.stack([b["per_example_values"][m] for b in B]) for m in ("az_err_mod180", "pose_rec_err", "cons_gap")}
    step_a, step_b = A[0]["step"], B[0]["step"]
    out = {"variant": v, "seeds": seeds, "step_a": step_a, "step_b": step_b}
    for m in MEASURES:
        eb = [b["metrics"][m]["mean"] for b in B]
        ea = [a["metrics"][m]["mean"] for a in A]
        out[m] = (float(np.mean(eb)), float(np.mean(ea)))
        out[m + "_per_seed"] = [(x, y) for x, y in zip(eb, ea)]
    for m, d in [("az_err_mod180", "min"), ("pose_rec_err", "min"), ("cons_gap", "max")]:
        f = results.finding(f"{step_a} vs {step_b} {m}", pa[m], pb[m], direction=d)
        out["find_" + m] = (f["mean"], f["lo"], f["hi"], f["verdict"])
    f = results.finding("beats chance", pa["az_err_mod180"], pa["az_err_mod180_shuffled"], direction="min")
    out[f"chance_{step_a}"] = (f["mean"], f["lo"], f["hi"], f["verdict"])
    # the mod-180 error under its own front/back-blind fit, where remeasure_pose.py has read both folders
    ja, jb = (R / d / "pose_mod180_aligned.json" for d in (args.later, args.earlier))
    if ja.is_file() and jb.is_file():
        ra, rb = (json.loads(j.read_text())["runs"].get(v, {}) for j in (ja, jb))
        if all(str(s) in ra and str(s) in rb for s in seeds):
            col = lambda r, k: np.stack([np.asarray(r[str(s)]["per_example"][k]) for s in seeds])
            a2, b2 = col(ra, "az_err_mod180_aligned"), col(rb, "az_err_mod180_aligned")
            out["az_err_mod180_aligned"] = (float(b2.mean()), float(a2.mean()))
            f = results.finding(f"{step_a} vs {step_b} az_err_mod180_aligned", a2, b2, direction="min")
            out["find_az_err_mod180_aligned"] = (f["mean"], f["lo"], f["hi"], f["verdict"])
            f = results.finding("beats chance (aligned)", a2, col(ra, "az_err_mod180_aligned_shuffled"), direction="min")
            out[f"chance_aligned_{step_a}"] = (f["mean"], f["lo"], f["hi"], f["verdict"])
    rows.append(out)
    print(json.dumps(out, default=float))
name = "3000" if args.earlier == "." else Path(args.earlier).name.removeprefix("deepvoxels_steps")
atomic_write_bytes(R / args.later / f"longer_vs_{name}.json", (json.dumps(rows, indent=1, default=float) + "\n").encode())
