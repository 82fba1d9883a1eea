"""experiments/deepvoxels/by_gap.py: the break-even gap of a known line and the bins' intervals are the
spec's scheme (`nvs_jax.results.compare`)."""

import importlib.util
from pathlib import Path

import numpy as np

from nvs_jax import results

_PATH = Path(__file__).resolve().parents[1] / "experiments" / "deepvoxels" / "by_gap.py"
_spec = importlib.util.spec_from_file_location("deepvoxels_by_gap", _PATH)
by_gap = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(by_gap)


def _table(noise=0.0, seed=0):
    """3 objects × 24 spiral views, gaps 0–23°; a row whose difference to NN is 0.5 · (gap − 10) dB."""
    rng = np.random.default_rng(seed)
    index = np.concatenate([j * 100000 + np.arange(24) for j in range(3)])
    gaps = np.tile(np.arange(24.0), 3)
    ref = 25.0 - 0.6 * gaps[None]
    row = ref + 0.5 * (gaps - 10.0) + noise * rng.normal(size=(3, index.size))
    return row, ref, gaps, results.blocks(index, 4, path_size=100000), index // 100000


def test_break_even_of_a_known_line():
    row, ref, gaps, clusters, strata = _table()
    be = by_gap.break_even(row, ref, gaps, clusters, strata, num_samples=200)
    assert abs(be["break_even_deg"] - 10.0) < 1e-9 and abs(be["slope_db_per_deg"] - 0.5) < 1e-9
    assert abs(be["lo"] - 10.0) < 1e-9 and abs(be["hi"] - 10.0) < 1e-9 and not be["extrapolated"]
    noisy = by_gap.break_even(*_table(noise=1.0), num_samples=400)
    assert noisy["lo"] < noisy["break_even_deg"] < noisy["hi"] and noisy["lo"] < 10.0 < noisy["hi"]


def test_bins_are_compare_over_their_views():
    row, ref, gaps, clusters, strata = _table(noise=1.0)
    bins = by_gap.binned(row, gaps, clusters, strata, (0.0, 8.0, 16.0, 24.0), ref=ref)
    assert [b["views"] for b in bins] == [24, 24, 24]
    sel = (gaps >= 8) & (gaps < 16)
    want = results.compare(row[:, sel], ref[:, sel], clusters=clusters[sel], strata=strata[sel])
    assert bins[1]["mean"] == want["mean"] and bins[1]["lo"] == want["lo"] and bins[1]["hi"] == want["hi"]
    one = by_gap.binned(row, gaps, clusters, strata, (0.0, 4.0, 24.0), ref=ref)[0]  # one block per object
    assert np.isnan(one["lo"]) and "two clusters" in one["no_interval"]
