"""How well an RGBD generator obeys its camera: pose accuracy, consistency at ±Δ and depth statistics.

RGBD-GAN (Noguchi & Harada, ICLR 2020) shows camera control only in figures (Fig. 1, 4, 5, 7: rows of
one latent swept over azimuth or elevation, the depth beside them; Fig. 6: normals and point clouds);
its only numbers are FIDs (Table 1). This module turns those figures into numbers. Every function
takes arrays -- generated RGB ``[N, H, W, 3]`` in [0, 1], depth ``[N, H, W]`` (z-depth, 0 = no surface),
cameras as azimuth / elevation in radians or OpenCV ``c2w`` ``[N, 4, 4]``, intrinsics ``[3, 3]`` -- so
it applies to any generator, not to one model's state. Angles follow `nvs_jax.camera.spherical_pose_jax`
(z-up world, azimuth from +x towards +y, camera at distance ``radius`` looking at the origin), the
cameras of RGBD-GAN's prior (Sec. 3.1 / 3.2) and of the ``category`` data.

1. **Pose accuracy** (`fit_pose_regressor`, `predict_pose`, `pose_accuracy`, `shuffled_pose_accuracy`).
   A small CNN is trained on *real* images with their ground-truth camera (cos / sin of azimuth and
   elevation), then reads the pose of generated images; `pose_accuracy` compares it with the commanded
   camera after the best global sign and offset (a generator may turn the other way, or place its
   azimuth 0 elsewhere: RGBD-GAN learns its camera convention without labels), and reports the
   front / back confusion that a car's near-symmetry invites. Two references belong beside a
   generator's numbers, and an experiment reports both: the **floor**, the regressor's own error on
   held-out real images against their true cameras (``pose_accuracy(*predict_pose(params, test_images),
   test_az, test_el)``: a generator cannot be measured better than the regressor reads real images),
   and the **chance level**, `shuffled_pose_accuracy` (the same predictions against permuted commands).
2. **Consistency at ±Δ** (`consistency_at_delta`, `consistency_forward_reversed`,
   `generator_consistency`). Two views of one object at azimuths a and a + Δ, warped into each other
   with their own depth (`nvs_jax.render.warp.rgbd_consistency_terms`, RGBD-GAN Eq. 1-5, occlusion-aware
   as Gordon et al. 2019), agree when the generator moved the camera by Δ and its depth is right. The
   same pair judged under the reversed camera change −Δ is the control: a generator that obeys its
   camera is more consistent at +Δ. The share of pixels the warp can use (the valid fraction) is
   reported beside the errors, because a collapsed depth makes the errors meaningless: depth that
   sends every pixel out of the other view leaves no valid pixel (error NaN here, where the training
   loss would read 0), and a constant depth -- RGBD-GAN's depth head starts at exactly 1, and stays
   there without the 3D loss -- is a plane through the look-at point, whose depth error is the same
   at +Δ and −Δ (and whose colour error is low only because the uniform background matches itself).
3. **Depth statistics** (`foreground_mask`, `depth_percentiles`, `background_nearer_rate`): the spread of
   the object's depth, and how often the background is placed in front of the object (an inverted
   depth, which Eq. 5 alone does not forbid).

Measures run on the host (NumPy, float64) except for the regressor and the warp, which are jitted and
compile once per shape. Undefined values are NaN (an empty mask, a pair with no valid pixel), as in
`nvs_jax.metrics`; means skip them and the counts of defined values are reported. Every function checks
its arguments and raises a ``ValueError`` that names the argument.
"""

from __future__ import annotations

import functools
import itertools
from typing import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from nvs_jax import camera, pose_tools
from nvs_jax.checks import positive_int
from nvs_jax.render import warp

__all__ = ["PoseRegressor", "fit_pose_regressor", "predict_pose", "pose_accuracy", "shuffled_pose_accuracy",
           "consistency_at_delta", "consistency_forward_reversed", "generator_consistency", "foreground_mask",
           "depth_percentiles", "background_nearer_rate", "FOREGROUND_THRESHOLD", "PERCENTILES", "cached_pose_regressor",
           "commanded_cameras", "pose_columns", "run_measures", "real_measures", "sweep", "DIRECTIONS", "ANGLES"]

# Colour distance from the background above which a pixel is foreground (`foreground_mask`). The
# ``category`` data renders on black (pyrender ``bg_color`` 0, depth 0): on its train split at 32²,
# 0.5 % of the surface pixels (182 of 35,334; dark wheels in shadow) are darker than 0.1, and 8 % of the
# pixels beside them without a surface (2,843, the antialiased silhouette) are brighter -- at 0.05 it is
# 11 and 4,065. 0.1 leaves a margin for a generator's background noise.
FOREGROUND_THRESHOLD = 0.1
PERCENTILES = (5.0, 25.0, 50.0, 75.0, 95.0)
NUM_OUTPUTS = 6  # the regressor's (cos a, sin a, cos 2a, sin 2a, cos e, sin e)
# flax and optax mix Python scalars and int32 step counts with float32 arrays, which the strict promotion
# the test suite turns on rejects; the regressor is traced under the rules the trainer uses
# (`nvs_jax.model_interface.DTYPE_PROMOTION`).
_PROMOTION = "standard"


# --------------------------------------------------------------------------------------------------
# Argument checks (on concrete arrays: these measures run eagerly)


def _float_array(x, name: str, ndim: int, letters: str) -> np.ndarray:
    shape = np.shape(x)
    if len(shape) != ndim:
        raise ValueError(f"{name} must have shape [{letters}], got {shape}")
    a = np.asarray(x)
    if not np.issubdtype(a.dtype, np.floating):
        raise ValueError(f"{name} must be a floating-point array, got dtype {a.dtype}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} has non-finite entries")
    return a


