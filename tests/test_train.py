"""The shared trainer on the pixel-regression baseline (``im2im_pixels``, the cheapest model): configs,
exact resumption after SIGKILL, sharded = unsharded, the non-finite guard, no recompilation, and the
command line (errors, evaluate, render, report)."""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from nvs_jax import camera, commands, models, train
from nvs_jax.synsin_baselines import Im2ImPixelsConfig, pose_code
from nvs_jax.data import Dataset, load_dataset

SIZE = 16
# One encoder stage keeps compilation short; every test in this file shares these compiled steps.
SMOKE = {"features": "8", "pose_features": "8", "progress": "false", "eval_every": "0", "image_every": "0",
         "log_every": "1", "tensorboard": "false"}


# --------------------------------------------------------------------------------------------------
# Tiny room datasets, in memory and in the nvs_jax layout on disk



def _one_device_flags() -> str:
    """This process's XLA flags (the suite's compiler options, `conftest.py`) on one host device: the
    reference is compiled with the same options, so the two processes can agree bit for bit."""
    flags = [f for f in os.environ.get("XLA_FLAGS", "").split() if "xla_force_host_platform_device_count" not in f]
    return " ".join(flags + ["--xla_force_host_platform_device_count=1"])

def _views(rng, v):
    """Smooth random images (so a network can fit them) with depth, and poses near the identity."""
    yy, xx = np.mgrid[0:SIZE, 0:SIZE] / SIZE
    images = []
    for _ in range(v):
        a, b, c = rng.uniform(-3, 3, 3)
        img = np.stack([np.sin(a * xx + b), np.cos(b * yy + c), np.sin(c * (xx + yy) + a)], -1) * 0.5 + 0.5
        images.append(img)
    depths = rng.uniform(1.0, 3.0, (v, SIZE, SIZE)).astype(np.float32)
    k = camera.intrinsics_from_fov(60.0, (SIZE, SIZE))
    c2w = np.stack([camera.perturb_pose(np.eye(4), rng=rng) for _ in range(v)]).astype(np.float32)
    return np.stack(images).astype(np.float32), depths, np.repeat(k[None], v, 0).astype(np.float32), c2w


def room_dataset(v=8, seed=0, split="train") -> Dataset:
    images, depths, ks, c2w = _views(np.random.default_rng(seed), v)
    pairs = np.array([[i, i + 1] for i in range(0, v - 1, 2)] + [[i + 1, i] for i in range(0, v - 1, 2)], np.int32)
    return Dataset(images, depths, ks, c2w, np.zeros(v, np.int32), pairs, {"family": "room", "split": split})


def write_dataset(root: Path, family="room", splits=("train", "val", "test"), v=8) -> Path:
    """A dataset in the nvs_jax layout (meta.json, <split>/transforms.json, PNG, .npy depth, pairs.json)."""
    import imageio.v3 as iio

    root.mkdir(parents=True)
    for s, split in enumerate(splits):
        images, depths, ks, c2w = _views(np.random.default_rng(10 + s), v)
        d = root / split
        d.mkdir()
        frames = []
        for i in range(v):
            iio.imwrite(d / f"{i:03d}.png", (images[i] * 255 + 0.5).astype(np.uint8))
            np.save(d / f"{i:03d}_depth.npy", depths[i])
            frames.append({"file_path": f"{i:03d}.png", "depth_file_path": f"{i:03d}_depth.npy",
                           "transform_matrix": camera.opencv_to_opengl(c2w[i]).tolist(), "scene": 0})
        spec = {**camera.intrinsics_to_file(ks[0]), "w": SIZE, "h": SIZE, "frames": frames}
        (d / "transforms.json").write_text(json.dumps(spec))
        if family == "room":
            pairs = [[i, i + 1] for i in range(0, v - 1, 2)] + [[i + 1, i] for i in range(0, v - 1, 2)]
            (d / "pairs.json").write_text(json.dumps({"pairs": pairs}))
    meta = {"family": family, "complete": True, "splits": list(splits), "format_version": 1, "seed": 0}
    (root / "meta.json").write_text(json.dumps(meta))
    return root


