"""Results on disk, in one format for every model and experiment, and the statistics of a table.

An **evaluation record** is a directory holding ``metrics.json`` (model, preset, step, split, data,
``metrics: {name: {mean, std, median, count}}``, ``directions``) and ``per_example.csv`` (one row per
scored example: its dataset index, the pair's views where the split has pairs, one column per
metric). ``nvs-jax evaluate`` writes it, ``nvs-jax report`` reads it, and the experiments write one
per model and seed (and per non-learned reference row), so that tables of different papers can be
put side by side from the files alone.

A **seed table** aggregates records of several seeds of one model: the mean over seeds of each
seed's mean over examples, the standard deviation across seeds, and each seed's value.

A **finding** "A beats B on metric m" is judged by `compare`: the difference of the two rows' means
over the same examples, paired where the data pair (the same examples for both rows; seed by seed when
seed s of both rows shares data and batch order), with clusters of examples that are not independent
(the pairs of one room, blocks of views along a spiral: `blocks`) counted as one, fixed groups (the
objects of a pooled table) as strata, and the seed variance estimated without the (S − 1) / S
understatement of a bootstrap over S seeds; a t interval on conservative degrees of freedom.
"A beats its own chance level" is a sign-flip permutation test on the paired readings
(`chance_test`). A finding is *held* when it is separated from zero in the claimed direction
(`verdict`); *reversed* when it is separated the other way; otherwise *not separated*. A table states
how many claims it makes and gives each its Holm-adjusted p-value (`adjust`).
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from nvs_jax.io import atomic_write_bytes

__all__ = ["parse_names", "parse_seeds", "metric_stats", "machine_info", "write_record", "read_record", "read_per_example", "seed_table",
           "blocks", "compare", "draws", "chance_test", "verdict", "holm", "finding", "adjust", "stack_seeds"]


def parse_names(text: str, known, flag: str) -> list[str]:
    """The comma-separated names of a command-line ``flag`` (empty entries dropped), each one of
    ``known``; `SystemExit` naming the flag, the bad name and the choices otherwise."""
    names = [n for n in str(text).split(",") if n]
    for n in names:
        if n not in known:
            raise SystemExit(f"{flag}: unknown name {n!r}; choose from {sorted(known)}")
    return names


def parse_seeds(text: str, flag: str = "--seeds") -> list[int]:
    """The comma-separated integer seeds of ``flag``: at least one; `SystemExit` naming the flag otherwise."""
    try:
        seeds = [int(s) for s in str(text).split(",") if s != ""]
    except ValueError:
        raise SystemExit(f"{flag} must be comma-separated integers, got {text!r}") from None
    if not seeds:
        raise SystemExit(f"{flag}: need at least one seed")
    return seeds


def metric_stats(values) -> dict:
    """``{mean, std, median, count}`` over the finite values (NaN marks an empty mask, +inf an exact
    PSNR); ``None`` entries when none is finite."""
    v = np.asarray(values, np.float64)
    finite = v[np.isfinite(v)]
    if finite.size == 0:
        return {"mean": None, "std": None, "median": None, "count": 0}
    return {"mean": float(finite.mean()), "std": float(finite.std()), "median": float(np.median(finite)),
            "count": int(finite.size)}


def _fmt(v) -> str:
    return "nan" if not np.isfinite(v) else f"{float(v):.6g}"


def machine_info() -> dict:
    """The machine a result was measured on: CPU model and core count, OS platform, JAX backend and
    devices, the JAX / jaxlib / NumPy versions and ``usable_cpus``, the cores the process may run on
    (its affinity: XLA's CPU backend splits its reductions by the threads it has, so one pinned core
    and two give gradients that differ in the last bits, which GAN training amplifies). Training is not
    bit-reproducible across machines, XLA versions or core counts, and timings only compare within
    one, so every record and benchmark names it."""
    import os
    import platform

    import jax
    import jaxlib

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.partition(":")[2].strip()
                break
    except OSError:
        pass
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {"cpu": cpu, "cpus": os.cpu_count(), "usable_cpus": usable, "arch": platform.machine(),
            "platform": platform.platform(),
            "backend": jax.default_backend(), "devices": [str(d) for d in jax.devices()],
            "jax": jax.__version__, "jaxlib": jaxlib.__version__, "numpy": np.__version__}


def write_record(out, *, model: str, per_example: Mapping[str, np.ndarray], directions: Mapping[str, str],
                 summary: Mapping[str, float] | None = None, pairs: np.ndarray | None = None,
                 unsummarised: Sequence[str] = (), files: Mapping[str, bytes] | None = None, **meta) -> dict:
    """Write an evaluation record into directory ``out`` (created), as a unit: ``metrics.json``,
    ``per_example.csv`` and ``files`` replace the old record together (`nvs_jax.records_io.write_unit`),
    so a reader never finds the new metrics beside the old examples.

    per_example: ``{"index": [N] int, metric: [N] float, ...}``; summary: metrics of the whole split
    (no per-example values, e.g. SWD) as floats; pairs: the dataset's ``[num_pairs, 2]`` (src, tgt)
    view table, so each row names its views; unsummarised: per-example columns that are data, not
    metrics (e.g. the angles a measure read), kept in ``per_example.csv`` without a summary in
    ``metrics.json``; meta: anything else for ``metrics.json`` (preset, step,
    split, data, seed, ...); ``machine`` defaults to `machine_info`; files: other files of the record
    ({name: bytes}, e.g. its sample grid). Returns the record written to
    ``metrics.json``.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"out: {out} is a file, not a directory")
    if "index" not in per_example:
        raise ValueError("per_example needs an 'index' entry (the dataset index of each row)")
    index = np.asarray(per_example["index"])
    names = [k for k in per_example if k != "index"]
    for k in names:
        if np.shape(per_example[k]) != index.shape:
            raise ValueError(f"per_example[{k!r}] has shape {np.shape(per_example[k])}, index {index.shape}")
    missing = [k for k in unsummarised if k not in names]
    if missing:
        raise ValueError(f"unsummarised names columns not in per_example: {missing}")
    summary = dict(summary or {})
    order = list(directions) + [k for k in names if k not in directions]
    order += [k for k in summary if k not in order]
    metrics = {}
    for k in order:
        if k in unsummarised:
            continue
        if k in per_example:
            metrics[k] = metric_stats(per_example[k])
        elif k in summary:
            v = summary[k]
            metrics[k] = {"mean": float(v) if v is not None and np.isfinite(v) else None, "std": None,
                          "median": None, "count": None}
    meta.setdefault("machine", machine_info())
    record = {"model": model, **meta, "num_examples": int(index.size), "metrics": metrics,
              "directions": {k: directions[k] for k in order if k in directions and k in metrics},
              "per_example": "per_example.csv"}
    rows = io.StringIO()
    w = csv.writer(rows)
    cols = [k for k in order if k in per_example]
    extra = ["src", "tgt"] if pairs is not None else []
    w.writerow(["index"] + extra + cols)
    for r, idx in enumerate(index):
        pair = [int(x) for x in pairs[int(idx)]] if pairs is not None else []
        w.writerow([int(idx)] + pair + [_fmt(per_example[k][r]) for k in cols])
    from nvs_jax.records_io import write_unit

    write_unit(out, {**dict(files or {}),
                     "metrics.json": (json.dumps(record, indent=1, default=str) + "\n").encode(),
                     "per_example.csv": rows.getvalue().encode()})
    return record


