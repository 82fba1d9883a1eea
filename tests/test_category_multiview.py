"""The category family's views per instance, same-instance pairs and the held-out ``orbit`` split:
poses that reproject the exact depth, the orbit's layout and instance ids, pairs of one car within the
stated azimuth range, the default dataset as it was, resumption, and bad arguments named in one line."""

import json
from pathlib import Path

import jax
import numpy as np
import pytest

from nvs_jax.data import ArgumentError, DatasetError, generate, get_batch, load_dataset
from nvs_jax.data.generation import (CATEGORY_ELEVATION_DEG, ORBIT_FIRST_INSTANCE, PAIR_AZIMUTH_DEG, plan)
from nvs_jax.render import warp

SIZE, SCENES, VIEWS, SEED, ORBIT = 32, 3, 3, 5, 2


@pytest.fixture(scope="module")
def multi(tmp_path_factory):
    """3 views of each of 2 train, 1 val, 1 test car and 2 orbit cars of the default 12 x 2 orbit, 32²."""
    return generate("category", tmp_path_factory.mktemp("mv") / "ds", size=SIZE, scenes=SCENES, views=VIEWS,
                    seed=SEED, orbit=ORBIT, progress=False)


@pytest.fixture(scope="module")
def single(tmp_path_factory):
    """The same arguments with the defaults: one view per instance, no orbit."""
    return generate("category", tmp_path_factory.mktemp("sv") / "ds", size=SIZE, scenes=SCENES, seed=SEED,
                    progress=False)


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _azimuth(c2w: np.ndarray) -> np.ndarray:
    """[V] azimuth (radians) of each camera's position, from +x towards +y."""
    c = np.asarray(c2w, np.float64)[..., :3, 3]
    return np.arctan2(c[..., 1], c[..., 0])


