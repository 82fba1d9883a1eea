"""Rendered data: geometry that catches every axis flip, closed-form depth, determinism, resumption,
foreign layouts and loader errors that name the file."""

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from nvs_jax import camera
from nvs_jax.data import (DatasetError, batch_indices, generate, get_batch, iterate_batches, load_dataset)
from nvs_jax.data.render import Renderer, SceneSpec, textured_mesh


@pytest.fixture(scope="module")
def object_dir(tmp_path_factory):
    return generate("object", tmp_path_factory.mktemp("obj") / "ds", size=64, views=16, seed=3, progress=False)


@pytest.fixture(scope="module")
def room_dir(tmp_path_factory):
    return generate("room", tmp_path_factory.mktemp("room") / "ds", size=32, scenes=3, views=2, seed=1,
                    progress=False)


def _bilinear(img, u, v):
    """Plain NumPy bilinear lookup at integer pixel centres; returns values and the 4 taps' spread."""
    h, w = img.shape[:2]
    u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
    fu, fv = u - u0, v - v0
    taps = []
    for dv, du, wt in ((0, 0, (1 - fu) * (1 - fv)), (0, 1, fu * (1 - fv)), (1, 0, (1 - fu) * fv), (1, 1, fu * fv)):
        taps.append((img[np.clip(v0 + dv, 0, h - 1), np.clip(u0 + du, 0, w - 1)], wt))
    val = sum(t * (wt[..., None] if t.ndim > wt.ndim else wt) for t, wt in taps)
    stack = np.stack([t for t, _ in taps])
    return val, stack


def test_reprojection_between_views_agrees(object_dir):
    """Unproject A's depth, move it into B, project: where B sees the same surface its depth agrees
    within 0.5 % and its colour closely. Any flipped axis (pose, intrinsics, image rows) breaks this."""
    ds = load_dataset(object_dir, "train")
    rel_errs, col_errs, counts = [], [], []
    centres = ds.c2w[:, :3, 3]
    for a in range(6):  # each view against its nearest neighbour (some surface is seen by both)
        dist = np.linalg.norm(centres - centres[a], axis=1)
        dist[a] = np.inf
        b = int(np.argmin(dist))
        da, ka = ds.depths[a].astype(np.float64), ds.intrinsics[a].astype(np.float64)
        v, u = np.nonzero(da > 0)
        z = da[v, u]
        pa = np.stack([(u - ka[0, 2]) / ka[0, 0] * z, (v - ka[1, 2]) / ka[1, 1] * z, z], -1)
        b_from_a = np.linalg.inv(ds.c2w[b].astype(np.float64)) @ ds.c2w[a].astype(np.float64)
        pb = pa @ b_from_a[:3, :3].T + b_from_a[:3, 3]
        kb = ds.intrinsics[b].astype(np.float64)
        ub = kb[0, 0] * pb[:, 0] / pb[:, 2] + kb[0, 2]
        vb = kb[1, 1] * pb[:, 1] / pb[:, 2] + kb[1, 2]
        inside = (ub >= 0) & (ub <= 63) & (vb >= 0) & (vb <= 63) & (pb[:, 2] > 0)
        dB, taps = _bilinear(ds.depths[b].astype(np.float64), ub[inside], vb[inside])
        smooth = (taps.min(0) > 0) & (taps.max(0) - taps.min(0) < 0.03 * taps.max(0))
        zb = pb[inside, 2]
        same = smooth & (np.abs(dB - zb) < 0.05 * zb)  # B sees the same surface, not an occluder
        assert same.sum() > 200, f"pair {a},{b}: only {same.sum()} co-visible pixels"
        rel_errs.append(np.abs(dB - zb)[same] / zb[same])
        cb, _ = _bilinear(ds.images[b].astype(np.float64), ub[inside], vb[inside])
        ca = ds.images[a][v[inside], u[inside]]
        col_errs.append(np.abs(cb - ca).mean(-1)[same])
        counts.append(int(same.sum()))
    rel, col = np.concatenate(rel_errs), np.concatenate(col_errs)
    print(f"\nreprojection over {sum(counts)} pixels: depth rel. error median {np.median(rel):.2e}, "
          f"p95 {np.percentile(rel, 95):.2e}, max {rel.max():.2e}; colour |diff| median {np.median(col):.3f}")
    assert np.median(rel) < 1e-3
    assert np.percentile(rel, 95) < 5e-3
    assert np.median(col) < 0.03


