"""Camera conventions shared by every op, model and dataset in nvs_jax.

One meaning everywhere (see docs/architecture.md, "Conventions"):

* Camera frame is OpenCV: x right, y down, z forward. A pose is a camera-to-world 4x4 ``c2w``.
  ``tgt_from_src = w2c_tgt @ c2w_src`` maps points in the source camera frame to the target frame.
* Intrinsics are 3x3 in pixels; pixel (row i, column j) has its centre at (u = j, v = i).
  Projection: u = fx X / Z + cx, v = fy Y / Z + cy.
* Depth is z-depth in scene units, 0 meaning "no surface".
* The world is z-up: the northern hemisphere is z > 0 and `look_at`'s default ``up`` is +z.

Files written for other tools (nerfstudio / NeRF ``transforms.json``) use OpenGL camera axes and pixel
centres at +0.5; `opengl_to_opencv`, `opencv_to_opengl`, `intrinsics_to_file` and `intrinsics_from_file`
are the only places that convert.

Array functions (`project`, `unproject`, `transform_points`, ...) are pure ``jnp`` and batched over
leading axes. Validation (`check_intrinsics`, `check_pose`) runs on concrete values and is skipped for
tracers, so the array functions still ``jit``. `look_at` and `spherical_pose` and the pose samplers are
NumPy and take an explicit ``np.random.Generator``: they feed dataset generation, which is NumPy
throughout. `look_at_jax` and `spherical_pose_jax` are their ``jnp`` twins (batched, differentiable). RGBD-GAN's
camera prior, which draws camera pairs inside a train step, is `nvs_jax.rgbdgan_camera`.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from nvs_jax.checks import check_last as _check_last

__all__ = [
    "check_image_size",
    "check_intrinsics",
    "check_pose",
    "intrinsics_from_fov",
    "intrinsics_from_params",
    "intrinsics_to_file",
    "intrinsics_from_file",
    "scale_intrinsics",
    "project",
    "unproject",
    "pixel_grid",
    "unproject_depth",
    "transform_points",
    "invert_pose",
    "relative_transform",
    "look_at",
    "opengl_to_opencv",
    "opencv_to_opengl",
    "spherical_pose",
    "look_at_jax",
    "spherical_pose_jax",
    "sample_hemisphere",
    "sample_azimuth_circle",
    "perturb_pose",
    "spiral_path",
    "rotation_matrix",
]

_GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])


# --------------------------------------------------------------------------------------------------
# Validation


def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def check_intrinsics(intrinsics, name: str = "intrinsics") -> None:
    """Raise ``ValueError`` naming ``name`` unless ``intrinsics`` is a usable [..., 3, 3] matrix.

    Shape is always checked; values (finite, fx > 0, fy > 0, last row [0, 0, 1]) only when concrete.
    """
    shape = np.shape(intrinsics)
    if len(shape) < 2 or shape[-2:] != (3, 3):
        raise ValueError(f"{name} must have shape [..., 3, 3], got {shape}")
    if not _is_concrete(intrinsics):
        return
    k = np.asarray(intrinsics, dtype=np.float64)
    if not np.all(np.isfinite(k)):
        raise ValueError(f"{name} has non-finite entries: {k.tolist()}")
    if np.any(k[..., 0, 0] <= 0) or np.any(k[..., 1, 1] <= 0):
        raise ValueError(f"{name} must have positive focal lengths, got fx={k[..., 0, 0]}, fy={k[..., 1, 1]}")
    if not np.allclose(k[..., 2, :], [0.0, 0.0, 1.0]):
        raise ValueError(f"{name} must have last row [0, 0, 1], got {k[..., 2, :].tolist()}")
    if not np.allclose(k[..., 1, 0], 0.0):
        raise ValueError(f"{name} must have K[1, 0] = 0, got {k[..., 1, 0]}")


def check_pose(pose, name: str = "c2w", *, atol: float = 1e-4) -> None:
    """Raise ``ValueError`` naming ``name`` unless ``pose`` is a rigid [..., 4, 4] transform.

    Checks shape always; when concrete also finiteness, an orthonormal rotation with determinant +1,
    and a last row of [0, 0, 0, 1].
    """
    shape = np.shape(pose)
    if len(shape) < 2 or shape[-2:] != (4, 4):
        raise ValueError(f"{name} must have shape [..., 4, 4], got {shape}")
    if not _is_concrete(pose):
        return
    p = np.asarray(pose, dtype=np.float64)
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{name} has non-finite entries")
    r = p[..., :3, :3]
    err = np.abs(np.swapaxes(r, -1, -2) @ r - np.eye(3)).max() if r.size else 0.0
    if err > atol:
        raise ValueError(f"{name}'s rotation is not orthonormal (max |RᵀR - I| = {err:.3g})")
    if r.size and np.any(np.linalg.det(r) < 0):
        raise ValueError(f"{name}'s rotation has determinant -1 (a reflection, not a camera)")
    if not np.allclose(p[..., 3, :], [0.0, 0.0, 0.0, 1.0], atol=atol):
        raise ValueError(f"{name} must have last row [0, 0, 0, 1], got {p[..., 3, :].tolist()}")


def check_image_size(image_size) -> tuple[int, int]:
    """(H, W) as ints from ``image_size``; ``ValueError`` naming it unless two positive integers."""
    try:
        h, w = (int(s) for s in image_size)
    except (TypeError, ValueError):
        raise ValueError(f"image_size must be (H, W), got {image_size!r}") from None
    if h <= 0 or w <= 0:
        raise ValueError(f"image_size must be positive, got {(h, w)}")
    return h, w


# --------------------------------------------------------------------------------------------------
# Intrinsics


def intrinsics_from_params(fl_x: float, fl_y: float, cx: float, cy: float) -> np.ndarray:
    """[3, 3] float32 intrinsics from focal lengths and principal point, all in our pixel convention."""
    k = np.array([[fl_x, 0.0, cx], [0.0, fl_y, cy], [0.0, 0.0, 1.0]], dtype=np.float32)
    check_intrinsics(k)
    return k


def intrinsics_from_fov(fov_y_deg: float, image_size: Sequence[int], fov_x_deg: float | None = None) -> np.ndarray:
    """[3, 3] intrinsics of an ideal pinhole with the principal point at the image centre.

    ``fov_y_deg`` spans the full image height edge to edge (H pixels of width 1), so
    fy = (H / 2) / tan(fov_y / 2); square pixels unless ``fov_x_deg`` is given. The centre of an
    H x W image is at ((W - 1) / 2, (H - 1) / 2) because pixel centres are integers.
    """
    h, w = check_image_size(image_size)
    if not (0.0 < float(fov_y_deg) < 180.0):
        raise ValueError(f"fov_y_deg must be in (0, 180), got {fov_y_deg}")
    fy = 0.5 * h / np.tan(np.deg2rad(fov_y_deg) / 2.0)
    if fov_x_deg is None:
        fx = fy
    else:
        if not (0.0 < float(fov_x_deg) < 180.0):
            raise ValueError(f"fov_x_deg must be in (0, 180), got {fov_x_deg}")
        fx = 0.5 * w / np.tan(np.deg2rad(fov_x_deg) / 2.0)
    return intrinsics_from_params(fx, fy, (w - 1) / 2.0, (h - 1) / 2.0)


def intrinsics_to_file(intrinsics) -> dict[str, float]:
    """Our [3, 3] intrinsics as nerfstudio's ``fl_x fl_y cx cy`` (pixel centres at +0.5)."""
    check_intrinsics(intrinsics)
    k = np.asarray(intrinsics, dtype=np.float64)
    return {"fl_x": float(k[0, 0]), "fl_y": float(k[1, 1]), "cx": float(k[0, 2] + 0.5), "cy": float(k[1, 2] + 0.5)}


