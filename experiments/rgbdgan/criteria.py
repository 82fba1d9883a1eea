"""Does each RGBD-GAN generator learn geometry? The study's criteria, per generator, side by side for the
official recipe at the table's 3,000 steps, its faithful long run at the official 32² schedule, and its best
variant beyond the paper.

    PYOPENGL_PLATFORM=egl python experiments/rgbdgan/criteria.py measure   # the best variants' checkpoints, 1–3 min each
    python experiments/rgbdgan/criteria.py report                          # results/geometry/criteria/ from the records

Sources, each committed:
- official, 3,000 steps: the table's records (`experiment.py`, 48 objects, 3 seeds). Their checkpoints are
  gone, so the relief, which the table's measures never took, is not known for them.
- the faithful long run: `trajectory.py`'s record of it (100 objects, one seed, its last measured step).
- the best variant: `trajectory.py` on the 3,000-step checkpoint of each of its 3 seeds (100 objects,
  `results/geometry/best/ROW/seedS/trajectory.json`), its SWD from the table's records.

The best variant is named by a rule fixed before these measures: of the spec's rows of the generator that go
beyond the paper and have 3 seeds, the one whose camera reading beats its own chance level by the most,
pooled over seeds (the table's `findings.json`): following the camera is the diagnosis's precondition for
depth to be learned (`probe.py`, `depth_descent.py`).

The criteria (the study's): the camera change recovered from a generated RGB-D pair within a third of the
commanded 0.5 rad (mean error ≤ 9.55°); the background farther than the object in ≥ 90 % of images; camera
following beyond chance (sign-flip permutation test over the objects, pooled over seeds); SWD not worse than
the generator's camera-conditioned row without the 3D loss by more than that row's seed spread (std over
seeds). The object's relief (10th–90th percentile of depth on it) is stated beside the real cars', not judged.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent
RESULTS = HERE / "results"
BEST_DIR = RESULTS / "geometry" / "best"
COMMANDED_DEG = float(np.degrees(0.5))
DELTA_MAX = COMMANDED_DEG / 3
BG_NEARER_MAX = 0.10

# generator -> (the official row, its row without the 3D loss, the faithful long run's trajectory and its record
# (test SWD) or None, why not)
GENERATORS = {
    "pggan": ("rgbdgan_pggan", "rgbdgan_pggan_no3d",
              (RESULTS / "geometry" / "long_run_pggan" / "trajectory.json",
               RESULTS / "runs" / "rgbdgan_pggan_long" / "seed0" / "metrics.json"), None),
    "stylegan": ("rgbdgan_stylegan", "rgbdgan_stylegan_no3d",
                 (RESULTS / "geometry" / "long_run" / "trajectory.json",
                  RESULTS / "geometry" / "long_run" / "metrics.json"), None),
    "deepvoxels": ("rgbdgan_deepvoxels", "rgbdgan_deepvoxels_no3d", None,
                   "not run: 0.78 s a step idle, 1.7 s beside another run, so the official 32² stage (~100k steps) is 22–47 h"),
}
CHANCE_SUFFIX = " obeys its camera (beats its own chance level)"


def generator_of(model: str) -> str | None:
    """The generator of a registry name among `GENERATORS` (None for another, e.g. the HoloGAN-like one)."""
    return next((g for g in GENERATORS if model.startswith(f"rgbdgan_{g}")), None)


def best_variant(rows, findings, generator: str) -> str:
    """The rule above. rows: (name, model, label) of the spec; findings: the table's findings (list of dicts)."""
    pooled = {f["a"]: f for f in findings if f["claim"].endswith(CHANCE_SUFFIX) and f.get("seeds_a") == 3}
    cands = [name for name, model, label in rows
             if generator_of(model) == generator and "beyond the paper" in label and name in pooled]
    if not cands:
        raise SystemExit(f"no row of the {generator} generator beyond the paper has a pooled 3-seed chance finding")
    return min(cands, key=lambda n: pooled[n]["mean"])