def read_per_example(path) -> dict[str, np.ndarray]:
    """``per_example.csv`` of a record (or the file itself) -> ``{column: [N] array}`` ("index",
    "src", "tgt" as integers, metrics as floats with NaN where undefined)."""
    path = Path(path)
    f = path / "per_example.csv" if path.is_dir() else path
    if not f.is_file():
        raise FileNotFoundError(f"{f}: no per_example.csv")
    with open(f, newline="") as fh:
        rows = list(csv.reader(fh))
    if not rows:
        raise ValueError(f"{f}: empty file")
    head, body = rows[0], rows[1:]
    out = {}
    for j, name in enumerate(head):
        col = [r[j] for r in body]
        out[name] = np.asarray([int(x) for x in col] if name in ("index", "src", "tgt") else
                               [float(x) for x in col], np.int64 if name in ("index", "src", "tgt") else np.float64)
    return out


def read_record(path) -> dict:
    """``metrics.json`` of a record, with its per-example columns under ``"per_example_values"``."""
    path = Path(path)
    f = path / "metrics.json"
    if not f.is_file():
        raise FileNotFoundError(f"{path}: no metrics.json")
    d = json.loads(f.read_text())
    d["per_example_values"] = read_per_example(path) if (path / "per_example.csv").is_file() else {}
    return d