def intrinsics_from_file(fl_x: float, fl_y: float, cx: float, cy: float) -> np.ndarray:
    """Inverse of `intrinsics_to_file`: a file's ``cx, cy`` are ours + 0.5."""
    return intrinsics_from_params(fl_x, fl_y, cx - 0.5, cy - 0.5)


def scale_intrinsics(intrinsics, scale_x: float, scale_y: float | None = None):
    """Intrinsics of the same camera after resizing the image by ``scale`` (new size / old size).

    Pixel edges scale, pixel centres do not: u_new + 0.5 = s (u_old + 0.5), so fx' = s fx and
    cx' = s (cx + 0.5) - 0.5, i.e. K' = A K with A = [[sx, 0, (sx - 1) / 2], [0, sy, (sy - 1) / 2],
    [0, 0, 1]]. NumPy input is checked and gives float32 NumPy; a jax array (also inside ``jit``,
    batched [..., 3, 3]) gives a jax array of its dtype.
    """
    scale_y = scale_x if scale_y is None else scale_y
    a = np.array([[scale_x, 0.0, (scale_x - 1.0) / 2], [0.0, scale_y, (scale_y - 1.0) / 2], [0.0, 0.0, 1.0]])
    if isinstance(intrinsics, jax.Array):
        return jnp.asarray(a, intrinsics.dtype) @ intrinsics
    k = np.array(intrinsics, dtype=np.float64)
    check_intrinsics(k)
    return (a @ k).astype(np.float32)