def _render_single(mesh, c2w, k, size=(40, 48)):
    tex = np.full((8, 8, 3), 200, np.uint8)
    spec = SceneSpec(meshes=[textured_mesh(mesh, tex, smooth=True)], lights=[], ambient=1.0)
    with Renderer(size) as r:
        return r.render(spec, c2w, k, znear=0.05, zfar=50.0)


def test_plane_depth_is_closed_form():
    import trimesh

    # a tilted plane through (0, 0, 0) with normal n, seen from a camera 3 units away
    n = np.array([0.3, -0.2, 1.0])
    n /= np.linalg.norm(n)
    t1 = np.cross(n, [1.0, 0, 0])
    t1 /= np.linalg.norm(t1)
    t2 = np.cross(n, t1)
    corners = np.array([5 * (sx * t1 + sy * t2) for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
    plane = trimesh.Trimesh(corners, [[0, 1, 2], [0, 2, 3]], process=False)
    c2w = camera.look_at([0.5, -0.4, 3.0], [0.0, 0.0, 0.0], up=(0, 1, 0))
    k = camera.intrinsics_from_params(40.0, 42.0, 22.7, 19.2)
    _, depth = _render_single(plane, c2w, k)
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones_like(u)], -1)  # z = 1
    rays_w = rays @ c2w[:3, :3].T
    o = c2w[:3, 3]
    z_exact = -(o @ n) / (rays_w @ n)  # ray o + z * ray_w hits n·x = 0 at this z-depth
    assert np.all(depth > 0)
    np.testing.assert_allclose(depth, z_exact, rtol=1e-4)


def test_sphere_depth_is_closed_form_and_background_is_zero():
    import trimesh

    r0 = 0.8
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=r0)
    c2w = camera.look_at([0.0, -3.0, 0.5], [0.0, 0.0, 0.0])
    k = camera.intrinsics_from_fov(40.0, (40, 48))
    rgb, depth = _render_single(sphere, c2w, k)
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones_like(u)], -1)
    o = np.linalg.inv(c2w)[:3, :3] @ -c2w[:3, 3] * -1  # sphere centre in the camera frame
    o = (np.linalg.inv(c2w) @ np.array([0, 0, 0, 1.0]))[:3]
    # |z ray - o|^2 = r^2 -> a z^2 - 2 b z + c = 0
    a = (rays ** 2).sum(-1)
    b = rays @ o
    c = o @ o - r0 ** 2
    disc = b ** 2 - a * c
    hit = disc > 0
    z_exact = np.where(hit, (b - np.sqrt(np.maximum(disc, 0))) / a, 0.0)
    inner = disc > 0.05 * a  # away from the silhouette, where the tessellation decides coverage
    np.testing.assert_allclose(depth[inner], z_exact[inner], rtol=2e-3)
    # tessellated facets lie inside the sphere: rendered depth is never in front of the true surface
    assert np.all(depth[inner] >= z_exact[inner] * (1 - 1e-4))
    far = ~hit & (disc < -0.05 * a)
    assert far.sum() > 100
    assert np.all(depth[far] == 0.0) and np.all(rgb[far] == 0.0)


def test_generation_is_deterministic(tmp_path):
    a = generate("category", tmp_path / "a", size=24, scenes=4, seed=7, progress=False)
    b = generate("category", tmp_path / "b", size=24, scenes=4, seed=7, progress=False)
    c = generate("category", tmp_path / "c", size=24, scenes=4, seed=8, progress=False)
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert len(files) > 10
    for f in files:
        assert (a / f).read_bytes() == (b / f).read_bytes(), f
    assert (a / "train/images/00000.png").read_bytes() != (c / "train/images/00000.png").read_bytes()


