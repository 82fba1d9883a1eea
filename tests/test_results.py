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


def _naive_compare(a, b, clusters, strata, paired):
    """Loops over seeds, clusters and strata: the same estimate and variance terms as `compare`."""
    from scipy import stats

    n = a.shape[1]
    labels = sorted({(strata[i], clusters[i]) for i in range(n)})

    def cell(x, s, lab):
        return np.mean([x[s, i] for i in range(n) if (strata[i], clusters[i]) == lab])

    w = {lab: sum(1 for i in range(n) if (strata[i], clusters[i]) == lab) / n for lab in labels}
    ma = {lab: np.mean([cell(a, s, lab) for s in range(a.shape[0])]) for lab in labels}
    mb = {lab: np.mean([cell(b, s, lab) for s in range(b.shape[0])]) for lab in labels}
    theta = sum(w[lab] * (ma[lab] - mb[lab]) for lab in labels)
    parts = []
    rows = ([[a, b]] if paired else [[a], [b]])
    for arms in rows:
        r = []
        for s in range(arms[0].shape[0]):
            r.append(sum(w[lab] * (cell(arms[0], s, lab) - (cell(arms[1], s, lab) if len(arms) > 1 else 0.0))
                         for lab in labels))
        if len(r) > 1:
            parts.append((np.var(r, ddof=1) / len(r), len(r) - 1))
    vc = 0.0
    for h in sorted(set(strata)):
        labs = [lab for lab in labels if lab[0] == h]
        wh = sum(w[lab] for lab in labs)
        mean_h = sum(w[lab] * (ma[lab] - mb[lab]) for lab in labs) / wh
        vc += len(labs) / (len(labs) - 1) * sum((w[lab] * (ma[lab] - mb[lab] - mean_h)) ** 2 for lab in labs)
    parts.append((vc, len(labels) - len(set(strata))))
    v = sum(x for x, _ in parts)
    df = min(d for x, d in parts if x > 0 and x >= 0.25 * v)
    q = stats.t.ppf(0.975, df)
    return theta, theta - q * np.sqrt(v), theta + q * np.sqrt(v), df


def test_compare_exact_cases_and_against_a_naive_loop():
    rng = np.random.default_rng(0)
    base = rng.normal(20.0, 2.0, (3, 40))
    same = results.compare(base, base.copy())
    assert same["mean"] == 0.0 and same["lo"] == 0.0 and same["hi"] == 0.0 and same["p"] == 1.0
    shifted = results.compare(base + 0.75, base)  # paired seeds: a constant shift is known exactly
    assert shifted["lo"] == pytest.approx(0.75) and shifted["hi"] == pytest.approx(0.75)
    assert shifted["paired_seeds"]
    holed = base.copy()
    holed[1, 5] = np.nan
    assert results.compare(holed, base)["n"] == 39  # a non-finite cell drops that example for both rows
    clusters, strata = np.arange(40) // 5 % 4, np.arange(40) // 20
    a = rng.normal(21.0, 2.0, (3, 40)) + np.array([[0.0], [0.8], [-0.8]])
    b = rng.normal(20.0, 2.0, (3, 40))
    for paired in (True, False):
        r = results.compare(a, b, clusters=clusters, strata=strata, paired_seeds=paired)
        theta, lo, hi, df = _naive_compare(a, b, clusters, strata, paired)
        assert r["mean"] == pytest.approx(theta) and r["lo"] == pytest.approx(lo) and r["hi"] == pytest.approx(hi)
        assert r["df"] == pytest.approx(df) and r["clusters"] == 8
    unequal = results.compare(a[:, :37], b[:2, :37], clusters=clusters[:37], strata=strata[:37])
    theta, lo, hi, _ = _naive_compare(a[:, :37], b[:2, :37], clusters[:37], strata[:37], False)
    assert not unequal["paired_seeds"] and unequal["lo"] == pytest.approx(lo) and unequal["hi"] == pytest.approx(hi)
    # a reference row (one seed, no seed variance) against three seeds
    ref = results.compare(a, b[0])
    theta, lo, hi, _ = _naive_compare(a, b[:1], np.arange(40), np.zeros(40, int), False)
    assert ref["lo"] == pytest.approx(lo) and ref["seeds_b"] == 1
    # a learned row with one seed against three: its unknown seed variance is the other row's, not zero
    one = results.compare(a[:1], b, paired_seeds=False)
    borrowed = results.compare(a[:1], b, paired_seeds=False, borrow_seeds=True)
    extra = np.var(b.mean(1), ddof=1)
    assert borrowed["se"] ** 2 == pytest.approx(one["se"] ** 2 + extra) and borrowed["hi"] > one["hi"]
    with pytest.raises(ValueError, match="two clusters"):
        results.compare(a, b, clusters=strata, strata=strata)
    with pytest.raises(ValueError, match="paired seeds"):
        results.compare(a, b[:2], paired_seeds=True)