def stack_seeds(per_seed: Sequence[Mapping[str, np.ndarray]], metric: str) -> np.ndarray:
    """``[S, N]`` values of ``metric`` for S seeds of one model, rows aligned by dataset index (every
    seed must have scored the same examples)."""
    if not per_seed:
        raise ValueError("no seeds given")
    ref = np.asarray(per_seed[0]["index"])
    order = np.argsort(ref)
    rows = []
    for s, per in enumerate(per_seed):
        idx = np.asarray(per["index"])
        if idx.shape != ref.shape or not np.array_equal(np.sort(idx), ref[order]):
            raise ValueError(f"seed {s} scored other examples than seed 0")
        rows.append(np.asarray(per[metric], np.float64)[np.argsort(idx)])
    return np.stack(rows)


def seed_table(per_seed: Sequence[Mapping[str, np.ndarray]], metrics: Sequence[str]) -> dict:
    """``{metric: {"mean", "std_seeds", "seeds": [per-seed mean], "n"}}``: each seed's mean over its
    finite examples, then the mean and standard deviation (ddof 1; 0 for one seed) across seeds."""
    table = {}
    for m in metrics:
        if not all(m in per for per in per_seed):
            continue
        means = []
        for per in per_seed:
            v = np.asarray(per[m], np.float64)
            v = v[np.isfinite(v)]
            means.append(float(v.mean()) if v.size else float("nan"))
        means = np.asarray(means)
        table[m] = {"mean": float(np.mean(means)), "std_seeds": float(np.std(means, ddof=1)) if means.size > 1 else 0.0,
                    "seeds": [float(x) for x in means], "n": int(np.asarray(per_seed[0][m]).size)}
    return table


# ---------------------------------------------------------------------------------------------------
# Inference: one scheme for every claim of every table.


