"""DeepVoxels' baselines (supplement Sec. 1, Table 1; architectures Sec. 6-8, Figs. 7-9), per scene.

Every learned baseline maps a *source* view — a training view near the target — and the target pose
to the target image. It trains with DeepVoxels' batches (`nvs_jax.deepvoxels.neighbour_batch`: the
source uniform among the target's 4 nearest training views by view direction), its border crop and
its evaluator; at validation and test time the source is the target's nearest *training* view (the
spec sets ``eval_sources``: `nvs_jax.train.score_run` and ``nvs-jax evaluate`` pass the training split).

The released code has none of the baselines, so their conditioning is our choice, written here once:

* **Nearest neighbour** (`nearest_neighbour`): not learned. The training image whose camera position
  (relative to the scene centre) has the highest cosine with the target's.
* **Tatarchenko et al.** (Sec. 6, Fig. 7): a convolutional encoder to a latent vector; the pose code —
  the 12 values of ``tgt_from_src[:3, :4]`` (relative rotation and translation), through two dense layers
  — is concatenated with the latent; a dense layer and an up-convolutional decoder give the image.
  L1 loss (Tatarchenko et al. also regress depth; the object data's depth is kept for evaluation).
* **Worrall et al.** (Sec. 7, Fig. 8): the encoder's latent is a set of 3-vectors (3 × 1850 in the
  supplement); it is rotated by the relative rotation ``R = tgt_from_src[:3, :3]`` and decoded. The
  translation is not used: cameras look at the object from a fixed distance. L1 loss.
* **Pix2Pix** (Sec. 8, Fig. 9): a U-Net to 1×1 (DeepVoxels' own `UNet`) on the source image with the
  12-value pose code tiled as extra input channels, plus DeepVoxels' PatchGAN (unconditional, as
  DeepVoxels' discriminator); loss 100 · L1 + 1 · GAN (pix2pix's λ = 100), Adam 2e-4, β1 = 0.5 (pix2pix).

All images enter the networks in [-0.5, 0.5] and leave through 0.5 · tanh, as in DeepVoxels.
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from nvs_jax import losses
from nvs_jax.model_interface import ModelSpec, TrainState, apply_gradients, register, schedule
from nvs_jax import deepvoxels as dv

__all__ = ["BaselineConfig", "nearest_neighbour", "pose_code", "relative_rotation", "INPUTS", "KINDS", "variant_config"]

KINDS = ("tatarchenko", "worrall", "pix2pix")
INPUTS = ("src_image", "src_c2w", "tgt_c2w", "intrinsics")


@dataclasses.dataclass(frozen=True)
class BaselineConfig:
    """Hyperparameters of one learned baseline.

    kind: "tatarchenko", "worrall" or "pix2pix".       image_size: side of the images.
    features: encoder widths, one stride-2 4×4 conv each (the decoder mirrors them); pix2pix: the
      U-Net's first width (doubled per level, capped at 8×).
    latent: Tatarchenko's latent width; Worrall's number of 3-vectors.   pose_features: pose MLP width.
    l1_weight, gan_weight: loss weights (gan 0: no discriminator step).
    lr, b1: Adam.   disc_features, disc_layers: the PatchGAN.   num_neighbours: the source sampler.
    test_norm: "batch" (per-view batch statistics at test time, as pix2pix) or "running".
    """

    kind: str = "tatarchenko"
    image_size: int = 512
    features: tuple[int, ...] = (32, 64, 128, 256, 256, 512)
    latent: int = 1024
    pose_features: int = 64
    l1_weight: float = 1.0
    gan_weight: float = 0.0
    lr: float = 1e-4
    b1: float = 0.9
    disc_features: int = 28
    disc_layers: int = 3
    num_neighbours: int = 4
    test_norm: str = "batch"

    def __post_init__(self):
        if self.test_norm not in ("batch", "running"):
            raise ValueError(f"test_norm must be 'batch' or 'running', got {self.test_norm!r}")
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {self.kind!r}")
        if not self.features or any(not isinstance(f, int) or f < 1 for f in self.features):
            raise ValueError(f"features must be positive ints, got {self.features!r}")
        for name in ("image_size", "latent", "pose_features", "disc_features", "disc_layers", "num_neighbours"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive int, got {v!r}")
        if dv._log2(self.image_size) is None:
            raise ValueError(f"image_size must be a power of 2, got {self.image_size}")
        if self.kind != "pix2pix" and 2 ** len(self.features) > self.image_size:
            raise ValueError(f"{len(self.features)} stride-2 levels do not fit a {self.image_size}² image")
        if self.l1_weight < 0 or self.gan_weight < 0:
            raise ValueError("loss weights must be >= 0")
        if self.lr <= 0 or not 0 <= self.b1 < 1:
            raise ValueError(f"lr must be positive and b1 in [0, 1), got {self.lr}, {self.b1}")


def nearest_neighbour(train_c2w, train_images, tgt_c2w, center=(0.0, 0.0, 0.0)) -> np.ndarray:
    """The nearest-neighbour baseline: for each target pose [B, 4, 4] the training image [V, H, W, 3]
    whose camera position (relative to ``center``) has the highest cosine with the target's; ties go to
    the lower index. Returns [B, H, W, 3]."""
    c = np.asarray(center, np.float64)
    a = np.asarray(train_c2w, np.float64)[:, :3, 3] - c
    b = np.asarray(tgt_c2w, np.float64)[:, :3, 3] - c
    a /= np.linalg.norm(a, axis=-1, keepdims=True)
    b /= np.linalg.norm(b, axis=-1, keepdims=True)
    return np.asarray(train_images)[np.argmax(b @ a.T, axis=1)]


def pose_code(src_c2w, tgt_c2w):
    """[B, 12]: ``tgt_from_src[:3, :4]`` row-major (the relative pose of source to target camera)."""
    rel = jnp.linalg.inv(tgt_c2w) @ src_c2w
    return rel[:, :3, :4].reshape(rel.shape[0], 12)


def relative_rotation(src_c2w, tgt_c2w):
    """[B, 3, 3]: the rotation of ``tgt_from_src``."""
    return (jnp.linalg.inv(tgt_c2w) @ src_c2w)[:, :3, :3]


class _Encoder(nn.Module):
    features: tuple[int, ...]

    @nn.compact
    def __call__(self, x, *, train):
        for i, f in enumerate(self.features):
            x = dv.PadConv(f, 4, 2, use_bias=i == 0)(x)
            x = nn.leaky_relu(dv._bn(x, train) if i else x, 0.2)
        return x.reshape(x.shape[0], -1)


class _Decoder(nn.Module):
    features: tuple[int, ...]
    image_size: int

    @nn.compact
    def __call__(self, z, *, train):
        s = self.image_size // 2 ** len(self.features)
        h = nn.relu(nn.Dense(s * s * self.features[-1])(z)).reshape(z.shape[0], s, s, self.features[-1])
        for f in reversed(self.features):
            b, hh, ww, c = h.shape
            h = jax.image.resize(h, (b, 2 * hh, 2 * ww, c), "bilinear")
            h = nn.relu(dv._bn(dv.PadConv(f, 3, 1, use_bias=False)(h), train))
        return 0.5 * jnp.tanh(dv.PadConv(3, 3, 1)(h))


class BaselineNet(nn.Module):
    """(src_image [B, H, W, 3] in [0, 1], src_c2w, tgt_c2w [B, 4, 4]) -> target image [B, H, W, 3] in [0, 1]."""

    cfg: BaselineConfig

    @nn.compact
    def __call__(self, src_image, src_c2w, tgt_c2w, *, train):
        c = self.cfg
        x = src_image - 0.5
        code = pose_code(src_c2w, tgt_c2w)
        if c.kind == "pix2pix":
            b, h, w, _ = x.shape
            tiled = jnp.broadcast_to(code[:, None, None, :], (b, h, w, 12))
            widths = tuple(min(c.features[0] * 2 ** i, 8 * c.features[0]) for i in range(dv._log2(c.image_size)))
            return 0.5 * jnp.tanh(dv.UNet(widths, 3)(jnp.concatenate([x, tiled], -1), train=train)) + 0.5
        e = _Encoder(c.features)(x, train=train)
        if c.kind == "tatarchenko":
            p = nn.leaky_relu(nn.Dense(c.pose_features)(code), 0.2)
            p = nn.leaky_relu(nn.Dense(c.pose_features)(p), 0.2)
            z = jnp.concatenate([nn.leaky_relu(nn.Dense(c.latent)(e), 0.2), p], -1)
        else:  # worrall: rotate the latent 3-vectors by the relative rotation
            v = nn.Dense(3 * c.latent)(e).reshape(e.shape[0], c.latent, 3)
            z = jnp.einsum("bij,bnj->bni", relative_rotation(src_c2w, tgt_c2w), v).reshape(e.shape[0], -1)
        return _Decoder(c.features, c.image_size)(z, train=train) + 0.5


def _nets(cfg: BaselineConfig):
    return BaselineNet(cfg), dv.PatchGAN(cfg.disc_features, cfg.disc_layers)


def _uses_gan(cfg: BaselineConfig) -> bool:
    return cfg.gan_weight > 0


def optimizers(cfg: BaselineConfig):
    opt = {"g": optax.adam(cfg.lr, b1=cfg.b1)}
    if _uses_gan(cfg):
        opt["d"] = optax.adam(cfg.lr, b1=cfg.b1)
    return opt


def batch(cfg: BaselineConfig, ds, indices, *, rng, source_ds=None):
    """DeepVoxels' batch (`nvs_jax.deepvoxels.neighbour_batch`). With ``source_ds`` (the training split,
    at evaluation: the spec sets ``eval_sources``) the source is the target's nearest view of
    ``source_ds`` — the protocol of every baseline's test row; ``source_ds`` being ``ds`` itself keeps the
    training sampler (the target excluded)."""
    if source_ds is None or source_ds is ds:
        return dv.neighbour_batch(cfg, ds, indices, rng=rng)
    return dv.neighbour_batch(cfg, ds, indices, rng=rng, source_ds=source_ds, pick="nearest")


def init(cfg: BaselineConfig, batch, *, key):
    if batch["src_image"].shape[1:3] != (cfg.image_size, cfg.image_size):
        raise ValueError(f"images are {batch['src_image'].shape[1:3]}, the {cfg.kind} config expects {cfg.image_size}²")
    gen, disc = _nets(cfg)
    kg, kd = jax.random.split(key)
    vg = jax.jit(lambda k: gen.init(k, batch["src_image"], batch["src_c2w"], batch["tgt_c2w"], train=False))(kg)
    params, cols = {"g": vg["params"]}, {"g": {"batch_stats": vg["batch_stats"]}}
    if _uses_gan(cfg):
        vd = jax.jit(lambda k: disc.init(k, batch["src_image"] - 0.5, train=False))(kd)
        params["d"], cols["d"] = vd["params"], {"batch_stats": vd["batch_stats"]}
    return params, cols


def predict(cfg: BaselineConfig, state: TrainState, inputs) -> dict:
    """``{"image": [B, H, W, 3]}`` from the source view and the two poses (no depth)."""
    gen, _ = _nets(cfg)
    variables = {"params": state.params["g"], **state.collections["g"]}
    if cfg.test_norm == "running":
        return {"image": gen.apply(variables, inputs["src_image"], inputs["src_c2w"], inputs["tgt_c2w"], train=False)}

    def one(x, s, t):  # per view, with its own batch statistics (pix2pix's test-time protocol)
        out, _ = gen.apply(variables, x[None], s[None], t[None], train=dv.TEST_BATCH_STATS, mutable=["batch_stats"])
        return out[0]

    return {"image": jax.vmap(one)(inputs["src_image"], inputs["src_c2w"], inputs["tgt_c2w"])}


def train_step(cfg: BaselineConfig, state: TrainState, batch, *, key, fraction, optimizers):
    """L1 on the cropped image (+ GAN for pix2pix); G and D from the same state."""
    del fraction
    gen, disc = _nets(cfg)
    border = dv.border_pixels(cfg.image_size)
    real = batch["tgt_image"]
    k_g, k_d = jax.random.split(key)

    def d_apply(params, stats, x):
        out, upd = disc.apply({"params": params, "batch_stats": stats}, x - 0.5, train=True, rngs={"dropout": k_d},
                              mutable=["batch_stats"])
        return out, upd["batch_stats"]

    def g_loss(g_params):
        fake, upd = gen.apply({"params": g_params, **state.collections["g"]}, batch["src_image"], batch["src_c2w"],
                              batch["tgt_c2w"], train=True, rngs={"dropout": k_g}, mutable=["batch_stats"])
        l1 = jnp.mean(jnp.abs(dv.crop(fake, border) - dv.crop(real, border)))
        terms = {"loss/l1": l1}
        loss = cfg.l1_weight * l1
        if _uses_gan(cfg):
            logits, _ = d_apply(state.params["d"], state.collections["d"]["batch_stats"], fake)
            terms["loss/gan_g"] = losses.bce_g(logits)
            loss = loss + cfg.gan_weight * terms["loss/gan_g"]
        return loss, (terms, upd["batch_stats"], jax.lax.stop_gradient(fake))

    (loss, (terms, g_stats, fake)), g_grads = jax.value_and_grad(g_loss, has_aux=True)(state.params["g"])
    grads, cols = {"g": g_grads}, {"g": {"batch_stats": g_stats}}
    if _uses_gan(cfg):
        b = real.shape[0]

        def d_loss(d_params):
            both, stats = d_apply(d_params, state.collections["d"]["batch_stats"], jnp.concatenate([real, fake]))
            return losses.bce_d(both[:b], both[b:]), stats

        (terms["loss/d"], d_stats), grads["d"] = jax.value_and_grad(d_loss, has_aux=True)(state.params["d"])
        cols["d"] = {"batch_stats": d_stats}
    state, norms = apply_gradients(state, grads, optimizers, collections=cols)
    return state, {"loss": loss, **terms, **norms}


def evaluator(cfg: BaselineConfig):
    """DeepVoxels' evaluator (border crop scaled with the image)."""
    return dv.evaluator(cfg)