def test_interrupted_generation_resumes_without_redoing_frames(tmp_path):
    full = generate("room", tmp_path / "full", size=24, scenes=3, views=2, seed=5, progress=False)

    class Crash(Exception):
        pass

    done = []

    def crash_after_five(frame):
        done.append(frame)
        if len(done) == 5:
            raise Crash

    part = tmp_path / "part"
    with pytest.raises(Crash):
        generate("room", part, size=24, scenes=3, views=2, seed=5, progress=False, _on_frame=crash_after_five)
    assert not (part / "meta.json").exists()
    with pytest.raises(DatasetError, match="incomplete|not a dataset"):
        load_dataset(part, "train")
    stamps = {p: p.stat().st_mtime_ns for p in part.rglob("*.png")}
    assert len(stamps) == 5
    rendered = []
    generate("room", part, size=24, scenes=3, views=2, seed=5, progress=False, _on_frame=rendered.append)
    assert len(rendered) == 12 - 5  # 3 rooms x 2 pairs x 2 frames, minus what was there
    assert all(p.stat().st_mtime_ns == t for p, t in stamps.items())
    for f in sorted(p.relative_to(full) for p in full.rglob("*") if p.is_file()):
        assert (full / f).read_bytes() == (part / f).read_bytes(), f
    # a finished dataset is left alone; other arguments for the same directory are refused
    generate("room", part, size=24, scenes=3, views=2, seed=5, progress=False, _on_frame=rendered.append)
    assert len(rendered) == 7
    with pytest.raises(DatasetError, match="different dataset"):
        generate("room", part, size=24, scenes=3, views=2, seed=6, progress=False)


def test_room_pairs_split_by_room_and_pose_ranges(room_dir):
    scenes = {}
    for split in ("train", "val", "test"):
        ds = load_dataset(room_dir, split)
        assert ds.pairs is not None and len(ds) == ds.pairs.shape[0] > 0
        scenes[split] = set(ds.scene.tolist())
        for s, t in ds.pairs:
            assert ds.scene[s] == ds.scene[t]
            delta = np.linalg.inv(ds.c2w[s].astype(np.float64)) @ ds.c2w[t].astype(np.float64)
            assert np.abs(delta[:3, 3]).max() <= 0.32 + 1e-4
            cos = (np.trace(delta[:3, :3]) - 1) / 2
            assert np.degrees(np.arccos(np.clip(cos, -1, 1))) <= np.sqrt(3) * 20 + 1e-3
        assert (ds.depths > 0).all()  # inside a closed room every pixel sees a surface
    assert not (scenes["train"] & scenes["val"]) and not (scenes["train"] & scenes["test"])
    assert not (scenes["val"] & scenes["test"])


def test_batches_are_a_pure_function_of_seed_and_step(room_dir):
    n, bs = 7, 3
    a = [batch_indices(n, bs, seed=4, step=s) for s in range(10)]
    b = [batch_indices(n, bs, seed=4, step=s) for s in range(10)]
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    flat = np.concatenate(a)[:14]
    assert sorted(flat[:7]) == list(range(7)) and sorted(flat[7:14]) == list(range(7))  # epochs are permutations
    assert not np.array_equal(np.concatenate(a), np.concatenate([batch_indices(n, bs, seed=5, step=s) for s in range(10)]))
    ds = load_dataset(room_dir, "train")
    it = iterate_batches(ds, 2, seed=0, start_step=3)
    first = next(it)
    ref = get_batch(ds, batch_indices(len(ds), 2, seed=0, step=3))
    for key in ref:
        np.testing.assert_array_equal(first[key], ref[key])
    # tgt_from_src maps source-camera points into the target camera
    x_src = np.array([0.1, -0.2, 1.5, 1.0])
    world = first["src_c2w"][0].astype(np.float64) @ x_src
    np.testing.assert_allclose(first["tgt_from_src"][0] @ x_src, np.linalg.inv(first["tgt_c2w"][0]) @ world, atol=1e-5)
    assert first["src_image"].shape == (2, 32, 32, 3) and first["src_depth"].shape == (2, 32, 32)


def test_resize_rescales_intrinsics_consistently(object_dir):
    full = load_dataset(object_dir, "test")
    half = load_dataset(object_dir, "test", image_size=32)
    assert half.images.shape[1:] == (32, 32, 3) and half.depths.shape[1:] == (32, 32)
    p = np.array([0.1, 0.2, 0.05])
    for i in range(3):
        w2c = np.linalg.inv(full.c2w[i].astype(np.float64))
        q = w2c[:3, :3] @ p + w2c[:3, 3]
        uf = full.intrinsics[i] @ q / q[2]
        uh = half.intrinsics[i] @ q / q[2]
        np.testing.assert_allclose(uh[:2], (uf[:2] + 0.5) / 2 - 0.5, atol=1e-4)  # pixel edges scale
    np.testing.assert_allclose(half.images.mean(), full.images.mean(), atol=2e-3)  # box filter keeps the mean


