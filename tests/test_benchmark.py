"""The cross-model benchmark's task (`nvs_jax.benchmark`): offsets and their bins against NumPy loops,
the sources and targets of the orbit task, the per-view scores against loops over pixels, the RGBD
self-consistency, the one-view training set of the GAN, and a smoke run of the whole benchmark spec."""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from nvs_jax import benchmark as bm
from nvs_jax import camera
from nvs_jax.data import generate, get_batch, load_dataset

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """2 views of each of 4 train, 1 val, 1 test car and 2 orbit cars (12 × 2 views), 16²."""
    return generate("category", tmp_path_factory.mktemp("bm") / "ds", size=16, scenes=5, views=2, seed=3, orbit=2,
                    progress=False)


@pytest.fixture(scope="module")
def orbit(data):
    return load_dataset(data, "orbit")


def _offset_loop(c2w_a, c2w_b):
    """Degrees between the directions of two cameras, from their azimuth and elevation (law of cosines)."""
    out = []
    for a, b in zip(c2w_a, c2w_b):
        ca, cb = np.asarray(a[:3, 3], np.float64), np.asarray(b[:3, 3], np.float64)
        az_a, az_b = np.arctan2(ca[1], ca[0]), np.arctan2(cb[1], cb[0])
        el_a, el_b = np.arcsin(ca[2] / np.linalg.norm(ca)), np.arcsin(cb[2] / np.linalg.norm(cb))
        cos = np.sin(el_a) * np.sin(el_b) + np.cos(el_a) * np.cos(el_b) * np.cos(az_a - az_b)
        out.append(np.degrees(np.arccos(min(1.0, max(-1.0, cos)))))
    return np.array(out)


def test_angular_offset_matches_the_spherical_law_of_cosines():
    rng = np.random.default_rng(0)
    az, el = rng.uniform(-np.pi, np.pi, (2, 50)), rng.uniform(-1.2, 1.2, (2, 50))
    dist = rng.uniform(0.5, 3.0, (2, 50))
    a = np.stack([camera.spherical_pose(float(x), float(y), float(r)) for x, y, r in zip(az[0], el[0], dist[0])])
    b = np.stack([camera.spherical_pose(float(x), float(y), float(r)) for x, y, r in zip(az[1], el[1], dist[1])])
    np.testing.assert_allclose(bm.angular_offset(a, b), _offset_loop(a, b), atol=1e-6)
    np.testing.assert_allclose(bm.angular_offset(a, a), 0.0, atol=1e-4)
    with pytest.raises(ValueError, match="c2w"):
        bm.view_direction(np.eye(4))


def test_offset_bins_match_a_loop_over_the_edges():
    rng = np.random.default_rng(1)
    edges = bm.OFFSET_EDGES
    off = np.concatenate([rng.uniform(0, 180, 500), np.array(edges)])  # every edge itself too
    want = []
    for o in off:
        b = 0
        for i in range(len(edges) - 1):
            if edges[i] < o <= edges[i + 1]:
                b = i
        want.append(b)  # 0 itself belongs to the first bin
    np.testing.assert_array_equal(bm.offset_bins(off), want)
    for bad in (-1.0, 180.5, np.nan):
        with pytest.raises(ValueError, match="offsets"):
            bm.offset_bins([10.0, bad])


def test_orbit_task_sources_targets_and_nearest_source(orbit):
    n, a, e = bm.orbit_layout(orbit)
    assert (n, a, e) == (2, 12, 2)
    one, three = bm.orbit_task(orbit, 1, held=3), bm.orbit_task(orbit, 3)
    assert one.sources == (0,) and three.sources == (0, 4, 8)
    # the same targets whatever the sources, none of them a source of the 3-source layout
    np.testing.assert_array_equal(one.pairs.pairs[:, 1], three.pairs.pairs[:, 1])
    assert len(one.instance) == n * (a * e - 3)
    assert not set(one.target_view) & {0, 4, 8}
    np.testing.assert_array_equal(one.instance, np.repeat(np.arange(n), a * e - 3))  # contiguous clusters
    for t in (one, three):
        for p, (i, v) in enumerate(zip(t.instance, t.target_view)):
            base = i * a * e
            offs = [_offset_loop(orbit.c2w[[base + v]], orbit.c2w[[base + s]])[0] for s in t.sources]
            assert t.source_view[p] == t.sources[int(np.argmin(offs))]
            assert t.pairs.pairs[p, 0] == base + t.source_view[p]
            np.testing.assert_allclose(t.offset[p], min(offs), atol=1e-5)
            np.testing.assert_allclose(t.offset_first[p], offs[0], atol=1e-5)
    assert three.offset.max() < 65 < one.offset.max()  # three sources 120° apart: no target beyond ~62°
    np.testing.assert_array_equal(one.offset, one.offset_first)
    with pytest.raises(ValueError, match="sources"):
        bm.orbit_task(orbit, 5)
    with pytest.raises(ValueError, match="instances"):
        bm.orbit_task(orbit, 1, instances=[2])
    with pytest.raises(ValueError, match="orbit split"):
        bm.orbit_layout(load_dataset(orbit.meta["dataset_root"], "train"))


