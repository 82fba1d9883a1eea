"""Results on disk, in one format for every model and experiment, and the statistics of a table.

An **evaluation record** is a directory holding ``metrics.json`` (model, preset, step, split, data,
``metrics: {name: {mean, std, median, count}}``, ``directions``) and ``per_example.csv`` (one row per
scored example: its dataset index, the pair's views where the split has pairs, one column per
metric). ``nvs-jax evaluate`` writes it, ``nvs-jax report`` reads it, and the experiments write one
per model and seed (and per non-learned reference row), so that tables of different papers can be
put side by side from the files alone.

A **seed table** aggregates records of several seeds of one model: the mean over seeds of each
seed's mean over examples, the standard deviation across seeds, and each seed's value.

A **finding** "A beats B on metric m" is judged by `bootstrap_difference`: a two-level paired
bootstrap that resamples the examples (the same draw for both models: the examples are paired) and,
independently for each model, its seeds, and reports the percentile interval of the mean difference.
With one seed it is the usual paired bootstrap over examples. A finding is *held* when the interval
excludes zero in the claimed direction; *reversed* when it excludes zero the other way; otherwise
*not separated*.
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
           "bootstrap_difference", "finding", "stack_seeds"]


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
                 unsummarised: Sequence[str] = (), **meta) -> dict:
    """Write an evaluation record into directory ``out`` (created; files replaced atomically).

    per_example: ``{"index": [N] int, metric: [N] float, ...}``; summary: metrics of the whole split
    (no per-example values, e.g. SWD) as floats; pairs: the dataset's ``[num_pairs, 2]`` (src, tgt)
    view table, so each row names its views; unsummarised: per-example columns that are data, not
    metrics (e.g. the angles a measure read), kept in ``per_example.csv`` without a summary in
    ``metrics.json``; meta: anything else for ``metrics.json`` (preset, step,
    split, data, seed, ...); ``machine`` defaults to `machine_info`. Returns the record written to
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
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out / "metrics.json", (json.dumps(record, indent=1, default=str) + "\n").encode())
    rows = io.StringIO()
    w = csv.writer(rows)
    cols = [k for k in order if k in per_example]
    extra = ["src", "tgt"] if pairs is not None else []
    w.writerow(["index"] + extra + cols)
    for r, idx in enumerate(index):
        pair = [int(x) for x in pairs[int(idx)]] if pairs is not None else []
        w.writerow([int(idx)] + pair + [_fmt(per_example[k][r]) for k in cols])
    atomic_write_bytes(out / "per_example.csv", rows.getvalue().encode())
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


def bootstrap_difference(a, b, *, num_samples: int = 10000, confidence: float = 0.95, seed: int = 0) -> dict:
    """Two-level paired bootstrap of ``mean(a) − mean(b)``.

    a: ``[S_a, N]`` (seeds × examples) of model A, b: ``[S_b, N]`` of model B on the same N examples
    (a 1-D array is one seed). An example is kept when every seed of both models scored it finitely.
    Each replicate draws N examples with replacement (shared by A and B), S_a seeds of A and S_b seeds
    of B with replacement (independently), and takes the difference of the two means over the drawn
    cells. Returns ``{"mean", "lo", "hi", "n", "seeds_a", "seeds_b"}`` (the point estimate is the
    difference of the full means).
    """
    a = np.atleast_2d(np.asarray(a, np.float64))
    b = np.atleast_2d(np.asarray(b, np.float64))
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1]:
        raise ValueError(f"a and b must be [seeds, N] over the same N examples, got {a.shape} and {b.shape}")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    keep = np.isfinite(a).all(0) & np.isfinite(b).all(0)
    a, b = a[:, keep], b[:, keep]
    n = a.shape[1]
    base = {"n": int(n), "seeds_a": int(a.shape[0]), "seeds_b": int(b.shape[0])}
    if n == 0:
        return {"mean": float("nan"), "lo": float("nan"), "hi": float("nan"), **base}
    rng = np.random.default_rng(seed)
    diffs = np.empty(num_samples)
    chunk = max(1, min(num_samples, 2_000_000 // max(n, 1)))
    for start in range(0, num_samples, chunk):
        k = min(chunk, num_samples - start)
        ex = rng.integers(0, n, (k, n))
        sa = rng.integers(0, a.shape[0], (k, a.shape[0]))
        sb = rng.integers(0, b.shape[0], (k, b.shape[0]))
        # mean over drawn seeds of the per-seed example mean over the drawn examples
        ma = np.stack([a[sa[:, j][:, None], ex].mean(1) for j in range(a.shape[0])], 1).mean(1)
        mb = np.stack([b[sb[:, j][:, None], ex].mean(1) for j in range(b.shape[0])], 1).mean(1)
        diffs[start:start + k] = ma - mb
    tail = 100 * (1 - confidence) / 2
    return {"mean": float(a.mean() - b.mean()), "lo": float(np.percentile(diffs, tail)),
            "hi": float(np.percentile(diffs, 100 - tail)), **base}


def finding(claim: str, a, b, *, direction: str = "max", **kw) -> dict:
    """Judge the claim "A is better than B": ``direction`` "max" (higher is better) or "min".

    Returns `bootstrap_difference`'s fields plus ``claim`` and ``verdict``: ``"held"`` when the interval
    excludes zero on the better side, ``"reversed"`` when it excludes zero on the other, else
    ``"not separated"``.
    """
    if direction not in ("max", "min"):
        raise ValueError(f"direction must be 'max' or 'min', got {direction!r}")
    r = bootstrap_difference(a, b, **kw)
    sign = 1.0 if direction == "max" else -1.0
    lo, hi = sorted((sign * r["lo"], sign * r["hi"]))
    if not np.isfinite(lo):
        verdict = "not separated"
    elif lo > 0:
        verdict = "held"
    elif hi < 0:
        verdict = "reversed"
    else:
        verdict = "not separated"
    return {"claim": claim, "direction": direction, **r, "verdict": verdict}


def claim_findings(claims, per_seed: Mapping[str, Sequence[Mapping[str, np.ndarray]]], **kw) -> list[dict]:
    """`finding` for each claim ``(claim, a, metric_a, b, metric_b, direction)`` — "A's metric_a is better
    than B's metric_b" — over ``per_seed`` (name -> one per-example mapping per seed, `read_record`'s
    ``"per_example_values"``). A claim whose model or metric is missing, or whose seeds scored other
    examples, is left out. Each finding carries ``a``, ``b``, ``metric_a``, ``metric_b`` (and ``metric``
    when the two are the same)."""
    found = []
    for claim, a, ma, b, mb, direction in claims:
        if a not in per_seed or b not in per_seed:
            continue
        try:
            va, vb = stack_seeds(per_seed[a], ma), stack_seeds(per_seed[b], mb)
        except (KeyError, ValueError):
            continue
        names = {"a": a, "b": b, "metric_a": ma, "metric_b": mb} | ({"metric": ma} if ma == mb else {})
        found.append(names | finding(claim, va, vb, direction=direction, **kw))
    return found
