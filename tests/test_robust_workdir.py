"""No run lost: one training per work dir (two real processes), resuming after what a kill leaves (a cut
last line of metrics.jsonl, a checkpoint whose files were cut short), a run already done left as it is,
and a non-finite config value refused before anything is written."""

from __future__ import annotations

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

import toy_model
from nvs_jax import train
from nvs_jax.records_io import WorkdirLock, read_jsonl

HERE = Path(__file__).resolve().parent


def toy_config(**over):
    return train.resolve_config(toy_model.SPEC, "smoke", {"num_devices": "1", **{k: str(v) for k, v in over.items()}})


def leaves(tree):
    return [np.asarray(x) for x in jax.tree.leaves(jax.device_get(tree))]


def fit_toy(work, **over):
    tc, mc = toy_config(**over)
    return train.fit(toy_model.SPEC, toy_model.frames(), work, tc, mc, val_ds=toy_model.frames(6, seed=1, split="val"))


# --------------------------------------------------------------------------------------------------
# The lock


def _train_cmd(data: Path, work: Path, *over: str) -> list[str]:
    code = ("import sys; import toy_model; from nvs_jax import cli; "
            f"sys.exit(cli.main(['train', 'toy', '--data', {str(data)!r}, '--workdir', {str(work)!r}, "
            f"'--preset', 'smoke', 'size=16', {', '.join(repr(o) for o in over)}]))")
    return [sys.executable, "-c", code]


def test_two_trainings_into_one_workdir_give_one_run_and_one_refusal(tmp_path):
    from test_train import write_dataset

    data = write_dataset(tmp_path / "data", family="object", splits=("train", "val"), v=4)
    work = tmp_path / "run"
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "XLA_FLAGS": "--xla_force_host_platform_device_count=1",
           "PYTHONPATH": str(HERE) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    first = subprocess.Popen(_train_cmd(data, work, "steps=100000", "seed=0"), env=env,
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 240
        while time.time() < deadline and first.poll() is None and not (work / "checkpoints" / "2").is_dir():
            time.sleep(0.05)
        assert first.poll() is None, first.stderr.read()
        # A second training, another seed, into the same work dir: refused, nothing of the first touched.
        second = subprocess.run(_train_cmd(data, work, "steps=100000", "seed=1"), env=env, capture_output=True,
                                text=True, timeout=240)
        assert second.returncode == 2, second.stderr
        assert f"is in use by another training (process {first.pid}" in second.stderr, second.stderr
        assert "Traceback" not in second.stderr
        assert json.loads((work / "config.json").read_text())["train"]["seed"] == 0
        assert first.poll() is None  # the first run goes on
    finally:
        first.send_signal(signal.SIGKILL)
        first.wait(timeout=60)
    # SIGKILL leaves the lock file with the dead process's pid: the next training takes it over and says so.
    assert json.loads((work / ".lock").read_text())["pid"] == first.pid
    latest = max(int(p.name) for p in (work / "checkpoints").iterdir() if p.name.isdigit())
    third = subprocess.run(_train_cmd(data, work, f"steps={latest + 2}"), env=env, capture_output=True, text=True,
                           timeout=240)
    assert third.returncode == 0, third.stderr
    assert f"took over the lock of process {first.pid}, which is no longer running" in third.stderr
    assert not (work / ".lock").exists()  # released at the end of the run
    steps = [r["step"] for r in read_jsonl(work / "metrics.jsonl")[0] if "loss" in r]
    assert steps == list(range(1, latest + 3))  # one run, its log continuous
    assert json.loads((work / "config.json").read_text())["train"]["seed"] == 0


def test_lock_refuses_a_live_holder_and_is_released(tmp_path):
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time; sys.path.insert(0, sys.argv[1]); "
                               "from nvs_jax.records_io import WorkdirLock; l = WorkdirLock(sys.argv[2]).acquire(); "
                               "print('locked', flush=True); time.sleep(60)", str(HERE.parent), str(tmp_path)],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(train.WorkdirError, match=f"in use by another training \\(process {holder.pid}"):
            train.lock_workdir(tmp_path)
    finally:
        holder.kill()
        holder.wait()
    lock = train.lock_workdir(tmp_path)  # the dead holder's lock is taken over
    assert lock.taken_over["pid"] == holder.pid
    lock.release()
    assert not (tmp_path / WorkdirLock.NAME).exists()
    with WorkdirLock(tmp_path) as again:
        assert again.taken_over is None


# --------------------------------------------------------------------------------------------------
# Resuming after a kill


