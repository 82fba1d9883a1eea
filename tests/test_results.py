"""Evaluation records on disk, seed tables and the two-level paired bootstrap (nvs_jax.results)."""

import json

import numpy as np
import pytest

from nvs_jax import results


def test_record_round_trip_with_pairs_nan_and_a_whole_split_metric(tmp_path):
    per = {"index": np.array([2, 0, 1]), "psnr": np.array([20.0, np.nan, 22.5]), "ssim": np.array([0.5, 0.25, 1.0])}
    pairs = np.array([[0, 1], [2, 3], [4, 5]])
    written = results.write_record(tmp_path / "rec", model="m", per_example=per,
                                   directions={"psnr": "max", "swd": "min"}, summary={"swd": 3.5}, pairs=pairs,
                                   seed=7, split="test")
    rec = results.read_record(tmp_path / "rec")
    assert written == {k: v for k, v in rec.items() if k != "per_example_values"}
    assert rec["model"] == "m" and rec["seed"] == 7 and rec["num_examples"] == 3
    assert rec["machine"] == results.machine_info() and rec["machine"]["cpus"] >= 1  # where it was measured
    assert 1 <= rec["machine"]["usable_cpus"] <= rec["machine"]["cpus"]  # and on how many of its cores
    assert rec["metrics"]["psnr"] == {"mean": 21.25, "std": 1.25, "median": 21.25, "count": 2}  # NaN left out
    assert rec["metrics"]["swd"] == {"mean": 3.5, "std": None, "median": None, "count": None}
    assert rec["directions"] == {"psnr": "max", "swd": "min"}
    v = rec["per_example_values"]
    np.testing.assert_array_equal(v["index"], [2, 0, 1])
    np.testing.assert_array_equal(v["src"], [4, 0, 2])  # the views of pairs 2, 0, 1
    np.testing.assert_array_equal(v["tgt"], [5, 1, 3])
    np.testing.assert_array_equal(v["ssim"], per["ssim"])
    assert np.isnan(v["psnr"][1]) and v["psnr"][0] == 20.0
    # a direction for a metric that is not there is not recorded
    results.write_record(tmp_path / "r2", model="m", per_example=per, directions={"psnr": "max", "fid": "min"})
    assert json.loads((tmp_path / "r2" / "metrics.json").read_text())["directions"] == {"psnr": "max"}


def test_unsummarised_columns_are_kept_per_example_without_a_summary(tmp_path):
    per = {"index": np.arange(3), "err": np.array([1.0, 2.0, 3.0]), "angle": np.array([10.0, -20.0, 30.0])}
    rec = results.write_record(tmp_path / "rec", model="m", per_example=per, directions={"err": "min"},
                               unsummarised=["angle"])
    assert set(rec["metrics"]) == {"err"} and rec["metrics"]["err"]["mean"] == 2.0
    back = results.read_record(tmp_path / "rec")
    assert "angle" not in back["metrics"]
    np.testing.assert_array_equal(back["per_example_values"]["angle"], per["angle"])
    with pytest.raises(ValueError, match="unsummarised.*'tilt'"):
        results.write_record(tmp_path / "bad", model="m", per_example=per, directions={}, unsummarised=["tilt"])


def test_record_rejects_bad_input(tmp_path):
    with pytest.raises(ValueError, match="index"):
        results.write_record(tmp_path / "a", model="m", per_example={"psnr": np.zeros(2)}, directions={})
    with pytest.raises(ValueError, match="psnr"):
        results.write_record(tmp_path / "a", model="m", per_example={"index": np.arange(3), "psnr": np.zeros(2)},
                             directions={})
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(ValueError, match="is a file"):
        results.write_record(f, model="m", per_example={"index": np.arange(1)}, directions={})


