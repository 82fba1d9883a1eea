"""Inverting a trained RGBD-GAN generator: a novel view of a given object from posed source images.

RGBD-GAN (Noguchi & Harada, ICLR 2020) is unconditional: G(latent, camera) draws *some* object at the
camera, never a given one, and the paper stops there. This module is a departure from the paper (and
from its official code, which has no inversion): to render a novel view of an object shown in posed
source images, it fits the generator's latent so that G(latent, source camera) reproduces the source
images, then renders the target cameras with G(latent*, target camera), RGB and depth. The generator's
parameters are frozen; only the latent moves.

What is optimised (``InversionConfig.space``):

* ``"z"`` -- the generator's input z [Z], for the PGGAN-like and the StyleGAN-like generator (the
  DeepVoxels-based one is not supported here). z enters through a pixel normalisation
  (`nvs_jax.nets.style.pixel_norm`), so only its direction matters: two z on one ray render the same
  object, and the residual is flat along the ray (Levenberg-Marquardt's damping handles that).
* ``"w"`` -- the StyleGAN-like generator's mapped latent w [W] (the output of its mapping network),
  camera-free. The camera still enters as in the model: the camera MLP of `rgbdgan.StyleMapping`
  turns [w, 16 θ] into the style of the 4² and 8² blocks, so a fitted w renders every camera.
  W has the mapping network's width and is not confined to the mapping's range, so it can fit more
  closely than z (and leave the training distribution): on the cpu preset's untrained StyleGAN,
  refitting its own render of a z, the best of 4 Adam starts (200 steps) reached 63-84 dB in w and
  26-30 dB in z. Starts are mapped z draws.

Noise: the StyleGAN-like generator adds per-pixel Gaussian noise maps (one per layer, scaled by a
learned per-channel weight that starts at 0; the official generator adds none) drawn from one noise
key per object. The inversion holds them fixed at ``noise_key`` -- the same draw at every camera and
in every start -- and does not fit them. The PGGAN-like generator has no noise.

The camera: as `rgbdgan.predict`, G reads only the azimuth and elevation of each camera centre
(`rgbdgan.angles_from_c2w`; OpenCV c2w looking at the origin of the z-up world); the distance and
the roll are ignored, and so are the intrinsics (the images are assumed to share the training
data's intrinsics).

The objective is the squared pixel residual between the source images (RGB in [0, 1]) and
clip(0.5 (G_rgb + 1), 0, 1) -- the model's [-1, 1] mapped back and clipped, as `rgbdgan.predict`
renders it (a pixel G pushes past white against a white source costs nothing; a saturated pixel
passes no gradient) -- summed over the source views: with several source views one latent explains
them all. Two optimisers (``InversionConfig.method``): ``"adam"`` (optax, a fixed number of steps on
the mean squared residual) and ``"lm"`` (optimistix Levenberg-Marquardt on the residual vector, at
most ``steps`` steps; each step linearises G, L Jacobian columns). Several random starts are fitted
in one jitted call (vmapped, or mapped where that is faster: ``InversionConfig.starts_in``), each
reported; the best by its fit to the sources is the answer. The fit is reported as PSNR of the
clipped render against each source image.

Pure functions: `start_latents`, `render`, `fit_latents` (the jitted core, batched over starts) and
`render_targets`; `invert` is the host-side entry point that checks the arguments, draws the starts
from an explicit PRNG key, compiles, and times the fit.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
import optimistix as optx

from nvs_jax import metrics, rgbdgan, train
from nvs_jax.nets import style

__all__ = ["InversionConfig", "Inversion", "generator_params", "latent_dim", "start_latents", "render",
           "fit_latents", "render_targets", "invert"]

SPACES = ("z", "w")
METHODS = ("adam", "lm")


@dataclasses.dataclass(frozen=True)
class InversionConfig:
    """How the latent is fitted.

    space: ``"z"`` (PGGAN-like and StyleGAN-like) or ``"w"`` (the StyleGAN-like generator's mapped latent).
    method: ``"adam"`` (optax) or ``"lm"`` (optimistix Levenberg-Marquardt).
    starts: random starts fitted in one call. steps: Adam's steps, or the optimistix solver's
    most steps. learning_rate: Adam's. rtol, atol: Levenberg-Marquardt's tolerances (optimistix's
    convergence test on the step and the cost). starts_in: how the starts are batched, ``"vmap"``
    (one vectorised fit) or ``"map"`` (`jax.lax.map`, one start after another inside the one jitted
    fit); ``"auto"`` vmaps Adam and maps Levenberg-Marquardt: on XLA CPU (cpu preset, 32², PGGAN,
    4 starts x 30 steps) the vmapped Levenberg-Marquardt took 103-116 s against 23-30 s mapped, while
    Adam's vmapped starts cost about their sum.
    """

    space: str = "z"
    method: str = "adam"
    starts: int = 4
    steps: int = 200
    learning_rate: float = 0.05
    rtol: float = 1e-5
    atol: float = 1e-7
    starts_in: str = "auto"

    def __post_init__(self):
        if self.space not in SPACES:
            raise ValueError(f"space must be one of {SPACES}, got {self.space!r}")
        if self.starts_in not in ("auto", "vmap", "map"):
            raise ValueError(f"starts_in must be 'auto', 'vmap' or 'map', got {self.starts_in!r}")
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        for name in ("starts", "steps"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        for name in ("learning_rate", "rtol", "atol"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")


class Inversion(NamedTuple):
    """The result of `invert` for one object (S starts, V source views, L the latent's size).

    latent:        [S, L] fitted latent of each start (in ``space``).
    start_latent:  [S, L] each start.
    psnr:          [S, V] PSNR (dB) of G(latent, source camera), clipped to [0, 1], against each source.
    start_psnr:    [S, V] the same at the starts.
    num_steps:     [S] steps each start took (Adam: always ``steps``).
    best:          index of the start with the highest mean PSNR over the sources.
    seconds:       wall time of the fit (all starts together, compilation excluded).
    compile_seconds: wall time of tracing and compiling the fit (about 0 when an earlier call with the
                   same config, options and shapes compiled it: jax keeps it).
    space:         ``"z"`` or ``"w"``.
    noise_key:     the noise key the latents were fitted with (pass it to `render_targets`).
    """

    latent: np.ndarray
    start_latent: np.ndarray
    psnr: np.ndarray
    start_psnr: np.ndarray
    num_steps: np.ndarray
    best: int
    seconds: float
    compile_seconds: float
    space: str
    noise_key: jax.Array

    @property
    def best_latent(self) -> np.ndarray:
        """[L] the latent of the best start."""
        return self.latent[self.best]


# --------------------------------------------------------------------------------------------------
# The generator as a function of one latent


def generator_params(params, *, ema: bool = True) -> dict:
    """G's parameters ``{"gen": ..., "map": ...}`` (no "map" for PGGAN) from a run's ``state.params``:
    the EMA generator (``gen_ema``, what `rgbdgan.predict` renders with) or, with ``ema=False``, the
    trained networks themselves."""
    if not isinstance(params, dict):
        raise ValueError(f"params must be a run's state.params dict, got {type(params).__name__}")
    if ema:
        if "gen_ema" not in params:
            raise ValueError(f"params has no 'gen_ema' (keys {sorted(params)}): pass a run's state.params "
                             f"or ema=False")
        return dict(params["gen_ema"])
    if "gen" not in params:
        raise ValueError(f"params has no 'gen' (keys {sorted(params)}): pass a run's state.params")
    return {n: params[n] for n in ("gen", "map") if n in params}


def latent_dim(cfg: rgbdgan.RGBDGANConfig, space: str) -> int:
    """L, the size of the latent fitted in ``space`` (z_dim, or the mapping width for w)."""
    _check_space(cfg, space)
    return cfg.z_dim if space == "z" else cfg.mapping_width


def _check_space(cfg, space):
    if cfg.generator not in ("pggan", "stylegan"):
        raise ValueError(f"the inversion fits the PGGAN-like and StyleGAN-like generators; generator="
                         f"{cfg.generator!r} is not supported")
    if space not in SPACES:
        raise ValueError(f"space must be one of {SPACES}, got {space!r}")
    if space == "w" and cfg.generator != "stylegan":
        raise ValueError(f"space='w' fits the StyleGAN-like generator's mapped latent; generator="
                         f"{cfg.generator!r} has none to fit: use space='z'")


def start_latents(cfg, g_params, starts: int, *, key, space: str = "z"):
    """[starts, L] random starts: z ~ N(0, I) from ``split(key, starts)``; for ``space="w"`` the
    mapping network's w of those z (starts on the generator's own w distribution)."""
    _check_space(cfg, space)
    z = jax.vmap(lambda k: jax.random.normal(k, (cfg.z_dim,)))(jax.random.split(key, starts))
    if space == "z":
        return z
    mapping = style.MappingNetwork(cfg.mapping_width, cfg.mapping_layers)
    return mapping.apply({"params": g_params["map"]["mapping"]}, z)


def render(cfg, g_params, latent, c2w, noise_key, *, space: str = "z"):
    """G(latent, camera) of one object at V cameras: latent [L], c2w [V, 4, 4], noise_key a typed key
    -> (rgb [V, H, W, 3] in ~[0, 1], not clipped; depth [V, H, W] z-depth). Unbatched in the latent.

    ``space="w"`` runs `rgbdgan.generate` itself with the mapping network's output replaced by
    ``latent`` (a flax method interceptor), so the camera MLP, the noise and the synthesis network
    are exactly the model's.
    """
    az, el = rgbdgan.angles_from_c2w(c2w)
    v = az.shape[0]
    noise_keys = jnp.broadcast_to(noise_key, (v,))
    if space == "z":
        rgb, depth = rgbdgan.generate(cfg, g_params, jnp.broadcast_to(latent, (v, latent.shape[-1])), az, el,
                                      noise_keys)
    else:
        w = jnp.broadcast_to(latent, (v, latent.shape[-1]))

        def with_w(next_fun, args, kwargs, context):
            if isinstance(context.module, style.MappingNetwork) and context.method_name == "__call__":
                return w
            return next_fun(*args, **kwargs)

        with nn.intercept_methods(with_w):
            rgb, depth = rgbdgan.generate(cfg, g_params, jnp.zeros((v, cfg.z_dim), jnp.float32), az, el,
                                          noise_keys)
    return 0.5 * (rgb + 1.0), depth


# --------------------------------------------------------------------------------------------------
# The fit


def _residual(cfg, space, latent, arrays):
    """[V H W 3] pixel residual of the clipped render against the sources; ``arrays`` = (g_params,
    images, c2w, noise_key), the pytree optimistix differentiates around (cfg and space are static)."""
    g_params, images, c2w, noise_key = arrays
    rgb, _ = render(cfg, g_params, latent, c2w, noise_key, space=space)
    return (jnp.clip(rgb, 0.0, 1.0) - images).reshape(-1)


def _fit_one(cfg, opts: InversionConfig, g_params, images, c2w, noise_key, latent0):
    """One start: latent0 [L] -> (latent [L], num_steps [])."""
    residual = functools.partial(_residual, cfg, opts.space)
    arrays = (g_params, images, c2w, noise_key)
    if opts.method == "adam":
        opt = optax.adam(opts.learning_rate)

        def step(carry, _):
            lat, state = carry
            grad = jax.grad(lambda y: jnp.mean(jnp.square(residual(y, arrays))))(lat)
            updates, state = opt.update(grad, state, lat)
            return (optax.apply_updates(lat, updates), state), None

        (latent, _), _ = jax.lax.scan(step, (latent0, opt.init(latent0)), None, length=opts.steps)
        return latent, jnp.asarray(opts.steps, jnp.int32)
    sol = optx.least_squares(residual, optx.LevenbergMarquardt(rtol=opts.rtol, atol=opts.atol), latent0,
                             args=arrays, max_steps=opts.steps, throw=False)
    return sol.value, sol.stats["num_steps"].astype(jnp.int32)


def _fit_psnr(cfg, space, g_params, images, c2w, noise_key, latent):
    rgb, _ = render(cfg, g_params, latent, c2w, noise_key, space=space)
    return metrics.psnr(jnp.clip(rgb, 0.0, 1.0), images)


def fit_latents(cfg, opts: InversionConfig, g_params, images, c2w, latents0, noise_key):
    """The jitted core: fit every start of ``latents0`` [S, L] to source ``images`` [V, H, W, 3] in
    [0, 1] at cameras ``c2w`` [V, 4, 4] (batched over S as ``opts.starts_in`` says; ``cfg`` and
    ``opts`` static).

    Returns ``{"latent": [S, L], "psnr": [S, V], "start_psnr": [S, V], "num_steps": [S]}``.
    """
    one = functools.partial(_fit_one, cfg, opts, g_params, images, c2w, noise_key)
    vectorised = opts.starts_in == "vmap" or (opts.starts_in == "auto" and opts.method == "adam")
    latent, num_steps = jax.vmap(one)(latents0) if vectorised else jax.lax.map(one, latents0)
    score = jax.vmap(functools.partial(_fit_psnr, cfg, opts.space, g_params, images, c2w, noise_key))
    return {"latent": latent, "psnr": score(latent), "start_psnr": score(latents0), "num_steps": num_steps}


_fit_jit = jax.jit(fit_latents, static_argnums=(0, 1))
_starts_jit = jax.jit(start_latents, static_argnums=(0, 2), static_argnames=("space",))


@functools.partial(jax.jit, static_argnums=(0,), static_argnames=("space",))
def _render_jit(cfg, g_params, latent, c2w, noise_key, *, space):
    rgb, depth = render(cfg, g_params, latent, c2w, noise_key, space=space)
    return jnp.clip(rgb, 0.0, 1.0), depth


# --------------------------------------------------------------------------------------------------
# Host-side entry points: argument checks, starts, timing


def _as_key(key, name):
    if not (isinstance(key, jax.Array) and jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key) and key.shape == ()):
        raise ValueError(f"{name} must be one typed PRNG key (jax.random.key(seed)), got "
                         f"{getattr(key, 'dtype', type(key).__name__)} {np.shape(key)}")
    return key


def _check_cameras(c2w, name, views=None):
    given = c2w = np.asarray(c2w, np.float32)
    if c2w.shape == (4, 4):
        c2w = c2w[None]
    if c2w.ndim != 3 or c2w.shape[1:] != (4, 4):
        raise ValueError(f"{name} must be [4, 4] or [V, 4, 4] camera-to-world matrices, got shape {given.shape}")
    if views is not None and c2w.shape[0] != views:
        raise ValueError(f"{name} must hold one camera per source image ({views}), got {c2w.shape[0]}")
    if not np.all(np.isfinite(c2w)):
        raise ValueError(f"{name} must be finite")
    if np.min(np.linalg.norm(c2w[:, :3, 3], axis=-1)) < 1e-6:
        raise ValueError(f"{name} has a camera centre at the origin: G reads its azimuth and elevation from the "
                         f"centre's direction (cameras look at the origin)")
    return c2w


def _check_images(cfg, images):
    given = images = np.asarray(images)
    if images.ndim == 3:
        images = images[None]
    s = cfg.image_size
    if images.ndim != 4 or images.shape[1:] != (s, s, 3):
        raise ValueError(f"images must be [H, W, 3] or [V, H, W, 3] with H = W = image_size {s}, got shape "
                         f"{given.shape}")
    if not np.issubdtype(images.dtype, np.floating):
        raise ValueError(f"images must be float in [0, 1], got dtype {images.dtype}")
    images = images.astype(np.float32)
    if not np.all(np.isfinite(images)) or images.min() < 0.0 or images.max() > 1.0:
        raise ValueError(f"images must be finite and in [0, 1], got range [{np.nanmin(images)}, {np.nanmax(images)}]")
    return images


def _check_g_params(cfg, g_params):
    need = ("gen",) if cfg.generator == "pggan" else ("gen", "map")
    if not isinstance(g_params, dict) or any(n not in g_params for n in need):
        got = sorted(g_params) if isinstance(g_params, dict) else type(g_params).__name__
        raise ValueError(f"g_params must hold {need} for generator={cfg.generator!r} (see generator_params), "
                         f"got {got}")


def _check_latent(cfg, latent, space):
    latent = np.asarray(latent, np.float32)
    dim = latent_dim(cfg, space)
    if latent.shape != (dim,):
        raise ValueError(f"latent must be [{dim}] (space={space!r}), got shape {latent.shape}")
    if not np.all(np.isfinite(latent)):
        raise ValueError("latent must be finite")
    return latent


def invert(cfg, g_params, images, c2w, *, key, options: InversionConfig = InversionConfig(),
           noise_key=None) -> Inversion:
    """Fit G's latent to one object's posed source views (see the module docstring).

    Args:
      cfg: the run's `rgbdgan.RGBDGANConfig`.
      g_params: G's parameters, ``generator_params(state.params)`` (the EMA generator by default).
      images: [V, H, W, 3] (or [H, W, 3]) source RGB in [0, 1], H = W = ``cfg.image_size``.
      c2w: [V, 4, 4] (or [4, 4]) their cameras, OpenCV camera-to-world looking at the origin.
      key: typed PRNG key of the random starts (``options.starts`` of them).
      options: the `InversionConfig`.
      noise_key: typed key of the StyleGAN-like generator's noise maps (held fixed); default
        ``fold_in(key, 1)``. Unused by the other generators.

    Returns:
      `Inversion`: every start's latent and PSNR, the best start, the fit's time and compile time.
    """
    if not isinstance(options, InversionConfig):
        raise ValueError(f"options must be an InversionConfig, got {type(options).__name__}")
    _check_space(cfg, options.space)
    _check_g_params(cfg, g_params)
    images = _check_images(cfg, images)
    c2w = _check_cameras(c2w, "c2w", views=images.shape[0])
    key = _as_key(key, "key")
    noise_key = jax.random.fold_in(key, 1) if noise_key is None else _as_key(noise_key, "noise_key")
    with train.dtype_policy():
        latents0 = _starts_jit(cfg, g_params, options.starts, key=jax.random.fold_in(key, 0), space=options.space)
        args = (g_params, jnp.asarray(images), jnp.asarray(c2w), latents0, noise_key)
        t0 = time.perf_counter()
        # Ahead of time, so that the fit is timed apart from its compilation; jax keeps the compiled
        # fit, and a later call with the same config, options and shapes reuses it.
        compiled = _fit_jit.lower(cfg, options, *args).compile()
        t1 = time.perf_counter()
        out = jax.block_until_ready(compiled(*args))
        t2 = time.perf_counter()
    out = jax.tree.map(np.asarray, out)
    best = int(np.argmax(np.nan_to_num(out["psnr"].mean(axis=1), nan=-np.inf)))
    return Inversion(latent=out["latent"], start_latent=np.asarray(latents0), psnr=out["psnr"],
                     start_psnr=out["start_psnr"], num_steps=out["num_steps"], best=best, seconds=t2 - t1,
                     compile_seconds=t1 - t0, space=options.space, noise_key=noise_key)


def render_targets(cfg, g_params, latent, c2w, *, noise_key, space: str = "z"):
    """G(latent, target cameras): latent [L] (e.g. ``Inversion.best_latent``), c2w [T, 4, 4] (or
    [4, 4]) -> (image [T, H, W, 3] in [0, 1] clipped as `rgbdgan.predict`, depth [T, H, W]), NumPy."""
    _check_space(cfg, space)
    _check_g_params(cfg, g_params)
    latent = _check_latent(cfg, latent, space)
    c2w = _check_cameras(c2w, "c2w")
    noise_key = _as_key(noise_key, "noise_key")
    with train.dtype_policy():
        image, depth = _render_jit(cfg, g_params, jnp.asarray(latent), jnp.asarray(c2w), noise_key, space=space)
    return np.asarray(image), np.asarray(depth)