def _spec():
    """The table's rows as (name, model, label) and its findings (`experiment.py`, its committed findings.json)."""
    from nvs_jax import experiment as ex

    rows = [(r.name, r.model, r.label) for r in ex.load_module(HERE / "experiment.py").ROWS]
    return rows, json.loads((RESULTS / "findings.json").read_text())


def _from_records(row: str):
    """Per seed [S, N]: recovered-Δ error, background nearer, az error and its chance reading (the table's)."""
    from nvs_jax import results

    per = [results.read_per_example(RESULTS / "runs" / row / f"seed{s}" / "per_example.csv") for s in range(3)]
    return {k: np.stack([p[m] for p in per]) for k, m in
            (("pose_rec_err", "pose_rec_err"), ("bg_nearer", "bg_nearer"), ("az_err", "az_err_mod180_aligned"),
             ("az_err_chance", "az_err_mod180_aligned_shuffled"))}


def _from_trajectory(recs):
    """[S, N] per quantity from trajectory records of one step each (lists of per-example dicts)."""
    return {k: np.stack([np.asarray(r[k], float) for r in recs]) for k in
            ("pose_rec_err", "bg_nearer", "relief", "az_err", "az_err_chance")}


def _swd(table, row):
    m = next(r for r in table if r["row"] == row)["metrics"]["swd"]
    return m["mean"], m.get("std_seeds")


def judge(label: str, source: str, v: dict, swd, swd_ref, real_relief) -> dict:
    """One row of the criteria table from per-example arrays [S, N] and the SWD (mean, std) of it and of the
    reference row without the 3D loss."""
    from nvs_jax import results

    f = results.finding(f"{label} follows its camera beyond chance", v["az_err"], v["az_err_chance"],
                        direction="min", chance=True)
    delta = float(np.mean(v["pose_rec_err"]))
    far = 1.0 - float(np.nanmean(v["bg_nearer"]))
    rel = float(np.nanmedian(v["relief"])) if "relief" in v else None
    swd_ok = None if swd is None or swd_ref[1] is None else bool(swd[0] <= swd_ref[0] + swd_ref[1])
    return {"label": label, "source": source, "seeds": int(v["az_err"].shape[0]), "objects": int(v["az_err"].shape[1]),
            "pose_rec_err_deg": delta, "delta_met": delta <= DELTA_MAX,
            "bg_farther": far, "bg_met": far >= 1.0 - BG_NEARER_MAX,
            "relief_median": rel, "real_relief_median": real_relief,
            "chance": {k: f[k] for k in ("mean", "lo", "hi", "p", "verdict")}, "chance_met": f["verdict"] == "held",
            "finding": f,
            "swd": None if swd is None else swd[0], "swd_ref": list(swd_ref), "swd_met": swd_ok}


