"""No wrong number reported as valid: a split that does not exist is an error naming it, a camera the
models would read wrongly is refused, a per-scene model is not scored on another scene, and every bad
field of a dataset file gets one line naming the file and the field."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

import toy_model
from nvs_jax import train
from nvs_jax.cli import main as cli_main
from nvs_jax.data import DatasetError, list_splits, load_dataset


@pytest.fixture(scope="module")
def nvs_data(tmp_path_factory):
    from test_train import write_dataset

    return write_dataset(tmp_path_factory.mktemp("nvs") / "data", family="object", splits=("train", "val", "test"),
                         v=4)


def _nerf_dir(nvs_data: Path, dst: Path, splits: dict[str, str]) -> Path:
    """A nerfstudio directory: ``splits`` maps our split names to the transforms file names to write."""
    dst.mkdir()
    for split, name in splits.items():
        spec = json.loads((nvs_data / split / "transforms.json").read_text())
        for f in spec["frames"]:
            shutil.copy(nvs_data / split / f["file_path"], dst / f"{split}_{f['file_path']}")
            f["file_path"] = f"{split}_{f['file_path']}"
            f.pop("depth_file_path")
        (dst / name).write_text(json.dumps(spec))
    return dst


def _one_line(capsys, *argv, message):
    code = cli_main(list(argv))
    err = capsys.readouterr().err
    assert code == 2, err
    assert message in err, err
    assert "Traceback" not in err and err.strip().count("\n") == 0, err


# --------------------------------------------------------------------------------------------------
# Splits that do not exist


def test_a_lone_transforms_json_is_the_train_split_only(nvs_data, tmp_path, capsys):
    d = _nerf_dir(nvs_data, tmp_path / "nerf", {"train": "transforms.json"})
    assert list_splits(d) == ["train"] and len(load_dataset(d, "train").images) == 4
    with pytest.raises(DatasetError, match=r"no split 'test'; it has \['train'\] \(a lone transforms.json is the "
                                           r"split 'train'"):
        load_dataset(d, "test")
    _one_line(capsys, "inspect", str(d), "--split", "test", message="no split 'test'")


def test_a_missing_split_of_transforms_files_is_named(nvs_data, tmp_path, capsys):
    d = _nerf_dir(nvs_data, tmp_path / "nerf", {"train": "transforms_train.json", "test": "transforms_test.json"})
    assert list_splits(d) == ["train", "test"]
    _one_line(capsys, "inspect", str(d), "--split", "val", message="no split 'val'; it has ['train', 'test']")


def test_val_split_that_does_not_exist_is_refused(nvs_data, tmp_path):
    from test_trainer import _one_line_error, _run

    work = tmp_path / "run"
    base = ["train", "toy", "--data", str(nvs_data), "--workdir", str(work), "--preset", "smoke", "size=16", "steps=2"]
    code, _, err = _run(base + ["--val-split", "nosuch"])
    _one_line_error(code, err, "--val-split 'nosuch':")
    assert "has no such split; it has ['train', 'val', 'test']" in err and not work.exists()
    code, _, err = _run(base + ["--val-split", "test"])  # a split that exists may be named
    assert code == 0 and "validation on test" in err, err


def _dv_tree(root: Path, objects=("cube",)) -> Path:
    from test_data_layout import _write_scene

    for obj in objects:
        for split in ("train", "validation", "test"):
            _write_scene(root / split / obj, toy_model.frames(3, seed=len(split)), depth=False)
    return root


def test_a_deepvoxels_split_without_its_intrinsics_is_named(tmp_path, capsys):
    root = _dv_tree(tmp_path / "dv")
    assert list_splits(root) == ["train", "val", "test"]
    (root / "validation" / "cube" / "intrinsics.txt").unlink()
    for call in (lambda: list_splits(root), lambda: load_dataset(root, "train")):
        with pytest.raises(DatasetError, match=r"validation/cube/intrinsics.txt: file not found \(the 'val' split "
                                               r"of object 'cube'\)"):
            call()
    _one_line(capsys, "inspect", str(root), message="validation/cube/intrinsics.txt: file not found")


def test_deepvoxels_grid_scale_zero_is_named_in_its_file(tmp_path):
    root = _dv_tree(tmp_path / "dv")
    k = root / "train" / "cube" / "intrinsics.txt"
    lines = k.read_text().splitlines()
    lines[3] = "0."
    k.write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match=r"train/cube/intrinsics.txt: the grid scale \(line 4\) must be positive"):
        load_dataset(root, "train")


def test_an_interrupted_generate_is_incomplete_not_foreign(tmp_path, capsys):
    d = tmp_path / "half"
    (d / "train").mkdir(parents=True)
    (d / ".generate.json").write_text("{}")
    _one_line(capsys, "inspect", str(d), message="dataset is incomplete (generation was interrupted")


# --------------------------------------------------------------------------------------------------
# Fields of transforms.json


@pytest.mark.parametrize("where, key, value, message", [
    ("top", "fl_x", None, "field 'fl_x' must be a number, got null"),
    ("top", "fl_x", "fifty", "field 'fl_x' must be a number, got \"fifty\""),
    ("top", "h", "tall", "field 'h' must be a number, got \"tall\""),
    ("frame", "scene", "abc", "field 'scene' must be a number, got \"abc\""),
    ("top", "camera_model", "OPENCV_FISHEYE", "camera_model 'OPENCV_FISHEYE' is not a pinhole camera"),
    ("top", "k1", 0.1, "lens distortion (k1=0.1) is not supported"),
    ("frame", "p1", -0.01, "lens distortion (p1=-0.01) is not supported"),
])
def test_bad_fields_of_transforms_json_name_the_file_and_the_field(nvs_data, tmp_path, capsys, where, key, value,
                                                                   message):
    d = tmp_path / "d"
    shutil.copytree(nvs_data, d)
    f = d / "train" / "transforms.json"
    spec = json.loads(f.read_text())
    (spec if where == "top" else spec["frames"][1])[key] = value
    f.write_text(json.dumps(spec))
    with pytest.raises(DatasetError, match="transforms.json") as e:
        load_dataset(d, "train")
    assert message in str(e.value)
    _one_line(capsys, "inspect", str(d), "--split", "train", message=message)


def test_zero_distortion_and_pinhole_models_load(nvs_data, tmp_path):
    d = tmp_path / "d"
    shutil.copytree(nvs_data, d)
    f = d / "train" / "transforms.json"
    spec = json.loads(f.read_text())
    spec.update(camera_model="PINHOLE", k1=0.0, k2=0, p1=0.0, p2=0.0)
    f.write_text(json.dumps(spec))
    np.testing.assert_array_equal(load_dataset(d, "train").intrinsics, load_dataset(nvs_data, "train").intrinsics)


# --------------------------------------------------------------------------------------------------
# A per-scene model on another scene


def test_a_per_scene_model_is_not_scored_on_another_scene(nvs_data, tmp_path):
    from test_trainer import _one_line_error, _run

    from test_train import write_dataset

    work = tmp_path / "run"
    code, _, err = _run(["train", "toy", "--data", str(nvs_data), "--workdir", str(work), "--preset", "smoke",
                         "size=16", "steps=2"])
    assert code == 0, err
    assert json.loads((work / "data.json").read_text())["scene"] == {"root": str(nvs_data.resolve()), "object": None}
    other = write_dataset(tmp_path / "other", family="object", splits=("train", "test"), v=4)
    code, _, err = _run(["evaluate", "--workdir", str(work), "--data", str(other)])
    _one_line_error(code, err, "a per-scene model scores only the scene it was trained on")
    assert str(other.resolve()) in err and str(nvs_data.resolve()) in err and not (work / "eval_test").exists()
    code, _, err = _run(["evaluate", "--workdir", str(work), "--data", str(nvs_data)])  # its own test split
    assert code == 0, err


def test_generated_scenes_are_told_apart_by_object_and_seed():
    from nvs_jax.data import Dataset

    def ds(**meta):
        f = toy_model.frames(2)
        return Dataset(f.images, None, f.intrinsics, f.c2w, f.scene, None,
                       {"generator": "nvs_jax.data.generate", "family": "object", **meta})

    spec = toy_model.SPEC
    a = train.scene_of(ds(object="pedestal", seed=0, split="train"))
    assert a == train.scene_of(ds(object="pedestal", seed=0, split="test", dataset_root="/elsewhere"))
    assert a != train.scene_of(ds(object="cube", seed=0)) and a != train.scene_of(ds(object="pedestal", seed=1))
    assert train.scene_of(toy_model.frames()) is None  # an in-memory dataset: unknown, not checked
    work = Path("/nonexistent")
    train.check_scene(spec, work, ds(object="cube", seed=0), "x")  # a run without data.json: not checked
