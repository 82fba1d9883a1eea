"""Records written as a unit (a kill or a full disk between two files leaves the old record whole and no
temporary file), and one-line errors for the inputs that gave tracebacks or misleading messages."""

from __future__ import annotations

import errno
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import toy_model
from nvs_jax import records_io, results, train
from test_trainer import _one_line_error, _run

HERE = Path(__file__).resolve().parent


def _last_line_error(code, err, message):
    """Exit code 2 and ``message`` on the one line after the progress bar's, no traceback."""
    assert code == 2, err
    assert "Traceback" not in err, err
    last = err.strip().replace("\r", "\n").splitlines()[-1]
    assert message in last and last.startswith("nvs-jax "), err


def _record(out, step, value):
    return results.write_record(out, model="m", per_example={"index": np.arange(3), "psnr": np.full(3, value)},
                                directions={"psnr": "max"}, step=step, machine={}, files={"samples.png": b"png%d" % step})


def _consistent(out, step, value):
    rec = results.read_record(out)
    assert rec["step"] == step and rec["metrics"]["psnr"]["mean"] == value
    np.testing.assert_array_equal(rec["per_example_values"]["psnr"], np.full(3, value))
    assert (out / "samples.png").read_bytes() == b"png%d" % step


def _leftovers(out: Path):
    return sorted(p.name for p in out.parent.iterdir() if p.name.startswith(f".{out.name}."))


def test_a_failure_between_the_files_of_a_record_leaves_the_old_record(tmp_path, monkeypatch):
    out = tmp_path / "eval_test"
    _record(out, 60, 20.0)
    (out / "notes.txt").write_text("kept")  # a file that is not part of the record is carried over
    real = records_io._write_synced

    def second_fails(path, data):
        if path.name == "per_example.csv":
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        real(path, data)

    monkeypatch.setattr(records_io, "_write_synced", second_fails)
    with pytest.raises(OSError, match="No space left"):
        _record(out, 40, 10.0)
    _consistent(out, 60, 20.0)
    assert _leftovers(out) == []
    monkeypatch.setattr(records_io, "_write_synced", real)
    _record(out, 40, 10.0)
    _consistent(out, 40, 10.0)
    assert (out / "notes.txt").read_text() == "kept"


def test_a_kill_between_the_files_of_a_record_leaves_the_old_record(tmp_path):
    out = tmp_path / "eval_test"
    _record(out, 60, 20.0)
    code = f"""
import os, sys
sys.path.insert(0, {str(HERE)!r})
from nvs_jax import records_io
from test_robust_records import _record
real = records_io._write_synced
def killed(path, data):
    real(path, data)
    if path.name == "metrics.json":
        os._exit(9)  # as SIGKILL: no cleanup runs
records_io._write_synced = killed
_record({str(out)!r}, 40, 10.0)
"""
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 9, res.stderr
    _consistent(out, 60, 20.0)  # the new metrics.json never sits beside the old per_example.csv
    assert len(_leftovers(out)) == 1  # the dead writer's directory ...
    _record(out, 50, 15.0)
    _consistent(out, 50, 15.0)
    assert _leftovers(out) == []  # ... is cleaned by the next write


def test_write_bytes_atomically_cleans_up_on_failure(tmp_path, monkeypatch):
    f = tmp_path / "a.gif"
    records_io.write_bytes_atomically(f, b"old")

    def full(path, data):
        with open(path, "wb") as fh:
            fh.write(data[:1])
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(records_io, "_write_synced", full)
    with pytest.raises(OSError):
        records_io.write_bytes_atomically(f, b"new")
    assert f.read_bytes() == b"old" and sorted(p.name for p in tmp_path.iterdir()) == ["a.gif"]


# --------------------------------------------------------------------------------------------------
# evaluate and render on a full disk


@pytest.fixture(scope="module")
def toy_run(tmp_path_factory):
    from test_train import write_dataset

    root = tmp_path_factory.mktemp("toyrun")
    data = write_dataset(root / "data", family="object", splits=("train", "val", "test"), v=4)
    code, _, err = _run(["train", "toy", "--data", str(data), "--workdir", str(root / "run"), "--preset", "smoke",
                         "size=16", "steps=2"])
    assert code == 0, err
    return data, root / "run"


def _full_disk(monkeypatch, name=None):
    real = records_io._write_synced

    def full(path, data):
        if name is None or path.name == name:
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        real(path, data)

    monkeypatch.setattr(records_io, "_write_synced", full)


def test_evaluate_on_a_full_disk_keeps_the_old_record_and_says_so(toy_run, monkeypatch):
    data, work = toy_run
    code, _, err = _run(["evaluate", "--workdir", str(work), "--data", str(data)])
    assert code == 0, err
    out = work / "eval_test"
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert set(before) == {"metrics.json", "per_example.csv", "samples.png"}
    _full_disk(monkeypatch, "per_example.csv")
    code, _, err = _run(["evaluate", "--workdir", str(work), "--data", str(data), "--limit", "1"])
    _last_line_error(code, err, f"no space left on device writing {out / 'per_example.csv'}; what was written before "
                     "is kept: free space and run the same command again")
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before and _leftovers(out) == []