def test_instance_views_and_first_views(data, orbit):
    one = bm.instance_views(orbit, 1, [0, 4, 8])
    assert one.family == "object" and one.pairs is None and len(np.unique(one.scene)) == 1
    np.testing.assert_array_equal(one.images, orbit.images[[24, 28, 32]])
    train = load_dataset(data, "train")
    assert train.pairs is not None
    first = bm.first_views(train)
    k = len(np.unique(train.scene))
    assert first.pairs is None and len(first.images) == k
    np.testing.assert_array_equal(first.images, train.images[:k])
    assert sorted(first.scene) == sorted(np.unique(train.scene))
    from nvs_jax import models

    spec = models.get("rgbdgan_stylegan")
    cfg = spec.presets["smoke"][1]
    with pytest.raises(ValueError, match="pairs"):
        spec.batch(cfg, train, np.arange(2), rng=np.random.default_rng(0))
    spec.batch(cfg, first, np.arange(2), rng=np.random.default_rng(0))  # the GAN reads the one-view set
    with pytest.raises(ValueError, match="views"):
        bm.instance_views(orbit, 0, [24])


def test_score_views_match_loops_over_pixels(orbit):
    t = bm.orbit_task(orbit, 1)
    b = get_batch(t.pairs, np.arange(6))
    rng = np.random.default_rng(2)
    pred = np.clip(b["tgt_image"] + rng.normal(0, 0.1, b["tgt_image"].shape), 0, 1).astype(np.float32)
    depth = (b["tgt_depth"] * rng.uniform(0.8, 1.3, b["tgt_depth"].shape)).astype(np.float32)
    s = bm.score_views(pred, depth, b["tgt_image"], b["tgt_depth"])
    for p in range(6):
        obj = b["tgt_depth"][p] > 0
        se = [(pred[p][y, x] - b["tgt_image"][p][y, x]) ** 2 for y in range(16) for x in range(16) if obj[y, x]]
        mse = np.mean(np.concatenate(se))
        np.testing.assert_allclose(s["psnr_obj"][p], 10 * np.log10(1 / mse), rtol=1e-5)
        np.testing.assert_allclose(s["psnr"][p], 10 * np.log10(1 / np.mean((pred[p] - b["tgt_image"][p]) ** 2)),
                                   rtol=1e-5)
        rel = [abs(depth[p][y, x] - b["tgt_depth"][p][y, x]) / b["tgt_depth"][p][y, x]
               for y in range(16) for x in range(16) if obj[y, x]]
        np.testing.assert_allclose(s["abs_rel"][p], np.mean(rel), rtol=1e-5)
    perfect = bm.score_views(b["tgt_image"], b["tgt_depth"], b["tgt_image"], b["tgt_depth"])
    assert np.all(perfect["abs_rel"] == 0) and np.all(np.isinf(perfect["psnr_obj"]))
    assert "abs_rel" not in bm.score_views(pred, None, b["tgt_image"], b["tgt_depth"])
    with pytest.raises(ValueError, match="image"):
        bm.score_views(pred[:2], None, b["tgt_image"], b["tgt_depth"])


def test_self_consistency_prefers_the_true_rgbd(orbit):
    t = bm.orbit_task(orbit, 1)
    b = get_batch(t.pairs, np.arange(len(t.pairs)))
    gt = bm.self_consistency(t, b["tgt_image"], b["tgt_depth"], b["intrinsics"], b["tgt_c2w"])
    # the next azimuth after view 11 (ring 0) is view 0, a source: no pair there
    last = (t.target_view == 11)
    assert np.all(np.isnan(gt[last])) and np.all(np.isfinite(gt[~last]))
    flat = np.where(b["tgt_depth"] > 0, np.float32(np.median(b["tgt_depth"][b["tgt_depth"] > 0])), 0.0)
    wrong = bm.self_consistency(t, b["tgt_image"], flat, b["intrinsics"], b["tgt_c2w"])
    assert np.nanmean(gt) < np.nanmean(wrong)
    swapped = bm.self_consistency(t, b["tgt_image"][::-1], b["tgt_depth"][::-1], b["intrinsics"], b["tgt_c2w"])
    assert np.nanmean(gt) < np.nanmean(swapped)