def _images(x, name: str, n: int | None = None) -> np.ndarray:
    a = _float_array(x, name, 4, "N, H, W, 3")
    if a.shape[-1] != 3:
        raise ValueError(f"{name} must have shape [N, H, W, 3], got {a.shape}")
    if a.shape[0] < 1:
        raise ValueError(f"{name} must hold at least one image, got shape {a.shape}")
    if n is not None and a.shape[0] != n:
        raise ValueError(f"{name} must hold {n} images to match the other arguments, got {a.shape[0]}")
    if a.size and (a.min() < -1e-6 or a.max() > 1.0 + 1e-6):
        raise ValueError(f"{name} must be in [0, 1], got values in [{a.min():.4g}, {a.max():.4g}]")
    return a


def _depths(x, name: str, shape: tuple | None = None) -> np.ndarray:
    a = _float_array(x, name, 3, "N, H, W")
    if shape is not None and a.shape != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)} to match the images, got {a.shape}")
    if a.size and a.min() < 0:
        raise ValueError(f"{name} must be >= 0 (z-depth, 0 = no surface), got a minimum of {a.min():.4g}")
    return a


def _mask(x, name: str, shape: tuple) -> np.ndarray:
    a = np.asarray(x)
    if a.shape != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)} to match depth, got {a.shape}")
    if a.dtype != np.bool_:
        raise ValueError(f"{name} must be a boolean array, got dtype {a.dtype}")
    return a


def _angles(x, name: str, n: int | None = None) -> np.ndarray:
    a = _float_array(x, name, 1, "N")
    if a.shape[0] < 1:
        raise ValueError(f"{name} must hold at least one angle, got shape {a.shape}")
    if n is not None and a.shape[0] != n:
        raise ValueError(f"{name} must have shape [{n}] to match the other angles, got {a.shape}")
    return a.astype(np.float64)


def _poses(x, name: str, n: int) -> np.ndarray:
    if np.shape(x) != (n, 4, 4):
        raise ValueError(f"{name} must have shape [{n}, 4, 4] (one camera per image), got {np.shape(x)}")
    camera.check_pose(x, name)
    return np.asarray(x, np.float32)


def _intrinsics(x, n: int) -> np.ndarray:
    camera.check_intrinsics(x, "intrinsics")
    k = np.asarray(x, np.float32)
    if k.shape == (3, 3):
        return np.broadcast_to(k, (n, 3, 3))
    if k.shape != (n, 3, 3):
        raise ValueError(f"intrinsics must have shape [3, 3] or [{n}, 3, 3], got {k.shape}")
    return k


def _nanmean(x) -> float:
    x = np.asarray(x, np.float64)
    ok = np.isfinite(x)
    return float(x[ok].mean()) if ok.any() else float("nan")


# --------------------------------------------------------------------------------------------------
# 1. Pose regressor and pose accuracy


class PoseRegressor(nn.Module):
    """images [B, H, W, 3] in [0, 1] -> [B, 6] = (cos a, sin a, cos 2a, sin 2a, cos e, sin e), unnormalised.

    Azimuth a is read twice: its first harmonic (cos a, sin a) tells front from back, its second
    (cos 2a, sin 2a) the car's axis, which the silhouette shows even where front and back look alike
    (on such a view a squared-error fit of the first harmonic alone shrinks towards 0 and its angle is
    noise: on 48 views of held-out procedural cars the second harmonic cut the error modulo 180° from
    ~32° to ~5°, 64 training cars × 4 views, 400 steps).
    ``len(widths)`` 3x3 convolutions with stride 2 and ReLU, then a ReLU dense layer of ``hidden`` units
    and a linear head. The features are flattened, not pooled: the pose lives in where things are.
    """

    widths: Sequence[int] = (16, 32, 64)
    hidden: int = 64

    @nn.compact
    def __call__(self, images):
        h = 2.0 * images - 1.0
        for i, c in enumerate(self.widths):
            h = nn.relu(nn.Conv(c, (3, 3), strides=(2, 2), name=f"conv{i}")(h))
        h = h.reshape(h.shape[0], -1)
        h = nn.relu(nn.Dense(self.hidden, name="hidden")(h))
        return nn.Dense(NUM_OUTPUTS, name="out")(h)


def _pose_targets(azimuth, elevation):
    return jnp.stack([jnp.cos(azimuth), jnp.sin(azimuth), jnp.cos(2.0 * azimuth), jnp.sin(2.0 * azimuth),
                      jnp.cos(elevation), jnp.sin(elevation)], axis=-1)


def _module_of(params) -> PoseRegressor:
    """The `PoseRegressor` whose parameters ``params`` are (its widths read from their shapes)."""
    try:
        widths, i = [], 0
        while f"conv{i}" in params:
            widths.append(int(params[f"conv{i}"]["kernel"].shape[-1]))
            i += 1
        hidden = int(params["hidden"]["kernel"].shape[-1])
        if not widths or params["out"]["kernel"].shape[-1] != NUM_OUTPUTS:
            raise KeyError
    except (KeyError, TypeError, AttributeError, IndexError):
        raise ValueError("params must be the parameters `fit_pose_regressor` returns "
                         "({'conv0': ..., 'hidden': ..., 'out': ...})") from None
    return PoseRegressor(widths=tuple(widths), hidden=hidden)


@functools.lru_cache(maxsize=None)
def _optimizer(learning_rate: float):
    return optax.adam(learning_rate)


_CHANNEL_ORDERS = tuple(itertools.permutations(range(3)))


def _augment(key, x):
    """A random permutation of the RGB channels and a brightness factor in [0.7, 1.3] per image of the
    batch x [B, H, W, 3]: a car's paint says nothing about its pose, and the regressor must not learn the
    training cars by their colours."""
    b = x.shape[0]
    k_perm, k_gain = jax.random.split(key)
    perm = jnp.asarray(_CHANNEL_ORDERS)[jax.random.randint(k_perm, (b,), 0, len(_CHANNEL_ORDERS))]  # [B, 3]
    x = jnp.take_along_axis(x, perm[:, None, None, :], axis=-1)
    gain = jax.random.uniform(k_gain, (b, 1, 1, 1), minval=0.7, maxval=1.3)
    return jnp.clip(x * gain, 0.0, 1.0)


@functools.partial(jax.jit, static_argnames=("module", "learning_rate", "batch_size", "augment"),
                   donate_argnums=(0, 1))
