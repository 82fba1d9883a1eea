"""VGG19 features for content (perceptual) losses, from a local weights file.

Pretrained weights cannot be downloaded by nvs_jax. A user who has them converts torchvision's VGG19
once, on a machine with torchvision::

    import numpy as np, torchvision
    sd = torchvision.models.vgg19(weights="IMAGENET1K_V1").features.state_dict()
    np.savez("vgg19.npz", **{f"features.{k}": v.numpy() for k, v in sd.items()})

and passes the file (``content_weights=vgg19.npz`` for SynSin). The file holds torchvision's names
(``features.<i>.weight`` [O, I, 3, 3], ``features.<i>.bias`` [O]); `load_vgg19` checks every array.

`content_loss` is pix2pixHD's VGG loss that SynSin uses: Σ_l λ_l ‖φ_l(x) − φ_l(y)‖₁ over relu1_1,
relu2_1, relu3_1, relu4_1 and relu5_1 with λ = (1/32, 1/16, 1/8, 1/4, 1), on ImageNet-normalised
inputs.
"""

from __future__ import annotations

import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["VGG19_LAYERS", "load_vgg19", "vgg19_features", "content_loss"]

# torchvision's vgg19.features: conv indices and their channels, with "M" for 2x2 max pools
_CFG = [64, 64, "M", 128, 128, "M", 256, 256, 256, 256, "M", 512, 512, 512, 512, "M", 512]
VGG19_LAYERS = ("relu1_1", "relu2_1", "relu3_1", "relu4_1", "relu5_1")
_TAPS = {0: "relu1_1", 5: "relu2_1", 10: "relu3_1", 19: "relu4_1", 28: "relu5_1"}  # torchvision conv index
_WEIGHTS = (1 / 32, 1 / 16, 1 / 8, 1 / 4, 1.0)
_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
_STD = np.array([0.229, 0.224, 0.225], np.float32)


def _conv_indices():
    idx, c_in, out = 0, 3, []
    for v in _CFG:
        if v == "M":
            idx += 1
            continue
        out.append((idx, c_in, v))
        c_in = v
        idx += 2  # conv, relu
    return out


@functools.lru_cache(maxsize=4)
def load_vgg19(path) -> tuple:
    """((kernel [3, 3, I, O], bias [O]), ...) for the convolutions up to relu5_1, from an .npz file."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"VGG19 weights file not found: {path}")
    try:
        data = np.load(path, allow_pickle=False)
    except Exception as e:
        raise ValueError(f"{path}: cannot read VGG19 weights ({type(e).__name__}: {e})") from None
    layers = []
    for idx, c_in, c_out in _conv_indices():
        wk, bk = f"features.{idx}.weight", f"features.{idx}.bias"
        if wk not in data or bk not in data:
            raise ValueError(f"{path}: missing {wk} / {bk} (expected torchvision's vgg19.features names)")
        w, b = data[wk], data[bk]
        if w.shape != (c_out, c_in, 3, 3) or b.shape != (c_out,):
            raise ValueError(f"{path}: {wk} has shape {w.shape}, expected {(c_out, c_in, 3, 3)}")
        layers.append((np.ascontiguousarray(w.transpose(2, 3, 1, 0), np.float32), b.astype(np.float32)))
    return tuple(layers)


def vgg19_features(params, images) -> dict:
    """{relu1_1 ... relu5_1: [B, h, w, C]} of ``images`` [B, H, W, 3] in [0, 1]."""
    x = (images - _MEAN.reshape((1,) * (images.ndim - 1) + (3,))) / _STD.reshape((1,) * (images.ndim - 1) + (3,))
    out, conv = {}, 0
    idx = 0
    for v in _CFG:
        if v == "M":
            x = jax.lax.reduce_window(x, -jnp.inf, jax.lax.max, (1, 2, 2, 1), (1, 2, 2, 1), "VALID")
            idx += 1
            continue
        w, b = params[conv]
        x = jax.lax.conv_general_dilated(x, jnp.asarray(w, x.dtype), (1, 1), "SAME",
                                         dimension_numbers=("NHWC", "HWIO", "NHWC")) + jnp.asarray(b, x.dtype)[None, None, None]
        x = jax.nn.relu(x)
        if idx in _TAPS:
            out[_TAPS[idx]] = x
        if idx == 28:
            break
        conv += 1
        idx += 2
    return out


def content_loss(params, pred, target):
    """Σ_l λ_l mean|φ_l(pred) − φ_l(target)| with pix2pixHD's weights; target features carry no gradient."""
    fp = vgg19_features(params, pred)
    ft = vgg19_features(params, target)
    return sum(w * jnp.mean(jnp.abs(fp[k] - jax.lax.stop_gradient(ft[k]))) for w, k in zip(_WEIGHTS, VGG19_LAYERS))
