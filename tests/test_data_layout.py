"""The official DeepVoxels layout: a scene rendered by our own renderer, written out the way the
DeepVoxels data is stored (``{train,validation,test}/<object>/`` with ``rgb/``, ``pose/``, ``depth/`` and
``intrinsics.txt``), read back through `load_dataset`. The geometry check is independent of how the
files were written: depth unprojected from one view, moved with the loaded poses into another and
projected with the loaded intrinsics must agree with that view's own depth."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from nvs_jax import camera
from nvs_jax.data import DatasetError, generate, list_splits, load_dataset

SIZE = 64


def _write_scene(folder: Path, ds, *, depth=True, k_file=None, size_line=None, world2cam=False):
    """Write ``ds`` as one DeepVoxels scene folder: 8-bit RGB, OpenCV camera-to-world poses (alternately
    one line of 16 numbers and four lines of four, as the official ``load_pose`` reads both), uint16
    depth in units of 1e-4 and the five-line ``intrinsics.txt``."""
    import imageio.v3 as iio

    (folder / "rgb").mkdir(parents=True)
    (folder / "pose").mkdir()
    if depth:
        (folder / "depth").mkdir()
    k = ds.intrinsics[0].astype(np.float64) if k_file is None else k_file
    h, w = ds.image_size if size_line is None else size_line
    lines = [f"{k[0, 0]:.6f} {k[0, 2]:.6f} {k[1, 2]:.6f} 0.", "0. 0. 0.", "1.4", "1.", f"{h} {w}"]
    if world2cam:
        lines.append("1")
    (folder / "intrinsics.txt").write_text("\n".join(lines) + "\n")
    for i in range(ds.images.shape[0]):
        name = f"{i:06d}"
        iio.imwrite(folder / "rgb" / f"{name}.png", np.round(ds.images[i] * 255).astype(np.uint8))
        pose = ds.c2w[i].astype(np.float64)
        pose = np.linalg.inv(pose) if world2cam else pose
        text = (" ".join(f"{x:.9f}" for x in pose.reshape(-1)) if i % 2 == 0
                else "\n".join(" ".join(f"{x:.9f}" for x in row) for row in pose))
        (folder / "pose" / f"{name}.txt").write_text(text + "\n")
        if depth:
            d = np.round(ds.depths[i].astype(np.float64) * 1e4)
            assert d.max() < 65535
            iio.imwrite(folder / "depth" / f"{name}.png", d.astype(np.uint16))


@pytest.fixture(scope="module")
def ours(tmp_path_factory):
    d = generate("object", tmp_path_factory.mktemp("obj") / "ds", size=SIZE, views=12, seed=5, progress=False)
    return {s: load_dataset(d, s) for s in ("train", "val", "test")}


@pytest.fixture(scope="module")
def dv_root(ours, tmp_path_factory):
    root = tmp_path_factory.mktemp("dv") / "deepvoxels"
    _write_scene(root / "train" / "pedestal", ours["train"])
    # validation states its intrinsics for images twice the size: the loader rescales them
    k2 = camera.scale_intrinsics(ours["val"].intrinsics[0], 2.0).astype(np.float64)
    _write_scene(root / "validation" / "pedestal", ours["val"], k_file=k2, size_line=(2 * SIZE, 2 * SIZE))
    # test: no depth (as in DeepVoxels' own test sets), world-to-camera poses flagged on line 6
    _write_scene(root / "test" / "pedestal", ours["test"], depth=False, world2cam=True)
    return root


def _bilinear(img, u, v):
    h, w = img.shape
    u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
    fu, fv = u - u0, v - v0
    taps = np.stack([img[np.clip(v0 + dv, 0, h - 1), np.clip(u0 + du, 0, w - 1)]
                     for dv in (0, 1) for du in (0, 1)])
    weights = np.stack([(1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv])
    return (taps * weights).sum(0), taps


def _reprojection_errors(a, b):
    """Relative depth error of A's surface points seen by B, on pixels both see and B sees smoothly."""
    da, ka, kb = a["depth"].astype(np.float64), a["k"].astype(np.float64), b["k"].astype(np.float64)
    v, u = np.nonzero(da > 0)
    z = da[v, u]
    pa = np.stack([(u - ka[0, 2]) / ka[0, 0] * z, (v - ka[1, 2]) / ka[1, 1] * z, z], -1)
    b_from_a = np.linalg.inv(b["c2w"].astype(np.float64)) @ a["c2w"].astype(np.float64)
    pb = pa @ b_from_a[:3, :3].T + b_from_a[:3, 3]
    ub = kb[0, 0] * pb[:, 0] / pb[:, 2] + kb[0, 2]
    vb = kb[1, 1] * pb[:, 1] / pb[:, 2] + kb[1, 2]
    h, w = b["depth"].shape
    inside = (ub >= 0) & (ub <= w - 1) & (vb >= 0) & (vb <= h - 1) & (pb[:, 2] > 0)
    db, taps = _bilinear(b["depth"].astype(np.float64), ub[inside], vb[inside])
    zb = pb[inside, 2]
    smooth = (taps.min(0) > 0) & (taps.max(0) - taps.min(0) < 0.03 * taps.max(0))
    same = smooth & (np.abs(db - zb) < 0.05 * zb)  # B sees this surface, not an occluder in front of it
    return np.abs(db - zb)[same] / zb[same]