def test_blocks_follow_each_path():
    np.testing.assert_array_equal(results.blocks(np.arange(8), 3), [0, 0, 0, 1, 1, 1, 2, 2])
    pooled = np.concatenate([np.arange(5), 100000 + np.arange(5)])
    labels = results.blocks(pooled, 2, path_size=100000)
    assert len(set(labels[:5]) & set(labels[5:])) == 0  # no block straddles two paths
    np.testing.assert_array_equal(np.unique(labels[:5], return_counts=True)[1], [2, 2, 1])


def test_verdicts_follow_the_direction():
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


def test_chance_test_is_exact_on_small_tables_and_monte_carlo_on_large():
    d = np.array([[1.0, 2.0, 3.0, 4.0]])
    r = results.chance_test(d, np.zeros_like(d))
    # 16 sign vectors; |sum| >= 10 only for all + and all -
    assert r["test"] == "exact sign flip" and r["p"] == pytest.approx(2 / 16) and r["mean"] == 2.5
    assert results.verdict(r, "max", alpha=0.2) == "held" and results.verdict(r, "min", alpha=0.2) == "reversed"
    rng = np.random.default_rng(1)
    err = rng.normal(40.0, 10.0, (3, 48))
    weak = err + rng.normal(2.5, 10.0, (3, 48))  # p of the order of 0.1: both tails count
    r = results.chance_test(err, weak, permutations=20000)
    x = (err - weak).mean(0)
    flips = np.abs((1 - 2 * rng.integers(0, 2, (20000, 48))) @ x) >= abs(x.sum())
    assert r["test"] == "Monte-Carlo sign flip" and 0.02 < r["p"] < 0.5
    assert r["p"] == pytest.approx(flips.mean(), abs=0.01)
    chance = err + rng.normal(6.0, 10.0, (3, 48))  # the error sits well below its chance level
    assert results.finding("beats chance", err, chance, direction="min", chance=True)["verdict"] == "held"


def test_holm_adjusts_step_down():
    adj = results.holm([0.01, 0.04, 0.03, np.nan, 0.5])
    np.testing.assert_allclose(adj[[0, 2, 1, 4]], [0.04, 0.09, 0.09, 0.5])
    assert np.isnan(adj[3])
    found = results.adjust([{"p": 0.01, "verdict": "held"}, {"p": 0.04, "verdict": "held"},
                            {"p": 0.04, "verdict": "reversed"}])
    assert [f["holm_verdict"] for f in found] == ["held", "not separated", "not separated"]
    assert [f["p_holm"] for f in found] == pytest.approx([0.03, 0.08, 0.08])


# Calibration. Synthetic tables with the structure and the variance components of the committed records
# (per-example differences, PSNR dB): SynSin — 3 seeds, 4 test rooms × 8 pairs, seed sd 0.45 per row
# (0.64 of the paired difference, synsin_gt_depth vs synsin), room sd 0.5, seed × room 0.5, pair 1.2;
# DeepVoxels — 3 seeds, 3 objects × 24 spiral views, seed sd 0.6 per row (0.8–0.9 per object, deepvoxels
# vs dv_worrall), block sd 0.3, view noise 1.0 with lag-1 autocorrelation 0.3 along the spiral.
TABLES = 1000


