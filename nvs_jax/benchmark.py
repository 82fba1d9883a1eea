"""The cross-model benchmark's task: a novel view of an unseen car from posed source views.

The data is the ``orbit`` split of a ``category`` dataset (`nvs_jax.data.generate` with ``orbit``):
held-out instances, each seen from ``A`` equally spaced azimuths (a random phase per instance) at each
of ``E`` elevations inside the training prior, with exact depth. An instance's frames are contiguous,
elevation-major: orbit view ``v = e·A + a``. Of each instance, ``sources`` views are given — equally
spaced azimuths on the first elevation ring (`source_views`) — and every other view is a target.

A target's *offset* is the angle (degrees) between its camera direction and the nearest source's, seen
from the orbit centre (`angular_offset`); results are binned by it (`OFFSET_EDGES`, right-closed bins
labelled by `OFFSET_LABELS`). Every model and reference is scored on the same targets by one function
(`score_views`): PSNR and SSIM over the image and over the object's pixels (the target's ground-truth
depth > 0), and depth AbsRel on the object's pixels, raw and median-scaled (RGBD-GAN's depth has no
fixed unit). `self_consistency` is the shared RGBD warp loss (`nvs_jax.render.warp.rgbd_consistency_loss`)
between a model's own renders of neighbouring orbit views, against the same for the ground truth.

Pure host-side functions over NumPy arrays and `nvs_jax.data.Dataset` values; the models' code is not
imported here.
"""

from __future__ import annotations

import dataclasses

import numpy as np

__all__ = ["OFFSET_EDGES", "OFFSET_LABELS", "OrbitTask", "view_direction", "angular_offset", "offset_bins",
           "source_views", "orbit_layout", "orbit_task", "instance_views", "first_views", "score_views",
           "self_consistency", "by_offset"]

# right-closed bins of the offset (degrees): (0, 22.5], (22.5, 45], ... labelled by their typical offset
OFFSET_EDGES = (0.0, 22.5, 45.0, 75.0, 105.0, 157.5, 180.0)
OFFSET_LABELS = (15, 30, 60, 90, 135, 180)


def view_direction(c2w) -> np.ndarray:
    """Unit vectors [..., 3] from the world origin (the orbit centre) to each camera centre."""
    c = np.asarray(c2w, np.float64)[..., :3, 3]
    n = np.linalg.norm(c, axis=-1, keepdims=True)
    if np.any(n <= 0):
        raise ValueError("c2w: a camera sits at the orbit centre; its direction is undefined")
    return c / n


def angular_offset(c2w_a, c2w_b) -> np.ndarray:
    """Angle (degrees, in [0, 180]) between the directions of cameras ``c2w_a`` and ``c2w_b`` (broadcast)."""
    cos = np.sum(view_direction(c2w_a) * view_direction(c2w_b), axis=-1)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def offset_bins(offsets, edges=OFFSET_EDGES) -> np.ndarray:
    """The bin of each offset: i for ``edges[i] < offset <= edges[i + 1]`` (an offset of exactly
    ``edges[0]`` falls in bin 0); ValueError for an offset outside [edges[0], edges[-1]]."""
    off = np.asarray(offsets, np.float64)
    e = np.asarray(edges, np.float64)
    if np.any(~np.isfinite(off)) or np.any(off < e[0]) or np.any(off > e[-1] + 1e-9):
        raise ValueError(f"offsets must lie in [{e[0]}, {e[-1]}] degrees, got {off.min()}..{off.max()}")
    return np.clip(np.searchsorted(e, off - 1e-9, side="left") - 1, 0, len(e) - 2).astype(np.int64)