def test_nerf_synthetic_and_deepvoxels_layouts_load(object_dir, tmp_path):
    import imageio.v3 as iio

    ours = load_dataset(object_dir, "test")
    # NeRF-synthetic style: camera_angle_x, file paths without extension, RGBA images
    nerf = tmp_path / "nerf"
    (nerf / "test").mkdir(parents=True)
    frames = []
    for i in range(3):
        rgba = np.concatenate([ours.images[i], (ours.images[i].max(-1) > 0)[..., None]], -1)
        iio.imwrite(nerf / "test" / f"r_{i}.png", np.round(rgba * 255).astype(np.uint8))
        frames.append({"file_path": f"./test/r_{i}", "transform_matrix": camera.opencv_to_opengl(ours.c2w[i]).tolist()})
    fx = float(ours.intrinsics[0, 0, 0])
    (nerf / "transforms_test.json").write_text(json.dumps({"camera_angle_x": 2 * np.arctan(32 / fx), "frames": frames}))
    ds = load_dataset(nerf, "test", background=0.0)
    np.testing.assert_allclose(ds.c2w, ours.c2w[:3], atol=1e-6)
    np.testing.assert_allclose(ds.intrinsics, ours.intrinsics[:3], rtol=1e-5)
    np.testing.assert_allclose(ds.images, ours.images[:3], atol=1 / 255 + 1e-6)
    assert ds.depths is None
    # DeepVoxels layout: rgb/, pose/ (OpenCV camera-to-world, 16 numbers), intrinsics.txt
    dv = tmp_path / "dv"
    (dv / "rgb").mkdir(parents=True)
    (dv / "pose").mkdir()
    k = ours.intrinsics[0]
    (dv / "intrinsics.txt").write_text(f"{k[0, 0] * 2} {k[0, 2] * 2} {k[1, 2] * 2} 0.\n0. 0. 0.\n1.4\n1.\n128 128\n")
    for i in range(3):
        iio.imwrite(dv / "rgb" / f"{i:06d}.png", np.round(ours.images[i] * 255).astype(np.uint8))
        (dv / "pose" / f"{i:06d}.txt").write_text(" ".join(map(str, ours.c2w[i].reshape(-1).tolist())))
    ds = load_dataset(dv, "train")
    np.testing.assert_allclose(ds.c2w, ours.c2w[:3], atol=1e-6)
    np.testing.assert_allclose(ds.intrinsics[0, 0, 0], k[0, 0], rtol=1e-6)
    assert ds.meta["near_plane"] == 1.4


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


@pytest.mark.parametrize("damage, match", [
    (lambda d: (d / "train/images/00002.png").write_bytes(b"\x89PNG\r\n\x1a\n broken"), "00002.png.*decode"),
    (lambda d: (d / "train/depth/00001.npy").write_bytes(b"not numpy"), "00001.npy.*cannot read"),
    (lambda d: np.save(d / "train/depth/00001.npy", np.zeros((3, 3), np.float32)), "00001.npy.*shape"),
    (lambda d: np.save(d / "train/depth/00001.npy", np.full((32, 32), np.nan, np.float32)), "00001.npy.*finite"),
    (lambda d: (d / "train/images/00003.png").unlink(), "00003.png.*not found"),
    (lambda d: (d / "train/transforms.json").write_text("{ truncated"), "transforms.json.*JSON"),
    (lambda d: (d / "train/pairs.json").write_text('{"pairs": [[0, 999]]}'), "pairs.json"),
    (lambda d: (d / "meta.json").write_text(json.dumps({**json.loads((d / "meta.json").read_text()),
                                                        "complete": False})), "meta.json.*incomplete"),
])
def test_corrupt_files_raise_naming_the_file(room_dir, tmp_path, damage, match):
    d = _copy(room_dir, tmp_path / "ds")
    damage(d)
    with pytest.raises(DatasetError, match=match):
        load_dataset(d, "train")


def test_bad_pose_in_file_raises(room_dir, tmp_path):
    d = _copy(room_dir, tmp_path / "ds")
    spec = json.loads((d / "train/transforms.json").read_text())
    spec["frames"][1]["transform_matrix"][0][0] = 3.0
    (d / "train/transforms.json").write_text(json.dumps(spec))
    with pytest.raises(DatasetError, match=r"transforms.json \(frame 1\).*orthonormal"):
        load_dataset(d, "train")