def blocks(index, length: int, *, path_size: int | None = None) -> np.ndarray:
    """Cluster labels of examples along a path (views of a spiral, frames of an orbit): consecutive
    runs of ``length`` positions form one cluster. ``index`` [N] are the positions; with ``path_size``,
    position ``index % path_size`` along path ``index // path_size`` (pooled records renumber each
    path's examples by a multiple of the path size), and blocks never straddle two paths."""
    if length < 1:
        raise ValueError(f"length must be >= 1, got {length}")
    index = np.asarray(index, np.int64)
    if path_size is None:
        return index // length
    return (index // path_size) * (path_size // length + 1) + (index % path_size) // length


def _cells(x, clusters, weights):
    """``x`` [S, N] -> [S, C]: each seed's mean over each cluster's examples (``clusters`` [N] codes)."""
    sums = np.zeros((x.shape[0], weights.size))
    np.add.at(sums.T, clusters, x.T)
    return sums / np.bincount(clusters, minlength=weights.size)


def _cluster_variance(m, weights, strata):
    """Variance of ``Σ_c w_c m_c`` from independent clusters within strata (each stratum's clusters
    about that stratum's weighted mean, with the C_h / (C_h − 1) small-sample factor), and its degrees
    of freedom (clusters less strata)."""
    v = 0.0
    for h in np.unique(strata):
        sel = strata == h
        c = int(sel.sum())
        if c < 2:
            raise ValueError("every stratum needs at least two clusters to estimate the example variance")
        w, x = weights[sel], m[sel]
        e = w * (x - (w * x).sum() / w.sum())
        v += c / (c - 1) * float((e ** 2).sum())
    return v, int(weights.size - np.unique(strata).size)


def _seed_variance(r):
    """Variance of the mean of S independent seed values ``r`` (ddof 1, so not understated for small
    S), and its degrees of freedom; (0, 0) for one seed."""
    s = r.size
    return (float(np.var(r, ddof=1)) / s, s - 1) if s > 1 else (0.0, 0)


def _t_interval(theta, parts, confidence):
    """θ ± t·√V with V the sum of independent variance terms ``parts`` [(v, df)], and the two-sided
    p-value of θ = 0. The degrees of freedom are those of the least-determined term that carries at
    least a quarter of V: Hsu's conservative choice for a sum of variances, over the terms that matter.
    Welch–Satterthwaite's df is liberal when a term has two (three seeds): on tables like DeepVoxels'
    it separated 6.4 % of zero effects at 95 %, this rule 2.6 % (`tests/test_results.py`)."""
    from scipy import stats

    v = sum(p for p, _ in parts)
    terms = [(p, d) for p, d in parts if p > 0 and d > 0]
    if v <= 0 or not terms:
        exact = 0.0 if theta != 0 else 1.0
        return theta, theta, 0.0, float("inf"), exact
    df = float(min(d for p, d in terms if p >= 0.25 * v))
    se = float(np.sqrt(v))
    q = float(stats.t.ppf(0.5 + confidence / 2, df))
    p = float(2 * stats.t.sf(abs(theta) / se, df))
    return theta - q * se, theta + q * se, se, df, p


def _prepare(a, b, clusters, strata):
    a = np.atleast_2d(np.asarray(a, np.float64))
    b = np.atleast_2d(np.asarray(b, np.float64))
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1]:
        raise ValueError(f"a and b must be [seeds, N] over the same N examples, got {a.shape} and {b.shape}")
    n = a.shape[1]
    clusters = np.arange(n) if clusters is None else np.asarray(clusters)
    strata = np.zeros(n, np.int64) if strata is None else np.asarray(strata)
    if clusters.shape != (n,) or strata.shape != (n,):
        raise ValueError(f"clusters and strata must be [N] = [{n}], got {clusters.shape} and {strata.shape}")
    keep = np.isfinite(a).all(0) & np.isfinite(b).all(0)
    a, b, clusters, strata = a[:, keep], b[:, keep], clusters[keep], strata[keep]
    # a cluster belongs to one stratum: code clusters within strata
    _, codes = np.unique(np.stack([strata, clusters]), axis=1, return_inverse=True)
    codes = codes.reshape(-1)
    weights = np.bincount(codes).astype(np.float64) / max(codes.size, 1)
    cstrata = np.zeros(weights.size, strata.dtype)
    cstrata[codes] = strata
    return a, b, codes, weights, cstrata