def source_views(sources: int, azimuths: int) -> tuple[int, ...]:
    """The orbit views given as sources: ``sources`` equally spaced azimuths of the first elevation ring
    (views 0, A/n, 2A/n, ...)."""
    if sources < 1 or azimuths % sources:
        raise ValueError(f"sources must be >= 1 and divide the orbit's {azimuths} azimuths, got {sources}")
    return tuple(range(0, azimuths, azimuths // sources))


def orbit_layout(ds) -> tuple[int, int, int]:
    """(instances, azimuths, elevations) of an orbit split, checked against its frames."""
    req = ds.meta.get("request", {})
    a, e = int(req.get("orbit_azimuths", 12)), int(req.get("orbit_elevations", 2))
    v = len(ds.images)
    if ds.meta.get("split") not in (None, "orbit") or v % (a * e):
        raise ValueError(f"ds: not an orbit split of {a} x {e} views per instance ({v} frames, split "
                         f"{ds.meta.get('split')!r})")
    n = v // (a * e)
    scene = np.asarray(ds.scene).reshape(n, a * e)
    if np.any(scene != scene[:, :1]) or len(np.unique(scene[:, 0])) != n:
        raise ValueError("ds: an orbit split's instances must be contiguous blocks of their views")
    return n, a, e


@dataclasses.dataclass(frozen=True)
class OrbitTask:
    """The scored (source, target) pairs of the benchmark.

    pairs:     a `Dataset` of the orbit frames with ``pairs`` [P, 2] (nearest source, target) frame
               indices: what a pair model (SynSin) and the references read.
    instance:  [P] instance number (0 .. n−1, in orbit order) of each pair: the cluster.
    target_view, source_view: [P] orbit view numbers; offset: [P] degrees to the nearest source;
    bin:       [P] `offset_bins` of the offset.
    sources:   the orbit views given as sources; instances: the orbit instances scored.
    azimuths:  A, the orbit's azimuths per ring.
    offset_first, bin_first: [P] the offset from view 0 (the 1-source task's source) and its bin.
    """

    pairs: object
    instance: np.ndarray
    target_view: np.ndarray
    source_view: np.ndarray
    offset: np.ndarray
    bin: np.ndarray
    sources: tuple[int, ...]
    instances: tuple[int, ...]
    azimuths: int
    offset_first: np.ndarray
    bin_first: np.ndarray


def orbit_task(ds, sources: int = 1, instances=None, *, held: int | None = None) -> OrbitTask:
    """The task on orbit split ``ds``: for each instance in ``instances`` (default all), every view that
    is not a source is a target, paired with its nearest source (`angular_offset`, ties to the first).
    ``held``: the views of that many sources (`source_views`) are never targets either, so that tasks
    with 1 and with ``held`` sources score the same targets (default: ``sources``). ``offset_first``:
    each target's offset from view 0, the one source of the 1-source task."""
    n, a, e = orbit_layout(ds)
    src = source_views(sources, a)
    held = sources if held is None else held
    skip = set(source_views(held, a)) | set(src)
    chosen = tuple(range(n)) if instances is None else tuple(int(i) for i in instances)
    if not chosen or any(not 0 <= i < n for i in chosen) or len(set(chosen)) != len(chosen):
        raise ValueError(f"instances must be distinct numbers in [0, {n}), got {instances}")
    rows = []
    for i in chosen:
        base = i * a * e
        c2w = ds.c2w[base:base + a * e]
        for v in range(a * e):
            if v in skip:
                continue
            off = angular_offset(c2w[v][None], c2w[list(src)])
            j = int(np.argmin(off))
            rows.append((i, v, src[j], float(off[j]), base + src[j], base + v, float(angular_offset(c2w[v], c2w[0]))))
    r = np.array(rows, dtype=np.float64)
    pair_ds = dataclasses.replace(ds, pairs=r[:, 4:6].astype(np.int32),
                                  meta={**ds.meta, "benchmark_sources": list(src)})
    offset = r[:, 3]
    return OrbitTask(pair_ds, r[:, 0].astype(np.int64), r[:, 1].astype(np.int64), r[:, 2].astype(np.int64), offset,
                     offset_bins(offset), src, chosen, a, r[:, 6], offset_bins(r[:, 6]))


def _frames(ds, idx, meta):
    idx = np.asarray(idx, np.int64)
    return dataclasses.replace(ds, images=ds.images[idx], depths=None if ds.depths is None else ds.depths[idx],
                               intrinsics=ds.intrinsics[idx], c2w=ds.c2w[idx], scene=ds.scene[idx], pairs=None,
                               meta=meta)


def instance_views(ds, instance: int, views) -> object:
    """Orbit views ``views`` of orbit instance ``instance`` as a one-scene dataset (family ``object``):
    what a per-scene model (DeepVoxels) is fitted on or renders."""
    n, a, e = orbit_layout(ds)
    if not 0 <= instance < n:
        raise ValueError(f"instance must be in [0, {n}), got {instance}")
    views = [int(v) for v in views]
    if not views or any(not 0 <= v < a * e for v in views):
        raise ValueError(f"views must be orbit views in [0, {a * e}), got {views}")
    idx = [instance * a * e + v for v in views]
    meta = {**ds.meta, "family": "object", "derived_from": "category orbit", "instance": int(ds.scene[idx[0]]),
            "orbit_views": views}
    return _frames(ds, idx, meta)


def first_views(ds) -> object:
    """The single-view training set inside a multi-view ``category`` split: view 0 of every instance
    (the frames are view-major, so those are the first ``instances`` frames), without pairs — the
    images a GAN trained on one view per instance sees."""
    inst = np.unique(ds.scene)
    k = len(inst)
    if len(ds.images) % k or not np.array_equal(np.sort(ds.scene[:k]), inst):
        raise ValueError("ds: not a view-major multi-view category split")
    meta = {**ds.meta, "views_per_instance": 1, "derived_from": "view 0 of each instance"}
    meta.pop("pair_azimuth_deg", None)
    return _frames(ds, np.arange(k), meta)


def score_views(image, depth, target_image, target_depth) -> dict[str, np.ndarray]:
    """Per-view scores [P] of predictions against targets (images [P, H, W, 3] in [0, 1], depths
    [P, H, W] with 0 = no surface): ``psnr``, ``ssim`` (the image), ``psnr_obj``, ``ssim_obj`` (the
    object's pixels: target depth > 0; SSIM from the full-image map, averaged over them), and with a
    predicted ``depth``, ``abs_rel`` and ``abs_rel_med`` (per-view median scaling) on the object's pixels."""
    import jax.numpy as jnp

    from nvs_jax.metrics import depth_errors, image_metrics

    image = np.clip(np.asarray(image, np.float32), 0.0, 1.0)
    target_image = np.asarray(target_image, np.float32)
    if image.shape != target_image.shape or image.ndim != 4:
        raise ValueError(f"image {image.shape} and target_image {target_image.shape} must be equal [P, H, W, 3]")
    obj = np.asarray(target_depth) > 0
    m = image_metrics(jnp.asarray(image), jnp.asarray(target_image), jnp.asarray(obj))
    out = {"psnr": m["psnr"], "ssim": m["ssim"], "psnr_obj": m["psnr_vis"], "ssim_obj": m["ssim_vis"]}
    if depth is not None:
        d = jnp.asarray(np.asarray(depth, np.float32))
        t = jnp.asarray(np.asarray(target_depth, np.float32))
        out["abs_rel"] = depth_errors(d, t).abs_rel
        out["abs_rel_med"] = depth_errors(d, t, median_scaling=True).abs_rel
    return {k: np.asarray(v, np.float64) for k, v in out.items()}


def self_consistency(task: OrbitTask, image, depth, intrinsics, c2w) -> np.ndarray:
    """Per target [P]: the RGBD warp loss (`nvs_jax.render.warp.rgbd_consistency_loss`, both directions,
    occlusion-aware, means over valid pixels) between the rendered RGBD of the target and of the next
    azimuth on its ring (the same instance), when that view is a target too; NaN otherwise. ``image``
    [P, H, W, 3], ``depth`` [P, H, W] (0 = no surface), ``intrinsics`` [P, 3, 3], ``c2w`` [P, 4, 4], in
    the task's pair order. With the targets' ground truth it is the level a perfect model scores."""
    import jax
    import jax.numpy as jnp

    from nvs_jax.render.warp import rgbd_consistency_loss

    at = {(int(i), int(v)): p for p, (i, v) in enumerate(zip(task.instance, task.target_view))}
    a = task.azimuths
    first, second = [], []
    for p, (i, v) in enumerate(zip(task.instance, task.target_view)):
        ring, az = divmod(int(v), a)
        q = at.get((int(i), ring * a + (az + 1) % a))
        if q is not None:
            first.append(p)
            second.append(q)
    out = np.full(len(task.instance), np.nan)
    if not first:
        return out
    f, s = np.array(first), np.array(second)
    loss = jax.jit(jax.vmap(lambda r1, d1, r2, d2, k, c1, c2: rgbd_consistency_loss(r1, d1, r2, d2, k, c1, c2)))
    arr = lambda x, i: jnp.asarray(np.asarray(x, np.float32)[i])  # noqa: E731
    vals = loss(arr(image, f), arr(depth, f), arr(image, s), arr(depth, s), arr(intrinsics, f), arr(c2w, f),
                arr(c2w, s))
    out[f] = np.asarray(vals, np.float64)
    return out


def by_offset(values, bins, clusters, num_bins: int = len(OFFSET_LABELS)) -> np.ndarray:
    """[num_bins, n_clusters] mean of ``values`` per offset bin and cluster (NaN where a cluster has no
    value in a bin): the per-instance curves the offset findings resample."""
    values, bins, clusters = np.asarray(values, np.float64), np.asarray(bins), np.asarray(clusters)
    ids = np.unique(clusters)
    out = np.full((num_bins, len(ids)), np.nan)
    for b in range(num_bins):
        for j, c in enumerate(ids):
            sel = (bins == b) & (clusters == c) & np.isfinite(values)
            if sel.any():
                out[b, j] = values[sel].mean()
    return out
