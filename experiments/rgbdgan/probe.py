"""The cheap probe of the 3D loss on ground-truth car pairs (`nvs_jax.rgbdgan_probe`): for the second view
rendered at a fraction f of the commanded camera change, the official L_3D and the camera-contrast term
(all-pixel means, as the trained variant; and over valid pixels with a 1 % occlusion tolerance) at the
true depth, the generators' flat initial depth and a background nearer than the car.

    PYOPENGL_PLATFORM=egl .venv/bin/python experiments/rgbdgan/probe.py [--pairs 48] [--out results/geometry]

Cost: about a minute. Writes probe.json (every value) into --out.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
FRACTIONS = (0.0, 0.25, 0.5, 0.75, 1.0)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pairs", type=int, default=48)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--size", type=int, default=32)
    p.add_argument("--ratio", type=float, default=0.5, help="the contrast term's ratio (the variants' 0.5)")
    p.add_argument("--out", default=str(HERE / "results" / "geometry"))
    args = p.parse_args(argv)

    from nvs_jax import rgbdgan_probe as probe, train
    from nvs_jax.data.car_pairs import render_car_pairs
    from nvs_jax.io import atomic_write_bytes

    rows = []
    for f in FRACTIONS:
        k, pairs, _ = render_car_pairs(args.pairs, args.seed, args.size, fraction=f)
        for name, (d1, d2) in probe.probe_depths(k, pairs).items():
            for geo in (1.0, 2.0):
                with train.dtype_policy():
                    s = probe.probe_scores(k, pairs, d1, d2, depth_weight=geo, contrast_ratio=args.ratio)
                    s["contrast_valid"] = probe.probe_scores(k, pairs, d1, d2, depth_weight=geo,
                                                             contrast_ratio=args.ratio, contrast_mean="valid",
                                                             occlusion_tolerance=0.01)["contrast"]
                rows.append({"fraction": f, "depth": name, "lambda_geo": geo, **s})
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out / "probe.json", json.dumps({"pairs": args.pairs, "seed": args.seed, "size": args.size,
                                                       "ratio": args.ratio, "rows": rows}, indent=1).encode())
    print("| depth | λ_geo | term | " + " | ".join(f"f = {f:g}" for f in FRACTIONS) + " |")
    print("|---|---|---|" + "---|" * len(FRACTIONS))
    for name in ("truth", "flat", "background_nearer"):
        for geo in (1.0, 2.0):
            for term in ("l3d", "contrast", "contrast_valid"):
                if term != "l3d" and geo == 2.0:
                    continue
                vals = [r[term] for r in rows if r["depth"] == name and r["lambda_geo"] == geo]
                print(f"| {name} | {geo:g} | {term} | " + " | ".join(f"{v:.4f}" for v in vals) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
