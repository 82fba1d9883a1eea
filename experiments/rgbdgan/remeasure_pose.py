"""Re-read the pose of recorded runs whose work dirs are here, with the mod-180 error under its own
front/back-blind fit (`nvs_jax.rgbdgan_measures.pose_accuracy`'s ``azimuth_error_mod180_aligned_deg``).

The table's ``az_err_mod180`` folds the error of the full-circle sign-and-offset fit. When about half of
a run's images are read half a turn off, that fit's offset can land near 90° from the true one and the
folded error exceeds chance although the run follows its camera modulo 180°. This script renders each
run's 48 commanded views again (the same latents and cameras as `run.py`'s ``measure``), reads them with
the committed regressor, checks that the folded error reproduces the record's, and writes
``OUT/pose_mod180_aligned.json``: per run the folded and the aligned error, the aligned chance level and
the per-object values; per variant pooled over its seeds, and for each generator with and without the 3D
loss, the findings (two-level paired bootstrap, `nvs_jax.results.finding`).

    PYOPENGL_PLATFORM=egl python experiments/rgbdgan/remeasure_pose.py            # the table's records
    PYOPENGL_PLATFORM=egl python experiments/rgbdgan/remeasure_pose.py \\
        --out experiments/rgbdgan/results/explore/deepvoxels_steps4500 --workdirs out/rgbdgan_longer
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import run as R  # noqa: E402  (this folder's experiment: its renderer, cameras and regressor)


def remeasure(wd: Path, record: dict, regressor) -> dict:
    from nvs_jax import train

    spec, tc, mc, _ = train.load_run(wd)
    state = train.restore_state(spec, tc, mc, wd, None, train.make_mesh(0), "latest")
    step = int(np.asarray(state.step))
    if step != record["step"]:
        raise SystemExit(f"{wd}: its latest checkpoint is at step {step}, the record at {record['step']}")
    n = R.NUM_OBJECTS
    az, el = R.commanded_cameras(mc, n)
    rgb, _ = R._renderer(spec, mc, state)(az, el, np.arange(10_000, 10_000 + n))
    pa, pe, acc, shuf = R.read_pose(regressor, rgb, az, el)
    cols = R._pose_columns(acc, shuf, pa, pe, az, el, n)
    old = np.asarray(record["per_example_values"]["az_err_mod180"], np.float64)
    return {"step": step, "folded_record": float(old.mean()),
            "folded_recomputed": float(acc["mean_azimuth_error_mod180_deg"]),
            "folded_max_abs_diff": float(np.max(np.abs(acc["azimuth_error_mod180_deg"] - old))),
            "aligned": float(cols["az_err_mod180_aligned"].mean()),
            "aligned_chance": float(cols["az_err_mod180_aligned_shuffled"].mean()),
            "flip_rate": float(acc["flip_rate"]), "sign_mod180": acc["sign_mod180"],
            "offset_mod180_deg": acc["offset_mod180_deg"],
            "per_example": {k: [float(x) for x in v] for k, v in cols.items()}}


def main(argv=None) -> int:
    from nvs_jax import results

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=str(HERE / "results"), help="the record folder (run.py's --out)")
    p.add_argument("--workdirs", default="out/rgbdgan_runs", help="run.py's --workdirs")
    p.add_argument("--data", default=str(HERE / "data"))
    p.add_argument("--regressor", default=str(HERE / "results" / "pose_regressor.msgpack"))
    args = p.parse_args(argv)
    out, wds = Path(args.out), Path(args.workdirs)
    cache = Path(args.regressor)
    if not cache.is_file():
        raise SystemExit(f"--regressor: no such file {cache} (the committed weights keep records paired)")
    regressor = R.pose_regressor(Path(args.data), cache)
    runs = {}
    for rec_dir in sorted((out / "runs").glob("*/seed*")):
        v, seed = rec_dir.parent.name, int(rec_dir.name.removeprefix("seed"))
        wd = wds / v / f"seed{seed}"
        if v.startswith("ref_") or not (rec_dir / "metrics.json").is_file() or not (wd / "config.json").is_file():
            continue
        r = remeasure(wd, results.read_record(rec_dir), regressor)
        runs.setdefault(v, {})[seed] = r
        print(f"{v} seed {seed} (step {r['step']}): folded {r['folded_record']:.1f}° (recomputed "
              f"{r['folded_recomputed']:.1f}°, max diff {r['folded_max_abs_diff']:.2g}), aligned {r['aligned']:.1f}° "
              f"(chance {r['aligned_chance']:.1f}°), flip rate {r['flip_rate']:.2f}", flush=True)
    if not runs:
        raise SystemExit(f"no recorded run in {out}/runs has its work dir in {wds}")

    def stack(v, key, seeds):
        return np.stack([np.asarray(runs[v][s]["per_example"][key]) for s in seeds])

    found = []
    for v, by_seed in runs.items():
        seeds = sorted(by_seed)
        for s in seeds:
            f = results.finding(f"{v} seed {s} beats chance (aligned)", stack(v, "az_err_mod180_aligned", [s]),
                                stack(v, "az_err_mod180_aligned_shuffled", [s]), direction="min")
            found.append({"a": v, "seeds": [s], **f})
        if len(seeds) > 1:
            f = results.finding(f"{v} beats chance (aligned)", stack(v, "az_err_mod180_aligned", seeds),
                                stack(v, "az_err_mod180_aligned_shuffled", seeds), direction="min")
            found.append({"a": v, "seeds": seeds, **f})
        base = v + "_no3d"
        if base in runs:
            common = sorted(set(seeds) & set(runs[base]))
            if common:
                f = results.finding(f"the 3D loss improves camera control ({v}, aligned)",
                                    stack(v, "az_err_mod180_aligned", common),
                                    stack(base, "az_err_mod180_aligned", common), direction="min")
                found.append({"a": v, "b": base, "seeds": common, **f})
    for f in found:
        print(f"{f['claim']}: {f['mean']:+.1f} [{f['lo']:+.1f}, {f['hi']:+.1f}] {f['verdict']}", flush=True)
    from nvs_jax.io import atomic_write_bytes

    doc = {"runs": {v: {str(s): r for s, r in by.items()} for v, by in runs.items()}, "findings": found,
           "regressor": R.regressor_id(cache)}
    atomic_write_bytes(out / "pose_mod180_aligned.json", (json.dumps(doc, indent=1, default=float) + "\n").encode())
    return 0


if __name__ == "__main__":
    sys.exit(main())