def compare(a, b, *, clusters=None, strata=None, paired_seeds: bool | None = None, borrow_seeds: bool = False,
            confidence: float = 0.95) -> dict:
    """The difference ``mean(a) − mean(b)`` of two rows on the same examples, with its interval.

    a: ``[S_a, N]`` (seeds × examples), b: ``[S_b, N]`` on the same N examples (a 1-D array is one seed;
    a non-learned row is one seed and has no seed variance). clusters: ``[N]`` labels of examples that
    are not independent (the pairs of one room, a block of views along a spiral: `blocks`); default
    every example its own. strata: ``[N]`` labels of fixed groups (the objects of a pooled table):
    clusters are independent within a stratum and the strata are not sampled. paired_seeds: seed s of
    A and seed s of B share their data and batch order (default: when both rows have the same S > 1),
    so the difference is taken seed by seed. borrow_seeds: both rows are learned and one has a single
    seed: its seed variance, unknown, is taken to be the other row's (the per-seed variance of that
    row, counted once more) instead of zero.

    The estimate is the mean over seeds of each seed's mean over the kept examples (an example is kept
    when every seed of both rows scored it finitely). Its variance is the sum of two terms, each from
    the data: the seed term, the variance of the per-seed values (of the paired differences, or of each
    row's seed means) divided by S with ddof 1 — the unbiased estimate that a bootstrap over S seeds
    understates by (S − 1) / S —, and the example term, the variance between the clusters of the
    seed-averaged difference within strata. Counting the seed × example noise in both terms makes it
    conservative by that noise over S·N. The interval is t-based (`_t_interval` for its degrees of
    freedom): with three seeds the seed term has two, and a normal or percentile interval would cover
    81 % where it claims 95 % (`tests/test_results.py` calibrates this on simulated tables).

    Returns ``{"mean", "lo", "hi", "se", "df", "p", "n", "clusters", "seeds_a", "seeds_b",
    "paired_seeds"}`` (``p``: two-sided, of a zero difference).
    """
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    a, b, codes, w, cstrata = _prepare(a, b, clusters, strata)
    sa, sb = a.shape[0], b.shape[0]
    if paired_seeds is None:
        paired_seeds = sa == sb and sa > 1
    if paired_seeds and sa != sb:
        raise ValueError(f"paired seeds need as many seeds in both rows, got {sa} and {sb}")
    base = {"n": int(codes.size), "clusters": int(w.size), "seeds_a": sa, "seeds_b": sb,
            "paired_seeds": bool(paired_seeds)}
    if codes.size == 0:
        nan = float("nan")
        return {"mean": nan, "lo": nan, "hi": nan, "se": nan, "df": nan, "p": nan, **base}
    ca, cb = _cells(a, codes, w), _cells(b, codes, w)
    theta = float((ca.mean(0) - cb.mean(0)) @ w)
    if paired_seeds:
        parts = [_seed_variance((ca - cb) @ w)]
    else:
        parts = [_seed_variance(ca @ w), _seed_variance(cb @ w)]
        if borrow_seeds and (sa == 1) != (sb == 1):
            v, df = parts[0] if sa > 1 else parts[1]
            parts.append((v * max(sa, sb), df))  # one seed of a row with the other's per-seed variance
    parts.append(_cluster_variance(ca.mean(0) - cb.mean(0), w, cstrata))
    lo, hi, se, df, p = _t_interval(theta, parts, confidence)
    return {"mean": theta, "lo": float(lo), "hi": float(hi), "se": se, "df": df, "p": p, **base}


def draws(clusters, strata=None, *, seeds_a: int = 1, seeds_b: int = 1, paired_seeds: bool | None = None,
          samples: int = 2000, seed: int = 0):
    """Resamples consistent with `compare`, for a statistic that is not a mean (a ratio, a crossing):
    ``samples`` draws of ``(seeds of A, seeds of B, examples)``, index arrays into A's and B's seeds and
    into the N examples.

    The strata are fixed; within each stratum of C_h clusters, C_h − 1 are drawn with replacement, and
    of a row's S seeds S − 1 (its one seed when S is 1), the same indices for both rows with
    ``paired_seeds`` (default: when both have the same S > 1). Drawing n − 1 of n makes the bootstrap
    variance of a mean (the population variance over n − 1) equal to the unbiased one over n, so for a
    linear statistic the draws' variance is `compare`'s seed and cluster terms instead of those terms
    times (S − 1) / S and (C_h − 1) / C_h (`tests/test_results.py`). The strata keep their relative
    weights when they hold equally many clusters of equal size (one object's spiral views each)."""
    clusters = np.asarray(clusters)
    n = clusters.size
    strata = np.zeros(n, np.int64) if strata is None else np.asarray(strata)
    if strata.shape != (n,):
        raise ValueError(f"strata must be [N] = [{n}], got {strata.shape}")
    if seeds_a < 1 or seeds_b < 1 or samples < 1:
        raise ValueError(f"seeds_a, seeds_b and samples must be >= 1, got {seeds_a}, {seeds_b}, {samples}")
    if paired_seeds is None:
        paired_seeds = seeds_a == seeds_b and seeds_a > 1
    if paired_seeds and seeds_a != seeds_b:
        raise ValueError(f"paired seeds need as many seeds in both rows, got {seeds_a} and {seeds_b}")
    members = []  # per stratum: the example indices of each of its clusters
    for h in np.unique(strata):
        in_h = np.flatnonzero(strata == h)
        groups = [in_h[clusters[in_h] == c] for c in np.unique(clusters[in_h])]
        if len(groups) < 2:
            raise ValueError("every stratum needs at least two clusters to resample")
        members.append(groups)
    rng = np.random.default_rng(seed)

    def pick(s):
        return rng.integers(0, s, s - 1) if s > 1 else np.zeros(1, np.int64)

    for _ in range(samples):
        ia = pick(seeds_a)
        ib = ia if paired_seeds else pick(seeds_b)
        ex = np.concatenate([groups[k] for groups in members for k in rng.integers(0, len(groups), len(groups) - 1)])
        yield ia, ib, ex