# --------------------------------------------------------------------------------------------------
# Projection (pure jnp, batched over leading axes)


def project(points, intrinsics, *, eps: float = 1e-12):
    """Project camera-frame points to pixels.

    Args:
      points: [..., 3] in the camera frame (OpenCV).
      intrinsics: [3, 3] or [..., 3, 3] broadcastable against ``points``' leading axes.
      eps: |z| is clamped to at least eps in the divide, so z = 0 gives large but finite (u, v).

    Returns:
      uv: [..., 2] pixel coordinates (u = column, v = row, integer pixel centres).
      z:  [...] depth along the optical axis; callers decide what z <= near means.
    """
    _check_last(points, 3, "points")
    check_intrinsics(intrinsics)
    points = jnp.asarray(points)
    k = jnp.asarray(intrinsics, dtype=points.dtype)
    z = points[..., 2]
    safe_z = jnp.where(jnp.abs(z) < eps, jnp.where(z < 0, -eps, eps), z)
    x = points[..., 0] / safe_z
    y = points[..., 1] / safe_z
    u = k[..., 0, 0] * x + k[..., 0, 1] * y + k[..., 0, 2]
    v = k[..., 1, 1] * y + k[..., 1, 2]
    return jnp.stack([u, v], axis=-1), z


def unproject(uv, depth, intrinsics):
    """Inverse of `project`: pixels ``uv`` [..., 2] at z-depth ``depth`` [...] -> points [..., 3]."""
    _check_last(uv, 2, "uv")
    check_intrinsics(intrinsics)
    uv = jnp.asarray(uv)
    depth = jnp.asarray(depth, dtype=uv.dtype)
    if depth.shape != uv.shape[:-1]:
        raise ValueError(f"depth must have shape {uv.shape[:-1]} to match uv {uv.shape}, got {depth.shape}")
    k = jnp.asarray(intrinsics, dtype=uv.dtype)
    y = (uv[..., 1] - k[..., 1, 2]) / k[..., 1, 1]
    x = (uv[..., 0] - k[..., 0, 2] - k[..., 0, 1] * y) / k[..., 0, 0]
    return jnp.stack([x * depth, y * depth, depth], axis=-1)


def pixel_grid(image_size: Sequence[int], dtype=jnp.float32):
    """[H, W, 2] pixel centres (u = j, v = i) of an H x W image."""
    h, w = check_image_size(image_size)
    v, u = jnp.meshgrid(jnp.arange(h, dtype=dtype), jnp.arange(w, dtype=dtype), indexing="ij")
    return jnp.stack([u, v], axis=-1)


def unproject_depth(depth, intrinsics):
    """Camera-frame points [..., H, W, 3] of a depth map [..., H, W] (every pixel, depth 0 included)."""
    depth = jnp.asarray(depth)
    if depth.ndim < 2:
        raise ValueError(f"depth must have shape [..., H, W], got {depth.shape}")
    grid = pixel_grid(depth.shape[-2:], dtype=depth.dtype)
    grid = jnp.broadcast_to(grid, depth.shape + (2,))
    k = jnp.asarray(intrinsics, dtype=depth.dtype)
    if k.ndim > 2:  # batched intrinsics [..., 3, 3] -> [..., 1, 1, 3, 3] against [..., H, W]
        k = k[..., None, None, :, :]
    return unproject(grid, depth, k)