def report(out: Path = RESULTS / "geometry" / "criteria") -> list[dict]:
    """criteria.json / .md (the table) and findings.json (the chance findings, Holm-adjusted over the table)
    in ``out``."""
    from nvs_jax import results
    from nvs_jax.io import atomic_write_bytes

    rows, findings = _spec()
    table = next(iter(json.loads((RESULTS / "results.json").read_text())["tables"].values()))
    labels = {name: label for name, _, label in rows}
    real = None
    found = []
    for g, (official, no3d, long_run, why_not) in GENERATORS.items():
        ref = _swd(table, no3d)
        found.append({"generator": g, **judge(labels[official], "table records, 3,000 steps", _from_records(official),
                                              _swd(table, official), ref, None)})
        if long_run is not None and long_run[0].is_file():
            rec = json.loads(long_run[0].read_text())
            last = max(rec["steps"], key=int)
            real = rec["real_relief_median"]
            lm = json.loads(long_run[1].read_text())["metrics"]["swd"]["mean"] if long_run[1].is_file() else None
            found.append({"generator": g, **judge(f"{labels[official]}, long run", f"trajectory, step {last}",
                                                  _from_trajectory([rec["steps"][last]["per_example"]]),
                                                  None if lm is None else (lm, None), ref, real)})
        else:
            found.append({"generator": g, "label": f"{labels[official]}, long run",
                          "source": why_not or f"not measured yet: {long_run[0].relative_to(ROOT)}"})
        best = best_variant(rows, findings, g)
        paths = [BEST_DIR / best / f"seed{s}" / "trajectory.json" for s in range(3)]
        if all(p.is_file() for p in paths):
            recs = [json.loads(p.read_text()) for p in paths]
            real = recs[0]["real_relief_median"]
            found.append({"generator": g, "row": best, **judge(
                labels[best], "trajectory, step 3000", _from_trajectory([r["steps"]["3000"]["per_example"] for r in recs]),
                _swd(table, best), ref, real)})
        else:
            found.append({"generator": g, "row": best, "label": labels[best],
                          "source": "not measured yet: criteria.py measure"})
    lines = [f"| generator | row | source | seeds × objects | recovered-Δ err ° (≤ {DELTA_MAX:.2f}) | bg farther (≥ 0.90) "
             f"| relief (real {real if real is None else f'{real:.3f}'}) | az err − chance ° [95 %] | SWD×10³ "
             "(no-3D row + its seed std) |", "|---|---|---|---|---|---|---|---|---|"]

    def mark(ok):
        return "" if ok is None else (" **met**" if ok else " not met")

    for f in found:
        if "chance" not in f:
            lines.append(f"| {f['generator']} | {f['label']} | {f['source']} | — | — | — | — | — | — |")
            continue
        c, rel = f["chance"], f["relief_median"]
        swd = "—" if f["swd"] is None else f"{f['swd']:.1f}"
        ref = f"{f['swd_ref'][0]:.1f}" + ("" if f["swd_ref"][1] is None else f" + {f['swd_ref'][1]:.1f}")
        lines.append(f"| {f['generator']} | {f['label']} | {f['source']} | {f['seeds']} × {f['objects']} | "
                     f"{f['pose_rec_err_deg']:.1f}{mark(f['delta_met'])} | {f['bg_farther']:.2f}{mark(f['bg_met'])} | "
                     f"{'not recorded' if rel is None else f'{rel:.3f}'} | {c['mean']:+.3g} [{c['lo']:+.3g}, "
                     f"{c['hi']:+.3g}]{mark(f['chance_met'])} | {swd} ({ref}){mark(f['swd_met'])} |")
    out.mkdir(parents=True, exist_ok=True)
    chance = results.adjust([f.pop("finding") for f in found if "finding" in f])
    atomic_write_bytes(out / "findings.json", json.dumps(chance, indent=1).encode())
    atomic_write_bytes(out / "criteria.json", json.dumps(found, indent=1).encode())
    atomic_write_bytes(out / "criteria.md", ("\n".join(lines) + "\n").encode())
    print("\n".join(lines))
    return found


def measure(workdirs: Path, data: Path) -> None:
    """`trajectory.py` on the 3,000-step checkpoint of each seed of each generator's best variant."""
    from nvs_jax import experiment as ex

    trajectory = ex.load_module(HERE / "trajectory.py")
    rows, findings = _spec()
    for g in GENERATORS:
        best = best_variant(rows, findings, g)
        for s in range(3):
            wd = workdirs / best / f"seed{s}"
            if not (wd / "checkpoints" / "3000").is_dir():
                raise SystemExit(f"{wd}: no 3,000-step checkpoint (train the row first: experiment.py run --rows {best})")
            print(f"== {best} seed {s}", flush=True)
            trajectory.main([str(wd), "--data", str(data), "--out", str(BEST_DIR / best / f"seed{s}" / "trajectory.json"),
                             "--every", "3000"])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("command", choices=("measure", "report"))
    p.add_argument("--workdirs", default="out/rgbdgan_runs", help="the table's work dirs (experiment.py's)")
    p.add_argument("--data", default=str(HERE / "data"))
    args = p.parse_args(argv)
    if args.command == "measure":
        measure(Path(args.workdirs), Path(args.data))
    report()
    return 0


if __name__ == "__main__":
    sys.exit(main())