_PAPER = {
    "tatarchenko": dict(features=(32, 64, 128, 256, 256, 512), latent=1024),
    "worrall": dict(features=(64, 64, 128, 256, 512, 512, 512, 512), latent=1850),
    "pix2pix": dict(features=(64,), l1_weight=100.0, gan_weight=1.0, lr=2e-4, b1=0.5),
}
_SIZE = {
    "smoke": dict(image_size=16, features=(4, 8), latent=8, pose_features=8, disc_features=4, disc_layers=2, lr=1e-3),
    "cpu": dict(image_size=64, features=(16, 32, 64, 64), latent=128, pose_features=32, disc_features=16, lr=5e-4),
    "paper": dict(image_size=512),
}


def variant_config(kind: str, preset: str = "paper", **overrides) -> BaselineConfig:
    """The `BaselineConfig` of ``kind`` at ``preset`` size."""
    if kind not in KINDS:
        raise ValueError(f"unknown baseline {kind!r}; choose from {KINDS}")
    if preset not in _SIZE:
        raise ValueError(f"unknown preset {preset!r}; choose from {sorted(_SIZE)}")
    cfg = {**_PAPER[kind], **_SIZE[preset]}
    if kind == "pix2pix" and preset != "paper":  # the U-Net's first width; pix2pix's Adam β1
        cfg.update(features=(cfg["features"][0],), lr=2e-4 if preset == "cpu" else 1e-3, b1=0.5)
    return BaselineConfig(kind=kind, **{**cfg, **overrides})


SPECS = {
    kind: register(ModelSpec(
        name=f"dv_{kind}", family="object", config=BaselineConfig,
        presets={p: (schedule("object", p), variant_config(kind, p)) for p in ("smoke", "cpu", "paper")},
        init=init, optimizers=optimizers, train_step=train_step, predict=predict, inputs=INPUTS, batch=batch,
        evaluator=evaluator, eval_sources=True, description=f"DeepVoxels' {kind} baseline (source view + pose -> target view)"),
        replace=True)
    for kind in KINDS
}
