"""A toy model that uses every capability of the trainer's model interface, for tests/test_trainer.py:

* its own batch function: frames plus a per-example noise drawn from the batch's generator;
* a mutable collection (``stats``: a step counter and a running mean of the batch colour);
* a network without an optimizer (``w_ema``: an exponential moving average of ``w``);
* a warm-up driven by the training fraction (a pull towards ``cfg.pull_to`` switched on at ``cfg.warmup``);
* an evaluator whose metric is accumulated over the whole split and minimised (``colour_gap``: the
  distance between the split's mean colour and the mean predicted colour).

Runnable as a script (``python toy_model.py DATA_DIR WORKDIR STEPS``) so that a test can SIGKILL it.
"""

from __future__ import annotations

import dataclasses
import sys

import jax
import jax.numpy as jnp
import numpy as np
import optax

from nvs_jax import camera, evaluation, model_interface, train
from nvs_jax.data import Dataset

SIZE = 8


@dataclasses.dataclass(frozen=True)
class ToyConfig:
    lr: float = 0.05
    ema_decay: float = 0.8
    warmup: float = 0.5
    pull_to: float = 0.25
    size: int = SIZE


def batch(cfg, ds, indices, *, rng):
    return {"image": ds.images[indices], "intrinsics": ds.intrinsics[indices],
            "noise": rng.normal(size=(len(indices),)).astype(np.float32),
            "index": np.asarray(indices, np.int32)}


def init(cfg, batch, *, key):
    w = jax.random.uniform(key, (3,), jnp.float32)
    return {"w": w, "w_ema": w}, {"w": {"stats": {"count": jnp.zeros((), jnp.int32), "mean": jnp.zeros((3,))}}}


def optimizers(cfg):
    return {"w": optax.adam(cfg.lr)}


def train_step(cfg, state, batch, *, key, fraction, optimizers):
    colour = jnp.mean(batch["image"], axis=(0, 1, 2))
    jitter = 0.01 * jnp.mean(batch["noise"]) + 0.001 * jax.random.normal(key, ())
    on = (fraction >= cfg.warmup).astype(jnp.float32)

    def loss_fn(w):
        fit = jnp.mean(jnp.square(w - colour - jitter))
        return fit + on * jnp.mean(jnp.square(w - cfg.pull_to)), fit

    (loss, fit), g = jax.value_and_grad(loss_fn, has_aux=True)(state.params["w"])
    stats = state.collections["w"]["stats"]
    count = stats["count"] + 1
    stats = {"count": count, "mean": stats["mean"] + (colour - stats["mean"]) / count.astype(jnp.float32)}
    state, norms = model_interface.apply_gradients(state, {"w": g}, optimizers, collections={"w": {"stats": stats}})
    ema = cfg.ema_decay * state.params["w_ema"] + (1 - cfg.ema_decay) * state.params["w"]
    state = state.replace(params={**state.params, "w_ema": ema})
    return state, {"loss": loss, "loss/fit": fit, "warmup_on": on, **norms}


def predict(cfg, state, inputs):
    b = inputs["intrinsics"].shape[0]
    return {"image": jnp.broadcast_to(state.params["w_ema"], (b, cfg.size, cfg.size, 3))}


def evaluator(cfg):
    def per_batch(batch, pred):
        return {"target_sum": jnp.sum(batch["image"], axis=(1, 2)), "pred_sum": jnp.sum(pred["image"], axis=(1, 2))}

    def init():
        return {"target": np.zeros(3), "pred": np.zeros(3), "n": 0}

    def update(acc, outputs, batch):
        n = outputs["target_sum"].shape[0] * cfg.size * cfg.size
        return {"target": acc["target"] + outputs["target_sum"].sum(0), "pred": acc["pred"] + outputs["pred_sum"].sum(0),
                "n": acc["n"] + n}

    def result(acc):
        gap = float(np.abs(acc["target"] / acc["n"] - acc["pred"] / acc["n"]).sum())
        return {"colour_gap": gap}, {}

    return evaluation.Evaluator(directions={"colour_gap": "min"}, primary="colour_gap", per_batch=per_batch,
                                init=init, update=update, result=result)


SPEC = model_interface.register(model_interface.ModelSpec(
    name="toy", family="object", config=ToyConfig,
    presets={"smoke": (dict(steps=12, batch_size=2, log_every=1, image_every=0, ckpt_every=2, eval_every=2,
                            eval_batches=0, keep=2, progress=False, tensorboard=False), ToyConfig())},
    init=init, optimizers=optimizers, train_step=train_step, predict=predict, inputs=("intrinsics",), batch=batch,
    evaluator=evaluator, description="a toy model for the trainer's tests"), replace=True)


def frames(v=10, seed=0, split="train") -> Dataset:
    rng = np.random.default_rng(seed)
    base = rng.uniform(0.2, 0.8, (v, 1, 1, 3))
    images = np.clip(base + 0.05 * rng.normal(size=(v, SIZE, SIZE, 3)), 0, 1).astype(np.float32)
    k = camera.intrinsics_from_fov(60.0, (SIZE, SIZE)).astype(np.float32)
    c2w = np.repeat(np.eye(4, dtype=np.float32)[None], v, 0)
    return Dataset(images, None, np.repeat(k[None], v, 0), c2w, np.zeros(v, np.int32), None,
                   {"family": "object", "split": split})


if __name__ == "__main__":  # python toy_model.py WORKDIR STEPS: a run a test can kill
    workdir, steps = sys.argv[1], sys.argv[2]
    tc, mc = train.resolve_config(SPEC, "smoke", {"steps": steps})
    train.fit(SPEC, frames(), workdir, tc, mc, val_ds=frames(6, seed=1, split="val"))