def chance_test(a, chance, *, clusters=None, strata=None, confidence: float = 0.95, permutations: int = 20000,
                seed: int = 0) -> dict:
    """Does a row beat its own chance level? ``a`` [S, N] and ``chance`` [S, N] are two readings of the
    same runs on the same examples (the error against the commanded cameras and against shuffled
    ones), so seeds and examples pair.

    The null hypothesis is that the runs ignore their input: then each cluster's seed-averaged
    difference is as likely to have either sign, and the p-value is that of the observed mean among
    the means under every sign flip of the clusters (within strata nothing changes: the flip is per
    cluster) — exact by enumeration up to 16 clusters, else ``permutations`` Monte-Carlo flips
    (p = (1 + #{|T*| ≥ |T|}) / (1 + permutations)). The test conditions on the trained runs (seed
    variance does not enter: under the null every run ignores its input), and so does the interval,
    a t interval over the clusters. Returns `compare`'s fields with ``p`` from the permutation test and
    ``test``: ``"exact sign flip"`` or ``"Monte-Carlo sign flip"``.
    """
    a, c, codes, w, cstrata = _prepare(a, chance, clusters, strata)
    if a.shape[0] != c.shape[0]:
        raise ValueError(f"a and chance must hold the same seeds, got {a.shape[0]} and {c.shape[0]}")
    m = _cells(a, codes, w).mean(0) - _cells(c, codes, w).mean(0)
    theta = float(m @ w)
    lo, hi, se, df, _ = _t_interval(theta, [_cluster_variance(m, w, cstrata)], confidence)
    k = w.size
    x = w * m
    if k <= 16:
        signs = 1 - 2 * ((np.arange(2 ** k)[:, None] >> np.arange(k)) & 1)
        t = signs @ x
        p = float(np.mean(np.abs(t) >= abs(theta) - 1e-12))
        test = "exact sign flip"
    else:
        rng = np.random.default_rng(seed)
        t = np.concatenate([rng.choice((-1.0, 1.0), (min(5000, permutations - i), k)) @ x
                            for i in range(0, permutations, 5000)])
        p = float((1 + np.sum(np.abs(t) >= abs(theta) - 1e-12)) / (1 + permutations))
        test = "Monte-Carlo sign flip"
    return {"mean": theta, "lo": float(lo), "hi": float(hi), "se": se, "df": df, "p": p, "n": int(codes.size),
            "clusters": int(k), "seeds_a": int(a.shape[0]), "seeds_b": int(c.shape[0]), "paired_seeds": True,
            "test": test}


def verdict(result: Mapping, direction: str, *, alpha: float = 0.05) -> str:
    """``"held"`` when the claim "A is better" (``direction`` "max": higher is better, or "min") is
    separated from zero on its side — the interval excludes zero, or for a permutation test p < alpha
    —, ``"reversed"`` when it is separated the other way, else ``"not separated"``."""
    if direction not in ("max", "min"):
        raise ValueError(f"direction must be 'max' or 'min', got {direction!r}")
    mean = result["mean"]
    if not np.isfinite(mean):
        return "not separated"
    if "test" in result:
        separated = result["p"] < alpha
    else:
        separated = result["lo"] > 0 or result["hi"] < 0
    if not separated:
        return "not separated"
    return "held" if (mean > 0) == (direction == "max") else "reversed"