def test_cli_generate_inspect_and_errors(tmp_path, capsys):
    from nvs_jax.cli import main

    out = tmp_path / "cat"
    assert main(["generate", "category", str(out), "--size", "16", "--scenes", "3", "--quiet"]) == 0
    assert main(["inspect", str(out)]) == 0
    assert (out / "contact_sheet_train.png").stat().st_size > 100
    printed = capsys.readouterr().out
    assert '"family": "category"' in printed
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "x.txt").write_text("mine")
    assert main(["generate", "object", str(tmp_path / "busy"), "--quiet"]) == 2
    assert "not empty" in capsys.readouterr().err
    assert (tmp_path / "busy" / "x.txt").read_text() == "mine"
    assert main(["generate", "object", str(tmp_path / "o"), "--object", "teapot", "--quiet"]) == 2
    assert "unknown object" in capsys.readouterr().err
    assert main(["inspect", str(tmp_path / "nowhere")]) == 2


# --------------------------------------------------------------------------------------------------
# val splits


def test_object_val_views_are_held_out_on_the_training_hemisphere(object_dir):
    from nvs_jax.data.generation import _rng

    train, val, test = (load_dataset(object_dir, s) for s in ("train", "val", "test"))
    assert load_dataset(object_dir, "train").meta["splits"] == ["train", "val", "test", "spiral"]
    assert val.images.shape[0] == 4  # views=16: as many as test
    centres = val.c2w[:, :3, 3].astype(np.float64)
    np.testing.assert_allclose(np.linalg.norm(centres, axis=1), 3.2, rtol=1e-5)
    elevation = np.degrees(np.arcsin(centres[:, 2] / 3.2))
    assert np.all((elevation >= 5.0 - 1e-4) & (elevation <= 85.0 + 1e-4))
    others = np.concatenate([train.c2w, test.c2w])[:, :3, 3]
    assert np.min(np.linalg.norm(centres[:, None] - others[None], axis=-1)) > 1e-3  # no view repeats
    # train and test still come from the one stream they always came from, untouched by val
    rng = _rng(3, "object", 0, 1)
    ref_train = camera.sample_hemisphere(16, radius=3.2, rng=rng, min_elevation_deg=5.0, max_elevation_deg=85.0)
    ref_test = camera.sample_hemisphere(4, radius=3.2, rng=rng, min_elevation_deg=5.0, max_elevation_deg=85.0)
    np.testing.assert_allclose(train.c2w, ref_train, atol=1e-6)
    np.testing.assert_allclose(test.c2w, ref_test, atol=1e-6)
    assert (val.depths > 0).any() and val.images.mean() > 0.05


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_val_views_option_changes_only_val(tmp_path):
    a = _files(generate("object", tmp_path / "a", size=16, views=8, seed=2, progress=False))
    b = _files(generate("object", tmp_path / "b", size=16, views=8, seed=2, val_views=2, progress=False))
    assert sorted(k for k in a if k.startswith("val/images/")) == [f"val/images/0000{i}.png" for i in range(4)]
    assert sorted(k for k in b if k.startswith("val/images/")) == ["val/images/00000.png", "val/images/00001.png"]
    for name, data in a.items():
        if not name.startswith(("val/", "meta.json")):
            assert b[name] == data, name


def test_category_val_holds_out_instances(tmp_path):
    d = generate("category", tmp_path / "cat", size=16, scenes=12, seed=4, progress=False)
    train, val, test = (load_dataset(d, s) for s in ("train", "val", "test"))
    assert train.meta["splits"] == ["train", "val", "test"]
    assert train.scene.tolist() == list(range(11)) and test.scene.tolist() == [11]
    assert val.scene.tolist() == [12]  # one more instance, so train and test are what they were
    spec = json.loads((d / "val/transforms.json").read_text())
    assert abs(spec["frames"][0]["elevation"]) <= np.deg2rad(17.5)
    np.testing.assert_allclose(np.linalg.norm(val.c2w[:, :3, 3], axis=1), 1.0, rtol=1e-5)
    assert not np.array_equal(val.images[0], test.images[0])


def _as_if_written_before_val(d: Path) -> None:
    """Turn a fresh dataset into what nvs_jax wrote before ``val`` existed: no val folder, meta without it."""
    shutil.rmtree(d / "val")
    meta = json.loads((d / "meta.json").read_text())
    meta["splits"].remove("val")
    del meta["frames"]["val"]
    meta["request"].pop("val_views", None)
    (d / "meta.json").write_text(json.dumps(meta, indent=1))