def _wrapped(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


# --------------------------------------------------------------------------------------------------
# The orbit's poses reproject its depth


@jax.jit
def _warp_and_project(stack, depth_b, k, a_from_b):
    sampled, valid = warp.backward_warp(stack, depth_b, k, a_from_b)
    return sampled, valid, warp.project_depth(depth_b, k, a_from_b)


def _reprojection(ds, a: int, b: int, c2w_a=None):
    """View a's depth seen from view b through the shared warp: (mutual fraction, relative errors).

    Each object pixel of b is moved into a (`warp.project_depth` gives its depth there) and a's depth map
    is sampled at the landing point (`warp.backward_warp`). A pixel counts as seen by both when every
    bilinear tap in a is on the object and the taps lie on one smooth surface (spread < 1 %), and as
    mutually visible when, besides, the sampled depth is within 5 % of the projected one (not an
    occluder). The fraction is mutually visible / seen by both."""
    c2w_a = ds.c2w[a] if c2w_a is None else c2w_a
    a_from_b = (np.linalg.inv(np.asarray(c2w_a, np.float64)) @ ds.c2w[b].astype(np.float64)).astype(np.float32)
    d_a, d_b = ds.depths[a], ds.depths[b]
    stack = np.stack([(d_a > 0).astype(np.float32), d_a, d_a * d_a], -1)
    out = _warp_and_project(stack, d_b, ds.intrinsics[b], a_from_b)
    sampled, valid, z_in_a = (np.asarray(x, np.float64) for x in out)
    valid = valid > 0
    cover, mean, mean_sq = sampled[..., 0], sampled[..., 1], sampled[..., 2]
    spread = np.sqrt(np.maximum(mean_sq - mean ** 2, 0.0))
    both = np.asarray(valid) & (d_b > 0) & (cover > 1 - 1e-6) & (spread < 0.01 * np.maximum(mean, 1e-9))
    rel = np.abs(mean - z_in_a) / np.where(z_in_a > 0, z_in_a, 1.0)
    mutual = both & (rel < 0.05)
    return mutual.sum() / max(both.sum(), 1), rel[mutual]


def test_orbit_poses_reproject_the_depth(multi):
    """Neighbours on the orbit (30° apart in azimuth; the two elevations, 17.5° apart) see the same car
    surface at the depth the other view's pose predicts. A camera placed at another view's pose (60°
    further) does not."""
    ds = load_dataset(multi, "orbit")
    a_per, rels, fracs = 24, [], []
    for j in range(ORBIT):
        for v in range(0, a_per, 3):
            e, az = divmod(v, 12)
            for w in (e * 12 + (az + 1) % 12, (1 - e) * 12 + az):  # next azimuth; the other elevation
                frac, rel = _reprojection(ds, j * a_per + v, j * a_per + w)
                assert rel.size > 20, (j, v, w, rel.size)
                fracs.append(frac)
                rels.append(rel)
    rel = np.concatenate(rels)
    print(f"\norbit reprojection over {rel.size} pixels: mutual fraction min {min(fracs):.3f}, depth rel. error "
          f"median {np.median(rel):.1e}, p90 {np.percentile(rel, 90):.1e}, p99 {np.percentile(rel, 99):.1e}")
    assert min(fracs) > 0.6  # the rest is hidden in the other view (wheels, cabin), 15-25 % at 32²
    # exact on the faces; the tail is pixels whose bilinear taps straddle an edge of the box-built car
    assert np.median(rel) < 2e-4 and np.percentile(rel, 90) < 5e-3
    # the control: view 0 with the pose of view 2 (60° on) cannot explain view 1's depth
    frac, bad = _reprojection(ds, 0, 1, c2w_a=ds.c2w[2])
    assert frac < 0.6 or np.median(bad) > 1e-2, (frac, np.median(bad))


def test_orbit_layout_and_instance_ids(multi):
    ds = load_dataset(multi, "orbit")
    meta = json.loads((multi / "meta.json").read_text())
    assert meta["splits"] == ["train", "val", "test", "orbit"]
    assert meta["orbit"] == {"instances": ORBIT, "first_instance": ORBIT_FIRST_INSTANCE, "azimuths": 12,
                             "elevations_deg": [-8.75, 8.75], "frame_order": "instance, elevation, azimuth"}
    assert ds.images.shape == (ORBIT * 24, SIZE, SIZE, 3) and ds.depths is not None and ds.pairs is None
    expect_ids = np.repeat(ORBIT_FIRST_INSTANCE + np.arange(ORBIT), 24)
    np.testing.assert_array_equal(ds.scene, expect_ids)
    held = {s: set(load_dataset(multi, s).scene.tolist()) for s in ("train", "val", "test")}
    assert not set(ds.scene.tolist()) & set.union(*held.values())  # unseen: no train, val or test car
    frames = json.loads((multi / "orbit/transforms.json").read_text())["frames"]
    assert [f["view"] for f in frames] == list(range(24)) * ORBIT
    assert [f["scene"] for f in frames] == expect_ids.tolist()
    # cameras at the category's distance, looking at the origin
    pos = ds.c2w[:, :3, 3].astype(np.float64)
    np.testing.assert_allclose(np.linalg.norm(pos, axis=1), meta["camera_distance"], rtol=1e-6)
    np.testing.assert_allclose(ds.c2w[:, :3, 2], -pos / np.linalg.norm(pos, axis=1, keepdims=True), atol=1e-6)
    el = np.rad2deg(np.arcsin(pos[:, 2] / np.linalg.norm(pos, axis=1))).reshape(ORBIT, 2, 12)
    np.testing.assert_allclose(el[:, 0], -8.75, atol=1e-4)
    np.testing.assert_allclose(el[:, 1], 8.75, atol=1e-4)
    assert np.abs(el).max() < CATEGORY_ELEVATION_DEG
    az = _azimuth(ds.c2w).reshape(ORBIT, 2, 12)
    np.testing.assert_allclose(_wrapped(np.diff(az, axis=-1) - np.pi / 6), 0.0, atol=1e-5)  # 30° steps
    np.testing.assert_allclose(_wrapped(az[:, 1] - az[:, 0]), 0.0, atol=1e-5)  # the same azimuths per elevation
    np.testing.assert_allclose(_wrapped(az.reshape(-1) - [f["azimuth"] for f in frames]), 0.0, atol=1e-5)
    assert abs(_wrapped(az[0, 0, 0] - az[1, 0, 0])) > 1e-3  # each instance has its own phase
    assert not np.array_equal(ds.images[0], ds.images[24])  # two different cars
    assert (ds.depths > 0).mean() > 0.05 and ds.depths.max() < 1.5


def test_orbit_instances_do_not_depend_on_scenes():
    """The orbit's cars and cameras are the same whatever the number of training instances."""
    a = plan("category", seed=3, scenes=3, views=1, radius=1.0, orbit=2, orbit_azimuths=4, orbit_elevations=1)
    b = plan("category", seed=3, scenes=40, views=2, radius=1.0, pair_azimuth_deg=45.0, orbit=2,
             orbit_azimuths=4, orbit_elevations=1)
    fa, fb = a["frames"]["orbit"], b["frames"]["orbit"]
    assert [f.scene for f in fa] == [f.scene for f in fb] == [ORBIT_FIRST_INSTANCE] * 4 + [ORBIT_FIRST_INSTANCE + 1] * 4
    np.testing.assert_array_equal(np.stack([f.c2w for f in fa]), np.stack([f.c2w for f in fb]))
    assert "orbit" not in plan("category", seed=3, scenes=3, views=1, radius=1.0)["frames"]


# --------------------------------------------------------------------------------------------------
# Views per instance and their pairs


def _expected_pairs(ds, limit_deg: float) -> set[tuple[int, int]]:
    """Every ordered pair of two frames of one instance within ±limit_deg relative azimuth, by loops."""
    az = _azimuth(ds.c2w)
    out = set()
    for s in range(len(ds.scene)):
        for t in range(len(ds.scene)):
            if s != t and ds.scene[s] == ds.scene[t]:
                d = np.rad2deg(abs((az[t] - az[s] + np.pi) % (2 * np.pi) - np.pi))
                if d <= limit_deg + 1e-4:
                    out.add((s, t))
    return out


@pytest.mark.parametrize("split", ["train", "val", "test"])
def test_pairs_are_of_one_instance_within_the_azimuth_range(multi, split):
    ds = load_dataset(multi, split)
    n = len(ds.scene) // VIEWS
    assert ds.images.shape[0] == n * VIEWS and ds.pairs is not None and len(ds) == ds.pairs.shape[0]
    np.testing.assert_array_equal(ds.scene, np.tile(ds.scene[:n], VIEWS))  # view-major
    src, tgt = ds.pairs[:, 0], ds.pairs[:, 1]
    np.testing.assert_array_equal(ds.scene[src], ds.scene[tgt])
    rel = np.rad2deg(np.abs(_wrapped(_azimuth(ds.c2w[tgt]) - _azimuth(ds.c2w[src]))))
    assert rel.max() <= PAIR_AZIMUTH_DEG + 1e-4
    assert {tuple(p) for p in ds.pairs.tolist()} == _expected_pairs(ds, PAIR_AZIMUTH_DEG)
    for i in range(n):  # view 0 pairs with every other view of its car, both ways
        for v in range(1, VIEWS):
            assert [i, v * n + i] in ds.pairs.tolist() and [v * n + i, i] in ds.pairs.tolist()
    el = np.rad2deg(np.arcsin(ds.c2w[:, 2, 3].astype(np.float64)))
    assert np.abs(el).max() <= CATEGORY_ELEVATION_DEG + 1e-4
    # the pair sampler: a pair batch of the loaded split
    batch = get_batch(ds, np.arange(len(ds)))
    np.testing.assert_array_equal(batch["src_image"], ds.images[src])
    np.testing.assert_array_equal(batch["tgt_depth"], ds.depths[tgt])
    np.testing.assert_allclose(batch["tgt_from_src"] @ np.linalg.inv(batch["src_c2w"]),
                               np.linalg.inv(batch["tgt_c2w"]), atol=1e-5)


@pytest.mark.parametrize("limit", [10.0, 45.0, 180.0])
def test_planned_pairs_follow_the_stated_range(limit):
    """On a plan of many instances (nothing rendered): pairs are exactly the same-instance pairs within
    ±limit, views spread over it, and the first views of K are those of K + 2."""
    kw = dict(seed=11, scenes=30, radius=1.0, pair_azimuth_deg=limit)
    p, p6 = plan("category", views=4, **kw), plan("category", views=6, **kw)
    for split in ("train", "val", "test"):
        frames = p["frames"][split]
        az = np.array([dict(f.extra)["azimuth"] for f in frames])
        scene = np.array([f.scene for f in frames])
        pairs = {tuple(x) for x in p["pairs"][split]}
        for s in range(len(frames)):
            for t in range(len(frames)):
                d = np.rad2deg(abs(_wrapped(az[t] - az[s])))
                inside = s != t and scene[s] == scene[t] and d <= limit + 1e-6
                assert ((s, t) in pairs) == inside, (split, s, t, d)
        n = len(frames) // 4
        offsets = np.rad2deg(np.abs(_wrapped(az[n:] - np.tile(az[:n], 3))))
        assert offsets.max() <= limit + 1e-6 and offsets.max() > 0.5 * limit
        np.testing.assert_array_equal(az, [dict(f.extra)["azimuth"] for f in p6["frames"][split][:4 * n]])
    # the other views' offsets are drawn independently of view 0's azimuth
    train = p["frames"]["train"]
    n = len(train) // 4
    az = np.array([dict(f.extra)["azimuth"] for f in train])
    assert abs(np.corrcoef(az[:n], _wrapped(az[n:2 * n] - az[:n]))[0, 1]) < 0.6


# --------------------------------------------------------------------------------------------------
# The default dataset is the one written before views and the orbit existed


# written by nvs_jax before this change: generate("category", scenes=3, seed=0), (scene, azimuth, elevation)
_BEFORE = {"train": [(0, -1.958844945628422, 0.05716857767474437), (1, -2.551354551093978, 0.22683218726864585)],
           "val": [(3, -2.2619241939285697, -0.14822477840781456)],
           "test": [(2, 0.6614855518286853, -0.12027397855508254)]}


def test_default_dataset_is_unchanged():
    p = plan("category", seed=0, scenes=3, views=1, radius=1.0)
    assert list(p["frames"]) == ["train", "val", "test"] and p["pairs"] == {}
    for split, before in _BEFORE.items():
        assert [(f.scene, *(v for _, v in f.extra)) for f in p["frames"][split]] == before
        assert all([k for k, _ in f.extra] == ["azimuth", "elevation"] for f in p["frames"][split])


def test_more_views_keep_the_single_view_files(multi, single):
    """Each split's first N frames (view 0) are byte for byte the single-view dataset's; the default
    dataset has no pairs, no orbit and no new keys."""
    one, many = _files(single), _files(multi)
    assert not any(k.endswith("pairs.json") or k.startswith("orbit/") for k in one)
    for name, data in one.items():
        if name.endswith((".png", ".npy")):
            assert many[name] == data, name
    for split in ("train", "val", "test"):
        a = json.loads(one[f"{split}/transforms.json"])["frames"]
        b = json.loads(many[f"{split}/transforms.json"])["frames"]
        assert len(b) == VIEWS * len(a)
        assert [{k: v for k, v in f.items() if k != "view"} for f in b[:len(a)]] == a
        assert [f["view"] for f in b] == [v for v in range(VIEWS) for _ in a]
    meta = json.loads(one["meta.json"])
    assert set(meta) == {"generator", "generator_version", "format_version", "family", "seed", "image_size",
                         "near", "far", "units", "world_up", "splits", "frames", "request", "complete",
                         "category", "camera_distance"}
    assert {k: v for k, v in meta["request"].items() if k != "generator_version"} == {
        "family": "category", "size": SIZE, "seed": SEED, "scenes": SCENES, "views": 1, "fov": 40.0,
        "radius": 1.0, "near": 0.5, "far": 1.5}
    assert load_dataset(single, "train").pairs is None


# --------------------------------------------------------------------------------------------------
# Reproducible, resumable, and an orbit added to a finished dataset


def test_orbit_is_reproducible_resumable_and_added_to_a_finished_dataset(tmp_path):
    kw = dict(size=16, scenes=2, seed=9, progress=False)
    orbit = dict(orbit=1, orbit_azimuths=4, orbit_elevations=1)
    fresh = _files(generate("category", tmp_path / "fresh", **kw, **orbit))

    class Crash(Exception):
        pass

    done = []

    def crash_in_the_orbit(frame):
        done.append(frame)
        if frame.split == "orbit" and frame.index == 1:
            raise Crash

    part = tmp_path / "part"
    with pytest.raises(Crash):
        generate("category", part, **kw, **orbit, _on_frame=crash_in_the_orbit)
    assert not (part / "meta.json").exists()
    with pytest.raises(DatasetError, match="incomplete|not a dataset"):
        load_dataset(part, "orbit")
    rendered = []
    generate("category", part, **kw, **orbit, _on_frame=rendered.append)
    assert len(done) + len(rendered) == 3 + 4  # train, val, test + the orbit, each frame rendered once
    assert _files(part) == fresh

    old = generate("category", tmp_path / "old", **kw)
    stamps = {p: p.stat().st_mtime_ns for p in old.rglob("*") if p.is_file() and p.name != "meta.json"}
    rendered = []
    generate("category", old, **kw, **orbit, _on_frame=rendered.append)
    assert {f.split for f in rendered} == {"orbit"} and len(rendered) == 4
    assert all(p.stat().st_mtime_ns == t for p, t in stamps.items())
    assert _files(old) == fresh
    with pytest.raises(DatasetError, match="different dataset"):  # another orbit is another dataset
        generate("category", old, **kw, orbit=2)


def test_an_orbit_grows_by_its_new_instances_only(tmp_path):
    """More orbit instances on a finished dataset (the same layout) render the new instances' views
    alone, leave every file already written as it was, and give the dataset a fresh run writes; fewer
    instances, or another layout, are another dataset."""
    kw = dict(size=16, scenes=2, seed=9, progress=False, orbit_azimuths=4, orbit_elevations=1)
    fresh = _files(generate("category", tmp_path / "fresh", **kw, orbit=3))
    grown = generate("category", tmp_path / "grown", **kw, orbit=1)
    stamps = {p: p.stat().st_mtime_ns for p in grown.rglob("*") if p.is_file() and p.suffix in (".png", ".npy")}
    rendered = []
    generate("category", grown, **kw, orbit=3, _on_frame=rendered.append)
    assert [(f.split, f.index) for f in rendered] == [("orbit", i) for i in range(4, 12)]
    assert all(p.stat().st_mtime_ns == t for p, t in stamps.items())
    assert _files(grown) == fresh
    assert len(load_dataset(grown, "orbit").images) == 12
    for bad in (dict(kw, orbit=2), dict(kw, orbit=4, orbit_azimuths=6)):
        with pytest.raises(DatasetError, match="different dataset"):
            generate("category", grown, **bad)


# --------------------------------------------------------------------------------------------------
# Bad arguments: one line naming the argument, nothing written


@pytest.mark.parametrize("family, bad, flag", [
    ("category", ["--views", "0"], "--views"),
    ("category", ["--views", "2", "--pair-azimuth", "0"], "--pair-azimuth"),
    ("category", ["--views", "2", "--pair-azimuth", "181"], "--pair-azimuth"),
    ("category", ["--views", "2", "--pair-azimuth", "nan"], "--pair-azimuth"),
    ("category", ["--pair-azimuth", "30"], "--pair-azimuth"),  # one view: no pairs
    ("category", ["--orbit", "-1"], "--orbit"),
    ("category", ["--orbit", "1", "--orbit-azimuths", "0"], "--orbit-azimuths"),
    ("category", ["--orbit", "1", "--orbit-elevations", "0"], "--orbit-elevations"),
    ("category", ["--orbit-elevations", "2"], "--orbit-elevations"),  # no orbit
    ("room", ["--orbit", "2"], "--orbit"),
    ("object", ["--pair-azimuth", "20"], "--pair-azimuth"),
])
def test_cli_bad_arguments_name_the_flag_and_write_nothing(tmp_path, capsys, family, bad, flag):
    from nvs_jax.cli import main

    out = tmp_path / "ds"
    small = {"category": ["--scenes", "2"], "room": ["--scenes", "3", "--views", "1"], "object": ["--views", "1"]}
    code = main(["generate", family, str(out), "--size", "16", *small[family], *bad, "--quiet"])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert err.count("\n") == 0 and "Traceback" not in err and err.startswith("nvs-jax generate: error: "), err
    assert f"argument {flag}:" in err, err
    assert not out.exists()


@pytest.mark.parametrize("kw, argument", [
    (dict(views=0), "views"), (dict(views=True), "views"), (dict(views=2.5), "views"),
    (dict(views=2, pair_azimuth="45"), "pair_azimuth"), (dict(views=2, pair_azimuth=float("inf")), "pair_azimuth"),
    (dict(orbit=1.0), "orbit"), (dict(orbit=2, orbit_azimuths=361), "orbit_azimuths"),
    (dict(scenes=ORBIT_FIRST_INSTANCE, orbit=1), "scenes"),
])
def test_bad_arguments_raise_naming_the_parameter(tmp_path, kw, argument):
    with pytest.raises(ArgumentError) as e:
        generate("category", tmp_path / "ds", size=16, **{"scenes": 2, **kw}, progress=False)
    assert e.value.argument == argument and "\n" not in str(e.value)
    assert not (tmp_path / "ds").exists()