def test_a_cut_last_line_of_metrics_jsonl_is_dropped_and_said(tmp_path, capsys):
    work = tmp_path / "run"
    fit_toy(work, steps=4)
    with open(work / "metrics.jsonl", "a") as f:
        f.write('{"step": 5, "time": 1.5, "loss": 0.')  # what a kill during a write leaves
    res = fit_toy(work, steps=6)
    assert int(res.state.step) == 6
    err = capsys.readouterr().err
    assert "metrics.jsonl: dropped its last line" in err and "cut short" in err
    records, note = read_jsonl(work / "metrics.jsonl")
    assert note is None and [r["step"] for r in records if "loss" in r] == list(range(1, 7))
    # a bad line that is not the last is corrupt data, named with its line
    lines = (work / "metrics.jsonl").read_text().splitlines()
    lines[1] = "{bad"
    (work / "metrics.jsonl").write_text("\n".join(lines) + "\n")
    with pytest.raises(train.WorkdirError, match="metrics.jsonl: line 2 is not a JSON record"):
        fit_toy(work, steps=8)


def _cut_short(ckdir: Path) -> None:
    """Truncate every file of a checkpoint to half its size (what a kill or a full disk leaves)."""
    for f in ckdir.rglob("*"):
        if f.is_file() and f.stat().st_size > 1:
            with open(f, "r+b") as fh:
                fh.truncate(f.stat().st_size // 2)


def test_a_corrupt_checkpoint_is_named_and_the_run_resumes_from_the_intact_one(tmp_path):
    fit_toy(tmp_path / "ref", steps=6, keep=3)  # the same schedule as the run below: 6 steps, then 8
    ref = fit_toy(tmp_path / "ref", steps=8, keep=3)
    work = tmp_path / "run"
    fit_toy(work, steps=6, keep=3)
    _cut_short(work / "checkpoints" / "6")
    with pytest.raises(train.WorkdirError, match=r"checkpoint 6 in .* is corrupt.*checkpoint 4 is intact: resume "
                                                 r"from it with --resume-from 4"):
        fit_toy(work, steps=8, keep=3)
    tc, mc = toy_config(steps=8, keep=3)
    res = train.fit(toy_model.SPEC, toy_model.frames(), work, tc, mc, val_ds=toy_model.frames(6, seed=1, split="val"),
                    resume_from=4)
    assert res.start_step == 4 and int(res.state.step) == 8
    assert (work / "corrupt" / "checkpoint_6").is_dir()  # kept, out of the run's way
    for x, y in zip(leaves(ref.state), leaves(res.state), strict=True):  # as if never interrupted
        np.testing.assert_array_equal(x, y)
    assert sorted(int(p.name) for p in (work / "checkpoints").iterdir() if p.name.isdigit()) == [4, 6, 8]
    with pytest.raises(train.WorkdirError, match=r"resume_from=3: no checkpoint at that step"):
        train.fit(toy_model.SPEC, toy_model.frames(), work, tc, mc, resume_from=3)


# --------------------------------------------------------------------------------------------------
# Nothing to do; a non-finite config value


def test_fewer_steps_than_done_leave_the_run_as_it_was(tmp_path):
    from test_trainer import _run

    from test_train import write_dataset

    data = write_dataset(tmp_path / "data", family="object", splits=("train",), v=4)
    work = tmp_path / "run"
    argv = ["train", "toy", "--data", str(data), "--workdir", str(work), "--preset", "smoke", "size=16"]
    code, _, err = _run(argv + ["steps=4"])
    assert code == 0, err
    before = {p.name: p.read_bytes() for p in work.iterdir() if p.is_file()}
    code, _, err = _run(argv + ["steps=2"])
    assert code == 0, err
    assert "nothing to do" in err and "is at step 4 and steps=2" in err and "finished" not in err
    after = {p.name: p.read_bytes() for p in work.iterdir() if p.is_file()}
    assert after == before  # config.json still says steps 4; nothing rewritten
    assert json.loads((work / "config.json").read_text())["train"]["steps"] == 4


def test_a_non_finite_config_value_is_refused_before_the_workdir_is_written(tmp_path):
    from test_trainer import _one_line_error, _run

    from test_train import write_dataset

    data = write_dataset(tmp_path / "data", family="object", splits=("train",), v=4)
    work = tmp_path / "run"
    for bad in ("lr=nan", "lr=inf", "ema_decay=-inf"):
        code, _, err = _run(["train", "toy", "--data", str(data), "--workdir", str(work), "--preset", "smoke",
                             "size=16", bad])
        _one_line_error(code, err, f"{bad.split('=')[0]}=")
        assert "must be a finite number" in err
        assert not work.exists(), bad
    with pytest.raises(train.ConfigError, match="lr=nan: must be a finite number"):
        train.check_finite_config(train.TrainConfig(), toy_model.ToyConfig(lr=float("nan")))