def transform_points(transform, points):
    """Apply a rigid transform ``R p + t`` to points, batched over leading axes.

    Args:
      transform: [4, 4] (one transform for every point) or [..., 4, 4] broadcastable against
        ``points``' leading axes (add unit axes yourself: a [B, 4, 4] against [B, H, W, 3] points is
        passed as ``transform[:, None, None]``). Cast to ``points``' dtype.
      points: [..., 3].

    Returns:
      [..., 3] in ``points``' dtype (NumPy input becomes a jax array).
    """
    _check_last(points, 3, "points")
    shape = np.shape(transform)
    if len(shape) < 2 or shape[-2:] != (4, 4):
        raise ValueError(f"transform must have shape [..., 4, 4], got {shape}")
    points = jnp.asarray(points)
    t = jnp.asarray(transform, dtype=points.dtype)
    if t.ndim == 2:
        # One transform for many points as a matrix product: its gradient with respect to the
        # transform is one contraction over the points, not a per-point [3, 3] outer product summed
        # afterwards. The translation gets explicit leading axes, since strict rank promotion rejects
        # adding a [3] vector to [..., 3] points.
        return jnp.matmul(points, t[:3, :3].T) + jnp.reshape(t[:3, 3], (1,) * (points.ndim - 1) + (3,))
    rotated = jnp.einsum("...ij,...j->...i", t[..., :3, :3], points)
    shift = t[..., :3, 3]
    return rotated + shift.reshape((1,) * (rotated.ndim - shift.ndim) + shift.shape)


def invert_pose(pose):
    """Inverse of a rigid [..., 4, 4] transform, using Rᵀ rather than a general inverse."""
    p = jnp.asarray(pose)
    r_t = jnp.swapaxes(p[..., :3, :3], -1, -2)
    t = -jnp.einsum("...ij,...j->...i", r_t, p[..., :3, 3])
    top = jnp.concatenate([r_t, t[..., None]], axis=-1)
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], p.dtype), p.shape[:-2] + (1, 4))
    return jnp.concatenate([top, bottom], axis=-2)


def relative_transform(c2w_src, c2w_tgt):
    """``tgt_from_src = w2c_tgt @ c2w_src``: source camera frame -> target camera frame."""
    check_pose(c2w_src, "c2w_src")
    check_pose(c2w_tgt, "c2w_tgt")
    return invert_pose(c2w_tgt) @ jnp.asarray(c2w_src)


# --------------------------------------------------------------------------------------------------
# Poses (NumPy: these build datasets)


def opengl_to_opencv(c2w_gl) -> np.ndarray:
    """Camera-to-world in OpenGL axes (x right, y up, z backward) -> OpenCV axes. The only converter."""
    check_pose(c2w_gl, "c2w_gl")
    return np.asarray(c2w_gl, dtype=np.float64) @ _GL_FROM_CV


def opencv_to_opengl(c2w_cv) -> np.ndarray:
    """Inverse of `opengl_to_opencv` (flipping y and z is its own inverse)."""
    check_pose(c2w_cv, "c2w_cv")
    return np.asarray(c2w_cv, dtype=np.float64) @ _GL_FROM_CV