def holm(pvalues) -> np.ndarray:
    """Holm's step-down adjustment of K p-values (the family: every claim of one table): the i-th
    smallest becomes max_{j ≤ i} min(1, (K − j + 1) p_(j)). NaN stays NaN and does not count."""
    p = np.asarray(pvalues, np.float64)
    out = np.full(p.shape, np.nan)
    ok = np.flatnonzero(np.isfinite(p))
    order = ok[np.argsort(p[ok], kind="stable")]
    k = order.size
    adj = np.minimum(1.0, (k - np.arange(k)) * p[order])
    out[order] = np.maximum.accumulate(adj) if k else adj
    return out


def finding(claim: str, a, b, *, direction: str = "max", chance: bool = False, **kw) -> dict:
    """Judge "A is better than B" (``direction`` "max" or "min"): `compare`, or with ``chance`` `chance_test`
    (B is A's own chance reading), plus ``claim``, ``direction`` and ``verdict`` (`verdict`)."""
    if direction not in ("max", "min"):
        raise ValueError(f"direction must be 'max' or 'min', got {direction!r}")
    r = chance_test(a, b, **kw) if chance else compare(a, b, **kw)
    return {"claim": claim, "direction": direction, **r, "verdict": verdict(r, direction)}


def adjust(findings: Sequence[dict], *, alpha: float = 0.05) -> list[dict]:
    """The findings of one table with ``p_holm`` (`holm` over all of them) and ``holm_verdict``: the
    verdict when ``p_holm`` < alpha, else "not separated"."""
    adj = holm([f["p"] for f in findings])
    return [{**f, "p_holm": float(q), "holm_verdict": f["verdict"] if np.isfinite(q) and q < alpha
             else "not separated"} for f, q in zip(findings, adj)]


def claim_findings(claims, per_seed: Mapping[str, Sequence[Mapping[str, np.ndarray]]], *, clusters=None,
                   strata=None, learned=None, **kw) -> list[dict]:
    """`finding` for each claim ``(claim, a, metric_a, b, metric_b, direction)`` — "A's metric_a is better
    than B's metric_b" — over ``per_seed`` (name -> one per-example mapping per seed, `read_record`'s
    ``"per_example_values"``). A claim of a row against itself on another metric (its chance reading) is
    a `chance_test`. clusters, strata: functions of the examples' dataset indices [N] -> labels [N]
    (`compare`); learned: the names of learned rows (a claim between two of them borrows the seed
    variance for a row with one seed: `compare`). A claim whose row or metric is missing, or whose seeds scored other examples, is left
    out. Each finding carries ``a``, ``b``, ``metric_a``, ``metric_b`` (and ``metric`` when the two are
    the same)."""
    found = []
    for claim, a, ma, b, mb, direction in claims:
        if a not in per_seed or b not in per_seed:
            continue
        try:
            va, vb = stack_seeds(per_seed[a], ma), stack_seeds(per_seed[b], mb)
        except (KeyError, ValueError):
            continue
        index = np.sort(np.asarray(per_seed[a][0]["index"]))
        if a != b and not np.array_equal(index, np.sort(np.asarray(per_seed[b][0]["index"]))):
            continue
        extra = {"clusters": None if clusters is None else clusters(index),
                 "strata": None if strata is None else strata(index)}
        names = {"a": a, "b": b, "metric_a": ma, "metric_b": mb} | ({"metric": ma} if ma == mb else {})
        chance = a == b and ma != mb
        if not chance and learned is not None:
            extra["borrow_seeds"] = a in learned and b in learned
        found.append(names | finding(claim, va, vb, direction=direction, chance=chance, **extra, **kw))
    return found