def _view(ds, i):
    return {"depth": ds.depths[i], "k": ds.intrinsics[i], "c2w": ds.c2w[i]}


def test_loaded_poses_reproject_the_loaded_depth(dv_root):
    train = load_dataset(dv_root, "train")
    assert train.depths is not None and train.meta["layout"] == "deepvoxels"
    centres = train.c2w[:, :3, 3]
    errs, counts = [], []
    for a in range(6):  # each view against its nearest neighbour
        dist = np.linalg.norm(centres - centres[a], axis=1)
        dist[a] = np.inf
        rel = _reprojection_errors(_view(train, a), _view(train, int(np.argmin(dist))))
        assert rel.size > 200, f"view {a}: only {rel.size} co-visible pixels"
        errs.append(rel)
        counts.append(rel.size)
    rel = np.concatenate(errs)
    print(f"\nDeepVoxels layout reprojection over {sum(counts)} pixels: median {np.median(rel):.2e}, "
          f"p95 {np.percentile(rel, 95):.2e}")
    assert np.median(rel) < 1e-3 and np.percentile(rel, 95) < 5e-3
    # a transposed pose (world-to-camera taken for camera-to-world) cannot reproject
    wrong = dict(_view(train, 1), c2w=np.linalg.inv(train.c2w[1].astype(np.float64)))
    bad = _reprojection_errors(_view(train, 0), wrong)
    assert bad.size < 50 or np.median(bad) > 1e-2


def test_loaded_values_follow_our_conventions(dv_root, ours):
    for split, folder in (("train", "train"), ("val", "validation"), ("test", "test")):
        ds = load_dataset(dv_root, split)
        ref = ours[split]
        assert ds.meta["split"] == split and ds.meta["object"] == "pedestal"
        assert Path(ds.meta["source"]) == dv_root / folder / "pedestal"
        np.testing.assert_allclose(ds.images, ref.images, atol=0.5 / 255 + 1e-6)
        np.testing.assert_allclose(ds.c2w, ref.c2w, atol=1e-5)  # test: inverted from world-to-camera
        np.testing.assert_allclose(ds.intrinsics, ref.intrinsics, atol=1e-4)  # val: rescaled from 2x
        assert ds.meta["near_plane"] == 1.4 and ds.meta["grid_barycenter"] == [0.0, 0.0, 0.0]
        if split == "test":
            assert ds.depths is None and ds.meta["world2cam_poses"]
        else:
            np.testing.assert_allclose(ds.depths, ref.depths, atol=0.5e-4 + 1e-6)
            assert np.array_equal(ds.depths == 0, ref.depths == 0)
    # across splits too: a val view against its nearest training view
    train, val = load_dataset(dv_root, "train"), load_dataset(dv_root, "val")
    j = int(np.argmin(np.linalg.norm(train.c2w[:, :3, 3] - val.c2w[0, :3, 3], axis=1)))
    rel = _reprojection_errors(_view(val, 0), _view(train, j))
    assert rel.size > 100 and np.median(rel) < 1e-3


def test_tree_folders_are_the_splits(dv_root, ours, tmp_path):
    assert list_splits(dv_root) == ["train", "val", "test"]
    # an object's folder inside the tree finds its siblings in the other splits
    for start in ("train", "validation", "test"):
        ds = load_dataset(dv_root / start / "pedestal", "val")
        assert ds.images.shape[0] == ours["val"].images.shape[0]
        assert Path(ds.meta["source"]) == dv_root / "validation" / "pedestal"
    assert list_splits(dv_root / "test" / "pedestal") == ["train", "val", "test"]
    # several objects: name one
    root = tmp_path / "two"
    shutil.copytree(dv_root, root)
    shutil.copytree(root / "train" / "pedestal", root / "train" / "mug")
    with pytest.raises(DatasetError, match=r"several objects \(mug, pedestal\)"):
        load_dataset(root, "train")
    assert load_dataset(root, "train", object_name="mug").meta["object"] == "mug"
    with pytest.raises(DatasetError, match="no split 'val'"):
        load_dataset(root, "val", object_name="mug")  # mug has only a train folder
    assert list_splits(root, object_name="mug") == ["train"]
    with pytest.raises(DatasetError, match="no object 'teapot'.*mug"):
        load_dataset(root, "train", object_name="teapot")
    with pytest.raises(DatasetError, match="folder of object 'pedestal', not 'mug'"):
        load_dataset(root / "train" / "pedestal", "train", object_name="mug")
    # a lone scene folder is one split, never silently another's
    lone = tmp_path / "lone"
    shutil.copytree(dv_root / "train" / "pedestal", lone)
    assert load_dataset(lone).images.shape[0] == ours["train"].images.shape[0]
    with pytest.raises(DatasetError, match="no split 'val'.*lone scene folder"):
        load_dataset(lone, "val")