def _fit_step(params, opt_state, images, azimuth, elevation, key, *, module, learning_rate, batch_size, augment):
    """One Adam step of the mean squared error on a batch drawn (with replacement) by ``key``."""
    k_idx, k_aug = jax.random.split(key)
    idx = jax.random.randint(k_idx, (batch_size,), 0, images.shape[0])
    x = _augment(k_aug, images[idx]) if augment else images[idx]
    y = _pose_targets(azimuth[idx], elevation[idx])

    def loss_fn(p):
        return jnp.mean(jnp.square(module.apply({"params": p}, x) - y))

    loss, grads = jax.value_and_grad(loss_fn)(params)
    updates, opt_state = _optimizer(learning_rate).update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, loss


@functools.partial(jax.jit, static_argnames=("module",))
def _init_params(key, images, *, module):
    return module.init(key, images)["params"]


def fit_pose_regressor(images, azimuth, elevation, *, key, steps: int = 400, batch_size: int = 32,
                       learning_rate: float = 2e-3, widths: Sequence[int] = (16, 32, 64), hidden: int = 64,
                       augment: bool = True):
    """Train a `PoseRegressor` on real images with their ground-truth cameras; returns its params.

    The regressor predicts (cos a, sin a, cos 2a, sin 2a, cos e, sin e) of azimuth a and elevation e
    (see `PoseRegressor`) with a mean squared error, Adam at ``learning_rate``, ``steps`` jitted steps
    of ``batch_size`` images drawn with replacement by ``fold_in(loop key, step)``; ``key`` is split
    once into the init and the loop key (a key of `nvs_jax.model_interface.KEY_IMPL`, "rbg", compiles the init
    ~4x faster on CPU than the default). With ``augment`` each batch has its RGB channels permuted and
    its brightness scaled at random (`_augment`): without it the regressor learns the training cars by
    their colours and generalises far worse to unseen ones. Train it on the
    real images a generator learned from (e.g. the ``category`` train split, angles from
    `nvs_jax.rgbdgan.angles_from_c2w`) and report its error on held-out real images as the floor of
    `pose_accuracy` (see the module docstring). A car seen from the front and from the back differs
    little (the procedural cars are boxes on four wheels), so expect its front / back confusions too:
    `pose_accuracy` reports the error modulo 180° and the flip rate for that reason.

    Args:
      images: [N, H, W, 3] in [0, 1]. predict_pose needs the same H, W.
      azimuth, elevation: [N] radians, the camera of each image.
      key: a JAX PRNG key.
      steps, batch_size: positive ints.
      learning_rate: Adam's step size (> 0).
      widths, hidden: the network (see `PoseRegressor`).
      augment: colour augmentation of the batches.

    Returns:
      the params pytree (a dict) that `predict_pose` takes.
    """
    x = _images(images, "images")
    n = x.shape[0]
    az = _angles(azimuth, "azimuth", n)
    el = _angles(elevation, "elevation", n)
    steps = positive_int(steps, "steps")
    batch_size = positive_int(batch_size, "batch_size")
    if not float(learning_rate) > 0:
        raise ValueError(f"learning_rate must be > 0, got {learning_rate}")
    widths = tuple(positive_int(w, "widths") for w in widths)
    if not widths:
        raise ValueError("widths must name at least one convolution width")
    module = PoseRegressor(widths=widths, hidden=positive_int(hidden, "hidden"))
    if not isinstance(key, jax.Array):
        raise ValueError(f"key must be a JAX PRNG key, got {type(key).__name__}")
    k_init, k_loop = jax.random.split(key)
    lr = float(learning_rate)
    with jax.numpy_dtype_promotion(_PROMOTION):
        xj = jnp.asarray(x, jnp.float32)
        azj, elj = jnp.asarray(az, jnp.float32), jnp.asarray(el, jnp.float32)
        params = _init_params(k_init, xj[:1], module=module)
        opt_state = _optimizer(lr).init(params)
        for step in range(steps):
            params, opt_state, _ = _fit_step(params, opt_state, xj, azj, elj, jax.random.fold_in(k_loop, step),
                                             module=module, learning_rate=lr, batch_size=batch_size,
                                             augment=bool(augment))
    return params


@functools.partial(jax.jit, static_argnames=("module",))
def _predict(params, images, *, module):
    out = module.apply({"params": params}, images)
    a1 = jnp.arctan2(out[:, 1], out[:, 0])
    a2 = 0.5 * jnp.arctan2(out[:, 3], out[:, 2])
    # the axis from the second harmonic, its direction (front or back) from the first
    az = jnp.where(jnp.cos(a1 - a2) >= 0, a2, a2 + jnp.pi)
    return jnp.arctan2(jnp.sin(az), jnp.cos(az)), jnp.arctan2(out[:, 5], out[:, 4])


