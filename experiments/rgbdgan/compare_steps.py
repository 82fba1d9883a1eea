"""The seed-1 DeepVoxels-generator runs continued to more steps against their own earlier records
(paired over the 48 objects; one seed). Writes LATER/longer_vs_EARLIER-name.json.

    python experiments/rgbdgan/compare_steps.py                                   # 4,500 vs 3,000
    python experiments/rgbdgan/compare_steps.py --later explore/deepvoxels_steps5500 \\
        --earlier explore/deepvoxels_steps4500                                    # 5,500 vs 4,500
"""
import argparse
import json
from pathlib import Path

from nvs_jax import results
from nvs_jax.data.dataset import atomic_write_bytes

R = Path("experiments/rgbdgan/results")
p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
p.add_argument("--later", default="explore/deepvoxels_steps4500", help="records folder under results/")
p.add_argument("--earlier", default=".", help="records folder under results/ (default: the table's)")
args = p.parse_args()
rows = []
for v in ["rgbdgan_deepvoxels", "rgbdgan_deepvoxels_no3d"]:
    a = results.read_record(R / args.later / "runs" / v / "seed1")
    b = results.read_record(R / args.earlier / "runs" / v / "seed1")
    pa, pb = a["per_example_values"], b["per_example_values"]
    if not (pa["index"] == pb["index"]).all():
        raise SystemExit(f"{v}: the two records score different objects")
    out = {"variant": v, "step_a": a["step"], "step_b": b["step"]}
    for m in ["swd", "az_err_mod180", "az_err_mod180_shuffled", "el_err", "cons_gap", "valid_fwd", "pose_rec_err",
              "depth_std_per_image", "fg_depth_median", "bg_nearer"]:
        out[m] = (b["metrics"][m]["mean"], a["metrics"][m]["mean"])
    for m, d in [("az_err_mod180", "min"), ("pose_rec_err", "min"), ("cons_gap", "max")]:
        f = results.finding(f"{a['step']} vs {b['step']} {m}", pa[m][None], pb[m][None], direction=d)
        out["find_" + m] = (f["mean"], f["lo"], f["hi"], f["verdict"])
    f = results.finding("beats chance", pa["az_err_mod180"][None], pa["az_err_mod180_shuffled"][None], direction="min")
    out[f"chance_{a['step']}"] = (f["mean"], f["lo"], f["hi"], f["verdict"])
    rows.append(out)
    print(json.dumps(out, default=float))
name = "3000" if args.earlier == "." else Path(args.earlier).name.removeprefix("deepvoxels_steps")
atomic_write_bytes(R / args.later / f"longer_vs_{name}.json", (json.dumps(rows, indent=1, default=float) + "\n").encode())