def smoke(**over):
    spec = models.get("im2im_pixels")
    return spec, *train.resolve_config(spec, "smoke", {**SMOKE, **{k: str(v) for k, v in over.items()}})


def leaves(tree):
    return [np.asarray(x) for x in jax.tree.leaves(jax.device_get(tree))]


# --------------------------------------------------------------------------------------------------
# Configs


def test_presets_overrides_and_their_errors():
    spec = models.get("im2im_pixels")
    assert set(spec.presets) >= {"smoke", "cpu", "paper"}
    tc, mc = train.resolve_config(spec, "smoke", {"steps": "7", "model.lr": "0.5", "features": "(4, 8)",
                                                  "train.nan_guard": "off"})
    assert (tc.steps, mc.lr, mc.features, tc.nan_guard) == (7, 0.5, (4, 8), False)
    assert tc.batch_size == spec.presets["smoke"][0]["batch_size"]
    with pytest.raises(train.ConfigError, match=r"unknown config key 'stepz'.*valid keys: .*batch_size.*pose_features"):
        train.resolve_config(spec, "smoke", {"stepz": "1"})
    with pytest.raises(train.ConfigError, match="unknown preset 'huge'.*smoke"):
        train.resolve_config(spec, "huge")
    with pytest.raises(train.ConfigError, match="steps='x'"):
        train.resolve_config(spec, "smoke", {"steps": "x"})
    with pytest.raises(train.ConfigError, match="batch_size must be positive"):
        train.resolve_config(spec, "smoke", {"batch_size": "0"})
    with pytest.raises(train.ConfigError, match="not key=value"):
        train.parse_overrides(["steps"])
    # The resolved config survives its JSON form exactly (tuples included).
    d = json.loads(json.dumps(train.config_to_dict(spec, "smoke", tc, mc)))
    assert train.config_from_dict(spec, d) == (tc, mc)
    with pytest.raises(models.UnknownModelError, match="unknown model 'nope'.*im2im"):
        models.get("nope")


@pytest.mark.parametrize("name,extra", [
    ("synsin", {}), ("deepvoxels", {}), ("dv_tatarchenko", {}),
    ("rgbdgan_stylegan", {"widths": "(8, 8, 8, 8)", "d_widths": "(8, 8, 8, 8)"})])
def test_image_size_is_one_fact(name, extra):
    """``image_size=`` (bare, ``train.`` or ``model.``) sets the size the data is resized to and, for a
    model built for one size, its config's field, which every preset's schedule takes (breaks if the
    trainer and the model read two fields, or a bare key is refused as ambiguous)."""
    spec = models.get(name)
    for preset, (over, cfg) in spec.presets.items():
        tc, mc = train.resolve_config(spec, preset)
        assert tc.image_size == getattr(mc, "image_size", over.get("image_size", 0)), preset
    for key in ("image_size", "train.image_size", "model.image_size"):
        if key == "model.image_size" and not hasattr(spec.presets["smoke"][1], "image_size"):
            continue
        tc, mc = train.resolve_config(spec, "smoke", {key: "32", **extra})
        assert tc.image_size == 32 and getattr(mc, "image_size", 32) == 32, key
    if hasattr(mc, "image_size"):  # a preset may not state the size twice
        with pytest.raises(ValueError, match="image_size is a field of"):
            models.ModelSpec(name="twice", family=spec.family, config=spec.config, init=spec.init,
                             train_step=spec.train_step, predict=spec.predict,
                             presets={"smoke": ({"image_size": 16}, spec.presets["smoke"][1])})