def predict_pose(params, images, *, batch_size: int = 256):
    """(azimuth [N], elevation [N]) in radians that the regressor of ``params`` reads from ``images``.

    Azimuth in [-π, π]: the axis a₂ = atan2(sin 2a, cos 2a) / 2 from the second harmonic, turned by π
    where the first harmonic's atan2(sin a, cos a) lies closer to a₂ + π (front / back); elevation
    atan2(sin e, cos e). ``images`` [N, H, W, 3] in [0, 1], of the size the regressor was trained on,
    are evaluated in chunks of min(``batch_size``, N), the last one padded (one compilation per chunk
    size). Returns float64 NumPy arrays.
    """
    x = _images(images, "images")
    module = _module_of(params)
    h, w = x.shape[1:3]
    for _ in module.widths:
        h, w = -(-h // 2), -(-w // 2)
    want = h * w * module.widths[-1]
    if params["hidden"]["kernel"].shape[0] != want:
        raise ValueError(f"images of size {x.shape[1:3]} do not fit this regressor (trained on another image "
                         f"size: its dense layer takes {params['hidden']['kernel'].shape[0]} features, these "
                         f"images give {want})")
    b = positive_int(batch_size, "batch_size")
    n = x.shape[0]
    b = min(b, n)
    pad = (-n) % b
    xp = np.concatenate([x, np.zeros((pad,) + x.shape[1:], x.dtype)]).astype(np.float32)
    az, el = [], []
    with jax.numpy_dtype_promotion(_PROMOTION):
        for i in range(0, n + pad, b):
            a, e = _predict(params, jnp.asarray(xp[i:i + b]), module=module)
            az.append(np.asarray(a))
            el.append(np.asarray(e))
    return np.concatenate(az)[:n].astype(np.float64), np.concatenate(el)[:n].astype(np.float64)


def _wrap(x):
    """Angles in radians wrapped to [-π, π)."""
    return (x + np.pi) % (2.0 * np.pi) - np.pi


def pose_accuracy(pred_az, pred_el, cmd_az, cmd_el, *, align: bool = True) -> dict:
    """How well the poses read from generated images (``pred``) follow the commanded cameras (``cmd``).

    A generator learns its camera convention without labels, so with ``align`` the commanded azimuth is
    first mapped by the best global sign s ∈ {+1, −1} and offset o: for each s, o is the circular mean
    of ``pred_az − s · cmd_az``; the s with the smaller mean error wins (+1 on a tie). Without
    ``align``, s = +1 and o = 0 (the regressor against ground truth: the floor). Then per example

    * ``azimuth_error_deg``: |wrap(pred − s · cmd − o)| in [0°, 180°];
    * ``azimuth_error_mod180_deg``: min(e, 180° − e), the error if front and back are not told apart;
    * ``flipped``: e > 90°, closer to a half turn than to none (a car drawn facing the other way);
    * ``azimuth_error_mod180_aligned_deg``: the error modulo 180° after a sign s₂ and offset o₂ of its
      own, fitted with front and back not told apart: o₂ is half the circular mean of 2 · (pred − s₂ ·
      cmd), so o₂ is defined modulo 180°. ``azimuth_error_mod180_deg`` folds the full-circle fit's error,
      and when about half the images are flipped that fit's offset can land near 90° from the true one
      and inflate the folded error past chance (a pose read as θ + 10° or θ + 170° by halves: the
      full-circle mean points 90° away, every folded error is 80°, this one 10°);
    * ``elevation_error_deg``: |pred_el − cmd_el| (not aligned: elevation has a sign the regressor reads,
      up and down differ).

    The sign and offset are fitted on the same examples they are scored on, which favours any input a
    little; `shuffled_pose_accuracy` runs the same fit on permuted commands, the chance level.

    Args:
      pred_az, pred_el, cmd_az, cmd_el: [N] radians (any branch: they are wrapped).
      align: fit the sign and offset.

    Returns:
      dict: the per-example [N] arrays above; their means ``mean_azimuth_error_deg``,
      ``median_azimuth_error_deg``, ``mean_azimuth_error_mod180_deg``, ``flip_rate``,
      ``mean_elevation_error_deg``, ``mean_azimuth_error_mod180_aligned_deg``; the fitted ``sign`` (int)
      and ``offset_deg``, and ``sign_mod180`` / ``offset_mod180_deg`` (in (−90°, 90°]).
    """
    pa = _angles(pred_az, "pred_az")
    n = pa.shape[0]
    pe = _angles(pred_el, "pred_el", n)
    ca = _angles(cmd_az, "cmd_az", n)
    ce = _angles(cmd_el, "cmd_el", n)
    best = None
    for sign in ((1, -1) if align else (1,)):
        r = pa - sign * ca
        offset = float(np.angle(np.mean(np.exp(1j * r)))) if align else 0.0
        err = np.abs(_wrap(r - offset))
        if best is None or err.mean() < best[2].mean() - 1e-12:
            best = (sign, offset, err)
    sign, offset, err = best
    best2 = None
    for sign2 in ((1, -1) if align else (1,)):
        r = pa - sign2 * ca
        offset2 = float(np.angle(np.mean(np.exp(2j * r)))) / 2.0 if align else 0.0
        e = np.abs(_wrap(r - offset2))
        m = np.minimum(e, np.pi - e)
        if best2 is None or m.mean() < best2[2].mean() - 1e-12:
            best2 = (sign2, offset2, m)
    sign2, offset2, m180 = best2
    err_deg = np.rad2deg(err)
    mod180 = np.minimum(err_deg, 180.0 - err_deg)
    flipped = err > np.pi / 2
    el_err = np.rad2deg(np.abs(_wrap(pe - ce)))
    return {"azimuth_error_deg": err_deg, "azimuth_error_mod180_deg": mod180, "flipped": flipped,
            "elevation_error_deg": el_err,
            "mean_azimuth_error_deg": float(err_deg.mean()), "median_azimuth_error_deg": float(np.median(err_deg)),
            "mean_azimuth_error_mod180_deg": float(mod180.mean()), "flip_rate": float(flipped.mean()),
            "mean_elevation_error_deg": float(el_err.mean()), "sign": int(sign),
            "offset_deg": float(np.rad2deg(offset)),
            "azimuth_error_mod180_aligned_deg": np.rad2deg(m180),
            "mean_azimuth_error_mod180_aligned_deg": float(np.rad2deg(m180).mean()),
            "sign_mod180": int(sign2), "offset_mod180_deg": float(np.rad2deg(offset2))}


def shuffled_pose_accuracy(pred_az, pred_el, cmd_az, cmd_el, *, rng: np.random.Generator,
                           permutations: int = 1, align: bool = True) -> dict:
    """The chance level of `pose_accuracy`: the same predictions against the commands permuted by ``rng``.

    Each of ``permutations`` draws one permutation (``rng.permutation``) and moves azimuth and elevation
    commands together, so the commands keep their distribution and lose their pairing. Returns the keys
    of `pose_accuracy`: the scalars averaged over the permutations, the per-example arrays and the
    ``sign`` / ``offset_deg`` of each permutation stacked ([P, N] and [P]).
    """
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    p = positive_int(permutations, "permutations")
    ca = _angles(cmd_az, "cmd_az")
    ce = _angles(cmd_el, "cmd_el", ca.shape[0])
    runs = []
    for _ in range(p):
        perm = rng.permutation(ca.shape[0])
        runs.append(pose_accuracy(pred_az, pred_el, ca[perm], ce[perm], align=align))
    out = {}
    for k in runs[0]:
        vals = [r[k] for r in runs]
        if isinstance(vals[0], np.ndarray) or k in ("sign", "offset_deg", "sign_mod180", "offset_mod180_deg"):
            out[k] = np.stack(vals)
        else:
            out[k] = float(np.mean(vals))
    return out


# --------------------------------------------------------------------------------------------------
# 2. Consistency at ±Δ


@functools.partial(jax.jit, static_argnames=("occlusion_aware", "near"))
def _terms(rgb1, depth1, rgb2, depth2, k, c2w1, c2w2, tol, *, occlusion_aware, near):
    def one(r1, d1, r2, d2, kk, p1, p2):
        t = warp.rgbd_consistency_terms(r1, d1, r2, d2, kk, p1, p2, occlusion_aware=occlusion_aware, near=near,
                                        occlusion_tolerance=tol)
        return t.rgb, t.depth, t.count

    return jax.vmap(one)(rgb1, depth1, rgb2, depth2, k, c2w1, c2w2)


def consistency_at_delta(rgb1, depth1, rgb2, depth2, intrinsics, c2w1, c2w2, *, mask1=None, mask2=None,
                         occlusion_aware: bool = True, occlusion_tolerance: float = 1e-2,
                         near: float = 1e-2) -> dict:
    """RGBD-GAN's warp consistency (Eq. 5, both directions) of N view pairs, as a measure.

    Pair i is view 1 (``rgb1[i]``, ``depth1[i]`` at ``c2w1[i]``) and view 2 (at ``c2w2[i]``); each is warped
    into the other with its own depth by `nvs_jax.render.warp.rgbd_consistency_terms` (occlusion-aware by
    default: a pixel whose projected depth lies behind the other view's surface is not compared). Unlike
    the training loss (which averages over all pixels, the invalid ones as 0), the errors here are means
    over the *valid* pixels of both directions together, and the valid share is reported beside them:

    * ``rgb_error`` [N]: mean |colour difference| (over channels and valid pixels; colours in [0, 1]);
    * ``depth_error`` [N]: mean |projected depth − warped depth| (scene units);
    * ``valid_fraction`` [N]: valid pixels / (2 H W), both directions;
    * ``mean_rgb_error``, ``mean_depth_error``, ``mean_valid_fraction``, ``defined`` (pairs with a
      valid pixel).

    A pair with no valid pixel has NaN errors (where the training loss would read a perfect 0): a
    depth collapsed onto or behind the camera sends every pixel out of the other view. ``mask1`` /
    ``mask2`` ([N, H, W] bool, e.g. `foreground_mask`) restrict the comparison to the object: depth is
    set to 0 (no surface) outside them, so a uniform background, consistent under any warp, does not
    dilute the error.

    Args:
      rgb1, rgb2: [N, H, W, 3] in [0, 1].
      depth1, depth2: [N, H, W] z-depth >= 0, 0 = no surface.
      intrinsics: [3, 3] shared, or [N, 3, 3].
      c2w1, c2w2: [N, 4, 4] OpenCV camera-to-world.
      occlusion_aware, occlusion_tolerance, near: as in `nvs_jax.render.warp.rgbd_consistency_loss`.
    """
    r1 = _images(rgb1, "rgb1")
    n, h, w, _ = r1.shape
    r2 = _images(rgb2, "rgb2", n)
    if r2.shape != r1.shape:
        raise ValueError(f"rgb2 must have the shape of rgb1 {r1.shape}, got {r2.shape}")
    d1 = _depths(depth1, "depth1", (n, h, w))
    d2 = _depths(depth2, "depth2", (n, h, w))
    if mask1 is not None:
        d1 = np.where(_mask(mask1, "mask1", (n, h, w)), d1, 0.0)
    if mask2 is not None:
        d2 = np.where(_mask(mask2, "mask2", (n, h, w)), d2, 0.0)
    k = _intrinsics(intrinsics, n)
    p1, p2 = _poses(c2w1, "c2w1", n), _poses(c2w2, "c2w2", n)
    if not float(occlusion_tolerance) >= 0:
        raise ValueError(f"occlusion_tolerance must be >= 0, got {occlusion_tolerance}")
    if not float(near) > 0:
        raise ValueError(f"near must be > 0, got {near}")
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    rgb, dep, count = _terms(f32(r1), f32(d1), f32(r2), f32(d2), f32(k), f32(p1), f32(p2),
                             jnp.float32(occlusion_tolerance), occlusion_aware=bool(occlusion_aware),
                             near=float(near))
    rgb, dep, count = (np.asarray(a, np.float64) for a in (rgb, dep, count))
    total = count.sum(axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        rgb_err = np.where(total > 0, (rgb * count).sum(-1) / total, np.nan)
        depth_err = np.where(total > 0, (dep * count).sum(-1) / total, np.nan)
    frac = total / (2.0 * h * w)
    return {"rgb_error": rgb_err, "depth_error": depth_err, "valid_fraction": frac,
            "mean_rgb_error": _nanmean(rgb_err), "mean_depth_error": _nanmean(depth_err),
            "mean_valid_fraction": float(frac.mean()), "defined": int(np.sum(total > 0))}


@jax.jit
def _rotate(c2w, delta):
    return jax.vmap(pose_tools.rotate_about_z)(c2w, delta)


def consistency_forward_reversed(rgb1, depth1, rgb2, depth2, intrinsics, c2w1, delta, **kwargs) -> dict:
    """`consistency_at_delta` of view pairs under the commanded azimuth change +Δ and the reversed −Δ.

    View 2 of pair i was *commanded* at view 1's camera turned by ``delta[i]`` about the world's vertical
    axis (`nvs_jax.pose_tools.rotate_about_z`, i.e. azimuth a + Δ). The pair is scored twice: with camera
    2 at +Δ (``forward``) and at −Δ (``reversed``, the generator turning the other way). A generator that
    obeys its camera, with a depth that carries its 3D shape, is more consistent forward.

    Args:
      rgb1, depth1, rgb2, depth2, intrinsics: as in `consistency_at_delta`.
      c2w1: [N, 4, 4] the camera of view 1.
      delta: scalar or [N] radians, the commanded azimuth change; must not be 0 (then forward = reversed).
      **kwargs: passed on to `consistency_at_delta` (masks, occlusion options).

    Returns:
      dict: ``forward`` and ``reversed`` (dicts of `consistency_at_delta`); ``rgb_difference`` and
      ``depth_difference`` [N] = reversed − forward (positive: the commanded direction explains the pair
      better); ``forward_better_rate`` (share of the pairs with both errors defined where the forward
      colour error is the smaller; NaN if none).
    """
    n = _images(rgb1, "rgb1").shape[0]
    p1 = _poses(c2w1, "c2w1", n)
    d = np.asarray(delta, np.float64)
    if d.ndim == 0:
        d = np.full((n,), float(d))
    d = _angles(d, "delta", n)
    if np.any(np.abs(_wrap(d)) < 1e-6) or np.any(np.abs(np.abs(_wrap(d)) - np.pi) < 1e-6):
        raise ValueError("delta must not be 0 or ±π (mod 2π): forward and reversed would be the same camera")
    fwd_c2w = np.asarray(_rotate(jnp.asarray(p1), jnp.asarray(d, jnp.float32)))
    rev_c2w = np.asarray(_rotate(jnp.asarray(p1), jnp.asarray(-d, jnp.float32)))
    fwd = consistency_at_delta(rgb1, depth1, rgb2, depth2, intrinsics, p1, fwd_c2w, **kwargs)
    rev = consistency_at_delta(rgb1, depth1, rgb2, depth2, intrinsics, p1, rev_c2w, **kwargs)
    both = np.isfinite(fwd["rgb_error"]) & np.isfinite(rev["rgb_error"])
    better = fwd["rgb_error"][both] < rev["rgb_error"][both]
    return {"forward": fwd, "reversed": rev, "rgb_difference": rev["rgb_error"] - fwd["rgb_error"],
            "depth_difference": rev["depth_error"] - fwd["depth_error"],
            "forward_better_rate": float(better.mean()) if both.any() else float("nan")}


def generator_consistency(generate_fn: Callable, azimuth, elevation, delta, intrinsics, *, radius: float = 1.0,
                          **kwargs) -> dict:
    """`consistency_forward_reversed` of a generator, from a function that renders it.

    ``generate_fn(azimuth [N], elevation [N]) -> (rgb [N, H, W, 3] in [0, 1], depth [N, H, W])`` must draw
    the same N objects on every call (fix its latents and noise: row i is object i), with cameras on the
    sphere of ``radius`` looking at the origin (`nvs_jax.camera.spherical_pose_jax`). It is called at
    (azimuth, elevation) and at (azimuth + Δ, elevation); the pairs are then scored as in
    `consistency_forward_reversed`. ``delta`` is a scalar or [N] radians; ``intrinsics`` [3, 3] those the
    generator renders with (its training data's). For a trained RGBD-GAN run (its ``predict`` reads the
    two angles back from the camera and draws object ``seed`` the same at every camera)::

        predict = jax.jit(lambda inputs: spec.predict(cfg, state, inputs))
        seeds = jnp.arange(n, dtype=jnp.int32)

        def generate_fn(az, el):
            out = predict({"tgt_c2w": camera.spherical_pose_jax(jnp.asarray(az), jnp.asarray(el), 1.0),
                           "seed": seeds})
            return out["image"], out["depth"]
    """
    if not callable(generate_fn):
        raise ValueError(f"generate_fn must be callable, got {type(generate_fn).__name__}")
    az = _angles(azimuth, "azimuth")
    n = az.shape[0]
    el = _angles(elevation, "elevation", n)
    d = np.asarray(delta, np.float64)
    d = _angles(np.full((n,), float(d)) if d.ndim == 0 else d, "delta", n)
    if not float(radius) > 0:
        raise ValueError(f"radius must be > 0, got {radius}")
    rgb1, depth1 = generate_fn(az.astype(np.float32), el.astype(np.float32))
    rgb2, depth2 = generate_fn((az + d).astype(np.float32), el.astype(np.float32))
    c2w1 = np.asarray(camera.spherical_pose_jax(jnp.asarray(az, jnp.float32), jnp.asarray(el, jnp.float32),
                                                float(radius)))
    return consistency_forward_reversed(np.asarray(rgb1), np.asarray(depth1), np.asarray(rgb2), np.asarray(depth2),
                                        intrinsics, c2w1, d, **kwargs)


# --------------------------------------------------------------------------------------------------
# 3. Depth statistics


def foreground_mask(rgb, *, background: float = 0.0, threshold: float = FOREGROUND_THRESHOLD):
    """[N, H, W] bool: the pixels whose colour differs from ``background`` by more than ``threshold``.

    max over channels of |rgb − background| > threshold. The ``category`` data (and so a generator that
    learned it) draws its cars on black (`nvs_jax.data.render.Renderer` clears to colour 0; depth 0
    there), hence ``background = 0``; see `FOREGROUND_THRESHOLD` for the threshold's error on that data.
    A generator that does not draw a uniform background needs a mask of its own.
    """
    x = _images(rgb, "rgb")
    if not 0.0 <= float(background) <= 1.0:
        raise ValueError(f"background must be in [0, 1], got {background}")
    if not 0.0 <= float(threshold) < 1.0:
        raise ValueError(f"threshold must be in [0, 1), got {threshold}")
    return np.max(np.abs(x - float(background)), axis=-1) > float(threshold)


def _region_mask(depth, mask, rgb, name: str, kw) -> np.ndarray:
    if mask is not None and rgb is not None:
        raise ValueError(f"give either {name} or rgb (to derive it with foreground_mask), not both")
    if mask is not None:
        return _mask(mask, name, depth.shape)
    if rgb is not None:
        x = _images(rgb, "rgb", depth.shape[0])
        if x.shape[:3] != depth.shape:
            raise ValueError(f"rgb must have shape {depth.shape + (3,)} to match depth, got {x.shape}")
        return foreground_mask(x, **kw)
    return None


def depth_percentiles(depth, mask=None, q: Sequence[float] = PERCENTILES, *, rgb=None, pooled: bool = False,
                      background: float = 0.0, threshold: float = FOREGROUND_THRESHOLD):
    """Percentiles ``q`` of the foreground depth of each image ([N, Q]; with ``pooled``, of all images: [Q]).

    The foreground is ``mask`` ([N, H, W] bool) if given; else, for generated images, `foreground_mask`
    of ``rgb`` (colour against the black background of the ``category`` data, ``background`` and
    ``threshold`` passed on); else every pixel. Pixels with depth 0 (no surface, the datasets'
    background) never count. Linear interpolation between order statistics (``np.percentile``'s
    default). An image with no foreground pixel gives NaN.
    """
    d = _depths(depth, "depth")
    qs = np.asarray(q, np.float64)
    if qs.ndim != 1 or qs.size < 1 or not np.all(np.isfinite(qs)) or qs.min() < 0 or qs.max() > 100:
        raise ValueError(f"q must be a sequence of percentiles in [0, 100], got {q!r}")
    m = _region_mask(d, mask, rgb, "mask", dict(background=background, threshold=threshold))
    keep = d > 0 if m is None else (m & (d > 0))
    if pooled:
        vals = d[keep]
        return np.percentile(vals, qs) if vals.size else np.full(qs.shape, np.nan)
    out = np.full((d.shape[0], qs.size), np.nan)
    for i in range(d.shape[0]):
        if keep[i].any():
            out[i] = np.percentile(d[i][keep[i]], qs)
    return out


def background_nearer_rate(depth, fg_mask=None, *, rgb=None, background: float = 0.0,
                           threshold: float = FOREGROUND_THRESHOLD) -> dict:
    """The share of images whose median background depth is nearer than their median foreground depth.

    An object in front of its background is the one thing a depth map must get right; a generator whose
    depth is inverted (the background pushed in front, which Eq. 5 does not forbid: an inverted depth
    can warp consistently for small Δ) shows a high rate. The foreground is ``fg_mask`` ([N, H, W]
    bool); for generated images without a mask, give ``rgb`` and it is `foreground_mask` (colour
    differing from the ``category`` data's black ``background`` by more than ``threshold``). It is not
    taken from the depth (e.g. its nearer half): that would make the rate 0 by construction. The
    background is the rest. Pixels with depth 0 (no surface) count in neither.

    Returns:
      dict: ``nearer`` [N] bool; ``defined`` [N] bool (the image has foreground and background pixels);
      ``median_foreground`` and ``median_background`` [N] (NaN where empty); ``rate`` = mean of
      ``nearer`` over the defined images (NaN if none); ``defined_count``.
    """
    d = _depths(depth, "depth")
    m = _region_mask(d, fg_mask, rgb, "fg_mask", dict(background=background, threshold=threshold))
    if m is None:
        raise ValueError("fg_mask is required (or rgb, to take the foreground from the colour): the "
                         "background is everything outside it")
    surface = d > 0
    n = d.shape[0]
    med_fg, med_bg = np.full(n, np.nan), np.full(n, np.nan)
    for i in range(n):
        fg, bg = m[i] & surface[i], ~m[i] & surface[i]
        if fg.any():
            med_fg[i] = np.median(d[i][fg])
        if bg.any():
            med_bg[i] = np.median(d[i][bg])
    defined = np.isfinite(med_fg) & np.isfinite(med_bg)
    nearer = defined & (np.where(defined, med_bg, 0.0) < np.where(defined, med_fg, 0.0))
    return {"nearer": nearer, "defined": defined, "median_foreground": med_fg, "median_background": med_bg,
            "rate": float(nearer[defined].mean()) if defined.any() else float("nan"),
            "defined_count": int(defined.sum())}


# --------------------------------------------------------------------------------------------------
# The measures of one trained run, per generated object (what an experiment records)

DELTA = 0.5  # rad: the azimuth change of the consistency pairs
NUM_OBJECTS = 48
ANGLES = ("pred_az", "pred_el", "cmd_az", "cmd_el")  # per-example data for later fits, not measures
DIRECTIONS = {"az_err_mod180": "min", "az_err": "min", "flipped": "min", "el_err": "min",
              "az_err_mod180_shuffled": "min", "az_err_mod180_aligned": "min",
              "az_err_mod180_aligned_shuffled": "min", "cons_rgb_fwd": "min", "cons_rgb_rev": "min",
              "cons_gap": "max", "valid_fwd": "max", "pose_rec_err": "min", "fg_depth_median": "min",
              "bg_nearer": "min"}


def cached_pose_regressor(images, azimuth, elevation, cache, *, steps: int = 1500):
    """The pose regressor of real ``images`` and their cameras (radians), trained once with key 0 and
    saved to ``cache`` (msgpack), read back when it exists; and its identity, the first 16 hex digits of
    the SHA-256 of the saved weights (the same code, data and key retrained on another machine reads
    other per-image angles, so two runs' pose measures pair only when one regressor read both)."""
    import hashlib
    from pathlib import Path

    from flax import serialization

    from nvs_jax.io import atomic_write_bytes

    cache = Path(cache)
    if not cache.is_file():
        params = jax.device_get(fit_pose_regressor(images, azimuth, elevation, key=jax.random.key(0), steps=steps))
        cache.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(cache, serialization.msgpack_serialize(params))
    raw = cache.read_bytes()
    return serialization.msgpack_restore(raw), hashlib.sha256(raw).hexdigest()[:16]


def commanded_cameras(azimuth_range, elevation_range, n: int):
    """The N commanded cameras (azimuth, elevation) every run is measured at: uniform over the prior, rng 0."""
    rng = np.random.default_rng(0)
    az = rng.uniform(azimuth_range[0], azimuth_range[1], n)
    el = rng.uniform(elevation_range[0], elevation_range[1], n)
    return az.astype(np.float32), el.astype(np.float32)


def _chance(shuf, n, key):
    """Each example's error against the permuted commands, averaged over the permutations: [N]."""
    return np.asarray(shuf[key], np.float64).reshape(-1, n).mean(0)


def pose_columns(regressor, rgb, az, el, *, align: bool = True) -> dict:
    """The per-example pose measures of images ``rgb`` at commanded (or true) cameras ``az``, ``el``: the
    folded and full-circle azimuth errors, the flip, the elevation error, the mod-180° error under its
    own front/back-blind fit, each with its chance level (8 permutations of the commands, rng 1), and
    the read and commanded angles in degrees; plus the fitted signs and offsets."""
    pa, pe = predict_pose(regressor, rgb)
    acc = pose_accuracy(pa, pe, az, el, align=align)
    shuf = shuffled_pose_accuracy(pa, pe, az, el, rng=np.random.default_rng(1), permutations=8, align=align)
    n = len(rgb)
    deg = lambda a: np.rad2deg(np.asarray(a, np.float64))  # noqa: E731
    per = {"az_err_mod180": acc["azimuth_error_mod180_deg"], "az_err": acc["azimuth_error_deg"],
           "flipped": acc["flipped"].astype(np.float64), "el_err": acc["elevation_error_deg"],
           "az_err_mod180_shuffled": _chance(shuf, n, "azimuth_error_mod180_deg"),
           "az_err_mod180_aligned": acc["azimuth_error_mod180_aligned_deg"],
           "az_err_mod180_aligned_shuffled": _chance(shuf, n, "azimuth_error_mod180_aligned_deg"),
           "pred_az": deg(pa), "pred_el": deg(pe), "cmd_az": deg(az), "cmd_el": deg(el)}
    fit = {"pose_sign": int(acc["sign"]), "pose_offset_deg": float(acc["offset_deg"]),
           "pose_sign_mod180": int(acc["sign_mod180"]), "pose_offset_mod180_deg": float(acc["offset_mod180_deg"])} \
        if align else {}
    return per, fit


def run_measures(render, regressor, intrinsics, azimuth_range, elevation_range, radius: float, *,
                 n: int = NUM_OBJECTS, delta: float = DELTA) -> tuple[dict, dict]:
    """Per-object measures of one camera-conditioned generator, ``render(az [N], el [N], latent seeds [N])
    -> (RGB [N, H, W, 3], depth [N, H, W])``, on the same N objects for every run (object i = latent seed
    10,000 + i at the commanded camera i of `commanded_cameras`), so that two runs pair by object:
    `pose_columns`; the consistency of views a and a + Δ under +Δ and −Δ (``cons_rgb_fwd`` /
    ``cons_rgb_rev``, their difference ``cons_gap``, the valid share ``valid_fwd``); ``pose_rec_err``,
    |Δ recovered from the RGBD pair − Δ| in degrees (`pose_tools.recover_azimuth`); the object's median
    depth and whether the background is nearer. Returns (per-example columns with ``index``, extras)."""
    seeds = np.arange(10_000, 10_000 + n)
    az, el = commanded_cameras(azimuth_range, elevation_range, n)
    rgb1, d1 = render(az, el, seeds)
    rgb2, d2 = render(az + delta, el, seeds)
    pose, fit = pose_columns(regressor, rgb1, az, el)
    c2w1 = np.asarray(camera.spherical_pose_jax(jnp.asarray(az), jnp.asarray(el), radius))
    m1, m2 = foreground_mask(rgb1), foreground_mask(rgb2)
    cons = consistency_forward_reversed(rgb1, d1, rgb2, d2, intrinsics, c2w1, delta, mask1=m1, mask2=m2)
    rec = np.array([abs(pose_tools.recover_azimuth(rgb1[i], d1[i], rgb2[i], d2[i], intrinsics, c2w1[i]).delta - delta)
                    for i in range(n)])
    bg = background_nearer_rate(d1, m1)
    per = {"index": np.arange(n), **pose,
           "cons_rgb_fwd": cons["forward"]["rgb_error"], "cons_rgb_rev": cons["reversed"]["rgb_error"],
           "cons_gap": cons["rgb_difference"], "valid_fwd": cons["forward"]["valid_fraction"],
           "pose_rec_err": np.rad2deg(rec), "fg_depth_median": depth_percentiles(d1, m1, q=(50.0,))[:, 0],
           "bg_nearer": np.where(bg["defined"], bg["nearer"].astype(np.float64), np.nan)}
    return per, {**fit, "forward_better_rate": float(cons["forward_better_rate"]), "delta": delta}


def real_measures(regressor, images, depths, azimuth, elevation) -> dict:
    """The same pose and depth columns for real images at their true cameras (the regressor's floor; no
    alignment fit), with ``index``."""
    pose, _ = pose_columns(regressor, images, azimuth, elevation, align=False)
    fg = depths > 0
    bg = background_nearer_rate(depths, fg)
    return {"index": np.arange(len(images)), **pose, "fg_depth_median": depth_percentiles(depths, fg, q=(50.0,))[:, 0],
            "bg_nearer": np.where(bg["defined"], bg["nearer"].astype(np.float64), np.nan)}


def sweep(render, elevation_range, *, seeds=(0, 1, 2, 3), num_az: int = 8, num_el: int = 5) -> dict:
    """Fixed latents swept over azimuth (elevation 0) and over the prior's elevation range (azimuth 0):
    ``{row name: [num_az, H, W, 3]}`` of RGB and depth rows (depth shaded on [0.5, 1.5], near bright;
    the shorter elevation rows padded with white), for a sample grid."""
    from nvs_jax import visual

    def shade(d):
        return np.stack([visual.colorize_depth(x, 0.5, 1.5) for x in d])

    az = np.linspace(-np.pi, np.pi, num_az, endpoint=False)
    el = np.linspace(elevation_range[0], elevation_range[1], num_el)
    rows = {}
    for s in seeds:
        rgb, d = render(az, np.zeros(num_az), np.full(num_az, s))
        rows[f"azimuth rgb {s}"], rows[f"azimuth depth {s}"] = rgb, shade(d)
    for s in seeds:
        rgb, d = render(np.zeros(num_el), el, np.full(num_el, s))
        white = np.ones((num_az - num_el,) + rgb.shape[1:], np.float32)
        rows[f"elevation rgb {s}"] = np.concatenate([rgb, white])
        rows[f"elevation depth {s}"] = np.concatenate([shade(d), white])
    return rows
