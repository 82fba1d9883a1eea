"""RGBD-GAN's camera prior p(c) and the pairs of cameras its 3D consistency loss compares (Sec. 2.2.2,
App. A): azimuth and elevation of a camera at distance 1 looking at the origin. Pure jnp with an explicit
key; the camera conventions are `nvs_jax.camera`'s."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from nvs_jax import camera

__all__ = ["RGBD_GAN_ELEVATION_RANGE", "CameraPair", "sample_camera_pair"]

RGBD_GAN_ELEVATION_RANGE = (-float(np.deg2rad(17.5)), float(np.deg2rad(17.5)))
"""RGBD-GAN's elevation prior in radians: ±17.5° (Sec. 3.2: a 35° range for every dataset)."""

_FULL_CIRCLE_TOL = 1e-3  # the official configs write the full circle as ±3.1415, 1.9e-4 short of 2π


class CameraPair(NamedTuple):
    """Two cameras per example from `sample_camera_pair`; every field is [B] radians."""

    azimuth1: jax.Array
    elevation1: jax.Array
    azimuth2: jax.Array
    elevation2: jax.Array

    def poses(self, radius=1.0, target=(0.0, 0.0, 0.0)):
        """(c2w1, c2w2), each [B, 4, 4]: `spherical_pose_jax` at ``radius`` (RGBD-GAN: 1) around ``target``."""
        return (camera.spherical_pose_jax(self.azimuth1, self.elevation1, radius, target),
                camera.spherical_pose_jax(self.azimuth2, self.elevation2, radius, target))


def _check_angle_range(rng, name: str, limit: float | None) -> tuple[float, float]:
    try:
        lo, hi = (float(a) for a in rng)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be two numbers (lo, hi) in radians, got {rng!r}") from None
    if not (np.isfinite(lo) and np.isfinite(hi) and lo <= hi):
        raise ValueError(f"{name} must satisfy lo <= hi (finite, radians), got {(lo, hi)}")
    if limit is not None and (lo < -limit or hi > limit):
        raise ValueError(f"{name} must lie within [-{limit:.6g}, {limit:.6g}] radians, got {(lo, hi)}")
    if limit is None and hi - lo > 2 * np.pi + _FULL_CIRCLE_TOL:
        raise ValueError(f"{name} spans more than a full circle; angles are in radians, got {(lo, hi)}")
    return lo, hi


def _second_angle(a1, d, lo: float, hi: float, full: bool, mode: str):
    """The second camera's angle from the first one ``a1`` and a draw ``d`` ~ U(-bound, bound)."""
    if full:
        # A circle has no boundary: move either way and wrap into [lo, lo + 2π) -- the same camera.
        return lo + jnp.mod(a1 + d - lo, 2 * np.pi)
    if mode == "toward_center":
        centre = 0.5 * (lo + hi)
        a2 = a1 - jnp.abs(d) * jnp.where(a1 >= centre, 1.0, -1.0).astype(a1.dtype)
    else:  # "reflect"
        a2 = a1 + d
        a2 = jnp.where(a2 > hi, 2 * hi - a2, a2)
        a2 = jnp.where(a2 < lo, 2 * lo - a2, a2)
    # Both rules stay inside [lo, hi] exactly; the clip only absorbs float rounding at the ends.
    return jnp.clip(a2, lo, hi)


