"""The trainer's model interface on a toy model that uses every part of it (tests/toy_model.py), the
wall between a model and its targets, image_size through fit and the CLI, the shared schedules, and the
command line's answers to bad input (one line, exit code 2, nothing left behind that blocks the
corrected command)."""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import toy_model
from nvs_jax import commands, models, train
from nvs_jax.data import load_dataset

HERE = Path(__file__).resolve().parent


def leaves(tree):
    return [np.asarray(x) for x in jax.tree.leaves(jax.device_get(tree))]


def toy_config(**over):
    return train.resolve_config(toy_model.SPEC, "smoke", {k: str(v) for k, v in over.items()})


# --------------------------------------------------------------------------------------------------
# A model that owns its batches, state and evaluation


@pytest.fixture(scope="module")
def toy_reference(tmp_path_factory):
    root = tmp_path_factory.mktemp("toy")
    tc, mc = toy_config(num_devices=1)
    result = train.fit(toy_model.SPEC, toy_model.frames(), root / "run", tc, mc,
                       val_ds=toy_model.frames(6, seed=1, split="val"))
    return root / "run", result


def test_toy_model_trains_with_its_batches_collections_ema_and_warmup(toy_reference):
    work, result = toy_reference
    st = jax.device_get(result.state)
    assert int(st.step) == 12
    # The collection counted every step and averaged the batch colours the model's batch function gave.
    stats = st.collections["w"]["stats"]
    tc, mc = toy_config(num_devices=1)
    colours = [train.train_batch(toy_model.SPEC, mc, toy_model.frames(), tc, s)["image"].mean(axis=(0, 1, 2))
               for s in range(12)]
    assert int(stats["count"]) == 12
    np.testing.assert_allclose(stats["mean"], np.mean(colours, 0), rtol=1e-5)
    # The EMA copy has no optimizer state and lags behind w.
    assert set(st.opt_state) == {"w"} and set(st.params) == {"w", "w_ema"}
    assert not np.allclose(st.params["w_ema"], st.params["w"])
    # The warm-up switched on at fraction 0.5: from step 6 on (fraction = step / 12).
    recs = [json.loads(ln) for ln in (work / "metrics.jsonl").read_text().splitlines()]
    on = {r["step"]: r["warmup_on"] for r in recs if "warmup_on" in r}
    assert [on[s] for s in range(1, 13)] == [0.0] * 6 + [1.0] * 6
    # The custom batch function's generator is a pure function of (seed, step).
    b1 = train.train_batch(toy_model.SPEC, mc, toy_model.frames(), tc, 3)
    b2 = train.train_batch(toy_model.SPEC, mc, toy_model.frames(), tc, 3)
    np.testing.assert_array_equal(b1["noise"], b2["noise"])
    assert not np.array_equal(b1["noise"], train.train_batch(toy_model.SPEC, mc, toy_model.frames(), tc, 4)["noise"])


def test_best_checkpoint_follows_the_minimised_accumulated_metric(toy_reference):
    work, _ = toy_reference
    recs = [json.loads(ln) for ln in (work / "metrics.jsonl").read_text().splitlines()]
    gaps = {r["step"]: r["val/colour_gap"] for r in recs if "val/colour_gap" in r}
    assert sorted(gaps) == [2, 4, 6, 8, 10, 12]
    best_step = min(gaps, key=gaps.get)
    worst_step = max(gaps, key=gaps.get)
    assert best_step != worst_step  # the direction decides which one is kept
    saved = [int(p.name) for p in (work / "best").iterdir() if p.name.isdigit()]
    assert saved == [best_step]
    # The metric is the one the evaluator accumulates over the whole split.
    tc, mc = toy_config(num_devices=1)
    scored = train.score_run(work, toy_model.frames(6, seed=1, split="val"), "val", checkpoint="best")
    assert scored.step == best_step
    assert scored.evaluation.summary["colour_gap"] == pytest.approx(gaps[best_step], rel=1e-6)
    val = toy_model.frames(6, seed=1, split="val")
    pred = np.asarray(scored.state.params["w_ema"])
    assert scored.evaluation.summary["colour_gap"] == pytest.approx(
        float(np.abs(val.images.mean(axis=(0, 1, 2)) - pred).sum()), rel=1e-5)
    with pytest.raises(train.ConfigError, match="best_metric='psnr' is not a metric of model 'toy'"):
        train.best_metric(toy_model.SPEC, mc, train.TrainConfig(best_metric="psnr"))


