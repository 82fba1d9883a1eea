"""The seed-1 DeepVoxels-generator runs continued to 4,500 steps against their own 3,000-step records
(paired over the 48 objects; one seed): writes results/explore/deepvoxels_steps4500/longer_vs_3000.json.

    python experiments/rgbdgan/compare_steps.py
"""
import json
from pathlib import Path
import numpy as np
from nvs_jax import results
R = Path("experiments/rgbdgan/results")
rows = []
for v in ["rgbdgan_deepvoxels", "rgbdgan_deepvoxels_no3d"]:
    a = results.read_record(R / "explore/deepvoxels_steps4500/runs" / v / "seed1")
    b = results.read_record(R / "runs" / v / "seed1")
    pa, pb = a["per_example_values"], b["per_example_values"]
    assert (pa["index"] == pb["index"]).all()
    out = {"variant": v, "step_a": a["step"], "step_b": b["step"]}
    for m in ["swd", "az_err_mod180", "az_err_mod180_shuffled", "el_err", "cons_gap", "valid_fwd", "pose_rec_err", "depth_std_per_image", "fg_depth_median", "bg_nearer"]:
        out[m] = (b["metrics"][m]["mean"], a["metrics"][m]["mean"])
    for m, d in [("az_err_mod180", "min"), ("pose_rec_err", "min"), ("cons_gap", "max")]:
        f = results.finding(f"4500 vs 3000 {m}", pa[m][None], pb[m][None], direction=d)
        out["find_" + m] = (f["mean"], f["lo"], f["hi"], f["verdict"])
    f = results.finding("beats chance at 4500", pa["az_err_mod180"][None], pa["az_err_mod180_shuffled"][None], direction="min")
    out["chance_4500"] = (f["mean"], f["lo"], f["hi"], f["verdict"])
    rows.append(out)
    print(json.dumps(out, indent=0, default=float))
(R / "explore/deepvoxels_steps4500/longer_vs_3000.json").write_text(json.dumps(rows, indent=1, default=float) + "\n")