def sample_camera_pair(key, batch: int, *, azimuth_range=(-np.pi, np.pi),
                       elevation_range=RGBD_GAN_ELEVATION_RANGE, max_delta: float = 0.5,
                       delta_fraction: float = 0.5, mode: str = "toward_center", dtype=jnp.float32) -> CameraPair:
    """RGBD-GAN's camera prior p(c) and its pairs (c1, c2) for the 3D consistency loss (Sec. 2.2.2, App. A).

    RGBD-GAN controls only azimuth and elevation of a camera at distance 1 from the origin looking
    at it (Sec. 3.1; `CameraPair.poses` builds the c2w poses). The first camera is uniform in the
    prior: azimuth in ``azimuth_range``, elevation in ``elevation_range``. The second changes each
    angle by an amount uniform in magnitude on [0, bound], ``bound = min(max_delta, delta_fraction *
    half_width)``, with ``half_width`` half the angle's range (π for the full circle).
    Both cameras of a pair are meant to render the *same* latent z (the official updater repeats
    the z of the first half of the batch for the second half).

    Facts from the official code (nogu-atsu/RGBD-GAN, ``CameraParamPrior``), which this follows:

    * Ranges are symmetric half-widths in radians: elevation 0.3054 (±17.5°) everywhere, azimuth
      3.1415 (the full circle) for cars, 1.0472 (±60°) for faces (the paper's 35°, 360° and 120°).
    * The delta is drawn in units of the half-width as U(0, 0.5) × min(1, 1 / half_width), i.e.
      ``0.5 × min(half_width, 1 rad)`` radians at most: 0.5 rad in azimuth (cars and faces) and
      0.5 × 0.3054 = 0.153 rad (8.75°) in elevation -- what ``max_delta = delta_fraction = 0.5``
      reproduces for any range.
    * How the second camera stays inside the prior. By default (the PGGAN and StyleGAN configs) the
      delta of a limited range always points towards the range's centre, so the second camera never
      leaves it and no clipping is needed: ``mode="toward_center"`` (the second camera's angle is
      then denser towards the centre than the prior). With ``uniform_distribution: True`` (the
      DeepVoxels config) its direction is random and an angle that leaves the range is reflected at
      the end it crossed (``2 hi - a`` or ``2 lo - a``), which keeps the second camera's marginal
      uniform: ``mode="reflect"``. A full-circle azimuth moves either way; the official code leaves
      it unwrapped by default (angles are periodic) and reflects it at ±π with
      ``uniform_distribution``. nvs_jax wraps it into the range in both modes: the same camera as
      the unwrapped angle, and unlike the reflection it keeps the delta of pairs near ±π.
    * The official code recognises the full circle by ``half_width == 3.1415``; here any azimuth
      range spanning at least 2π - 1e-3 is the full circle [lo, lo + 2π).

    The official code names the angles by the axes of its y-up camera (x rotation = elevation,
    y rotation = azimuth); nvs_jax's world is z-up (`spherical_pose_jax`). The prior is symmetric,
    so the two parameterisations give the same distribution of views.

    Args:
      key: a ``jax.random`` key.
      batch: B, the number of pairs (static).
      azimuth_range: (lo, hi) radians, static; at most a full circle.
      elevation_range: (lo, hi) radians within [-π/2, π/2], static.
      max_delta: largest change of either angle in radians (>= 0).
      delta_fraction: largest change as a fraction of the angle's half-width, in [0, 1].
      mode: ``"toward_center"`` or ``"reflect"``, the rule for a limited range (see above).
      dtype: floating dtype of the angles.

    Returns:
      `CameraPair` of [B] arrays (azimuth1, elevation1, azimuth2, elevation2), every angle inside its
      range; |elevation2 - elevation1| <= bound and the circular distance of the azimuths <= bound.
    """
    if isinstance(batch, (bool, np.bool_)) or not isinstance(batch, (int, np.integer)) or batch < 0:
        raise ValueError(f"batch must be a non-negative int, got {batch!r}")
    if mode not in ("toward_center", "reflect"):
        raise ValueError(f"mode must be 'toward_center' or 'reflect', got {mode!r}")
    if not (np.isfinite(max_delta) and max_delta >= 0):
        raise ValueError(f"max_delta must be >= 0 (radians), got {max_delta}")
    if not 0.0 <= delta_fraction <= 1.0:
        # Above 1 a delta towards the centre could overshoot the far end of the range.
        raise ValueError(f"delta_fraction must be in [0, 1], got {delta_fraction}")
    if not jnp.issubdtype(dtype, jnp.floating):
        raise ValueError(f"dtype must be a floating dtype, got {dtype}")
    az_lo, az_hi = _check_angle_range(azimuth_range, "azimuth_range", None)
    el_lo, el_hi = _check_angle_range(elevation_range, "elevation_range", np.pi / 2)
    full = az_hi - az_lo >= 2 * np.pi - _FULL_CIRCLE_TOL
    if full:
        az_hi = az_lo + 2 * np.pi
    k_az, k_el, k_daz, k_del = jax.random.split(key, 4)
    angles = []
    for k1, k2, lo, hi, circle in ((k_az, k_daz, az_lo, az_hi, full), (k_el, k_del, el_lo, el_hi, False)):
        bound = min(float(max_delta), float(delta_fraction) * 0.5 * (hi - lo))
        a1 = jax.random.uniform(k1, (batch,), dtype, lo, hi)
        d = jax.random.uniform(k2, (batch,), dtype, -bound, bound)
        angles.append((a1, _second_angle(a1, d, lo, hi, circle, mode)))
    (az1, az2), (el1, el2) = angles
    return CameraPair(az1, el1, az2, el2)
