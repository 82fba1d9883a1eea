"""Baselines on ``room`` pairs that need no 3D rendering op: SynSin's Im2Im (appendix C) and a
pixel-regression encoder-decoder.

``im2im`` — the paper's Im2Im: Zhou et al.'s appearance flow (ECCV 2016) as SynSin's official code
re-implements it (``models/encoderdecoder.py``, ``ViewAppearanceFlow``). Read top to bottom:

1. encoder: the source image I (in [−1, 1]) through 3×3 stride-2 convolutions (16, 32, 64, 128, 256,
   512 channels at 256², each followed by ReLU and then batch norm), flattened (4 × 4 × 512 = 8192)
   and through two fully connected layers of 4096 (ReLU, batch norm);
2. angle encoder: the relative pose T as 12 numbers (``pose_code``) through two fully connected layers
   (128, 256; ReLU, batch norm) — SynSin's change to Zhou et al., whose discrete azimuth / elevation
   cannot express its viewpoint changes (rotations about every axis and translations);
3. decoder: the two codes concatenated (4096 + 256) through two fully connected layers of 4096,
   reshaped to an 8 × 8 × 64 map, then five times (3×3 conv, ReLU, batch norm, nearest ×2 upsampling)
   with 256, 128, 64, 32, 16 channels, and a last 3×3 conv to 2 channels with tanh: a flow field
   [B, H, W, 2] of absolute sampling positions (x, y) in ``grid_sample``'s normalised coordinates;
4. output: the input image bilinearly sampled at the flow (``grid_sample`` with zero padding and, as
   in the PyTorch 1.4 the official code pins, ``align_corners=False``: x = −1 is the left edge of the
   left pixel, x = 1 the right edge of the right pixel). The output holds only input colours, blended.

It trains with SynSin's losses and optimiser (``BaseModel`` and ``options/train_options.py``, which
every model type shares): L1 + content (λ = 10, only with VGG weights, as `nvs_jax.synsin`) +
hinge GAN against the two-scale patch discriminators with discriminator feature matching (Σ over
layers × λ_feat / num_D, λ_feat = 10), Adam β = (0, 0.9) for G and D. The learning rates and loss
weights of each preset are `nvs_jax.synsin`'s for the same preset, read from it, so the two models'
table rows share their losses and learning rates.

Choices where the official code does not decide, or cannot be followed:
* The pose code is the 12 values of ``tgt_from_src[:3, :4]``, the transform SynSin's own model moves its
  points by. The official ``ViewAppearanceFlow`` multiplies the input's inverse extrinsics by the
  output's extrinsics, in that order (c2w_src · w2c_tgt, where SynSin's projection uses w2c_tgt ·
  c2w_src): the change of view conjugated by the input's pose, which depends on that absolute pose.
* The official encoder and decoder follow their fully connected layers with ``BatchNorm2d`` on [B, 4096]
  tensors, which PyTorch refuses (it wants 4D input); here they are batch norm over the features (what
  ``BatchNorm1d`` does), as the angle encoder has.
* The official code samples the image in [−1, 1], so flow outside the image fades towards 0 there,
  mid-grey; so does this one (a sample inside the image is the same either way).
* L1 is measured on [0, 1] images and D sees [−1, 1] ones, as in `nvs_jax.synsin` (the official code
  measures L1 on [−1, 1] images: a factor 2 on λ_l1 for both models alike).
* Batch norm uses the batch statistics while training and running averages (PyTorch's momentum 0.1)
  at evaluation, as PyTorch's ``eval()``; flax's default initialisers replace PyTorch's.
* The cpu and smoke presets keep the layers' kinds and order with narrower widths and fewer stride-2
  stages: at 64² the cpu network keeps the paper's 4 × 4 encoder map and 8 × 8 decoder start (two
  stages fewer on each side); the smoke network, for 16² or 32² test images, is smaller still.

``im2im_pixels`` — a pixel-regression encoder-decoder (not the paper's baseline): convolutional encoder,
the pose code through two dense layers tiled over the bottleneck, a convolutional decoder that predicts
the target's pixels (tanh), trained with L1 only. It is the trainer's cheap test model.
"""