def test_render_on_a_full_disk_leaves_no_temporary_file(toy_run, tmp_path, monkeypatch):
    _, work = toy_run
    _full_disk(monkeypatch)
    gif = tmp_path / "r.gif"
    code, _, err = _run(["render", "--workdir", str(work), "--path", "orbit", "--frames", "2", "--out", str(gif)])
    _last_line_error(code, err, f"no space left on device writing {gif};")
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------------------------------
# One-line errors


def test_render_refuses_zero_distances_bad_seeds_and_non_rigid_paths(toy_run, tmp_path):
    _, work = toy_run
    gif = tmp_path / "o.gif"
    zeros = tmp_path / "zeros.npy"
    np.save(zeros, np.zeros((2, 4, 4)))
    for argv, message in (
        (["--distance", "0"], "--distance must be a positive distance, got 0.0"),
        (["--focus", "0"], "--focus must be a positive distance, got 0.0"),
        (["--distance", "nan"], "--distance must be a positive distance"),
        (["--seed", "2147483648"], "--seed must be an integer in [0, 2^31), got 2147483648"),
        (["--seed", "-1"], "--seed must be an integer in [0, 2^31), got -1"),
        (["--path", str(zeros)], f"--path {zeros}: matrix 0's rotation is not orthonormal"),
    ):
        code, _, err = _run(["render", "--workdir", str(work), "--out", str(gif), *argv])
        _one_line_error(code, err, message)
        assert not gif.exists()
    code, _, err = _run(["render", "--workdir", str(work), "--out", str(gif), "--path", str(zeros)])
    assert "expected rigid camera-to-world poses" in err and "tgt_from_src" not in err  # a world-pose model
    from nvs_jax.commands import UsageError, _read_path_file

    with pytest.raises(UsageError, match="expected rigid tgt_from_src transforms"):
        _read_path_file(zeros)
    code, _, err = _run(["render", "--workdir", str(work), "--out", str(gif), "--distance", "2", "--frames", "2"])
    assert code == 0 and gif.is_file(), err


@pytest.mark.parametrize("content, message", [
    ([], "not an nvs-jax run config (expected a JSON object naming its 'model')"),
    ({}, "not an nvs-jax run config (expected a JSON object naming its 'model')"),
    ({"model": "toy", "train": [1]}, "'train' must be a JSON object"),
])
def test_a_config_json_that_is_no_run_config_is_one_line(toy_run, tmp_path, content, message):
    data, _ = toy_run
    work = tmp_path / "w"
    work.mkdir()
    (work / "config.json").write_text(json.dumps(content))
    code, _, err = _run(["train", "toy", "--data", str(data), "--workdir", str(work), "--preset", "smoke"])
    _one_line_error(code, err, message)
    code, _, err = _run(["evaluate", "--workdir", str(work), "--data", str(data)])
    _one_line_error(code, err, message)


@pytest.mark.parametrize("metrics, message", [
    ([1, 2], "'metrics' must be an object"),
    ({"psnr": {"mean": "high"}}, "metric 'psnr': mean must be a number or null, got \"high\""),
    ({"psnr": 3}, "metric 'psnr' must be an object"),
])
def test_report_refuses_malformed_metrics_in_one_line(tmp_path, metrics, message):
    f = tmp_path / "metrics.json"
    f.write_text(json.dumps({"model": "m", "metrics": metrics}))
    code, _, err = _run(["report", str(f), "--out", str(tmp_path / "r.md")])
    _one_line_error(code, err, message)


def test_a_missing_batch_spec_says_how_to_write_it(toy_run, tmp_path):
    import shutil

    _, work = toy_run
    w = tmp_path / "w"
    shutil.copytree(work, w)
    (w / "batch_spec.json").unlink()
    code, _, err = _run(["render", "--workdir", str(w), "--out", str(tmp_path / "o.gif")])
    _one_line_error(code, err, "batch_spec.json is missing")
    assert "run its training command once more" in err and "pass data" not in err


def test_non_finite_validation_metrics_are_logged_as_null_and_said_once(tmp_path, capsys):
    log = train.Logger(tmp_path, 0, 4, False, True)
    log.scalars(2, {"val/psnr_invis": float("nan"), "val/psnr": 20.0})
    log.scalars(4, {"val/psnr_invis": float("inf"), "val/psnr": 21.0})
    log.close()
    recs = [json.loads(ln) for ln in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["val/psnr_invis"] for r in recs] == [None, None] and [r["val/psnr"] for r in recs] == [20.0, 21.0]
    assert "NaN" not in (tmp_path / "metrics.jsonl").read_text()
    err = capsys.readouterr().err
    assert err.count("val/psnr_invis has no finite value") == 1 and "logged as null" in err
    assert "val/psnr " not in err and "NaN or Inf" not in err  # no tensorboardX warning either


def test_a_full_disk_during_train_is_one_line(toy_run, tmp_path, monkeypatch):
    data, _ = toy_run

    def full(self, state):
        raise OSError(errno.ENOSPC, "No space left on device", "checkpoints/2")

    monkeypatch.setattr(train.Checkpoints, "save", full)
    code, _, err = _run(["train", "toy", "--data", str(data), "--workdir", str(tmp_path / "w"), "--preset", "smoke",
                         "size=16", "steps=2"])
    assert code == 2 and "error: no space left on device writing checkpoints/2" in err, err
    assert "Traceback" not in err
    assert not (tmp_path / "w" / ".lock").exists()  # released on the way out
