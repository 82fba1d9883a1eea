"""The weight of the opacity prior (`rgbdgan.opacity_prior`, the ``rgbdgan_deepvoxels_binary`` variant),
set so that its gradient is near the adversarial term's at a trained official voxel generator.

    PYOPENGL_PLATFORM=egl .venv/bin/python experiments/rgbdgan/opacity_weight.py \
        out/rgbdgan_runs/rgbdgan_deepvoxels/seed0 --out experiments/rgbdgan/results/voxel_depth_binary/opacity_weight.json

At the run's latest checkpoint, on one batch of fake pairs (the train step's own sampler, key 7): the
global norm of the gradient, over the generator's parameters, of the non-saturating G loss against the
run's discriminator, and of the prior at λ = 1. The chosen λ is the ratio rounded to one significant
figure (a choice made on the training objective, before the variant was trained; the test split is not
read).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("workdir")
    p.add_argument("--out", required=True, help="a JSON file")
    args = p.parse_args(argv)

    import jax
    import numpy as np
    import optax

    from nvs_jax import losses, rgbdgan, train
    from nvs_jax.records_io import write_bytes_atomically

    wd = Path(args.workdir)
    spec, tc, cfg, _ = train.load_run(wd)
    if cfg.generator != "deepvoxels" or cfg.occlusion != "opacity":
        raise SystemExit(f"{wd}: a {cfg.generator} / {cfg.occlusion} run; the prior needs the opacity voxel generator")
    state = train.restore_state(spec, tc, cfg, wd, None, train.make_mesh(1), "latest")
    with train.dtype_policy():
        _, az, el, z, nk = rgbdgan.fake_pairs(cfg, jax.random.key(7, impl=train.KEY_IMPL), tc.batch_size // 2)
        g = {n: state.params[n] for n in ("gen", "map")}

        def terms(gp):
            rgb, _, logits = rgbdgan.generate(cfg, gp, z, az, el, nk, return_logits=True)
            return losses.nonsaturating_g(rgbdgan._discriminate(cfg, state.params["dis"], rgb)), \
                rgbdgan.opacity_prior(logits)

        adv_norm = float(jax.jit(lambda gp: optax.global_norm(jax.grad(lambda q: terms(q)[0])(gp)))(g))
        prior_norm = float(jax.jit(lambda gp: optax.global_norm(jax.grad(lambda q: terms(q)[1])(gp)))(g))
        adv, prior = (float(v) for v in jax.jit(terms)(g))
    ratio = adv_norm / prior_norm
    rec = {"workdir": str(wd), "step": int(state.step), "pairs": tc.batch_size // 2, "adv": adv, "prior": prior,
           "grad_norm_adv": adv_norm, "grad_norm_prior_per_unit_weight": prior_norm, "ratio": ratio,
           "lambda_opacity": float(f"{ratio:.0e}") if ratio >= 1 else float(f"{ratio:.1g}")}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    write_bytes_atomically(Path(args.out), json.dumps(rec, indent=1).encode())
    print(json.dumps(rec, indent=1))
    return 0 if np.isfinite(ratio) else 1


if __name__ == "__main__":
    sys.exit(main())
