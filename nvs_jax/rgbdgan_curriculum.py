"""A curriculum for RGBD-GAN, beyond the paper: the 3D loss switched on only once the generator's images
follow its camera.

Why (the geometry study, experiments/rgbdgan/README.md): the official schedule turns L_3D (Eq. 5) on at
a fixed ~0.7 % of training. At that point a 2D generator's images barely move with the camera, and for
images that ignore the camera the loss is lowest with depth at the rotation centre, which a rotation
leaves in place: the generators stay in that basin. Descending the depth alone learns the car's shape
once the second view follows at least half the camera change (`rgbdgan_probe`, depth_descent.py).

The procedure (`fit`): train with the 3D loss off (``warmup`` beyond 1: the 3D and floor terms are
computed and logged but never enter G's loss) in ``workdir/camera_phase``, testing at every
``check_every`` steps whether the images follow the camera (`camera_following`: a sign-flip permutation
test of the pose error against its shuffled-command chance level, on objects the final measures never
see); at the first step S that passes, copy that checkpoint into ``workdir`` and train on from it with
the run's own config and ``warmup = S / steps``: the 3D loss is on from S. The two phases differ in
``warmup`` alone and every step is a function of the seed and the step, so the result is the run with
``warmup = S / steps`` from the start. A run that never passes keeps the 3D loss off to the end
(``switch_step`` None). The decision is written to ``workdir/switch.json`` (atomic) and read back on
resume.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path
from typing import Callable

import numpy as np

__all__ = ["camera_following", "fit", "SWITCH_FILE", "PHASE_DIR"]

SWITCH_FILE = "switch.json"
PHASE_DIR = "camera_phase"
FOLLOW_SEED = 20_000  # latent seeds 20,000 + i: disjoint from the measures' 10,000 + i
OFF = 1.5  # a warmup no training fraction reaches: the 3D loss never on


def camera_following(render: Callable, regressor, azimuth_range, elevation_range, *, n: int = 48,
                     alpha: float = 0.05) -> dict:
    """Do the images follow the camera? ``render(az [N], el [N], latent seeds [N]) -> RGB [N, H, W, 3]``
    on N objects (latent seeds `FOLLOW_SEED` + i at cameras uniform over the prior, rng 1): the pose
    regressor's mod-180° error against the commanded azimuth and against shuffled commands
    (`rgbdgan_measures.pose_columns`), one-sided: ``passed`` when the error is below chance and the
    exact-or-Monte-Carlo sign-flip test (`nvs_jax.results.chance_test`) gives p < ``alpha``."""
    from nvs_jax import results
    from nvs_jax import rgbdgan_measures as rm

    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha must be in (0, 1), got {alpha}")
    rng = np.random.default_rng(1)
    az = rng.uniform(azimuth_range[0], azimuth_range[1], n).astype(np.float32)
    el = rng.uniform(elevation_range[0], elevation_range[1], n).astype(np.float32)
    rgb = np.asarray(render(az, el, np.arange(FOLLOW_SEED, FOLLOW_SEED + n)))
    per, _ = rm.pose_columns(regressor, rgb, az, el)
    err, chance = per["az_err_mod180_aligned"], per["az_err_mod180_aligned_shuffled"]
    t = results.chance_test(err[None], chance[None])
    return {"az_err": float(np.mean(err)), "chance": float(np.mean(chance)), "p": float(t["p"]),
            "passed": bool(t["mean"] < 0 and t["p"] < alpha), "objects": n}


def _read(path: Path):
    return json.loads(path.read_text()) if path.is_file() else None


def fit(spec, train_ds, workdir, train_cfg, model_cfg, *, follows: Callable, check_every: int = 250,
        val_ds=None, preset: str = "cpu", progress: Callable = print):
    """Train ``model_cfg``'s RGBD-GAN with the 3D loss switched on at the first multiple of
    ``check_every`` where ``follows(state, model_cfg) -> dict`` (`camera_following`'s) passes (module
    docstring). Returns (`FitResult` of the run in ``workdir``, meta: the switch step, the checks)."""
    from nvs_jax import train
    from nvs_jax.io import atomic_write_bytes
    from nvs_jax.train.checkpoints import prepare_workdir

    if not getattr(model_cfg, "use_3d", False):
        raise ValueError("the curriculum switches the 3D loss on: model_cfg.use_3d must be True")
    if check_every < 1 or check_every > train_cfg.steps:
        raise ValueError(f"check_every must be in [1, steps={train_cfg.steps}], got {check_every}")
    workdir = Path(workdir)
    phase_dir = workdir / PHASE_DIR
    decision = _read(workdir / SWITCH_FILE)
    if decision is None:
        off_cfg = dataclasses.replace(model_cfg, warmup=OFF)
        checks, switch = [], None
        for s in range(check_every, train_cfg.steps + 1, check_every):
            phase_cfg = dataclasses.replace(train_cfg, steps=s, ckpt_every=check_every,
                                            keep=train_cfg.steps // check_every + 1)
            res = train.fit(spec, train_ds, phase_dir, phase_cfg, off_cfg, val_ds=val_ds, preset=preset)
            check = {"step": s, **follows(res.state, off_cfg)}
            checks.append(check)
            progress(f"   camera following at step {s}: error {check['az_err']:.1f}° against chance "
                     f"{check['chance']:.1f}°, p = {check['p']:.3g}{' — the 3D loss goes on' if check['passed'] else ''}")
            if check["passed"]:
                switch = s
                break
        decision = {"switch_step": switch, "check_every": check_every, "checks": checks}
        workdir.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(workdir / SWITCH_FILE, json.dumps(decision, indent=1).encode())
    switch = decision["switch_step"]
    meta = {"switch_step": switch, "switch_checks": decision["checks"]}
    if switch is None:  # never followed: the run is the camera phase, 3D loss off throughout
        res = train.fit(spec, train_ds, phase_dir, dataclasses.replace(train_cfg, ckpt_every=check_every),
                        dataclasses.replace(model_cfg, warmup=OFF), val_ds=val_ds, preset=preset)
        for name in ("config.json", "data.json", "batch_spec.json", "metrics.jsonl", "checkpoints", "best"):
            src = phase_dir / name
            if src.is_dir():
                shutil.copytree(src, workdir / name, dirs_exist_ok=True)
            elif src.is_file():
                atomic_write_bytes(workdir / name, src.read_bytes())
        return dataclasses.replace(res, workdir=workdir), meta
    on_cfg = dataclasses.replace(model_cfg, warmup=switch / train_cfg.steps)
    ckpts = workdir / "checkpoints"
    if not ckpts.is_dir() or not any(p.name.isdigit() for p in ckpts.iterdir()):
        # the run's own config first (the checkpoint is the camera phase's, whose warmup differs), as `fit`
        # writes it: after the model's `configure` on the data
        prepare_workdir(workdir, spec, preset, train_cfg,
                        spec.configure(on_cfg, train_ds) if spec.configure is not None else on_cfg)
        src = phase_dir / "checkpoints" / str(switch)
        if not src.is_dir():
            raise FileNotFoundError(f"{src}: the camera phase's checkpoint at the switch step is missing")
        ckpts.mkdir(parents=True, exist_ok=True)
        tmp = ckpts / f".{switch}.copying"
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.copytree(src, tmp)
        tmp.rename(ckpts / str(switch))
        log = phase_dir / "metrics.jsonl"  # the curve's first phase
        if log.is_file():
            kept = [ln for ln in log.read_text().splitlines() if ln.strip() and json.loads(ln)["step"] <= switch]
            atomic_write_bytes(workdir / "metrics.jsonl", ("\n".join(kept) + "\n").encode())
    return train.fit(spec, train_ds, workdir, train_cfg, on_cfg, val_ds=val_ds, preset=preset), meta
