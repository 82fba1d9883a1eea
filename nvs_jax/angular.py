"""Angular gap of held-out views to the training views, and results binned by it.

A held-out view's *gap* is the angle between its viewing direction (the camera's +z axis, OpenCV) and that of
the nearest training view — the quantity that decides how far a nearest-neighbour image must be moved, and
that DeepVoxels' dense 479-view sets keep small (median ~3° at 512²). For cameras that look at one point,
as the ``object`` family's do, it is also the angle between the camera positions seen from that point.

NumPy only (host-side analysis of committed records); unbatched over the pose sets.
"""

from __future__ import annotations

import numpy as np

__all__ = ["view_directions", "angular_gap", "gap_bins", "bin_labels"]


def view_directions(c2w) -> np.ndarray:
    """[V, 3] unit viewing directions (camera +z axis in world) of poses ``c2w`` [V, 4, 4] (or [V, 3, 4])."""
    c2w = np.asarray(c2w, np.float64)
    if c2w.ndim != 3 or c2w.shape[1:] not in ((4, 4), (3, 4)):
        raise ValueError(f"c2w must be [V, 4, 4] camera-to-world poses, got shape {c2w.shape}")
    z = c2w[:, :3, 2]
    n = np.linalg.norm(z, axis=-1, keepdims=True)
    if not np.all(np.isfinite(z)) or np.any(n < 1e-12):
        raise ValueError("c2w has a non-finite or zero viewing direction")
    return z / n


def angular_gap(query_c2w, train_c2w) -> tuple[np.ndarray, np.ndarray]:
    """Each query view's angle to the nearest training view by viewing direction.

    query_c2w: [Q, 4, 4]; train_c2w: [V, 4, 4] (V >= 1). Returns ``(gap_deg [Q], nearest [Q] int)``: the
    smallest angle in degrees and the training index that attains it (ties: the lower index, as
    `nvs_jax.deepvoxels.nearest_views`).
    """
    q, t = view_directions(query_c2w), view_directions(train_c2w)
    if len(t) == 0:
        raise ValueError("train_c2w holds no views")
    cos = np.clip(q @ t.T, -1.0, 1.0)  # [Q, V]
    nearest = np.argmax(cos, axis=1)  # first maximum: the lower index on ties
    # arccos loses precision near 0°; the chord length gives the small angles exactly
    chord = np.linalg.norm(q - t[nearest], axis=-1)
    gap = np.degrees(2.0 * np.arcsin(np.clip(chord / 2.0, 0.0, 1.0)))
    return gap, nearest.astype(np.int64)


def gap_bins(gap_deg, edges) -> np.ndarray:
    """[Q] int bin of each gap for bin ``edges`` [E + 1] (increasing; the last may be ``inf``): bin b holds
    ``edges[b] <= gap < edges[b + 1]``; -1 where a gap lies outside every bin."""
    g = np.asarray(gap_deg, np.float64)
    e = np.asarray(edges, np.float64)
    if e.ndim != 1 or e.size < 2 or not np.all(np.diff(e) > 0) or np.isnan(e).any():
        raise ValueError(f"edges must be at least two increasing numbers, got {edges!r}")
    b = np.searchsorted(e, g, side="right") - 1
    return np.where((b >= 0) & (b < e.size - 1) & np.isfinite(g), b, -1).astype(np.int64)


def bin_labels(edges) -> list[str]:
    """``["0–5°", "5–10°", ..., "≥ 25°"]`` for bin ``edges``."""
    e = list(edges)
    return [f"≥ {e[i]:g}°" if not np.isfinite(e[i + 1]) else f"{e[i]:g}–{e[i + 1]:g}°" for i in range(len(e) - 1)]
