"""Baselines that need no rendering op: SynSin's Im2Im (appendix C, after Zhou et al. 2016).

Im2Im is a pose-conditioned encoder-decoder on ``room`` pairs: a convolutional encoder takes the source
image to a bottleneck, an "angle encoder" maps the change in viewpoint to a code that is tiled over the
bottleneck's pixels and concatenated with it, and a decoder produces the target image. SynSin's
appendix C replaces the four angle values of Zhou et al. (cos and sin of azimuth and elevation) by the
12 values of the relative transform T = [R | t] (``tgt_from_src[:3, :4]``, row-major), since its
viewpoint changes rotate about every axis and translate.

Departures: the appearance-flow output of Zhou et al. is replaced by direct pixel regression (SynSin's
Im2Im predicts pixels), and the model is trained with L1 only here (SynSin trains its baselines with
its own L1 + content + GAN losses; the content network needs pretrained weights that do not ship).
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from nvs_jax import evaluation, models, train

__all__ = ["Im2ImConfig", "Im2Im", "pose_code", "IM2IM"]


@dataclasses.dataclass(frozen=True)
class Im2ImConfig:
    """Im2Im hyperparameters.

    features: encoder widths; each entry is one stride-2 stage, so H and W must be divisible by
      2**len(features). The decoder mirrors them.
    pose_features: width of the angle encoder (two dense layers) whose output is tiled at the bottleneck.
    lr, b1, b2: Adam (SynSin's optimiser: beta = (0, 0.9), G learning rate 1e-4).
    """

    features: tuple[int, ...] = (16, 32, 64)
    pose_features: int = 32
    lr: float = 1e-4
    b1: float = 0.0
    b2: float = 0.9

    def __post_init__(self):
        if not self.features or any(f <= 0 for f in self.features):
            raise ValueError(f"features must be positive widths, got {self.features}")
        if self.pose_features <= 0:
            raise ValueError(f"pose_features must be positive, got {self.pose_features}")
        if self.lr <= 0:
            raise ValueError(f"lr must be positive, got {self.lr}")


def pose_code(tgt_from_src):
    """The 12 values of SynSin's Im2Im pose input: ``[R | t]`` of ``tgt_from_src`` [..., 4, 4], row-major.

    Batched over leading axes: returns [..., 12].
    """
    t = jnp.asarray(tgt_from_src)
    if t.shape[-2:] != (4, 4):
        raise ValueError(f"tgt_from_src must have shape [..., 4, 4], got {t.shape}")
    return t[..., :3, :4].reshape(t.shape[:-2] + (12,))


class Im2Im(nn.Module):
    """Source image [B, H, W, 3] in [0, 1] + pose code [B, 12] -> target image [B, H, W, 3] in [0, 1]."""

    features: tuple[int, ...]
    pose_features: int

    @nn.compact
    def __call__(self, image, code):
        b, h, w, _ = image.shape
        x = image * 2.0 - 1.0
        for f in self.features:  # encoder: stride-2 conv + conv per stage
            x = nn.leaky_relu(nn.Conv(f, (4, 4), strides=2)(x), 0.2)
            x = nn.leaky_relu(nn.Conv(f, (3, 3))(x), 0.2)
        # The angle encoder (SynSin appendix C: 12 values of T in place of Zhou et al.'s 4 angles).
        p = nn.relu(nn.Dense(self.pose_features)(code))
        p = nn.relu(nn.Dense(self.pose_features)(p))
        bh, bw = x.shape[1:3]
        p = jnp.broadcast_to(p[:, None, None, :], (b, bh, bw, self.pose_features))
        x = jnp.concatenate([x, p], axis=-1)
        x = nn.leaky_relu(nn.Conv(self.features[-1], (3, 3))(x), 0.2)
        for f in reversed(self.features):  # decoder: nearest x2 upsampling + conv per stage
            x = jax.image.resize(x, (b, x.shape[1] * 2, x.shape[2] * 2, x.shape[3]), "nearest")
            x = nn.leaky_relu(nn.Conv(f, (3, 3))(x), 0.2)
        x = nn.Conv(3, (3, 3))(x)
        return (jnp.tanh(x) + 1.0) * 0.5


def _net(cfg: Im2ImConfig) -> Im2Im:
    return Im2Im(features=cfg.features, pose_features=cfg.pose_features)


def optimizers(cfg: Im2ImConfig):
    return {"g": optax.adam(cfg.lr, b1=cfg.b1, b2=cfg.b2)}


def _check_size(cfg: Im2ImConfig, image_shape) -> None:
    h, w = image_shape[1:3]
    m = 2 ** len(cfg.features)
    if h % m or w % m:
        raise ValueError(f"image size {h}x{w} must be divisible by {m} for features={cfg.features} "
                         f"(set image_size= or fewer features)")


def init(cfg: Im2ImConfig, batch, *, key):
    """Parameters for pair batches (``src_image`` [B, H, W, 3], ``tgt_from_src`` [B, 4, 4]); no collections."""
    _check_size(cfg, batch["src_image"].shape)
    params = _net(cfg).init(key, batch["src_image"], pose_code(batch["tgt_from_src"]))["params"]
    return {"g": params}, {}


def predict(cfg: Im2ImConfig, state: train.TrainState, inputs) -> dict:
    """``{"image": [B, H, W, 3]}``; Im2Im predicts no depth."""
    image = _net(cfg).apply({"params": state.params["g"]}, inputs["src_image"], pose_code(inputs["tgt_from_src"]))
    return {"image": image}


def train_step(cfg: Im2ImConfig, state: train.TrainState, batch, *, key, fraction, optimizers):
    """One Adam step on the L1 photometric loss ``mean |I_pred - I_tgt|``."""
    del key, fraction  # deterministic network, constant loss

    def loss_fn(params):
        pred = _net(cfg).apply({"params": params}, batch["src_image"], pose_code(batch["tgt_from_src"]))
        return jnp.mean(jnp.abs(pred - batch["tgt_image"]))

    l1, grads = jax.value_and_grad(loss_fn)(state.params["g"])
    state, norms = train.apply_gradients(state, {"g": grads}, optimizers)
    return state, {"loss": l1, "loss/l1": l1, **norms}


def evaluator(cfg: Im2ImConfig) -> evaluation.Evaluator:
    """SynSin's protocol (Both / Vis / InVis), so Im2Im sits in SynSin's table."""
    del cfg
    return evaluation.view_synthesis_evaluator(vis_masks=True)


IM2IM = models.register(models.ModelSpec(
    name="im2im",
    family="room",
    config=Im2ImConfig,
    presets={
        # The schedules SynSin trains with (same batch size and steps in one table).
        "smoke": (train.schedule("room", "smoke"), Im2ImConfig(features=(8, 16), pose_features=8, lr=1e-3)),
        "cpu": (train.schedule("room", "cpu"), Im2ImConfig(features=(16, 32, 64), pose_features=32, lr=1e-3)),
        # SynSin's setting: 256^2, batch 32, 50k iterations, Adam (0, 0.9) at 1e-4; Zhou et al.'s encoder
        # of six stride-2 stages.
        "paper": (train.schedule("room", "paper"),
                  Im2ImConfig(features=(16, 32, 64, 128, 256, 512), pose_features=128, lr=1e-4)),
    },
    init=init,
    optimizers=optimizers,
    train_step=train_step,
    predict=predict,
    inputs=("src_image", "tgt_from_src"),
    evaluator=evaluator,
    needs_pairs=True,
    description="SynSin's Im2Im baseline: pose-conditioned encoder-decoder, L1 on room pairs",
))