@pytest.mark.parametrize("family, kw", [("object", dict(views=4)), ("category", dict(scenes=5))])
def test_dataset_without_val_loads_and_a_rerun_adds_only_val(tmp_path, family, kw):
    fresh = generate(family, tmp_path / "fresh", size=16, seed=6, progress=False, **kw)
    old = _copy(fresh, tmp_path / "old")
    _as_if_written_before_val(old)
    assert load_dataset(old, "train").images.shape[0] > 0
    with pytest.raises(DatasetError, match="no split 'val'"):
        load_dataset(old, "val")
    stamps = {p: p.stat().st_mtime_ns for p in old.rglob("*") if p.is_file() and p.name != "meta.json"}
    rendered = []
    generate(family, old, size=16, seed=6, progress=False, _on_frame=rendered.append, **kw)
    assert rendered and {f.split for f in rendered} == {"val"}
    assert all(p.stat().st_mtime_ns == t for p, t in stamps.items())  # nothing else rewritten
    assert _files(old) == _files(fresh)
    # an interrupted generation recorded by the older nvs_jax resumes too (its record lacks val_views)
    part = _copy(fresh, tmp_path / "part")
    _as_if_written_before_val(part)
    meta = json.loads((part / "meta.json").read_text())
    (part / ".generate.json").write_text(json.dumps(meta["request"]))
    (part / "meta.json").unlink()
    shutil.rmtree(part / "train" / "images")
    generate(family, part, size=16, seed=6, progress=False, **kw)
    assert _files(part) == _files(fresh)


# --------------------------------------------------------------------------------------------------
# The command line with bad input: one line naming the argument, nothing left behind


def _cli(argv, capsys):
    from nvs_jax.cli import main

    code = main(argv)
    captured = capsys.readouterr()
    return code, captured.err.strip()


def _one_line_error(err: str, *needles: str) -> None:
    assert err.count("\n") == 0 and "Traceback" not in err, err
    assert err.startswith("nvs-jax "), err
    for n in needles:
        assert n in err, (n, err)


@pytest.mark.parametrize("family, bad, good, flag", [
    ("category", ["--size", "100000"], ["--size", "16"], "--size"),
    ("category", ["--size", "4"], ["--size", "16"], "--size"),
    ("category", ["--seed", "-1"], ["--seed", "1"], "--seed"),
    ("category", ["--scenes", "1"], ["--scenes", "2"], "--scenes"),
    ("room", ["--scenes", "2"], ["--scenes", "3"], "--scenes"),
    ("category", ["--scenes", "2", "--val-views", "3"], ["--scenes", "2"], "--val-views"),
    ("object", ["--val-views", "0"], ["--val-views", "1"], "--val-views"),
    ("object", ["--object", "teapot"], ["--object", "cube"], "--object"),
])
def test_cli_generate_bad_argument_leaves_nothing_behind(tmp_path, capsys, family, bad, good, flag):
    out = tmp_path / "ds"
    small = {"category": ["--scenes", "2"], "room": ["--scenes", "3", "--views", "1"],
             "object": ["--views", "1"]}[family]
    code, err = _cli(["generate", family, str(out), "--size", "16", *small, *bad, "--quiet"], capsys)
    assert code == 2
    _one_line_error(err, f"argument {flag}:")
    assert not out.exists()
    code, err = _cli(["generate", family, str(out), "--size", "16", *small, *good, "--quiet"], capsys)
    assert code == 0, err
    assert load_dataset(out, "train").images.shape[0] > 0


def test_cli_generate_into_a_file(tmp_path, capsys):
    f = tmp_path / "notes.txt"
    f.write_text("mine")
    for target in (f, f / "ds"):
        code, err = _cli(["generate", "category", str(target), "--size", "16", "--scenes", "2", "--quiet"], capsys)
        assert code == 2
        _one_line_error(err, "argument OUT:", str(f))
    assert f.read_text() == "mine"
    code, err = _cli(["generate", "category", str(tmp_path / "ds"), "--size", "16", "--scenes", "2", "--quiet"], capsys)
    assert code == 0, err