from __future__ import annotations

import dataclasses
import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from nvs_jax import evaluation, synsin
from nvs_jax.checks import to_tuple
from nvs_jax.model_interface import ModelSpec, TrainState, apply_gradients, register, schedule
from nvs_jax.nets.blocks import MultiscaleDiscriminator
from nvs_jax.render.sampling import bilinear_sample

__all__ = ["Im2ImConfig", "AppearanceFlow", "Im2ImPixelsConfig", "Im2ImPixels", "pose_code", "identity_flow",
           "flow_to_pixels", "sample_at_flow", "IM2IM", "IM2IM_PIXELS"]


def pose_code(tgt_from_src):
    """The 12 values of SynSin's Im2Im pose input: ``[R | t]`` of ``tgt_from_src`` [..., 4, 4], row-major.

    Batched over leading axes: returns [..., 12].
    """
    t = jnp.asarray(tgt_from_src)
    if t.shape[-2:] != (4, 4):
        raise ValueError(f"tgt_from_src must have shape [..., 4, 4], got {t.shape}")
    return t[..., :3, :4].reshape(t.shape[:-2] + (12,))


# --------------------------------------------------------------------------------------------------
# Flow fields: grid_sample's normalised coordinates and the sampler


def flow_to_pixels(flow, image_size):
    """Normalised sampling positions -> pixel coordinates of an image of ``image_size`` (H, W).

    flow: [..., 2] (x, y), ``grid_sample`` with ``align_corners=False``: x = −1 is the left edge of
    column 0 and x = 1 the right edge of column W − 1, so u = ((x + 1) W − 1) / 2 (pixel centres at
    integers, `docs/architecture.md`); likewise v from y and H. Returns [..., 2] (u, v).
    """
    h, w = image_size
    u = ((flow[..., 0] + 1.0) * w - 1.0) * 0.5
    v = ((flow[..., 1] + 1.0) * h - 1.0) * 0.5
    return jnp.stack([u, v], axis=-1)


def identity_flow(image_size, dtype=jnp.float32):
    """The flow [H, W, 2] that samples every pixel at its own centre: x_j = (2j + 1) / W − 1."""
    h, w = image_size
    x = (2.0 * jnp.arange(w, dtype=dtype) + 1.0) / w - 1.0
    y = (2.0 * jnp.arange(h, dtype=dtype) + 1.0) / h - 1.0
    return jnp.stack(jnp.meshgrid(x, y, indexing="xy"), axis=-1)


def sample_at_flow(image, flow):
    """``image`` [B, H, W, C] bilinearly sampled at ``flow`` [B, h, w, 2] (normalised, see
    `flow_to_pixels`) with zero padding -> [B, h, w, C]: ``F.grid_sample(image, flow)`` of the official
    code (bilinear, zeros, ``align_corners=False``). Batched over B."""
    if image.ndim != 4 or flow.ndim != 4 or flow.shape[-1] != 2 or flow.shape[0] != image.shape[0]:
        raise ValueError(f"need image [B, H, W, C] and flow [B, h, w, 2], got {image.shape} and {flow.shape}")
    return jax.vmap(bilinear_sample)(image, flow_to_pixels(flow, image.shape[1:3]))


# --------------------------------------------------------------------------------------------------
# im2im: the appearance-flow network