def test_cli_inspect_reads_the_tree(dv_root, capsys):
    from nvs_jax.cli import main

    assert main(["inspect", str(dv_root), "--out", str(dv_root.parent / "sheet.png")]) == 0
    report = json.loads(capsys.readouterr().out.split("\ncontact sheet:")[0])
    assert list(report) == ["train", "val", "test"]
    assert report["val"]["frames"] == 4 and report["test"]["depth_min"] is None
    assert main(["inspect", str(dv_root), "--object", "teapot"]) == 2
    assert "teapot" in capsys.readouterr().err


@pytest.mark.parametrize("damage, match", [
    (lambda s: (s / "depth" / "000001.png").write_bytes(b""), r"depth/000001.png: depth image file is empty"),
    (lambda s: (s / "depth" / "000002.png").unlink(), r"depth/000002.png: depth image file not found"),
    (lambda s: (s / "rgb" / "000003.png").write_bytes(b"\x89PNG\r\n\x1a\n broken"), r"rgb/000003.png: cannot decode"),
    (lambda s: (s / "pose" / "000001.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0 0 0 0"), r"000001.txt.*16 numbers"),
    (lambda s: (s / "pose" / "000002.txt").write_text("2 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1"), r"000002.txt.*orthonormal"),
    (lambda s: (s / "pose" / "000004.txt").unlink(), r"000004.txt: pose file not found"),
    (lambda s: (s / "intrinsics.txt").write_text("100 31.5 31.5 0.\n0. 0. 0.\n1.4\n"), r"intrinsics.txt: expected"),
])
def test_corrupt_deepvoxels_files_raise_naming_the_file(dv_root, tmp_path, damage, match):
    root = tmp_path / "dv"
    shutil.copytree(dv_root, root)
    damage(root / "train" / "pedestal")
    with pytest.raises(DatasetError, match=match):
        load_dataset(root, "train")


def test_deepvoxels_takes_its_grid_from_the_official_layout(dv_root, tmp_path):
    """Training on an official-layout scene puts DeepVoxels' grid where its intrinsics.txt says: centre =
    the barycenter, side = the scale (the official voxel size is scale / R), the first frustum plane at the
    near plane; the run's config.json holds them, and grid_from_data=false keeps the preset's grid. The
    train, evaluate and render commands work on the tree."""
    import dataclasses

    from nvs_jax import deepvoxels as dv
    from nvs_jax import models, train

    root = tmp_path / "moved"
    shutil.copytree(dv_root, root)
    k = root / "train" / "pedestal" / "intrinsics.txt"
    lines = k.read_text().splitlines()
    lines[1], lines[2], lines[3] = "0.1 -0.2 0.3", "1.25", "2.5"
    k.write_text("\n".join(lines) + "\n")
    spec = models.get("deepvoxels")
    ds = load_dataset(root / "train" / "pedestal", image_size=16)
    _, mc = train.resolve_config(spec, "smoke", {})
    got = dv.configure(mc, ds)
    assert got.grid_center == (0.1, -0.2, 0.3) and got.grid_side == 2.5 and got.near_plane == 1.25
    assert got.grid.voxel_size == 2.5 / mc.grid_resolution
    depths = np.asarray(dv.plane_depths(got, ds.c2w[0]))
    np.testing.assert_allclose(depths[:2], [1.25, 1.25 + 2.5 / mc.grid_resolution], rtol=1e-6)
    assert dv.configure(dataclasses.replace(mc, grid_from_data=False), ds) == dataclasses.replace(mc, grid_from_data=False)
    # the commands a user types, on the tree: train, evaluate the test split (no depth there), a spiral
    from nvs_jax.cli import main

    work = tmp_path / "run"
    scene = str(root / "train" / "pedestal")
    assert main(["train", "deepvoxels", "--data", scene, "--workdir", str(work), "--preset", "smoke", "steps=2",
                 "progress=false", "tensorboard=false", "num_devices=1"]) == 0
    stored = json.loads((work / "config.json").read_text())["model_config"]
    assert stored["grid_center"] == [0.1, -0.2, 0.3] and stored["grid_side"] == 2.5 and stored["near_plane"] == 1.25
    assert main(["evaluate", "deepvoxels", "--workdir", str(work), "--data", scene, "--split", "test",
                 "--checkpoint", "latest"]) == 0
    res = json.loads((work / "eval_test" / "metrics.json").read_text())
    assert res["num_examples"] == len(load_dataset(scene, "test").images) and "psnr" in res["metrics"]
    gif = tmp_path / "spiral.gif"
    assert main(["render", "deepvoxels", "--workdir", str(work), "--path", "spiral", "--frames", "3",
                 "--out", str(gif)]) == 0
    import imageio.v3 as iio

    assert iio.imread(gif, index=None).shape[:3] == (3, 16, 16)