def test_pose_code_is_the_row_major_rt_of_tgt_from_src():
    t = np.random.default_rng(0).normal(size=(3, 4, 4)).astype(np.float32)
    code = np.asarray(pose_code(t))
    for b in range(3):
        ref = [t[b, i, j] for i in range(3) for j in range(4)]  # R row by row, each row followed by t_i
        np.testing.assert_array_equal(code[b], ref)
    with pytest.raises(ValueError, match="tgt_from_src"):
        pose_code(np.zeros((3, 3, 4)))
    with pytest.raises(ValueError, match="divisible by 8"):
        models.get("im2im_pixels").init(Im2ImPixelsConfig(features=(4, 4, 4)),
                                        {"src_image": np.zeros((1, 12, 12, 3)), "tgt_from_src": np.zeros((1, 4, 4))},
                                        key=None)


# --------------------------------------------------------------------------------------------------
# Exact resumption after SIGKILL


def kill_after_checkpoint(cmd, env, ckdir: Path, step: int) -> int:
    """Run ``cmd``, SIGKILL it as soon as a checkpoint of ``step`` or later exists in ``ckdir``; return
    the latest checkpointed step."""
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:
        done = [int(p.name) for p in ckdir.glob("*") if p.name.isdigit()] if ckdir.exists() else []
        if any(s >= step for s in done):
            proc.send_signal(signal.SIGKILL)
            break
        time.sleep(0.002)
    proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL, "the run finished before it could be killed"
    return max(int(p.name) for p in ckdir.glob("*") if p.name.isdigit())


def _cli(*args):
    return [sys.executable, "-m", "nvs_jax.cli", *args]


