"""Non-learned reference rows for SynSin's table, on the experiment's own held-out room pairs:

* **copy input** — the prediction is the source image;
* **input mean colour** — a constant image of the source's mean colour;
* **GT-depth splat + fill** — the source's RGB forward-splatted into the target with its ground-truth
  depth (`splat_points`, the radius SynSin uses at this size, K = 16, γ = 1, alpha compositing), the
  uncovered rest filled with the source's mean colour;
* **GT-depth splat + fill through a bottleneck** — the same image area-averaged to a quarter (a half)
  of its side and bilinearly upsampled back: what SynSin's g loses if nothing finer than its innermost
  level survives (two stride-2 levels and no skip connection: 16² at 64², 64² at the paper's 256²; one
  level: 32² at 64²). Diagnostic rows, not baselines; the row's name carries the bottleneck's side.

Scored by the same evaluator as the models (`nvs_jax.evaluation.view_synthesis_evaluator`: PSNR / SSIM on
Both, Vis and InVis; SSIM as SynSin's evaluation computes it, the zero-padded same-size map averaged over
every pixel of the image or mask, `nvs_jax.metrics.ssim`). Writes ``results/references.json``,
``results/references_per_example.csv`` and one evaluation record per row (``results/runs/ref_KIND/seed0/``,
the format of `nvs_jax.results`, which run.py reads):

    .venv/bin/python experiments/synsin/references.py            # about a minute on 2 cores
    .venv/bin/python experiments/synsin/references.py --size 256 --data out/data/room_synsin_256 \
        --out experiments/synsin/results/explore/references_256   # the same rooms and pairs at 256²
"""

from __future__ import annotations

import argparse
import csv
import io
import json
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def predictions(batch, kind: str, radius: float):
    import jax
    import jax.numpy as jnp

    from nvs_jax import camera
    from nvs_jax.render.splat import splat_points

    src = jnp.asarray(batch["src_image"])
    mean = jnp.mean(src, axis=(1, 2), keepdims=True)
    if kind == "copy_input":
        return src
    if kind == "mean_colour":
        return jnp.broadcast_to(mean, src.shape)
    b, h, w, _ = src.shape
    pts = camera.unproject_depth(jnp.asarray(batch["src_depth"]), jnp.asarray(batch["intrinsics"]))
    pts = camera.transform_points(jnp.asarray(batch["tgt_from_src"])[:, None, None], pts)

    def one(p, f, k, d):
        keep = (d > 0).reshape(-1)  # no surface: no point (its z is 0, behind the near plane anyway)
        p = jnp.where(keep[:, None], p.reshape(-1, 3), jnp.nan)
        return splat_points(p, f.reshape(-1, 3), k, image_size=(h, w), radius=radius, points_per_pixel=16,
                            gamma=1.0, compositor="alpha")

    res = jax.vmap(one)(pts, src, jnp.asarray(batch["intrinsics"]), jnp.asarray(batch["src_depth"]))
    image = res.features + (1.0 - res.alpha[..., None]) * mean
    if kind == "gt_depth_splat_fill":
        return image
    if kind.startswith("gt_depth_splat_fill_"):  # through a bottleneck int(suffix) pixels on a side
        f = h // int(kind.rsplit("_", 1)[1])
        small = image.reshape(b, h // f, f, w // f, f, 3).mean(axis=(2, 4))  # area average
        return jax.image.resize(small, image.shape, "bilinear")
    raise ValueError(f"unknown reference {kind!r}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default="out/data/room_synsin", help="the experiment's room dataset (generated when missing)")
    p.add_argument("--scenes", type=int, default=40)
    p.add_argument("--views", type=int, default=8)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--size", type=int, default=None, help="image side of --data (generated at it when missing; 64)")
    p.add_argument("--split", default="test")
    p.add_argument("--out", default=str(HERE / "results"))
    args = p.parse_args(argv)

    import jax

    from nvs_jax import evaluation, synsin, train
    from nvs_jax.data import generate, get_batch, load_dataset
    from nvs_jax.io import atomic_write_bytes

    data = Path(args.data)
    if not (data / "meta.json").exists():
        generate("room", data, size=args.size or 64, scenes=args.scenes, views=args.views, seed=args.seed,
                 progress=True)
    ds = load_dataset(data, args.split)
    h = ds.image_size[0]
    if args.size is not None and h != args.size:
        raise SystemExit(f"--data {data} holds {h}² images, not --size {args.size}: pass another --data folder")
    radius = synsin.variant_config("synsin", "cpu").splat_radius(h)  # SynSin's footprint at this size
    ev = evaluation.view_synthesis_evaluator(vis_masks=True, ssim_padding="zero")
    rows, per_rows = {}, {}
    if h % 4:
        raise SystemExit(f"{data}: image side {h} is not a multiple of 4 (the bottleneck rows need one)")
    for kind in ("copy_input", "mean_colour", "gt_depth_splat_fill", f"gt_depth_splat_fill_{h // 4}",
                 f"gt_depth_splat_fill_{h // 2}"):
        def score(batch, kind=kind):
            with train.dtype_policy():
                return ev.per_batch(batch, {"image": predictions(batch, kind, radius)})

        fn = jax.jit(score)
        acc = ev.init()
        for idx, count in train.padded_batches(len(ds), 8):
            host = get_batch(ds, idx)
            out = {k: np.asarray(v)[:count] for k, v in fn(host).items()}
            acc = ev.update(acc, out, None)
        summary, per = ev.result(acc)
        rows[kind] = summary
        per_rows[kind] = per
        print(kind, ", ".join(f"{k} {v:.3f}" for k, v in summary.items()))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rec = {"data": str(data), "split": args.split, "pairs": len(ds), "image_size": list(ds.image_size),
           "splat": {"radius_px": radius, "points_per_pixel": 16, "gamma": 1.0, "compositor": "alpha"},
           "ssim_padding": "zero",
           "rows": rows}
    atomic_write_bytes(out / "references.json", (json.dumps(rec, indent=1) + "\n").encode())
    buf = io.StringIO()
    w = csv.writer(buf)
    metrics = list(next(iter(per_rows.values())))
    w.writerow(["reference", "pair", "src", "tgt"] + metrics)
    for kind, per in per_rows.items():
        for i in range(len(ds)):
            w.writerow([kind, i, *ds.pairs[i].tolist()] + [f"{per[m][i]:.6g}" for m in metrics])
    atomic_write_bytes(out / "references_per_example.csv", buf.getvalue().encode())
    from nvs_jax import results

    for kind, per in per_rows.items():  # one evaluation record per row, beside the models' (run.py reads them)
        per = dict(per) if "index" in per else {"index": np.arange(len(ds)), **per}
        results.write_record(out / "runs" / f"ref_{kind}" / "seed0", model=f"ref_{kind}", per_example=per,
                             directions=ev.directions, pairs=ds.pairs, split=args.split, seed=0,
                             data=str(data.absolute()), ssim_padding="zero", reference=True)
    print(f"wrote {out / 'references.json'}, {out / 'references_per_example.csv'} and {out / 'runs'}/ref_*")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
