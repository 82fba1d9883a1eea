"""`experiments/rgbdgan/criteria.py`: the rule that names each generator's best variant and the verdict of
each geometry criterion, on synthetic records whose answers are known."""

from pathlib import Path

import numpy as np
import pytest

from nvs_jax import experiment as ex

HERE = Path(__file__).resolve().parents[1] / "experiments" / "rgbdgan"


@pytest.fixture(scope="module")
def crit():
    return ex.load_module(HERE / "criteria.py")


def _chance(row, mean, seeds=3):
    return {"a": row, "b": row, "claim": f"{row[8:]} obeys its camera (beats its own chance level)", "mean": mean,
            "seeds_a": seeds}


def test_best_variant_is_the_beyond_paper_row_that_beats_its_chance_most(crit):
    rows = [("rgbdgan_pggan", "rgbdgan_pggan", "PGGAN + 3D loss"),
            ("rgbdgan_pggan_a", "rgbdgan_pggan", "a (beyond the paper)"),
            ("rgbdgan_pggan_b", "rgbdgan_pggan", "b (beyond the paper)"),
            ("rgbdgan_pggan_one_seed", "rgbdgan_pggan", "c (beyond the paper)"),
            ("rgbdgan_stylegan_x", "rgbdgan_stylegan", "x (beyond the paper)"),
            ("rgbdgan_hologan", "rgbdgan_hologan", "HoloGAN-like")]
    findings = [_chance("rgbdgan_pggan", -20.0),  # the official row: never a variant
                _chance("rgbdgan_pggan_a", -4.0), _chance("rgbdgan_pggan_b", -9.0),
                _chance("rgbdgan_pggan_one_seed", -30.0, seeds=1),  # one seed: not eligible
                _chance("rgbdgan_stylegan_x", -50.0),  # another generator
                {**_chance("rgbdgan_pggan_a", -40.0), "claim": "pggan_a obeys its camera (beats its own chance "
                 "level), seed 0"}]  # a per-seed finding, not the pooled one
    assert crit.best_variant(rows, findings, "pggan") == "rgbdgan_pggan_b"
    assert crit.best_variant(rows, findings, "stylegan") == "rgbdgan_stylegan_x"
    with pytest.raises(SystemExit, match="deepvoxels"):
        crit.best_variant(rows, findings, "deepvoxels")


def test_the_committed_spec_names_one_best_variant_per_generator(crit):
    import json

    spec = ex.load_module(HERE / "experiment.py")
    rows = [(r.name, r.model, r.label) for r in spec.ROWS]
    findings = json.loads((HERE / "results" / "findings.json").read_text())
    best = {g: crit.best_variant(rows, findings, g) for g in crit.GENERATORS}
    assert best == {"pggan": "rgbdgan_pggan_camera_gain", "stylegan": "rgbdgan_stylegan_camera_all",
                    "deepvoxels": "rgbdgan_deepvoxels_binary"}


def _per(rng, seeds, n, *, delta, bg_nearer, follows):
    chance = rng.uniform(20, 60, (seeds, n))
    return {"pose_rec_err": np.full((seeds, n), delta) + rng.normal(0, 0.5, (seeds, n)),
            "bg_nearer": (rng.uniform(size=(seeds, n)) < bg_nearer).astype(float),
            "relief": np.full((seeds, n), 0.1),
            "az_err": chance - follows + rng.normal(0, 2, (seeds, n)), "az_err_chance": chance}


def test_judge_marks_each_criterion_met_only_when_it_is(crit):
    rng = np.random.default_rng(0)
    good = crit.judge("good", "synthetic", _per(rng, 3, 100, delta=5.0, bg_nearer=0.02, follows=15.0),
                      (80.0, 3.0), (79.0, 2.0), 0.2)
    assert good["delta_met"] and good["bg_met"] and good["chance_met"] and good["swd_met"]
    assert good["bg_farther"] > 0.9 and good["relief_median"] == pytest.approx(0.1)
    bad = crit.judge("bad", "synthetic", _per(rng, 3, 100, delta=28.6, bg_nearer=0.98, follows=0.0),
                     (85.0, 3.0), (79.0, 2.0), 0.2)
    assert not (bad["delta_met"] or bad["bg_met"] or bad["chance_met"] or bad["swd_met"])
    # the bounds themselves: a third of the commanded change, 90 % of images
    edge = crit.judge("edge", "synthetic", {**_per(rng, 1, 50, delta=0.0, bg_nearer=0.0, follows=15.0),
                                            "pose_rec_err": np.full((1, 50), crit.COMMANDED_DEG / 3 + 0.01),
                                            "bg_nearer": np.r_[np.ones(6), np.zeros(44)][None]},
                      None, (79.0, None), None)
    assert not edge["delta_met"] and not edge["bg_met"] and edge["swd_met"] is None