STEPS = 16  # of the reference run; checkpoints every 2 steps, the last 2 kept


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted run on one device: (dataset dir, work dir, FitResult)."""
    root = tmp_path_factory.mktemp("reference")
    data = write_dataset(root / "data", splits=("train",))
    spec, tc, mc = smoke(steps=STEPS, ckpt_every=2, keep=2, num_devices=1)
    result = train.fit(spec, load_dataset(data, "train"), root / "run", tc, mc)
    return data, root / "run", result


def test_resume_after_sigkill_gives_the_uninterrupted_parameters(tmp_path, reference):
    data, ref_dir, ref = reference
    argv = ["train", "im2im_pixels", "--data", str(data), "--workdir", str(tmp_path / "killed"), "--preset", "smoke",
            f"steps={STEPS}", "ckpt_every=2", "keep=2", *(f"{k}={v}" for k, v in SMOKE.items())]
    # A fresh process on one device: the program the reference ran, compiled anew. The resumed process
    # loads that executable from the persistent cache instead of compiling it a second time.
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "XLA_FLAGS": _one_device_flags(),
           "JAX_COMPILATION_CACHE_DIR": str(tmp_path / "xla_cache"),
           "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0", "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "-1"}
    work = tmp_path / "killed"
    killed_at = kill_after_checkpoint(_cli(*argv), env, work / "checkpoints", STEPS // 2)
    assert STEPS // 2 <= killed_at < STEPS

    res = subprocess.run(_cli(*argv), env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert f"resumed at step {killed_at}" in res.stderr

    spec, tc, mc = smoke(steps=STEPS)
    ds = load_dataset(data, "train")
    mesh = train.make_mesh(1)
    batch = train.get_batch(ds, np.arange(tc.batch_size))
    b = train.restore_state(spec, tc, mc, work, batch, mesh, "latest")
    assert int(ref.state.step) == int(b.step) == STEPS
    for x, y in zip(leaves(ref.state), leaves(b), strict=True):
        np.testing.assert_array_equal(x, y)
    # Equality is not trivial: the parameters still move from step to step.
    before = train.restore_state(spec, tc, mc, ref_dir, batch, mesh, STEPS - 2)
    assert max(float(np.max(np.abs(x - y))) for x, y in zip(leaves(before.params), leaves(b.params))) > 1e-5

    # The resumed log has each step once, in order, with the uninterrupted run's losses.
    def losses(w):
        recs = [json.loads(ln) for ln in (w / "metrics.jsonl").read_text().splitlines()]
        return [(r["step"], r["loss"]) for r in recs if "loss" in r]

    assert losses(work) == losses(ref_dir)
    assert [s for s, _ in losses(work)] == list(range(1, STEPS + 1))


# --------------------------------------------------------------------------------------------------
# Sharding, recompilation, the guard


def test_sharded_equals_unsharded_and_no_recompile(tmp_path, reference):
    assert len(jax.devices()) == 2
    data, _, ref = reference
    ds = load_dataset(data, "train")
    spec, tc, mc = smoke(steps=STEPS, ckpt_every=2, keep=2, num_devices=2)
    # The jitted step `fit` uses (cached per model, config and mesh); other tests in this process may
    # have compiled it for other shapes already, so only the entries these calls add are counted.
    step_fn = train.make_train_step(spec, mc, train.make_mesh(2), nan_guard=True)
    before = step_fn._cache_size()
    two = train.fit(spec, ds, tmp_path / "two", tc, mc)
    after = step_fn._cache_size()
    assert after >= 1 and after - before <= 1  # this step ran, compiled at most once
    assert two.state.params["g"]["Conv_0"]["kernel"].sharding.mesh.size == 2
    assert ref.state.params["g"]["Conv_0"]["kernel"].sharding.mesh.size == 1
    for x, y in zip(leaves(ref.state), leaves(two.state), strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-6)
    # A second run with the same shapes reuses the compiled step.
    _, tc3, _ = smoke(steps=3, num_devices=2)
    train.fit(spec, ds, tmp_path / "again", tc3, mc)
    assert train.make_train_step(spec, mc, train.make_mesh(2), nan_guard=True) is step_fn
    assert step_fn._cache_size() == after


def test_a_batch_that_does_not_split_over_the_devices_is_refused(tmp_path):
    spec, tc, mc = smoke(batch_size=3)
    with pytest.raises(train.ConfigError, match="batch_size=3 must be divisible by the 2 devices"):
        train.fit(spec, room_dataset(), tmp_path / "w", tc, mc)


def test_nan_guard_stops_at_the_step_saves_debug_and_keeps_checkpoints(tmp_path):
    ds = room_dataset()
    spec, tc, mc = smoke(steps=8, ckpt_every=2)
    n = len(ds)

    def first_use(frame):  # the first step whose batch holds a pair with this frame (source or target)
        return next(s for s in range(100)
                    if np.isin(ds.pairs[train.batch_indices(n, tc.batch_size, seed=tc.seed, step=s)], frame).any())

    frame = next(f for f in range(ds.images.shape[0]) if 2 <= first_use(f) < 8)
    bad_step = first_use(frame)
    images = ds.images.copy()
    images[frame, 3, 4, 1] = np.nan
    bad = Dataset(images, ds.depths, ds.intrinsics, ds.c2w, ds.scene, ds.pairs, ds.meta)
    with pytest.raises(train.NonFiniteError) as err:
        train.fit(spec, bad, tmp_path / "w", tc, mc)
    e = err.value
    assert e.step == bad_step and e.term == "loss/l1"
    assert f"non-finite loss/l1 = nan at step {bad_step}" in str(e)
    report = json.loads((e.debug_dir / "report.json").read_text())
    assert report["step"] == bad_step and "loss/l1" in report["non_finite"]
    saved = np.load(e.debug_dir / "batch.npz")
    assert np.isnan(saved["tgt_image"]).any() or np.isnan(saved["src_image"]).any()
    # Earlier checkpoints survive, and the debug state is the finite state before the bad step.
    ck = train.Checkpoints(tmp_path / "w", tc.keep, read_only=True)
    assert ck.latest_step() == (bad_step // 2) * 2
    ck.close()
    import orbax.checkpoint as ocp

    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), train.restore_state(
        spec, tc, mc, tmp_path / "w", train.get_batch(ds, [0, 1]), train.make_mesh(0), "latest"))
    dbg = ocp.StandardCheckpointer().restore((e.debug_dir / "state").absolute(), abstract)
    assert int(dbg.step) == bad_step
    assert all(np.all(np.isfinite(x)) for x in leaves(dbg.params))
    # Looked at late (no logging or checkpoints until the end), the guard names the same step and saves the
    # same state and batch.
    _, late, _ = smoke(steps=12, ckpt_every=0, log_every=0)
    with pytest.raises(train.NonFiniteError) as err2:
        train.fit(spec, bad, tmp_path / "late", late, mc)
    assert err2.value.step == bad_step
    np.testing.assert_array_equal(np.load(err2.value.debug_dir / "batch.npz")["index"], saved["index"])
    dbg2 = ocp.StandardCheckpointer().restore((err2.value.debug_dir / "state").absolute(), abstract)
    for x, y in zip(leaves(dbg), leaves(dbg2), strict=True):
        np.testing.assert_array_equal(x, y)
    # The same run on clean data passes through that step (the guard is not what stops it).
    clean = train.fit(spec, ds, tmp_path / "clean", tc, mc)
    assert int(clean.state.step) == 8


# --------------------------------------------------------------------------------------------------
# Command line


def _run(argv):
    """``nvs-jax ARGV`` in-process through `commands.register`: (exit code, stdout, stderr)."""
    parser = argparse.ArgumentParser(prog="nvs-jax")
    commands.register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = args.func(args)
    return code, out.getvalue(), err.getvalue()


def test_command_line_errors_are_one_line_with_exit_code_2(tmp_path):
    room = write_dataset(tmp_path / "room", splits=("train",), v=4)
    obj = write_dataset(tmp_path / "object", family="object", splits=("train",), v=4)
    other = tmp_path / "other"
    other.mkdir()
    (other / "config.json").write_text(json.dumps({"model": "deepvoxels", "train": {}, "model_config": {}}))
    base = ["--data", str(room), "--workdir", str(tmp_path / "w")]
    cases = [
        (["train", "im2imm", *base], "unknown model 'im2imm'"),
        (["train", "im2im_pixels", *base, "--preset", "laptop"], "unknown preset 'laptop'"),
        (["train", "im2im_pixels", *base, "--preset", "smoke", "lr=1", "widht=3"], "unknown config key 'widht'"),
        (["train", "im2im_pixels", "--data", str(obj), "--workdir", str(tmp_path / "w")],
         "holds a 'object' dataset; model 'im2im_pixels' needs a 'room' dataset"),
        (["train", "im2im_pixels", "--data", str(room), "--workdir", str(other)], "holds a run of model 'deepvoxels'"),
        (["train", "im2im_pixels", "--data", str(tmp_path / "missing"), "--workdir", str(tmp_path / "w")],
         "not found"),
        (["evaluate", "im2im_pixels", "--workdir", str(other), "--data", str(room)],
         "holds a run of model 'deepvoxels'"),
        (["report", str(tmp_path / "nothing"), "--out", str(tmp_path / "r.md")], "no metrics.json"),
    ]
    for argv, message in cases:
        code, _, err = _run(argv)
        assert code == 2, (argv, err)
        assert message in err and "Traceback" not in err and err.count("\n") == 1, (argv, err)
    assert not (tmp_path / "w").exists()  # nothing was written by the refused commands


def test_train_evaluate_render_report_end_to_end(tmp_path):
    data = write_dataset(tmp_path / "data")
    work = tmp_path / "run"
    common = ["features=8", "pose_features=8", "progress=false", "log_every=1"]
    code, _, err = _run(["train", "im2im_pixels", "--data", str(data), "--workdir", str(work), "--preset", "smoke",
                         "steps=4", *common])
    assert code == 0, err
    cfg = json.loads((work / "config.json").read_text())
    assert cfg["model"] == "im2im_pixels" and cfg["train"]["steps"] == 4 and cfg["model_config"]["features"] == [8]
    assert sorted(int(p.name) for p in (work / "checkpoints").iterdir()) == [2, 4]  # keep=2 of 0, 2, 4
    assert [p.name for p in (work / "best").iterdir()] and list((work / "images").glob("step_*.png"))
    assert list((work / "tb").glob("events.out.tfevents.*"))
    # A checkpoint of another config is refused; the same config (longer) resumes; a finished run is a no-op.
    code, _, err = _run(["train", "im2im_pixels", "--data", str(data), "--workdir", str(work), "pose_features=16"])
    assert code == 2 and "model.pose_features" in err
    code, _, err = _run(["train", "im2im_pixels", "--data", str(data), "--workdir", str(work), "steps=6"])
    assert code == 0 and "resumed at step 4, finished at step 6" in err
    assert sorted(int(p.name) for p in (work / "checkpoints").iterdir()) == [4, 6]

    code, out, err = _run(["evaluate", "im2im_pixels", "--workdir", str(work), "--data", str(data), "--checkpoint",
                           "latest"])
    assert code == 0, err
    res = json.loads((work / "eval_test" / "metrics.json").read_text())
    assert res["step"] == 6 and res["num_examples"] == 8
    assert {"psnr", "ssim", "psnr_vis", "psnr_invis", "ssim_vis", "ssim_invis"} <= set(res["metrics"])
    rows = list(csv.DictReader(open(work / "eval_test" / "per_example.csv")))
    assert [int(r["index"]) for r in rows] == list(range(8))
    # Per-example PSNR against a naive NumPy PSNR of the model's own predictions.
    test = load_dataset(data, "test")
    spec, tc, mc, _ = train.load_run(work)
    mesh = train.make_mesh(0)
    state = train.restore_state(spec, tc, mc, work, train.get_batch(test, [0, 1]), mesh, "latest")
    predict = train.make_predict(spec, mc, mesh)
    assert train.make_predict(spec, mc, mesh) is predict  # one compiled predict per config, not one per call
    for r in rows[:3]:
        i = int(r["index"])
        batch = train.put_batch(train.get_batch(test, [i, i]), mesh)
        pred = np.asarray(predict(state, batch)["image"][0], np.float64)
        tgt = test.images[test.pairs[i, 1]].astype(np.float64)
        se = sum((pred[y, x, c] - tgt[y, x, c]) ** 2 for y in range(SIZE) for x in range(SIZE) for c in range(3))
        np.testing.assert_allclose(float(r["psnr"]), 10 * np.log10(1.0 / (se / (SIZE * SIZE * 3))), rtol=1e-4)
        assert (int(r["src"]), int(r["tgt"])) == tuple(test.pairs[i])
    psnrs = np.array([float(r["psnr"]) for r in rows])
    np.testing.assert_allclose(res["metrics"]["psnr"]["mean"], psnrs.mean(), rtol=1e-5)

    gif = tmp_path / "spin.gif"
    code, _, err = _run(["render", "im2im_pixels", "--workdir", str(work), "--data", str(data), "--input", "test:1",
                         "--path", "orbit", "--frames", "5", "--out", str(gif)])
    assert code == 0, err
    import imageio.v3 as iio

    frames = iio.imread(gif, index=None)
    assert frames.shape[:3] == (5, SIZE, SIZE)
    # An image file as input (resized to the training size, with the training intrinsics), a spiral path.
    photo = tmp_path / "photo.png"
    iio.imwrite(photo, (np.random.default_rng(1).random((40, 30, 3)) * 255).astype(np.uint8))
    code, _, err = _run(["render", "--workdir", str(work), "--input", str(photo), "--path", "spiral",  # model: the work dir's
                         "--frames", "3", "--out", str(tmp_path / "photo.gif")])
    assert code == 0, err
    assert iio.imread(tmp_path / "photo.gif", index=None).shape[:3] == (3, SIZE, SIZE)
    code, _, err = _run(["render", "im2im_pixels", "--workdir", str(work), "--input", str(photo), "--out",
                         str(tmp_path / "x.avi")])
    assert code == 2 and "--out must end in .gif or .mp4" in err

    second = tmp_path / "eval_copy"  # without the model's name: the work dir's
    code, _, err = _run(["evaluate", "--workdir", str(work), "--data", str(data), "--split", "val", "--out", str(second)])
    assert code == 0, err
    assert json.loads((second / "metrics.json").read_text())["model"] == "im2im_pixels"
    report = tmp_path / "rep" / "report.md"
    code, _, err = _run(["report", str(work / "eval_test"), str(second / "metrics.json"), "--out", str(report)])
    assert code == 0, err
    text = report.read_text()
    table = json.loads(report.with_suffix(".json").read_text())
    assert len(table["rows"]) == 2 and table["rows"][0]["psnr"] == pytest.approx(res["metrics"]["psnr"]["mean"])
    assert "| im2im_pixels | smoke | 6 | test | 8 |" in text and "psnr_vis" in text
    assert (tmp_path / "rep" / "report_metrics.png").is_file() and "samples.png" in text


def test_trajectories_start_at_the_input_view_and_look_at_the_focus():
    for kind in ("spiral", "orbit"):
        t = commands.trajectory(kind, 8, radius=0.2, focus=2.0, max_angle_deg=20.0)
        assert t.shape == (8, 4, 4)
        np.testing.assert_allclose(t[0], np.eye(4), atol=1e-6)
        for m in t:  # the focus point stays on every camera's optical axis
            p = m[:3, :3] @ np.array([0.0, 0.0, 2.0]) + m[:3, 3]
            np.testing.assert_allclose(p[:2], 0.0, atol=1e-5)
    orbit = commands.trajectory("orbit", 4, radius=0.2, focus=2.0, max_angle_deg=20.0)
    yaw = np.degrees(np.arctan2(orbit[1, 0, 2], orbit[1, 0, 0]))
    assert abs(abs(yaw) - 20.0) < 1e-3


def test_evaluation_reports_depth_errors_of_models_that_predict_depth():
    """A probe model whose prediction is the target image and 1.1 x the target depth."""
    import dataclasses

    import optax

    @dataclasses.dataclass(frozen=True)
    class ProbeConfig:
        scale: float = 1.1

    def init(cfg, batch, *, key):
        return {"g": {"b": jax.numpy.zeros(())}}, {}

    def predict(cfg, state, inputs):  # an oracle: it declares the targets as its inputs
        return {"image": inputs["tgt_image"], "depth": inputs["tgt_depth"] * cfg.scale}

    from nvs_jax import evaluation

    spec = models.ModelSpec(name="probe", family="room", config=ProbeConfig, presets={"smoke": ({}, ProbeConfig())},
                            init=init, optimizers=lambda cfg: {"g": optax.sgd(0.1)}, train_step=None,
                            predict=predict, inputs=("tgt_image", "tgt_depth"), needs_pairs=True,
                            evaluator=lambda cfg: evaluation.view_synthesis_evaluator(vis_masks=True))
    ds = room_dataset()
    depths = ds.depths.copy()
    depths[:, :4] = 0.0  # no surface in the top rows: those pixels do not count
    ds = Dataset(ds.images, depths, ds.intrinsics, ds.c2w, ds.scene, ds.pairs, ds.meta)
    mesh = train.make_mesh(0)
    state = train.make_init(spec, ProbeConfig(), mesh)(train.put_batch(train.get_batch(ds, [0, 1]), mesh),
                                                       *train.root_keys(0))
    ev = train.evaluate_dataset(spec, ProbeConfig(), state, ds, 2, mesh, keep_predictions=2)
    per, pred, batch = ev.per_example, ev.predictions, ev.batch
    assert ev.directions["psnr"] == "max" and ev.directions["abs_rel"] == "min"
    assert per["index"].tolist() == list(range(len(ds)))
    assert np.all(np.isinf(per["psnr"])) and np.allclose(per["ssim"], 1.0)
    np.testing.assert_allclose(per["abs_rel"], 0.1, rtol=1e-5)
    np.testing.assert_allclose(per["abs_rel_med"], 0.0, atol=1e-6)
    np.testing.assert_array_equal(per["delta1"], 1.0)
    for i in range(len(ds)):
        gt = depths[ds.pairs[i, 1]].astype(np.float64)
        sq = [(0.1 * gt[y, x]) ** 2 for y in range(SIZE) for x in range(SIZE) if gt[y, x] > 0]
        np.testing.assert_allclose(per["rmse"][i], np.sqrt(np.mean(sq)), rtol=1e-4)
    rows = train.visual_rows(batch, pred)
    assert list(rows) == ["input", "prediction", "target", "depth", "gt depth"]
    grid = train.image_grid(rows)
    assert grid.shape == (5 * (SIZE + 2) + 2, 2 * (SIZE + 2) + 2, 3) and grid.dtype == np.uint8


def test_registry_refuses_a_taken_name_and_bad_specs():
    spec = models.get("im2im_pixels")
    with pytest.raises(ValueError, match="already registered"):
        models.register(models.ModelSpec(name="im2im_pixels", family="room", config=Im2ImPixelsConfig, presets={},
                                         init=None, train_step=None, predict=None))
    assert models.register(spec) is spec  # the same spec again is a no-op
    with pytest.raises(ValueError, match="preset 'x' of model 'bad' is a TrainConfig"):
        models.ModelSpec(name="bad", family="room", config=Im2ImPixelsConfig, presets={"x": ({}, train.TrainConfig())},
                         init=None, train_step=None, predict=None)
    assert "im2im_pixels" in models.names() and "im2im" in models.names()


def test_nan_guard_names_a_non_finite_gradient_when_the_loss_is_finite(tmp_path):
    """A probe whose loss sqrt(w) is 0 at w = 0 but whose gradient there is +inf."""
    import dataclasses

    import optax

    @dataclasses.dataclass(frozen=True)
    class ProbeConfig:
        start: float = 1.0

    def init(cfg, batch, *, key):
        return {"g": {"w": jax.numpy.asarray(cfg.start)}}, {}

    def train_step(cfg, state, batch, *, key, fraction, optimizers):
        loss, g = jax.value_and_grad(lambda p: jax.numpy.sqrt(p["w"]))(state.params["g"])
        state, norms = train.apply_gradients(state, {"g": g}, optimizers)
        return state, {"loss": loss, "loss/sqrt": loss, **norms}

    spec = models.ModelSpec(name="sqrt_probe", family="room", config=ProbeConfig,
                            presets={"smoke": ({}, ProbeConfig())}, init=init,
                            optimizers=lambda cfg: {"g": optax.sgd(0.25)}, train_step=train_step,
                            predict=lambda cfg, state, inputs: {"image": inputs["src_image"]},
                            inputs=("src_image",), needs_pairs=True)
    tc = smoke(steps=5, ckpt_every=1)[1]
    with pytest.raises(train.NonFiniteError) as err:
        train.fit(spec, room_dataset(), tmp_path / "w", tc, ProbeConfig(start=0.0))
    assert err.value.step == 0 and err.value.term == "grad_norm/g"
    assert "non-finite grad_norm/g = inf at step 0" in str(err.value)


def test_a_config_field_added_since_a_run_reads_as_its_default(tmp_path):
    """A work dir written before a config field existed resumes when the field keeps its default, and is
    refused (naming the field) when it does not."""
    from nvs_jax.train.checkpoints import check_workdir, prepare_workdir

    spec = models.get("deepvoxels")
    tc, mc = train.resolve_config(spec, "smoke", {})
    work = tmp_path / "run"
    prepare_workdir(work, spec, "smoke", tc, mc)
    (work / "checkpoints" / "0").mkdir(parents=True)
    stored = json.loads((work / "config.json").read_text())
    del stored["model_config"]["gru_candidate"], stored["train"]["nan_guard"]
    (work / "config.json").write_text(json.dumps(stored))
    check_workdir(work, spec, "smoke", tc, mc)  # both at their defaults: the same config
    with pytest.raises(train.WorkdirError, match="model.gru_candidate"):
        check_workdir(work, spec, "smoke", tc, dataclasses.replace(mc, gru_candidate="tanh"))