def _synsin_tables(rng, effect):
    t, s, c, k = TABLES, 3, 4, 8
    def arm():
        return (rng.normal(0, 0.45, (t, s, 1, 1)) + rng.normal(0, 0.35, (t, 1, c, 1)) +
                rng.normal(0, 0.35, (t, s, c, 1)) + rng.normal(0, 0.85, (t, s, c, k))).reshape(t, s, c * k)
    shared = rng.normal(0, 2.0, (t, 1, c, 1)).repeat(k, 3).reshape(t, 1, c * k)  # the rooms both rows see
    return arm() + shared + effect, arm() + shared, np.arange(c * k) // k, None


def _deepvoxels_tables(rng, effect):
    t, s, o, v, rho = TABLES, 3, 3, 24, 0.3
    def arm():
        e = np.empty((t, s, o, v))
        e[..., 0] = rng.normal(0, 1, (t, s, o))
        for i in range(1, v):
            e[..., i] = rho * e[..., i - 1] + np.sqrt(1 - rho ** 2) * rng.normal(0, 1, (t, s, o))
        return (rng.normal(0, 0.6, (t, s, 1, 1)) + rng.normal(0, 0.3, (t, 1, o, v // 4)).repeat(4, 3) +
                0.7 * e).reshape(t, s, o * v)
    index = np.arange(o)[:, None] * 100000 + np.arange(v)
    return arm() + effect, arm(), results.blocks(index.reshape(-1), 4, path_size=100000), index.reshape(-1) // 100000


def _old_scheme(a, b, rng, draws=400):
    """The former two-level bootstrap: examples resampled as independent (shared by both rows), each row's
    seeds resampled independently, percentile interval."""
    s, n = a.shape
    ex = rng.integers(0, n, (draws, n))
    sa, sb = rng.integers(0, s, (draws, s)), rng.integers(0, s, (draws, s))
    ma = np.stack([a[sa[:, j][:, None], ex].mean(1) for j in range(s)], 1).mean(1)
    mb = np.stack([b[sb[:, j][:, None], ex].mean(1) for j in range(s)], 1).mean(1)
    return np.percentile(ma - mb, [2.5, 97.5])


@pytest.mark.parametrize("tables", [_synsin_tables, _deepvoxels_tables], ids=["synsin", "deepvoxels"])
def test_calibration_false_held_and_coverage_and_the_old_scheme_fails(tables):
    rng = np.random.default_rng(11)
    se = np.sqrt(0.05 * 0.95 / TABLES)  # simulation error of a 5 % rate
    for effect in (0.0, 0.8):
        a, b, clusters, strata = tables(rng, effect)
        out = [results.compare(a[i], b[i], clusters=clusters, strata=strata) for i in range(TABLES)]
        lo, hi = np.array([r["lo"] for r in out]), np.array([r["hi"] for r in out])
        if effect == 0.0:
            false_held = np.mean(lo > 0)  # "A beats B" called held when A and B are the same
            assert np.mean((lo > 0) | (hi < 0)) <= 0.05 + 2 * se
            assert false_held <= 0.025 + 2 * np.sqrt(0.025 * 0.975 / TABLES)
            old = np.array([_old_scheme(a[i], b[i], rng) for i in range(300)])
            assert np.mean((old[:, 0] > 0) | (old[:, 1] < 0)) > 0.10  # the old scheme: S = 3 understatement
        else:
            assert np.mean((lo <= effect) & (effect <= hi)) >= 0.93


def test_command_line_lists_name_the_flag():
    assert results.parse_names("a,,b", {"a", "b"}, "--rows") == ["a", "b"]
    with pytest.raises(SystemExit, match="--rows: unknown name 'c'"):
        results.parse_names("a,c", {"a", "b"}, "--rows")
    assert results.parse_seeds("0,2,") == [0, 2]
    with pytest.raises(SystemExit, match="--seeds must be comma-separated integers"):
        results.parse_seeds("0,x")
    with pytest.raises(SystemExit, match="at least one seed"):
        results.parse_seeds(",")


def test_chance_test_calibration_on_camera_ignoring_runs():
    """Runs that ignore their camera: the read azimuth is independent of the commanded one, the error is
    the folded angular distance (skewed, in [0°, 90°]), the chance level its mean over 8 permuted
    commands, as `rgbdgan_measures.shuffled_pose_accuracy` reads it. "Beats chance" must be called in
    at most 5 % of 1,000 simulated tables of 3 seeds × 48 objects, and nearly always for runs that
    follow the camera within ±30°."""
    rng = np.random.default_rng(4)
    t, s, n = 1000, 3, 48

    def folded(x):
        return np.abs((x + 90.0) % 180.0 - 90.0)

    cmd = rng.uniform(-180, 180, (t, 1, n))
    for follows, bound in ((False, 0.05 + 2 * np.sqrt(0.05 * 0.95 / t)), (True, None)):
        read = cmd + rng.uniform(-30, 30, (t, s, n)) if follows else rng.uniform(-180, 180, (t, s, n))
        err = folded(read - cmd)
        perm = np.stack([rng.permutation(n) for _ in range(8)])
        chance = folded(read[..., None, :] - cmd[..., perm]).mean(-2)
        held = np.mean([results.finding("", err[i], chance[i], direction="min", chance=True,
                                        permutations=999, seed=i)["verdict"] == "held" for i in range(t)])
        if follows:
            assert held > 0.99
        else:
            assert held <= bound


def test_claim_findings_pair_the_named_metrics_cluster_and_skip_what_is_missing():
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
    found = results.claim_findings(claims, per_seed, clusters=lambda i: i // 4)
    assert [f["claim"] for f in found] == ["good beats bad", "good beats its chance"]
    first, second = found
    assert first["verdict"] == second["verdict"] == "held"
    assert second["test"] == "exact sign flip" and second["clusters"] == 10  # 2^10 flips enumerated
    assert first["clusters"] == 10 and "test" not in first and "test" in second
    assert first["metric"] == "err" and "metric" not in second
    direct = results.finding("good beats bad", results.stack_seeds(per_seed["good"], "err"),
                             results.stack_seeds(per_seed["bad"], "err"), direction="min", clusters=idx // 4)
    assert first["lo"] == pytest.approx(direct["lo"]) and first["hi"] == pytest.approx(direct["hi"])
    # examples are aligned by index, not by row
    aligned = results.claim_findings([("x", "good", "err", "shuffled", "err", "min")], per_seed)[0]
    ref = results.finding("x", results.stack_seeds(per_seed["good"], "err"),
                          results.stack_seeds(per_seed["shuffled"], "err"), direction="min")
    assert aligned["mean"] == pytest.approx(ref["mean"])


@pytest.mark.parametrize("paired", [False, True])
def test_draws_give_a_mean_compares_variance(paired):
    """On additive seed + cluster data (no interaction, so `compare`'s variance is exact), the variance
    of the mean over `draws` is `compare`'s se² (strata fixed, C_h − 1 of C_h clusters and S − 1 of S
    seeds drawn); drawing n of n would understate it by (C − 1) / C and (S − 1) / S."""
    rng = np.random.default_rng(3)
    strata = np.repeat(np.arange(3), 16)  # 3 objects × 4 blocks of 4 views
    clusters = results.blocks(np.arange(48), 4)
    s = 3
    a = rng.normal(0, 1.0, (s, 1)) + rng.normal(0, 2.0, 12)[clusters] + strata
    b = rng.normal(0, 1.0, (s, 1)) + rng.normal(0, 0.5, 12)[clusters] if paired else np.zeros((1, 48))
    ref = results.compare(a, b, clusters=clusters, strata=strata)
    assert ref["paired_seeds"] is paired
    stat = [a[ia][:, ex].mean() - b[ib][:, ex].mean()
            for ia, ib, ex in results.draws(clusters, strata, seeds_a=s, seeds_b=b.shape[0], samples=20000, seed=1)]
    assert np.var(stat) / ref["se"] ** 2 == pytest.approx(1.0, abs=0.05)
    # every draw keeps each stratum's share: C_h − 1 blocks of each object
    ia, ib, ex = next(results.draws(clusters, strata, seeds_a=s, seeds_b=b.shape[0]))
    assert np.bincount(strata[ex]).tolist() == [12, 12, 12] and ia.size == s - 1 and (ib is ia) == paired
    with pytest.raises(ValueError, match="two clusters"):
        next(results.draws(np.zeros(48), strata))