def test_cli_generate_size_beyond_the_gl_driver(tmp_path, capsys, monkeypatch):
    from nvs_jax.data import render

    out = tmp_path / "ds"
    monkeypatch.setattr(render, "_gl_max_render_side", lambda offscreen: 40)  # a driver allowing 40-px buffers
    code, err = _cli(["generate", "category", str(out), "--size", "16", "--scenes", "2", "--quiet"], capsys)
    assert code == 2
    _one_line_error(err, "argument --size:", "48", "at most 40")
    assert not out.exists()
    monkeypatch.undo()
    code, err = _cli(["generate", "category", str(out), "--size", "16", "--scenes", "2", "--quiet"], capsys)
    assert code == 0, err


def test_resume_record_is_written_only_once_a_view_rendered(tmp_path, monkeypatch):
    from nvs_jax.data.render import Renderer

    def broken(self, *a, **k):
        raise RuntimeError("GL context lost")

    out = tmp_path / "ds"
    monkeypatch.setattr(Renderer, "render", broken)
    with pytest.raises(RuntimeError, match="context lost"):
        generate("category", out, size=16, scenes=2, seed=0, progress=False)
    assert not out.exists()
    (tmp_path / "kept").mkdir()  # a directory the user made is kept, empty
    with pytest.raises(RuntimeError):
        generate("category", tmp_path / "kept", size=16, scenes=2, seed=0, progress=False)
    assert (tmp_path / "kept").is_dir() and not any((tmp_path / "kept").iterdir())
    monkeypatch.undo()
    generate("category", out, size=16, scenes=2, seed=1, progress=False)  # other arguments are welcome
    generate("category", tmp_path / "kept", size=16, scenes=2, seed=1, progress=False)
    assert load_dataset(out, "val").images.shape[0] == 1
    # a directory holding only a record of a generation that never rendered a view claims nothing
    stale = tmp_path / "stale"
    stale.mkdir()
    (stale / ".generate.json").write_text(json.dumps({"family": "category", "size": 100000, "seed": -1}))
    generate("category", stale, size=16, scenes=2, seed=1, progress=False)
    assert _files(stale) == _files(out)


@pytest.mark.parametrize("damage, needle", [
    (lambda p: p.write_bytes(b""), "empty (0 bytes)"),
    (lambda p: p.write_bytes(bytes(range(256)) * 3), "cannot decode image"),
    (lambda p: p.write_bytes(p.read_bytes()[:60]), "cannot decode image"),
])
def test_cli_inspect_corrupt_image_names_the_file(tmp_path, capsys, damage, needle):
    out = tmp_path / "ds"
    assert _cli(["generate", "category", str(out), "--size", "16", "--scenes", "2", "--quiet"], capsys)[0] == 0
    png = out / "train/images/00000.png"
    good = png.read_bytes()
    damage(png)
    code, err = _cli(["inspect", str(out)], capsys)
    assert code == 2
    _one_line_error(err, str(png), needle)
    assert "pip" not in err and "plugin" not in err
    code, err = _cli(["inspect", str(png)], capsys)  # the image itself is no dataset
    assert code == 2
    _one_line_error(err, str(png), "is a file")
    png.write_bytes(good)
    code, err = _cli(["inspect", str(out)], capsys)
    assert code == 0, err


def test_meshes_and_lights_reach_gl_in_the_scene_spec_order():
    """pyrender keeps nodes in sets ordered by memory address: draw order (which decides coinciding
    surfaces) and the order lights are summed in would change from run to run."""
    import trimesh

    from nvs_jax.data.render import Light

    meshes = [textured_mesh(trimesh.creation.box(extents=[1.0 + i, 1, 1]), np.full((4, 4, 3), 9 * i, np.uint8))
              for i in range(12)]
    lights = [Light("directional", intensity=1.0 + i, direction=(0.1 * i, 1.0, -1.0)) for i in range(4)]
    lights += [Light("point", intensity=10.0 + i, position=(0.0, i, 2.0)) for i in range(3)]
    with Renderer((8, 8)) as r:
        scene = r._build(SceneSpec(meshes=meshes, lights=lights))
        widths = [float(np.ptp(n.mesh.primitives[0].positions[:, 0])) for n in scene.mesh_nodes]
        assert widths == pytest.approx([1.0 + i for i in range(12)])
        assert [n.light.intensity for n in scene.light_nodes] == [1.0, 2.0, 3.0, 4.0, 10.0, 11.0, 12.0]
        assert [n.light.intensity for n in scene.directional_light_nodes] == [1.0, 2.0, 3.0, 4.0]