@dataclasses.dataclass(frozen=True)
class Im2ImConfig(synsin.SynSinRecipe):
    """Im2Im (appearance flow) hyperparameters; the defaults are the official code's at 256². It trains
    by SynSin's recipe: the losses, discriminators and optimisers are `nvs_jax.synsin.SynSinRecipe`'s fields.

    encoder_features: widths of the stride-2 3×3 convolutions (one halving each).
    fc_features: width of the encoder's two and the decoder's first fully connected layers.
    pose_features: widths of the angle encoder's fully connected layers (its last is concatenated).
    decoder_channels: channels of the map the decoder's second fully connected layer is reshaped to, at
      1 / 2**len(decoder_features) of the image.
    decoder_features: widths of the decoder's (3×3 conv, ReLU, BN, ×2 upsampling) stages.
    """

    encoder_features: tuple = (16, 32, 64, 128, 256, 512)
    fc_features: int = 4096
    pose_features: tuple = (128, 256)
    decoder_channels: int = 64
    decoder_features: tuple = (256, 128, 64, 32, 16)

    def __post_init__(self):
        super().__post_init__()
        for name in ("encoder_features", "pose_features", "decoder_features"):
            object.__setattr__(self, name, to_tuple(getattr(self, name)))
            widths = getattr(self, name)
            if not widths or not all(isinstance(w, int) and w > 0 for w in widths):
                raise ValueError(f"{name} must be positive widths, got {widths!r}")
        for name in ("fc_features", "decoder_channels"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")


class AppearanceFlow(nn.Module):
    """I [B, H, W, 3] in [0, 1] + pose code [B, 12] -> (I sampled at the flow [B, H, W, 3] in [0, 1],
    flow [B, H, W, 2] in (−1, 1)). H and W must be divisible by 2**len(decoder_features)."""

    cfg: Im2ImConfig

    @nn.compact
    def __call__(self, image, code, *, train: bool):
        c = self.cfg
        b, h, w, _ = image.shape
        # ReLU then batch norm, the official order; momentum 0.9 is PyTorch's 0.1
        norm = functools.partial(nn.BatchNorm, use_running_average=not train, momentum=0.9, epsilon=1e-5)
        x = image * 2.0 - 1.0
        # 1. encoder: stride-2 convs (PyTorch's padding 1 on both sides), flatten, two FC layers
        e = x
        for f in c.encoder_features:
            e = norm()(nn.relu(nn.Conv(f, (3, 3), strides=2, padding=((1, 1), (1, 1)))(e)))
        e = e.reshape(b, -1)
        for _ in range(2):
            e = norm()(nn.relu(nn.Dense(c.fc_features)(e)))
        # 2. angle encoder: the 12 values of T (SynSin appendix C)
        p = code
        for f in c.pose_features:
            p = norm()(nn.relu(nn.Dense(f)(p)))
        # 3. decoder: FC bottleneck with the pose code, reshaped to a small map, convs and upsampling
        z = jnp.concatenate([e, p], axis=-1)
        levels = len(c.decoder_features)
        h0, w0 = h // 2 ** levels, w // 2 ** levels
        z = norm()(nn.relu(nn.Dense(c.fc_features)(z)))
        z = norm()(nn.relu(nn.Dense(c.decoder_channels * h0 * w0)(z)))
        d = z.reshape(b, h0, w0, c.decoder_channels)
        for f in c.decoder_features:
            d = norm()(nn.relu(nn.Conv(f, (3, 3), padding=((1, 1), (1, 1)))(d)))
            d = jnp.repeat(jnp.repeat(d, 2, axis=1), 2, axis=2)  # nearest x2
        flow = jnp.tanh(nn.Conv(2, (3, 3), padding=((1, 1), (1, 1)))(d))
        # 4. the output is the input sampled at the flow (in [-1, 1], as the official code samples)
        out = sample_at_flow(x, flow)
        return (out + 1.0) * 0.5, flow


def _im2im_nets(cfg: Im2ImConfig):
    return AppearanceFlow(cfg), MultiscaleDiscriminator(cfg.disc_features, cfg.disc_layers, scales=2)


def im2im_optimizers(cfg: Im2ImConfig):
    """Adam for the appearance-flow network and for the discriminators (SynSin's optimiser)."""
    return {"g": optax.adam(cfg.lr_g, b1=cfg.b1, b2=cfg.b2), "d": optax.adam(cfg.lr_d, b1=cfg.b1, b2=cfg.b2)}


def _check_size(image_shape, levels: int, what: str) -> None:
    """H and W of ``image_shape`` [B, H, W, C] divisible by 2**levels (``what`` names the field)."""
    h, w = image_shape[1:3]
    m = 2 ** levels
    if h % m or w % m:
        raise ValueError(f"image size {h}x{w} must be divisible by {m} for {what} (set image_size= or fewer stages)")


def im2im_init(cfg: Im2ImConfig, batch, *, key):
    """``({"g": flow network, "d": discriminators}, {net: {"batch_stats": ...}})`` for pair batches."""
    _check_size(batch["src_image"].shape, len(cfg.decoder_features), f"decoder_features={cfg.decoder_features}")
    gen, disc = _im2im_nets(cfg)
    kg, kd = jax.random.split(key)
    vg = jax.jit(lambda k, x, t: gen.init(k, x, pose_code(t), train=False))(kg, batch["src_image"],
                                                                           batch["tgt_from_src"])
    vd = jax.jit(lambda k, x: disc.init(k, x, train=False))(kd, batch["src_image"] * 2.0 - 1.0)
    return ({"g": vg["params"], "d": vd["params"]},
            {"g": {"batch_stats": vg["batch_stats"]}, "d": {"batch_stats": vd.get("batch_stats", {})}})


def im2im_predict(cfg: Im2ImConfig, state: TrainState, inputs) -> dict:
    """``{"image": [B, H, W, 3]}``: the source image sampled at the predicted flow (no depth)."""
    gen, _ = _im2im_nets(cfg)
    image, _ = gen.apply({"params": state.params["g"], **state.collections["g"]}, inputs["src_image"],
                         pose_code(inputs["tgt_from_src"]), train=False)
    return {"image": image}


def im2im_train_step(cfg: Im2ImConfig, state: TrainState, batch, *, key, fraction, optimizers):
    """One generator and one discriminator Adam step on SynSin's losses (Sec. 3.4,
    `nvs_jax.synsin.synthesis_step`) with the official feature-matching weight (Σ over D's layers,
    averaged over the two scales, × λ_feat). Besides the losses, ``flow/outside`` is the share of output
    pixels sampled beyond the outer pixel centres (they fade towards grey)."""
    del key, fraction  # no noise, constant losses
    gen, disc = _im2im_nets(cfg)
    code = pose_code(batch["tgt_from_src"])

    def generate(g_params):
        (image, flow), g_upd = gen.apply({"params": g_params, **state.collections["g"]}, batch["src_image"], code,
                                         train=True, mutable=["batch_stats"])
        uv = flow_to_pixels(flow, image.shape[1:3])
        u, v = uv[..., 0], uv[..., 1]
        outside = (u < 0.0) | (u > image.shape[2] - 1.0) | (v < 0.0) | (v > image.shape[1] - 1.0)
        outside = jnp.mean(outside.astype(jnp.float32))
        return image, {"batch_stats": g_upd["batch_stats"]}, 0.0, {"flow/outside": outside}

    state, metrics, _ = synsin.synthesis_step(cfg, state, batch, generate, disc, optimizers)
    return state, metrics


def view_synthesis_evaluator(cfg) -> evaluation.Evaluator:
    """SynSin's protocol (Both / Vis / InVis), so both baselines sit in SynSin's table."""
    del cfg
    return evaluation.view_synthesis_evaluator(vis_masks=True)


def _synsin_recipe(preset: str) -> dict:
    """SynSin's loss weights, discriminators and optimiser at ``preset``, read from `nvs_jax.synsin`."""
    s = synsin.variant_config("synsin", preset)
    return {f.name: getattr(s, f.name) for f in dataclasses.fields(synsin.SynSinRecipe) if f.name != "content_weights"}


IM2IM_PRESETS = {
    # 16² or 32² test data: a 4 x 4 (8 x 8) encoder map, an 8 x 8 (16 x 16) decoder start.
    "smoke": Im2ImConfig(encoder_features=(8, 16), fc_features=32, pose_features=(8, 16), decoder_channels=8,
                         decoder_features=(8,), **_synsin_recipe("smoke")),
    # 64²: the paper's 4 x 4 encoder map and 8 x 8 decoder start, narrower layers.
    "cpu": Im2ImConfig(encoder_features=(16, 32, 64, 64), fc_features=512, pose_features=(128, 256),
                       decoder_channels=16, decoder_features=(64, 32, 16), **_synsin_recipe("cpu")),
    # 256²: the official network.
    "paper": Im2ImConfig(**_synsin_recipe("paper")),
}

IM2IM = register(ModelSpec(
    name="im2im",
    family="room",
    config=Im2ImConfig,
    presets={p: (schedule("room", p), cfg) for p, cfg in IM2IM_PRESETS.items()},
    init=im2im_init,
    optimizers=im2im_optimizers,
    train_step=im2im_train_step,
    predict=im2im_predict,
    inputs=("src_image", "tgt_from_src"),
    evaluator=view_synthesis_evaluator,
    needs_pairs=True,
    description="SynSin's Im2Im baseline: appearance flow (FC bottleneck with the pose, samples the input), "
                "SynSin's losses",
))


# --------------------------------------------------------------------------------------------------
# im2im_pixels: a pixel-regression encoder-decoder, L1 only


@dataclasses.dataclass(frozen=True)
class Im2ImPixelsConfig:
    """Pixel-regression encoder-decoder hyperparameters.

    features: encoder widths; each entry is one stride-2 stage, so H and W must be divisible by
      2**len(features). The decoder mirrors them.
    pose_features: width of the pose encoder (two dense layers) whose output is tiled at the bottleneck.
    lr, b1, b2: Adam.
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


class Im2ImPixels(nn.Module):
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


def _pixels_net(cfg: Im2ImPixelsConfig) -> Im2ImPixels:
    return Im2ImPixels(features=cfg.features, pose_features=cfg.pose_features)


def pixels_optimizers(cfg: Im2ImPixelsConfig):
    return {"g": optax.adam(cfg.lr, b1=cfg.b1, b2=cfg.b2)}


def pixels_init(cfg: Im2ImPixelsConfig, batch, *, key):
    """Parameters for pair batches (``src_image`` [B, H, W, 3], ``tgt_from_src`` [B, 4, 4]); no collections."""
    _check_size(batch["src_image"].shape, len(cfg.features), f"features={cfg.features}")
    params = _pixels_net(cfg).init(key, batch["src_image"], pose_code(batch["tgt_from_src"]))["params"]
    return {"g": params}, {}


def pixels_predict(cfg: Im2ImPixelsConfig, state: TrainState, inputs) -> dict:
    """``{"image": [B, H, W, 3]}``; no depth."""
    image = _pixels_net(cfg).apply({"params": state.params["g"]}, inputs["src_image"],
                                   pose_code(inputs["tgt_from_src"]))
    return {"image": image}


def pixels_train_step(cfg: Im2ImPixelsConfig, state: TrainState, batch, *, key, fraction, optimizers):
    """One Adam step on the L1 photometric loss ``mean |I_pred - I_tgt|``."""
    del key, fraction  # deterministic network, constant loss

    def loss_fn(params):
        pred = _pixels_net(cfg).apply({"params": params}, batch["src_image"], pose_code(batch["tgt_from_src"]))
        return jnp.mean(jnp.abs(pred - batch["tgt_image"]))

    l1, grads = jax.value_and_grad(loss_fn)(state.params["g"])
    state, norms = apply_gradients(state, {"g": grads}, optimizers)
    return state, {"loss": l1, "loss/l1": l1, **norms}


IM2IM_PIXELS = register(ModelSpec(
    name="im2im_pixels",
    family="room",
    config=Im2ImPixelsConfig,
    presets={
        "smoke": (schedule("room", "smoke"), Im2ImPixelsConfig(features=(8, 16), pose_features=8, lr=1e-3)),
        "cpu": (schedule("room", "cpu"), Im2ImPixelsConfig(features=(16, 32, 64), pose_features=32, lr=1e-3)),
        "paper": (schedule("room", "paper"),
                  Im2ImPixelsConfig(features=(16, 32, 64, 128, 256, 512), pose_features=128, lr=1e-4)),
    },
    init=pixels_init,
    optimizers=pixels_optimizers,
    train_step=pixels_train_step,
    predict=pixels_predict,
    inputs=("src_image", "tgt_from_src"),
    evaluator=view_synthesis_evaluator,
    needs_pairs=True,
    description="pixel-regression encoder-decoder (pose tiled at the bottleneck), L1 only; not the paper's Im2Im",
))