def test_by_offset_matches_a_loop():
    rng = np.random.default_rng(4)
    v, bins, cl = rng.normal(size=60), rng.integers(0, 6, 60), rng.integers(0, 3, 60)
    v[::7] = np.nan
    got = bm.by_offset(v, bins, cl)
    for b in range(6):
        for c in range(3):
            sel = [x for x, bb, cc in zip(v, bins, cl) if bb == b and cc == c and np.isfinite(x)]
            if sel:
                np.testing.assert_allclose(got[b, c], np.mean(sel))
            else:
                assert np.isnan(got[b, c])


def _spec():
    from nvs_jax import experiment as ex

    return ex.load_module(ROOT / "experiments/compare/experiment.py")


def test_the_whole_benchmark_runs_at_smoke_size(tmp_path):
    from nvs_jax import experiment as ex

    mod = _spec()
    e = mod.smoke(tmp_path)
    ex.run(e)
    out = ex.report(e)
    res = Path(e.out)
    for f in ("results.md", "findings.json", "grid.png", "offsets.png", "offsets.json", "cost_error.png"):
        assert (res / f).is_file(), f
    recs = ex.load_records(e)
    names = {r.name for r in e.rows} | {r.name for r in e.references}
    assert {n for (_, n) in recs} == names
    targets = None
    for (_, name), rs in recs.items():
        pe = rs[0]["per_example_values"]
        idx = np.asarray(pe["index"])
        targets = idx if targets is None else targets
        np.testing.assert_array_equal(idx, targets)  # every row on the same targets
        if name != "ref_gt_rgbd":
            assert np.isfinite(np.asarray(pe["psnr_obj"])).all(), name
            binned = np.stack([np.asarray(pe[f"psnr_obj_b{o}"]) for o in bm.OFFSET_LABELS])
            assert (np.isfinite(binned).sum(0) == 1).all(), name  # each target in exactly one bin
    for name in ("synsin", "deepvoxels_src1", "rgbdgan"):
        assert np.isfinite(np.asarray(recs[(e.tasks[0].name, name)][0]["per_example_values"]["abs_rel"])).all()
    gan = recs[(e.tasks[0].name, "rgbdgan")][0]
    assert gan["inversion_seconds_per_car"] > 0 and np.isfinite(gan["per_example_values"]["inversion_psnr"]).all()
    offsets = json.loads((res / "offsets.json").read_text())
    assert set(offsets["rows"]) == names - {"ref_gt_rgbd"}
    assert out["findings"]


def test_offset_curves_compare_the_rows_on_the_cars_they_all_scored(tmp_path):
    """A costly row scored on part of the cars (DeepVoxels on the first `DV_CARS`): the curves and the
    best row by offset are drawn on the cars every row scored, and the other rows on all theirs too."""
    mod = _spec()
    e = mod.EXPERIMENT
    offsets = np.array([17.5, 30.0, 60.0, 90.0, 135.0, 180.0])
    assert (bm.offset_bins(offsets) == np.arange(6)).all()

    def rec(cars, psnr):
        index = np.concatenate([c * mod.TARGETS + np.arange(6) for c in cars])
        return {"seed": 0, "_dir": tmp_path / "none", "per_example_values": {
            "index": index, "offset": np.tile(offsets, len(cars)), "psnr_obj": np.asarray(psnr(index // mod.TARGETS), float)}}

    task = e.tasks[0].name
    records = {(task, "synsin"): [rec(range(4), lambda c: np.where(c < 2, 20.0, 10.0))],
               (task, "deepvoxels_src1"): [rec(range(2), lambda c: np.full(c.shape, 16.0))]}
    mod.figures(e, records, tmp_path)
    got = json.loads((tmp_path / "offsets.json").read_text())
    assert got["cars"] == [0, 1] and got["all_cars"] == 4
    np.testing.assert_allclose(got["rows"]["synsin"]["psnr_obj"], 20.0)  # on cars 0-1 only
    np.testing.assert_allclose(got["rows_all_cars"]["synsin"]["psnr_obj"], 15.0)
    assert set(got["rows_all_cars"]) == {"synsin"}
    assert set(got["best_main_row_by_offset"].values()) == {"synsin"}
    assert (tmp_path / "offsets.png").is_file() and (tmp_path / "cost_error.png").is_file()
