"""The RGBD-GAN curriculum (`nvs_jax.rgbdgan_curriculum`): the 3D loss off until the camera check passes,
on from that step, and the result the same run as one trained with that switch from the start. Smoke
sizes (16²), a few steps."""

import dataclasses
import json

import jax
import numpy as np
import pytest

from nvs_jax import models, rgbdgan_curriculum as rc, train
from test_rgbdgan import _tiny_category

STEPS, EVERY = 6, 3


def _setup():
    spec = models.get("rgbdgan_stylegan")
    tc, mc = train.resolve_config(spec, "smoke", {"progress": "false", "tensorboard": "false", "steps": str(STEPS),
                                                  "log_every": "1", "eval_every": "0", "image_every": "0"})
    return spec, tc, mc, _tiny_category(12, "train")


def _log(workdir):
    return [json.loads(ln) for ln in (workdir / "metrics.jsonl").read_text().splitlines() if ln.strip()]


def _follows_from(step):
    calls = []

    def follows(state, cfg):
        s = int(jax.device_get(state.step))
        calls.append((s, cfg.warmup))
        return {"az_err": 30.0, "chance": 40.0, "p": 0.01 if s >= step else 0.5, "passed": s >= step}
    return follows, calls


def test_the_3d_loss_goes_on_at_the_first_passing_check_and_equals_that_schedule_from_the_start(tmp_path):
    """A check at 3 with the 3D loss off (the camera phase's warmup beyond 1) passes and switches it on
    from step 3: the log reads warmup_on 0 to step 3 and 1 after, and the final parameters are those of
    one run with warmup = 3 / 6 from step 0 (breaks if the switch copies the wrong checkpoint, the phase
    trains with the 3D loss on, or the resumed run keeps it off)."""
    spec, tc, mc, ds = _setup()
    follows, calls = _follows_from(EVERY)
    res, meta = rc.fit(spec, ds, tmp_path / "run", tc, mc, follows=follows, check_every=EVERY, progress=lambda s: None)
    assert meta["switch_step"] == EVERY and [c["step"] for c in meta["switch_checks"]] == [EVERY]
    assert calls == [(EVERY, rc.OFF)] and res.start_step == EVERY  # trained on from the phase's checkpoint
    on = {r["step"]: r["warmup_on"] for r in _log(tmp_path / "run") if "warmup_on" in r}
    assert set(on) == set(range(1, STEPS + 1))
    # a step's log is the step from state.step = s - 1, at fraction (s - 1) / steps
    assert all(on[s] == 0.0 for s in range(1, EVERY + 1)) and all(on[s] == 1.0 for s in range(EVERY + 1, STEPS + 1)), on
    direct = train.fit(spec, ds, tmp_path / "direct", tc, dataclasses.replace(mc, warmup=EVERY / STEPS))
    for a, b in zip(jax.tree.leaves(res.state.params), jax.tree.leaves(direct.state.params)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    scored = train.score_run(tmp_path / "run", ds, "train", checkpoint="latest")
    assert scored.step == STEPS and scored.model_cfg.warmup == pytest.approx(EVERY / STEPS)
    # resumed: the decision is read back, nothing is checked or trained again
    again, meta2 = rc.fit(spec, ds, tmp_path / "run", tc, mc, follows=pytest.fail, check_every=EVERY,
                          progress=lambda s: None)
    assert meta2 == meta and again.start_step == STEPS


def test_a_run_that_never_follows_keeps_the_3d_loss_off(tmp_path):
    spec, tc, mc, ds = _setup()
    follows, calls = _follows_from(10 ** 6)
    res, meta = rc.fit(spec, ds, tmp_path / "run", tc, mc, follows=follows, check_every=EVERY,
                       progress=lambda s: None)
    assert meta["switch_step"] is None and [c for c, _ in calls] == [EVERY, STEPS]
    assert all(r["warmup_on"] == 0.0 for r in _log(tmp_path / "run") if "warmup_on" in r)
    scored = train.score_run(tmp_path / "run", ds, "train", checkpoint="latest")
    assert scored.step == STEPS and scored.model_cfg.warmup == rc.OFF


def test_the_curriculum_refuses_what_it_cannot_switch(tmp_path):
    spec, tc, mc, ds = _setup()
    with pytest.raises(ValueError, match="use_3d"):
        rc.fit(spec, ds, tmp_path / "a", tc, dataclasses.replace(mc, use_3d=False), follows=pytest.fail)
    with pytest.raises(ValueError, match="check_every"):
        rc.fit(spec, ds, tmp_path / "b", tc, mc, follows=pytest.fail, check_every=STEPS + 1)