def look_at(eye, target=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """OpenCV camera-to-world [4, 4] for a camera at ``eye`` whose +z axis points at ``target``.

    Image "up" (-y) is as close to ``up`` as possible. Raises ``ValueError`` when eye == target or the
    viewing direction is parallel to ``up``.
    """
    eye = np.asarray(eye, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    up = np.asarray(up, dtype=np.float64)
    for name, a in (("eye", eye), ("target", target), ("up", up)):
        if a.shape != (3,):
            raise ValueError(f"{name} must have shape [3], got {a.shape}")
    _check_look_at(eye, target, up)
    forward = target - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, down, forward, eye
    return c2w


def spherical_pose(azimuth, elevation, radius, target=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Camera at (azimuth, elevation) in radians on a sphere of ``radius`` around ``target``, looking at it.

    azimuth is measured in the xy plane from +x towards +y, elevation from the xy plane towards +z.
    """
    ca, sa, ce, se = np.cos(azimuth), np.sin(azimuth), np.cos(elevation), np.sin(elevation)
    eye = np.asarray(target, dtype=np.float64) + radius * np.array([ce * ca, ce * sa, se])
    if abs(se) > 1.0 - 1e-9:  # at a pole, any horizontal image-up works; pick a stable one
        up = (np.cos(azimuth + np.pi), np.sin(azimuth + np.pi), 0.0) if se > 0 else (ca, sa, 0.0)
    return look_at(eye, target, up)


# --------------------------------------------------------------------------------------------------
# Poses (jnp: trace under jit / vmap / grad, batched over leading axes)


def _float_dtype_of(x):
    """The floating dtype of ``x`` as jnp would store it; the default float for ints, lists and scalars."""
    dtype = jnp.asarray(x).dtype
    return dtype if jnp.issubdtype(dtype, jnp.floating) else jnp.result_type(float)


def _norm(v):
    """|v| over the last axis, keeping it: [..., 3] -> [..., 1]."""
    return jnp.sqrt(jnp.sum(jnp.square(v), axis=-1, keepdims=True))


def _pose_from_axes(right, down, forward, eye):
    """[..., 4, 4] camera-to-world with the given [..., 3] axis columns and centre."""
    top = jnp.stack([right, down, forward, eye], axis=-1)  # [..., 3, 4]
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], top.dtype), top.shape[:-2] + (1, 4))
    return jnp.concatenate([top, bottom], axis=-2)


def look_at_jax(eye, target=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0)):
    """`look_at` in ``jnp``: OpenCV camera-to-world poses that trace under ``jit``, ``vmap`` and ``grad``.

    Batched over leading axes: ``eye``, ``target`` and ``up`` are [..., 3] and broadcast against each
    other. Equal to `look_at` (to float rounding) wherever `look_at` is defined: +z points from
    ``eye`` at ``target`` and image up (-y) is as close to ``up`` as possible.

    Degenerate inputs -- eye == target, or a viewing direction parallel to ``up`` -- raise the same
    ``ValueError`` as `look_at` when the inputs are concrete. Under tracing they cannot raise, so
    they give a valid pose instead: eye == target looks along world +x (with zero gradient with
    respect to the inputs), and a direction parallel to ``up`` takes its right vector from the
    world axis least aligned with it. Values and gradients stay finite in both cases; near-parallel
    directions have large gradients, as the pose itself changes quickly there.

    Args:
      eye: [..., 3] camera centres in world coordinates.
      target: [..., 3] points the optical axes pass through.
      up: [..., 3] world directions that image up should follow (not necessarily unit length).

    Returns:
      [..., 4, 4] camera-to-world in ``eye``'s floating dtype (the default float for non-float input).
    """
    dtype = _float_dtype_of(eye)
    eye, target, up = (jnp.asarray(a, dtype) for a in (eye, target, up))
    for name, a in (("eye", eye), ("target", target), ("up", up)):
        _check_last(a, 3, name)
    lead = np.broadcast_shapes(eye.shape[:-1], target.shape[:-1], up.shape[:-1])
    eye, target, up = (jnp.broadcast_to(a, lead + (3,)) for a in (eye, target, up))
    if all(_is_concrete(a) for a in (eye, target, up)):
        _check_look_at(np.asarray(eye, np.float64), np.asarray(target, np.float64), np.asarray(up, np.float64))
    forward = target - eye
    # `look_at`'s thresholds. A degenerate input is replaced by a stand-in *before* any division
    # (the double-where pattern), so neither its value nor its gradient can become inf or NaN.
    coincide = jnp.sum(jnp.square(forward), axis=-1, keepdims=True) < 1e-24
    forward = jnp.where(coincide, jnp.array([1.0, 0.0, 0.0], dtype), forward)
    forward = forward / _norm(forward)
    right = jnp.cross(forward, up)
    # The fallback axis is the world axis least aligned with the viewing direction, so that its
    # cross product with it is never small (|forward x axis|² >= 2/3).
    parallel = jnp.sum(jnp.square(right), axis=-1, keepdims=True) < 1e-18
    axis = jax.nn.one_hot(jnp.argmin(jnp.abs(forward), axis=-1), 3, dtype=dtype)
    right = jnp.where(parallel, jnp.cross(forward, axis), right)
    # Mathematically a no-op; in float32 a near-parallel cross product is small and its rounding
    # error is not, so remove its component along the viewing direction before normalising: the
    # pose stays orthonormal to rounding however close to parallel the inputs are.
    right = right - jnp.sum(right * forward, axis=-1, keepdims=True) * forward
    right = right / _norm(right)
    down = jnp.cross(forward, right)
    return _pose_from_axes(right, down, forward, eye)


def _check_look_at(eye, target, up) -> None:
    """`look_at`'s checks on concrete [..., 3] arrays."""
    for name, a in (("eye", eye), ("target", target), ("up", up)):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name} has non-finite entries: {a.tolist()}")
    forward = target - eye
    n = np.linalg.norm(forward, axis=-1, keepdims=True)
    if np.any(n < 1e-12):
        raise ValueError("look_at: eye and target coincide")
    if np.any(np.linalg.norm(np.cross(forward / n, up), axis=-1) < 1e-9):
        raise ValueError("look_at: viewing direction is parallel to up; pass another up vector")


def spherical_pose_jax(azimuth, elevation, radius, target=(0.0, 0.0, 0.0)):
    """`spherical_pose` in ``jnp`` for the z-up world: a camera on a sphere looking at its centre.

    Batched over leading axes: ``azimuth``, ``elevation`` and ``radius`` are [...] and ``target``
    [..., 3], all broadcast against each other. Angles are in radians, as in `spherical_pose`:
    azimuth in the xy plane from +x towards +y, elevation from the xy plane towards +z, so the
    camera sits at ``target + radius (cos e cos a, cos e sin a, sin e)``.

    The axes are written in closed form, ``right = (-sin a, cos a, 0)``,
    ``down = (sin e cos a, sin e sin a, -cos e)``, ``forward = -(cos e cos a, cos e sin a, sin e)``,
    which is what `look_at` with up = +z gives for |e| < 90°. At the poles (e = ±90°, where up = +z
    is parallel to the viewing direction) the same formula is the limit from the equator side: at
    the north pole image up is ``-(cos a, sin a, 0)``, at the south pole ``(cos a, sin a, 0)`` --
    exactly the up vectors `spherical_pose` picks there. The pose is therefore smooth in both angles
    everywhere, poles included, and so are its gradients. Beyond the poles (|e| > 90°) the formula
    carries on over the top with the image upside down, where `spherical_pose` would flip it upright:
    keep elevation in [-90°, 90°] to match it.

    Args:
      azimuth, elevation: [...] radians.
      radius: [...] distance to ``target`` (> 0; checked when concrete).
      target: [..., 3] world point the cameras look at.

    Returns:
      [..., 4, 4] OpenCV camera-to-world in ``azimuth``'s floating dtype.
    """
    dtype = _float_dtype_of(azimuth)
    azimuth, elevation, radius = (jnp.asarray(a, dtype) for a in (azimuth, elevation, radius))
    target = jnp.asarray(target, dtype)
    _check_last(target, 3, "target")
    if _is_concrete(radius) and not np.all(np.asarray(radius) > 0):
        raise ValueError(f"radius must be > 0, got {np.asarray(radius).tolist()}")
    lead = np.broadcast_shapes(azimuth.shape, elevation.shape, radius.shape, target.shape[:-1])
    azimuth, elevation, radius = (jnp.broadcast_to(a, lead) for a in (azimuth, elevation, radius))
    target = jnp.broadcast_to(target, lead + (3,))
    ca, sa, ce, se = jnp.cos(azimuth), jnp.sin(azimuth), jnp.cos(elevation), jnp.sin(elevation)
    zero = jnp.zeros_like(ca)
    outward = jnp.stack([ce * ca, ce * sa, se], axis=-1)
    right = jnp.stack([-sa, ca, zero], axis=-1)
    down = jnp.stack([se * ca, se * sa, -ce], axis=-1)
    return _pose_from_axes(right, down, -outward, target + radius[..., None] * outward)


def _rng(rng) -> np.random.Generator:
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    return rng


def sample_hemisphere(n: int, *, radius: float, rng: np.random.Generator, min_elevation_deg: float = 0.0,
                      max_elevation_deg: float = 90.0, target=(0.0, 0.0, 0.0)) -> np.ndarray:
    """[n, 4, 4] OpenCV poses uniform in area on the northern hemisphere (z > 0), looking at ``target``.

    Elevation is limited to [min_elevation_deg, max_elevation_deg]; uniform area means sin(elevation)
    is uniform on that range.
    """
    rng = _rng(rng)
    if not 0.0 <= min_elevation_deg < max_elevation_deg <= 90.0:
        raise ValueError(f"need 0 <= min_elevation_deg < max_elevation_deg <= 90, got "
                         f"{min_elevation_deg}, {max_elevation_deg}")
    az = rng.uniform(0.0, 2 * np.pi, n)
    s = rng.uniform(np.sin(np.deg2rad(min_elevation_deg)), np.sin(np.deg2rad(max_elevation_deg)), n)
    el = np.arcsin(s)
    return np.stack([spherical_pose(a, e, radius, target) for a, e in zip(az, el)]) if n else np.zeros((0, 4, 4))


def sample_azimuth_circle(n: int, *, radius: float, rng: np.random.Generator, max_elevation_deg: float = 17.5,
                          target=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """RGBD-GAN's camera distribution: azimuth uniform on the full circle, elevation uniform in ±max.

    Returns (poses [n, 4, 4], angles [n, 2] = (azimuth, elevation) in radians).
    """
    rng = _rng(rng)
    if not 0.0 <= max_elevation_deg < 90.0:
        raise ValueError(f"max_elevation_deg must be in [0, 90), got {max_elevation_deg}")
    az = rng.uniform(-np.pi, np.pi, n)
    el = rng.uniform(-np.deg2rad(max_elevation_deg), np.deg2rad(max_elevation_deg), n)
    poses = np.stack([spherical_pose(a, e, radius, target) for a, e in zip(az, el)]) if n else np.zeros((0, 4, 4))
    return poses, np.stack([az, el], axis=-1)


def rotation_matrix(angles) -> np.ndarray:
    """[3, 3] rotation R = Rz(c) @ Ry(b) @ Rx(a) for ``angles`` = (a, b, c) in radians."""
    a, b, c = (float(x) for x in angles)
    rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    rz = np.array([[np.cos(c), -np.sin(c), 0], [np.sin(c), np.cos(c), 0], [0, 0, 1]])
    return rz @ ry @ rx


def perturb_pose(c2w, *, rng: np.random.Generator, max_angle_deg: float = 20.0,
                 max_translation: float = 0.32) -> np.ndarray:
    """A new camera near ``c2w``: rotated by up to ±max_angle_deg about each of its own axes and moved
    by up to ±max_translation along each of them (SynSin's Habitat protocol, Sec. 4.1)."""
    rng = _rng(rng)
    check_pose(c2w, "c2w")
    c2w = np.asarray(c2w, dtype=np.float64)
    angles = np.deg2rad(rng.uniform(-max_angle_deg, max_angle_deg, 3))
    delta = np.eye(4)
    delta[:3, :3] = rotation_matrix(angles)
    delta[:3, 3] = rng.uniform(-max_translation, max_translation, 3)
    return c2w @ delta  # delta is expressed in the camera's own frame


def spiral_path(n: int, *, radius: float, min_elevation_deg: float = 15.0, max_elevation_deg: float = 60.0,
                turns: float = 2.0, target=(0.0, 0.0, 0.0)) -> np.ndarray:
    """[n, 4, 4] smooth spiral over the northern hemisphere: ``turns`` full azimuth turns while the
    elevation rises from min to max and back, for novel-view sequences."""
    t = np.linspace(0.0, 1.0, n, endpoint=False)
    az = 2 * np.pi * turns * t
    el = np.deg2rad(min_elevation_deg + (max_elevation_deg - min_elevation_deg) * 0.5 * (1 - np.cos(2 * np.pi * t)))
    return np.stack([spherical_pose(a, e, radius, target) for a, e in zip(az, el)]) if n else np.zeros((0, 4, 4))