def test_train_eval_logs_the_training_split_beside_val(tmp_path):
    """``train_eval=true`` logs ``train/<metric>`` at every validation, on the first ``eval_batches`` batches
    of the training split (the toy's colour gap is |mean colour of those images − w_ema|: it fails if the
    val split, another state or another slice is scored); off by default."""
    tc, mc = toy_config(num_devices=1, train_eval=True)
    frames, val = toy_model.frames(), toy_model.frames(6, seed=1, split="val")
    result = train.fit(toy_model.SPEC, frames, tmp_path / "run", tc, mc, val_ds=val)
    recs = [json.loads(ln) for ln in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    gaps = {r["step"]: r["train/colour_gap"] for r in recs if "train/colour_gap" in r}
    assert sorted(gaps) == sorted(r["step"] for r in recs if "val/colour_gap" in r)
    n = tc.eval_batches * tc.batch_size or len(frames.images)
    w = np.asarray(jax.device_get(result.state.params["w_ema"]))
    assert gaps[12] == pytest.approx(float(np.abs(frames.images[:n].mean(axis=(0, 1, 2)) - w).sum()), rel=1e-5)
    assert gaps[12] != pytest.approx(float(np.abs(val.images.mean(axis=(0, 1, 2)) - w).sum()), rel=1e-3)
    assert not train.TrainConfig().train_eval


def test_toy_model_resumes_after_sigkill_to_the_identical_state(tmp_path, toy_reference):
    _, ref = toy_reference
    work = tmp_path / "killed"
    from test_train import _one_device_flags, kill_after_checkpoint

    env = {**os.environ, "JAX_PLATFORMS": "cpu", "XLA_FLAGS": _one_device_flags(),
           "PYTHONPATH": str(HERE) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    cmd = [sys.executable, str(HERE / "toy_model.py"), str(work), "12"]

    killed_at = kill_after_checkpoint(cmd, env, work / "checkpoints", 4)
    assert 4 <= killed_at < 12
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    tc, mc = toy_config(num_devices=1)
    example = train.eval_batch(toy_model.SPEC, mc, toy_model.frames(), np.arange(2))
    resumed = train.restore_state(toy_model.SPEC, tc, mc, work, example, train.make_mesh(1), "latest")
    assert int(resumed.step) == 12
    for x, y in zip(leaves(ref.state), leaves(resumed), strict=True):  # params, EMA, optimizer, collections
        np.testing.assert_array_equal(x, y)


def test_predict_sees_only_the_declared_inputs(tmp_path):
    """The evaluator strips the targets: a model that reads one fails, and what reaches predict is
    exactly the declared inputs."""
    import optax

    seen = {}

    def predict(cfg, state, inputs):
        seen["keys"] = sorted(inputs)
        return {"image": inputs["image"]}  # reads the target: must not be possible

    spec = models.ModelSpec(name="cheat", family="object", config=toy_model.ToyConfig,
                            presets={"smoke": ({}, toy_model.ToyConfig())}, init=toy_model.init,
                            optimizers=lambda cfg: {"w": optax.sgd(0.1)}, train_step=toy_model.train_step,
                            predict=predict, inputs=("intrinsics", "c2w"), batch=toy_model.batch,
                            evaluator=toy_model.evaluator)
    mesh = train.make_mesh(1)
    ds = toy_model.frames()
    state = train.make_init(spec, toy_model.ToyConfig(), mesh)(
        train.put_batch(train.eval_batch(spec, toy_model.ToyConfig(), ds, np.arange(2)), mesh), *train.root_keys(0))
    with pytest.raises(KeyError, match="image"):
        train.evaluate_dataset(spec, toy_model.ToyConfig(), state, ds, 2, mesh)
    assert seen["keys"] == ["intrinsics"]  # the batch function gives no c2w; the image and noise are stripped
    full = train.eval_batch(spec, toy_model.ToyConfig(), ds, np.arange(2))
    assert sorted(train.strip_inputs(spec, {**full, "c2w": ds.c2w[:2]})) == ["c2w", "intrinsics"]
    # The models of the paper declare no target among their inputs.
    for name in models.names():
        inputs = set(models.get(name).inputs)
        assert not inputs & {"tgt_image", "tgt_depth", "image", "depth"}, (name, inputs)


# --------------------------------------------------------------------------------------------------
# Schedules, image_size, config parsing


def test_compared_models_share_one_schedule_per_preset():
    room = [n for n in models.names() if models.get(n).family == "room"]
    assert "im2im" in room and "im2im_pixels" in room and "synsin" in room
    for preset in ("smoke", "cpu", "paper"):
        scheds = {n: train.resolve_config(models.get(n), preset)[0] for n in room}
        keys = {(t.steps, t.batch_size, t.image_size, t.eval_every, t.eval_batches) for t in scheds.values()}
        assert len(keys) == 1, (preset, keys)


def test_tuple_fields_parse_from_the_command_line():
    spec = models.get("synsin")
    tc, mc = train.resolve_config(spec, "smoke", {"f_blocks": "((16, 'id'), (8, 'down'))", "depth_features": "8,8",
                                                  "occlusion_features": "4"})
    assert mc.f_blocks == ((16, "id"), (8, "down")) and mc.depth_features == (8, 8) and mc.occlusion_features == (4,)
    with pytest.raises(train.ConfigError, match="f_blocks entries"):
        train.resolve_config(spec, "smoke", {"f_blocks": "((16, 'sideways'),)"})
    with pytest.raises(train.ConfigError, match="features"):
        train.resolve_config(models.get("im2im_pixels"), "smoke", {"features": "(8, 'x')"})
    # Sequence[int] fields (RGBD-GAN's widths) parse to tuples of ints too
    _, gan = train.resolve_config(models.get("rgbdgan_pggan"), "smoke", {"widths": "(8, 8, 8)",
                                                                         "d_widths": "8, 8, 8"})
    assert gan.widths == (8, 8, 8) and gan.d_widths == (8, 8, 8) and all(type(w) is int for w in gan.widths)
    with pytest.raises(train.ConfigError, match="widths"):
        train.resolve_config(models.get("rgbdgan_pggan"), "smoke", {"widths": "(8, 'x')"})


def _run(argv):
    """``nvs-jax ARGV`` in-process through `commands.register`: (exit code, stdout, stderr)."""
    parser = argparse.ArgumentParser(prog="nvs-jax")
    commands.register(parser.add_subparsers(dest="command", required=True))
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        args = parser.parse_args(argv)
        code = args.func(args)
    return code, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def room64(tmp_path_factory):
    from test_train import write_dataset  # the tiny room layout of the trainer's tests

    import test_train

    old = test_train.SIZE
    test_train.SIZE = 64
    try:
        return write_dataset(tmp_path_factory.mktemp("room64") / "data", splits=("train", "val", "test"), v=4)
    finally:
        test_train.SIZE = old


def test_image_size_through_fit_and_the_command_line(tmp_path, room64):
    spec = models.get("im2im_pixels")
    tc, mc = train.resolve_config(spec, "smoke", {"image_size": "32", "steps": "2", "features": "8",
                                                  "pose_features": "8", "progress": "false",
                                                  "tensorboard": "false", "image_every": "0"})
    ds = load_dataset(room64, "train")
    assert ds.image_size == (64, 64)
    res = train.fit(spec, ds, tmp_path / "fit", tc, mc, val_ds=load_dataset(room64, "val"))
    assert json.loads((tmp_path / "fit" / "data.json").read_text())["image_size"] == [32, 32]
    assert int(res.state.step) == 2
    scored = train.score_run(tmp_path / "fit", room64, "test")
    assert scored.dataset.image_size == (32, 32) and scored.evaluation.predictions["image"].shape[1:3] == (32, 32)
    code, _, err = _run(["train", "im2im_pixels", "--data", str(room64), "--workdir", str(tmp_path / "cli"), "--preset",
                         "smoke", "image_size=32", "steps=2", "features=8", "pose_features=8", "progress=false",
                         "tensorboard=false"])
    assert code == 0, err
    assert json.loads((tmp_path / "cli" / "data.json").read_text())["image_size"] == [32, 32]
    code, out, err = _run(["evaluate", "im2im_pixels", "--workdir", str(tmp_path / "cli"), "--data", str(room64)])
    assert code == 0, err
    from PIL import Image

    samples = np.asarray(Image.open(tmp_path / "cli" / "eval_test" / "samples.png"))
    assert samples.shape[1] == 2 * (32 + 2) + 2  # the first batch (two pairs) at 32² (64² would be 2 · 66 + 2)


# --------------------------------------------------------------------------------------------------
# Bad input, as a new user tries it


def _one_line_error(code, err, message):
    assert code == 2, err
    assert message in err, err
    assert "Traceback" not in err and err.strip().count("\n") == 0, err


def test_bad_config_values_are_refused_before_the_workdir_is_touched(tmp_path, room64):
    work = tmp_path / "w"
    base = ["train", "synsin", "--data", str(room64), "--workdir", str(work), "--preset", "smoke", "progress=false",
            "tensorboard=false", "steps=1", "image_size=32"]
    for bad, message in (("compositor=bogus", "compositor must be"), ("points_per_pixel=0", "points_per_pixel must"),
                         ("gamma=-1", "gamma must be"), ("batch_size=16", "batch_size=16 is larger than the 4")):
        code, _, err = _run(base + [bad])
        _one_line_error(code, err, message)
        assert not work.exists(), bad  # nothing was written
    code, _, err = _run(base)  # the corrected command works in the same place
    assert code == 0, err


def test_workdir_that_is_a_file_and_evaluate_limit(tmp_path, room64):
    f = tmp_path / "file"
    f.write_text("x")
    code, _, err = _run(["train", "im2im_pixels", "--data", str(room64), "--workdir", str(f), "--preset", "smoke"])
    _one_line_error(code, err, "is a file, not a directory")
    code, _, err = _run(["evaluate", "im2im_pixels", "--workdir", str(f), "--data", str(room64)])
    _one_line_error(code, err, "is a file, not a directory")
    code, _, err = _run(["evaluate", "im2im_pixels", "--workdir", str(tmp_path), "--data", str(room64), "--limit", "0"])
    _one_line_error(code, err, "--limit must be >= 1")


@pytest.fixture(scope="module")
def trained(tmp_path_factory, room64):
    work = tmp_path_factory.mktemp("trained") / "run"
    code, _, err = _run(["train", "im2im_pixels", "--data", str(room64), "--workdir", str(work), "--preset", "smoke",
                         "steps=1", "features=8", "pose_features=8", "progress=false", "tensorboard=false",
                         "image_size=32"])
    assert code == 0, err
    return work


def test_render_refuses_bad_arguments_before_any_work(tmp_path, trained):
    notimg = tmp_path / "notes.png"
    notimg.write_text("this is not an image")
    empty = tmp_path / "empty.png"
    empty.write_bytes(b"")
    gif = tmp_path / "o.gif"
    for argv, message in (
        (["--input", str(notimg)], f"--input {notimg}: not a readable image"),
        (["--input", str(empty)], f"--input {empty}: not a readable image"),
        (["--input", str(notimg), "--fps", "0"], "--fps must be positive"),
        (["--input", str(notimg), "--frames", "0"], "--frames must be >= 1"),
    ):
        code, _, err = _run(["render", "im2im_pixels", "--workdir", str(trained), "--out", str(gif), *argv])
        _one_line_error(code, err, message)
        assert not gif.exists()


def test_render_crops_an_input_of_another_aspect_ratio_and_says_so(tmp_path, trained):
    import imageio.v3 as iio

    wide = tmp_path / "wide.png"
    img = np.zeros((20, 60, 3), np.uint8)
    img[:, 20:40] = 255  # a white centre third: after the centre crop the input is all white
    iio.imwrite(wide, img)
    code, _, err = _run(["render", "im2im_pixels", "--workdir", str(trained), "--input", str(wide), "--frames", "2",
                         "--out", str(tmp_path / "w.gif")])
    assert code == 0, err
    assert "centre-cropped to 20x20" in err
    from nvs_jax.commands import _read_input_image

    with contextlib.redirect_stderr(io.StringIO()):
        crop = _read_input_image(wide, (32, 32))
    assert crop.shape == (32, 32, 3) and crop.min() > 0.99


def test_train_help_lists_the_models_and_the_config_keys(tmp_path):
    parser = argparse.ArgumentParser(prog="nvs-jax")
    commands.register(parser.add_subparsers(dest="command", required=True))
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit):
        parser.parse_args(["train", "--help"])
    text = out.getvalue()
    for name in models.names():
        assert name in text
    assert "batch_size" in text and "--show-config" in text
    code, shown, err = _run(["train", "synsin", "--show-config", "--preset", "smoke", "gamma=2"])
    assert code == 0, err
    cfg = json.loads(shown)
    assert cfg["model_config"]["gamma"] == 2.0 and "points_per_pixel" in cfg["model_config"]
    assert "batch_size" in cfg["train"]


def test_render_drives_a_model_that_renders_a_camera_alone(tmp_path, toy_reference):
    """The toy model's inputs hold no source view: render builds camera batches along a world path."""
    work, _ = toy_reference
    gif = tmp_path / "toy.gif"
    code, out, err = _run(["render", "toy", "--workdir", str(work), "--path", "orbit", "--frames", "3",
                           "--out", str(gif)])
    assert code == 0, err
    import imageio.v3 as iio

    frames = iio.imread(gif, index=None)  # identical frames: the GIF writer merges them into one
    assert frames.shape[1:3] == (toy_model.SIZE, toy_model.SIZE) and "wrote 3 frames" in out
    state = train.restore_state(toy_model.SPEC, *toy_config(num_devices=1), work,
                                train.eval_batch(toy_model.SPEC, toy_config()[1], toy_model.frames(), np.arange(2)),
                                train.make_mesh(1), "best")
    colour = np.round(np.clip(np.asarray(state.params["w_ema"]), 0, 1) * 255)
    np.testing.assert_allclose(frames[0, 0, 0, :3], colour, atol=3)  # GIF palette quantisation
    code, _, err = _run(["render", "toy", "--workdir", str(work), "--input", "test:0", "--out", str(gif)])
    _one_line_error(code, err, "renders from a camera path alone; drop --input")
    poses = __import__("nvs_jax.commands", fromlist=["world_path"]).world_path("orbit", 4, distance=2.0,
                                                                               elevation_deg=10.0)
    np.testing.assert_allclose(np.linalg.norm(poses[:, :3, 3], axis=-1), 2.0, rtol=1e-6)
    for c2w in poses:  # every camera looks at the origin: its optical axis passes through it
        to_origin = -c2w[:3, 3] / np.linalg.norm(c2w[:3, 3])
        np.testing.assert_allclose(c2w[:3, 2], to_origin, atol=1e-6)


def test_compiled_memory_reports_xla_buffers():
    """`train.compiled_memory`: XLA's byte counts of a compiled function, with peak = temporaries +
    arguments + outputs; an argument of 1,000 float32 and an output of 2,000 float32 are counted, and a
    donated argument's aliased output is subtracted once in live_bytes."""
    x = jnp.ones(1000, jnp.float32)
    compiled = jax.jit(lambda a: jnp.concatenate([jnp.sin(a), jnp.cos(a)])).lower(x).compile()
    m = train.compiled_memory(compiled)
    assert m["argument_size_in_bytes"] >= 4000 and m["output_size_in_bytes"] >= 8000
    assert m["peak_bytes"] == m["temp_size_in_bytes"] + m["argument_size_in_bytes"] + m["output_size_in_bytes"]
    assert m["alias_size_in_bytes"] == 0 and m["live_bytes"] == m["peak_bytes"]
    # A donated argument: the output is written into its buffer, which live_bytes counts once.
    donated = jax.jit(lambda a: a * 2.0, donate_argnums=0).lower(x).compile()
    d = train.compiled_memory(donated)
    assert d["alias_size_in_bytes"] == 4000
    assert d["live_bytes"] == d["peak_bytes"] - 4000

    class NoReport:  # a backend without buffer analysis
        def memory_analysis(self):
            raise NotImplementedError

    assert train.compiled_memory(NoReport()) is None