def test_seed_table_and_stack_seeds_align_by_index():
    s0 = {"index": np.array([0, 1, 2]), "psnr": np.array([1.0, 2.0, 3.0])}
    s1 = {"index": np.array([2, 0, 1]), "psnr": np.array([6.0, 4.0, np.nan])}  # mean over finite: 5
    t = results.seed_table([s0, s1], ["psnr", "missing"])
    assert list(t) == ["psnr"]
    assert t["psnr"]["seeds"] == [2.0, 5.0] and t["psnr"]["mean"] == 3.5
    assert t["psnr"]["std_seeds"] == pytest.approx(np.std([2.0, 5.0], ddof=1))
    stacked = results.stack_seeds([s0, s1], "psnr")
    np.testing.assert_array_equal(stacked[0], [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(stacked[1], [4.0, np.nan, 6.0])
    with pytest.raises(ValueError, match="seed 1 scored other examples"):
        results.stack_seeds([s0, {"index": np.array([0, 1, 5]), "psnr": np.zeros(3)}], "psnr")


def _naive_two_level(a, b, num, rng):
    """Loops: draw examples (shared), then seeds of each model, mean of the drawn cells."""
    out = []
    n = a.shape[1]
    for _ in range(num):
        ex = rng.integers(0, n, n)
        ma = np.mean([a[rng.integers(0, a.shape[0])][ex].mean() for _ in range(a.shape[0])])
        mb = np.mean([b[rng.integers(0, b.shape[0])][ex].mean() for _ in range(b.shape[0])])
        out.append(ma - mb)
    return np.percentile(out, [2.5, 97.5])


def test_bootstrap_difference_exact_cases_and_against_a_naive_loop():
    rng = np.random.default_rng(0)
    base = rng.normal(20.0, 2.0, (3, 40))
    # one seed: the paired bootstrap over examples; equal models give [0, 0], a shift c gives [c, c]
    same = results.bootstrap_difference(base[0], base[0].copy())
    assert same["mean"] == 0.0 and same["lo"] == 0.0 and same["hi"] == 0.0 and same["n"] == 40
    shifted = results.bootstrap_difference(base[0] + 0.75, base[0])
    assert shifted["lo"] == pytest.approx(0.75) and shifted["hi"] == pytest.approx(0.75)
    # several seeds of identical rows: seed draws change nothing
    rows = np.repeat(base[:1], 3, 0)
    shifted = results.bootstrap_difference(rows + 0.75, rows[:2])
    assert shifted["lo"] == pytest.approx(0.75) and shifted["hi"] == pytest.approx(0.75)
    # a non-finite cell in any seed drops that example for both
    holed = base.copy()
    holed[1, 5] = np.nan
    assert results.bootstrap_difference(holed, base)["n"] == 39
    # the interval against a naive loop of the same scheme (different draws: Monte Carlo tolerance)
    a = rng.normal(21.0, 2.0, (3, 40)) + np.array([[0.0], [0.8], [-0.8]])  # seeds differ by offsets
    b = rng.normal(20.0, 2.0, (2, 40))
    r = results.bootstrap_difference(a, b, num_samples=4000, seed=1)
    lo, hi = _naive_two_level(a, b, 4000, np.random.default_rng(2))
    assert r["mean"] == pytest.approx(a.mean() - b.mean())
    assert abs(r["lo"] - lo) < 0.12 and abs(r["hi"] - hi) < 0.12
    # seed variance widens the interval: the same examples with the seed offsets averaged away
    flat = results.bootstrap_difference(a.mean(0, keepdims=True), b.mean(0, keepdims=True), seed=1)
    assert (r["hi"] - r["lo"]) > 1.3 * (flat["hi"] - flat["lo"])


def test_finding_verdicts_follow_the_direction():
    rng = np.random.default_rng(3)
    b = rng.normal(0.0, 1.0, (3, 50))
    better = b + 1.0 + rng.normal(0.0, 0.1, (3, 50))
    assert results.finding("a > b", better, b)["verdict"] == "held"
    assert results.finding("b > a", b, better)["verdict"] == "reversed"
    assert results.finding("a < b (lower is better)", b, better, direction="min")["verdict"] == "held"
    assert results.finding("a < b", better, b, direction="min")["verdict"] == "reversed"
    noisy = b + rng.normal(0.0, 1.0, (3, 50))
    assert results.finding("noise", noisy - noisy.mean() + b.mean(), b)["verdict"] == "not separated"
    with pytest.raises(ValueError, match="direction"):
        results.finding("x", b, b, direction="up")


def test_claim_findings_pair_the_named_metrics_and_skip_what_is_missing():
    rng = np.random.default_rng(5)
    idx = np.arange(40)

    def seeds(offset, order=None):
        out = []
        for s in range(3):
            o = idx if order is None else order
            base = rng.normal(0.0, 1.0, 40)
            out.append({"index": o, "err": base + offset, "chance": base + offset + 2.0})
        return out

    per_seed = {"good": seeds(0.0), "bad": seeds(1.5), "shuffled": seeds(0.0, order=idx[::-1])}
    claims = [("good beats bad", "good", "err", "bad", "err", "min"),
              ("good beats its chance", "good", "err", "good", "chance", "min"),
              ("a run that is missing", "good", "err", "absent", "err", "min"),
              ("a metric that is missing", "good", "psnr", "bad", "psnr", "max")]
    found = results.claim_findings(claims, per_seed, num_samples=2000)
    assert [f["claim"] for f in found] == ["good beats bad", "good beats its chance"]
    first, second = found
    assert first["verdict"] == second["verdict"] == "held"
    assert first["metric"] == "err" and "metric" not in second
    assert (second["metric_a"], second["metric_b"]) == ("err", "chance")
    direct = results.finding("good beats bad", results.stack_seeds(per_seed["good"], "err"),
                             results.stack_seeds(per_seed["bad"], "err"), direction="min", num_samples=2000)
    assert first["mean"] == pytest.approx(direct["mean"]) and first["lo"] == pytest.approx(direct["lo"])
    # the direction reaches the verdict; examples are aligned by index, not by row
    flipped = results.claim_findings([("bad beats good", "bad", "err", "good", "err", "min")], per_seed)
    assert flipped[0]["verdict"] == "reversed"
    aligned = results.claim_findings([("x", "good", "err", "shuffled", "err", "min")], per_seed)[0]
    ref = results.finding("x", results.stack_seeds(per_seed["good"], "err"),
                          results.stack_seeds(per_seed["shuffled"], "err"), direction="min")
    assert aligned["mean"] == pytest.approx(ref["mean"])


def test_command_line_lists_name_the_flag():
    assert results.parse_names("a,,b", {"a", "b"}, "--rows") == ["a", "b"]
    with pytest.raises(SystemExit, match="--rows: unknown name 'c'"):
        results.parse_names("a,c", {"a", "b"}, "--rows")
    assert results.parse_seeds("0,2,") == [0, 2]
    with pytest.raises(SystemExit, match="--seeds must be comma-separated integers"):
        results.parse_seeds("0,x")
    with pytest.raises(SystemExit, match="at least one seed"):
        results.parse_seeds(",")
