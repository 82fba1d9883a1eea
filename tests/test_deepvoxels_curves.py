"""`experiments/deepvoxels/curves.py`: the learning-curve summary from hand-written records."""

import json
from pathlib import Path

import pytest

from nvs_jax import experiment as ex

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def curves():
    return ex.load_module(ROOT / "experiments" / "deepvoxels" / "curves.py")


def _write_run(root: Path, obj: str, rows):
    d = root / "runs" / obj / "deepvoxels_relu" / "seed0"  # curves.py's default row
    d.mkdir(parents=True)
    lines = ["step,minutes,loss,val/psnr,train/psnr"]
    for step, val, tr in rows:  # the trainer's layout: val and training-view scores on rows of their own
        lines += [f"{step - 10},{step / 100 - 0.1},1.0,,", f"{step},{step / 100},,{val},", f"{step},{step / 100 + 0.01},,,{tr}"]
    (d / "curve.csv").write_text("\n".join(lines) + "\n")


def test_curves_find_the_crossing_and_the_overfitting(curves, tmp_path):
    rule = tmp_path / "view_rule.json"
    rule.write_text(json.dumps({"per_object": {"cube": {"10": {"val_psnr_mean": 12.0}},
                                               "mug": {"10": {"val_psnr_mean": 20.0}}}}))
    _write_run(tmp_path, "cube", [(500, 11.0, 12.0), (1000, 12.0, 14.0), (1500, 11.5, 15.0), (2000, 13.0, 16.5)])
    _write_run(tmp_path, "mug", [(500, 18.0, 19.0), (1000, 19.0, 21.0)])
    assert curves.main(["--records", str(tmp_path), "--view-rule", str(rule), "--compact", str(tmp_path / "none")]) == 0
    s = json.loads((tmp_path / "curves.json").read_text())["per_object"]
    cube, mug = s["cube"]["seed0"], s["mug"]["seed0"]
    assert cube["first_step_at_or_above_nn"] == 1000  # 12.0 meets the level 12.0
    assert cube["best_step"] == 2000 and cube["val_psnr_at"]["2000"] == 13.0 and cube["val_psnr_at"]["4000"] is None
    assert cube["train_minus_val_last"] == pytest.approx(3.5) and cube["last_minus_nn"] == pytest.approx(1.0)
    assert cube["minutes_since_first_log"] == pytest.approx(20.01)
    assert mug["first_step_at_or_above_nn"] is None and mug["last_minus_nn"] == pytest.approx(-1.0)
    md = (tmp_path / "curves.md").read_text()
    assert "| mug | 20.00 |" in md and "never" in md
    assert (tmp_path / "curves.png").stat().st_size > 0


def test_curves_name_a_missing_input(curves, tmp_path):
    with pytest.raises(SystemExit, match="--view-rule"):
        curves.main(["--records", str(tmp_path), "--view-rule", str(tmp_path / "nope.json")])
    rule = tmp_path / "view_rule.json"
    rule.write_text(json.dumps({"per_object": {"cube": {"10": {"val_psnr_mean": 12.0}}}}))
    with pytest.raises(SystemExit, match="--records"):
        curves.main(["--records", str(tmp_path), "--view-rule", str(rule)])
