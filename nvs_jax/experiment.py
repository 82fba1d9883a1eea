"""Experiments as specs: rows, seeds, references and claims declared once, run and reported here.

An experiment file (``experiments/<paper>/experiment.py``) builds one `Experiment` and calls `main`:

    python experiments/synsin/experiment.py run [--main] [--rows a,b] [--seeds 0,1] [--lanes 2] [--background]
    python experiments/synsin/experiment.py report

`run` trains every (task, row, seed) that has no evaluation record yet, seed-major (a stopped run
leaves complete seeds), and writes one record per row and seed as soon as it is scored
(``OUT/runs/[TASK/]ROW/seedS/``: `nvs_jax.results.write_record`'s ``metrics.json`` + ``per_example.csv``,
plus ``curve.csv``, the run's logged training curve, and for the first seed ``samples.npz``, its first
predictions), so that the report needs the records alone. A recorded row is never retrained. With
``lanes=2`` the jobs are split between two processes, each pinned to one core (`os.sched_setaffinity`:
XLA's CPU reductions depend on the thread count, so a record names the cores it ran on), optionally in
the background with a log per lane.

`report` reads the records and writes ``results.md`` / ``results.json`` (a table per task — and per
pooled group — with the mean ± standard deviation over seeds and each seed's value, the best value of
each column bold within the table, the paper's numbers beside), ``findings.md`` / ``findings.json``
(every claim on every metric: `nvs_jax.results.claim_findings` with the experiment's clusters, the
number of claims stated and a Holm-adjusted p-value for each), ``grid.png`` (the first seed's samples
of every row) and ``curves.png`` (every seed's training curve) — the figures only when the records
carry what they need; figures drawn earlier from work dirs are left as they are otherwise.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from nvs_jax import results

__all__ = ["Row", "Reference", "Claim", "Column", "Task", "Experiment", "Measured", "run", "lanes_of", "report", "load",
           "main", "load_records"]

Value = bool | int | float | str


@dataclasses.dataclass(frozen=True)
class Row:
    """One learned row: ``model`` (a registry name) at ``preset`` with config ``overrides`` (typed values
    for the train or model config), seen in the table as ``label``; ``paper``: the paper's numbers by
    metric; ``prepare``: the training data this row sees (``(train Dataset) -> Dataset``: a view subset,
    pose noise); ``train``: a training procedure other than one `nvs_jax.train.fit`
    (``(spec, train_ds, workdir, train_cfg, model_cfg, val_ds) -> (FitResult, train_ds, extra meta)``);
    ``score``: how the trained row is measured instead of the trainer's evaluator on the experiment's
    split (``(workdir, task, split, train_ds, seed) -> Measured``, its ``meta["step"]`` the step scored:
    a task the model reaches through more than its ``predict``, as a GAN through inversion);
    ``steps``: the row's own step budget (default: the experiment's; ``--steps`` does not change it);
    ``main``: part of the main comparison; ``records``: another experiment's ``out`` folder that trains
    and records this row (the same tasks, split and steps): this experiment reads its records there
    and never trains it, so a row two experiments share is trained once."""

    name: str
    model: str
    label: str
    overrides: Mapping[str, Value] = dataclasses.field(default_factory=dict)
    preset: str = "cpu"
    paper: Mapping[str, float] = dataclasses.field(default_factory=dict)
    prepare: Callable | None = None
    train: Callable | None = None
    score: Callable | None = None
    steps: int | None = None
    main: bool = False
    records: str | None = None


@dataclasses.dataclass(frozen=True)
class Reference:
    """A non-learned row, one record (seed 0) per task: ``compute(task, split) -> Measured``."""

    name: str
    label: str
    compute: Callable | None = None
    paper: Mapping[str, float] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass(frozen=True)
class Claim:
    """"A is better than B" on each of ``metrics`` (the direction is the records'), or with ``chance``
    A's metric against A's own chance reading ``chance[metric]`` (`nvs_jax.results.chance_test`).
    ``per_task``: judged on each task as well as on the pooled group; ``per_seed``: one finding per
    seed as well (a chance claim: which runs obey their input)."""

    text: str
    a: str
    b: str
    metrics: tuple[str, ...]
    chance: Mapping[str, str] | None = None
    per_task: bool = False
    per_seed: bool = False


@dataclasses.dataclass(frozen=True)
class Column:
    """A column of the table: ``metric`` from the records, its ``header`` and ``digits``; ``best``: bold the
    best value (not for a chance level or a statistic without a better side)."""

    metric: str
    header: str
    digits: int = 2
    best: bool = True


@dataclasses.dataclass(frozen=True)
class Task:
    """A dataset the rows train and are scored on: ``path`` (generated with ``generate`` kwargs of
    `nvs_jax.data.generate` when missing), ``folder`` in ``runs/`` ("" for one task), ``load``: split ->
    `Dataset` instead of reading ``path`` (tests)."""

    name: str
    path: str | None = None
    generate: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    folder: str = ""
    load: Callable | None = None

    def dataset(self, split: str, image_size: int | None = None):
        if self.load is not None:
            ds = self.load(split)
            return ds
        from nvs_jax.data import load_dataset

        return load_dataset(self.path, split, image_size=image_size or None)

    def ensure(self, progress: bool = True) -> None:
        """Generate the task's data when it is missing, or when the stored dataset has fewer orbit
        instances than ``generate`` asks for (`nvs_jax.data.generate` renders the new ones)."""
        if self.load is not None or self.path is None:
            return
        meta = Path(self.path) / "meta.json"
        if meta.is_file():
            stored = json.loads(meta.read_text()).get("request", {})
            if not int(self.generate.get("orbit") or 0) > int(stored.get("orbit") or 0):
                return
        from nvs_jax.data import generate

        generate(out=self.path, progress=progress, **self.generate)


@dataclasses.dataclass
class Measured:
    """What a row's measure (or a reference) yields for its record: per-example values with ``index``,
    whole-split ``summary`` values, ``directions``, per-example ``unsummarised`` data columns, the pairs
    table (``[P, 2]``, so each row names its views), extra ``meta`` for ``metrics.json`` and ``samples``
    (named ``[K, H, W, 3]`` images for the grid)."""

    per_example: dict
    directions: dict
    summary: dict = dataclasses.field(default_factory=dict)
    unsummarised: tuple = ()
    pairs: Any = None
    meta: dict = dataclasses.field(default_factory=dict)
    samples: dict = dataclasses.field(default_factory=dict)


@dataclasses.dataclass(frozen=True)
class Experiment:
    """A table of learned ``rows`` and non-learned ``references`` on ``tasks`` at ``seeds`` and ``steps``,
    scored on ``split``, with ``claims``; ``columns`` of the table; ``clusters`` / ``strata``: functions
    of the examples' indices (pooled indices: task j's example i is ``j·POOL + i``) -> labels for
    `nvs_jax.results.compare`; ``pool``: one table over every task as well as one per task;
    ``measure(scored, task, train_ds) -> Measured`` instead of the evaluator's per-example values;
    ``curve``: the logged keys drawn in ``curves.png``; ``figures(experiment, records, out)``: the
    experiment's own figures and tables, drawn by `report` after the shared ones (from the records
    alone); ``out`` and ``workdirs``: default folders; ``subsets``: ``(name, index -> bool mask)`` of
    examples that some rows score alone (a costly row run on part of the task): each table is repeated
    on every subset, each row restricted to its examples there, and the claims between rows that scored
    different examples are tested on the subset (`groups`)."""

    name: str
    title: str
    rows: tuple[Row, ...]
    tasks: tuple[Task, ...]
    columns: tuple[Column, ...]
    steps: int
    seeds: tuple[int, ...] = (0, 1, 2)
    references: tuple[Reference, ...] = ()
    claims: tuple[Claim, ...] = ()
    split: str = "test"
    clusters: Callable | None = None
    strata: Callable | None = None
    pool: bool = False
    measure: Callable | None = None
    curve: tuple[str, ...] = ("loss",)
    note: str = ""
    out: str = "results"
    workdirs: str = "out/runs"
    samples: int = 4
    step_digits: int = 3
    figures: Callable | None = None
    subsets: tuple[tuple[str, Callable], ...] = ()

    def __post_init__(self):
        names = [r.name for r in self.rows] + [r.name for r in self.references]
        if len(set(names)) != len(names):
            raise ValueError(f"{self.name}: row names must be unique, got {names}")
        for c in self.claims:
            for n in (c.a, c.b):
                if n not in names:
                    raise ValueError(f"{self.name}: claim {c.text!r} names {n!r}, which is no row")
            if c.chance is not None and (c.a != c.b or set(c.chance) != set(c.metrics)):
                raise ValueError(f"{self.name}: chance claim {c.text!r} must compare a row with itself, a chance "
                                 "metric per metric")
        if not self.tasks or not self.seeds or self.steps < 1:
            raise ValueError(f"{self.name}: needs a task, a seed and steps >= 1")

    @property
    def labels(self) -> dict[str, str]:
        return {r.name: r.label for r in self.rows} | {r.name: r.label for r in self.references}

    @property
    def paper(self) -> dict[str, Mapping[str, float]]:
        return {r.name: r.paper for r in self.rows} | {r.name: r.paper for r in self.references}


POOL = 100000  # pooled examples: task j's example i has index j·POOL + i


def record_dir(out, task: Task, row: str, seed: int) -> Path:
    return Path(out) / "runs" / task.folder / row / f"seed{seed}"


def _strings(overrides: Mapping[str, Value]) -> dict[str, str]:
    return {k: (str(v).lower() if isinstance(v, bool) else str(v)) for k, v in overrides.items()}


def _write(path: Path, content: str | bytes) -> None:
    from nvs_jax.io import atomic_write_bytes

    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, content.encode() if isinstance(content, str) else content)


def _evaluated(scored) -> Measured:
    ev = scored.evaluation
    samples = {}
    if ev.predictions is not None and "image" in ev.predictions:
        samples["prediction"] = np.asarray(ev.predictions["image"])
        for key in ("src_image", "tgt_image", "image"):
            if ev.batch is not None and key in ev.batch:
                samples.setdefault("target" if key != "src_image" else "input", np.asarray(ev.batch[key]))
    per = set(ev.per_example)
    return Measured(per_example=dict(ev.per_example), directions=dict(ev.directions),
                    summary={k: v for k, v in ev.summary.items() if k not in per},
                    pairs=getattr(scored.dataset, "pairs", None), samples=samples)


def _curve(workdir: Path, keys: Sequence[str]) -> str | None:
    """The run's logged curve as CSV (step, minutes since the first log, each key), from ``metrics.jsonl``."""
    log = workdir / "metrics.jsonl"
    if not log.is_file():
        return None
    rows = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
    rows = [r for r in rows if any(k in r for k in keys)]
    if not rows:
        return None
    t0 = rows[0].get("time", 0.0)
    lines = ["step,minutes," + ",".join(keys)]
    for r in rows:
        vals = [results._fmt(r[k]) if k in r else "" for k in keys]
        lines.append(f"{r['step']},{results._fmt((r.get('time', t0) - t0) / 60)}," + ",".join(vals))
    return "\n".join(lines) + "\n"


def train_row(experiment: Experiment, task: Task, row: Row, seed: int, *, out, workdir, progress: bool = False,
              steps: int | None = None) -> dict:
    """Train (or resume) ``row`` at ``seed`` on ``task``, measure it on the experiment's split and write
    its record (with its curve and, for the first seed, its samples). Returns the record."""
    from nvs_jax import models, train

    steps = experiment.steps if steps is None else steps
    spec = models.get(row.model)
    overrides = {"tensorboard": "false", **_strings(row.overrides), "steps": str(steps), "seed": str(seed),
                 "progress": str(progress).lower()}
    train_cfg, model_cfg = train.resolve_config(spec, row.preset, overrides)
    clean_ds = task.dataset("train", train_cfg.image_size)
    train_ds = row.prepare(clean_ds) if row.prepare is not None else clean_ds
    val_ds = task.dataset("val", train_cfg.image_size)
    workdir = Path(workdir)
    t0 = time.perf_counter()
    extra: dict = {}
    if row.train is not None:
        fitted, train_ds, extra = row.train(spec, train_ds, workdir, train_cfg, model_cfg, val_ds, clean_ds)
    else:
        fitted = train.fit(spec, train_ds, workdir, train_cfg, model_cfg, val_ds=val_ds, preset=row.preset,
                           data_path=task.path)
    train_time = time.perf_counter() - t0
    rec = record_dir(out, task, row.name, seed)
    carried = _carried(rec, steps, fitted, extra)
    if row.score is not None:
        m = row.score(workdir, task, experiment.split, train_ds, seed)
        step = int(m.meta.pop("step", steps))
    else:
        data = task.dataset(experiment.split, train_cfg.image_size) if task.load is not None else task.path
        scored = train.score_run(workdir, data, experiment.split, model=row.model, checkpoint="latest",
                                 keep_predictions=experiment.samples if seed == experiment.seeds[0] else 0,
                                 mesh=train.make_mesh(train_cfg.num_devices), sources=train_ds)
        m = experiment.measure(scored, task, train_ds) if experiment.measure is not None else _evaluated(scored)
        step = scored.step
    training = {"train_time_s": train_time, "steps_per_second": float(fitted.steps_per_second),
                "resumed_from": int(fitted.start_step), **extra}
    written = results.write_record(
        rec, model=row.name, per_example=m.per_example, directions=m.directions, summary=m.summary,
        pairs=m.pairs, unsummarised=m.unsummarised, preset=row.preset, step=step, split=experiment.split,
        seed=seed, task=task.name, data=str(Path(task.path).absolute()) if task.path else task.name,
        registry_model=row.model, overrides=dict(row.overrides), training_views=len(train_ds.images),
        **(training | carried), **m.meta)
    curve = _curve(workdir, experiment.curve)
    if curve is not None:
        _write(rec / "curve.csv", curve)
    if m.samples and seed == experiment.seeds[0]:
        _write_samples(rec, m.samples)
    return written


TRAINING_KEYS = ("train_time_s", "steps_per_second", "resumed_from")


def _carried(rec: Path, steps: int, fitted, extra: Mapping) -> dict:
    """What a rescore keeps of the earlier record at ``rec``: when the run was finished already (it
    resumed at ``steps`` and trained nothing), the training's time, rate and resume point and the row's
    own training meta (``extra``'s keys) are the earlier record's, since a resume that trains nothing
    measures none of them; ``rescored``: the earlier record's task. Empty when anything was trained."""
    f = rec / "metrics.json"
    if int(fitted.start_step) < steps or not f.is_file():
        return {}
    prior = json.loads(f.read_text())
    if prior.get("step") != steps or "train_time_s" not in prior:
        return {}
    keep = {k: prior[k] for k in (*TRAINING_KEYS, *extra) if k in prior}
    return keep | {"rescored": {"task": prior.get("task"), "num_examples": prior.get("num_examples")}}


def _write_samples(rec: Path, samples: Mapping[str, np.ndarray]) -> None:
    import io

    buf = io.BytesIO()
    np.savez_compressed(buf, **{k: (np.clip(v, 0, 1) * 255).round().astype(np.uint8) for k, v in samples.items()})
    _write(rec / "samples.npz", buf.getvalue())


def write_references(experiment: Experiment, out) -> None:
    """Each reference's record on each task (seed 0), unless it exists for the experiment's split."""
    for task in experiment.tasks:
        for ref in experiment.references:
            rec = record_dir(out, task, ref.name, 0)
            if _recorded(rec, experiment.split, None, task.name) or ref.compute is None:
                continue
            m = ref.compute(task, experiment.split)
            results.write_record(rec, model=ref.name, per_example=m.per_example, directions=m.directions,
                                 summary=m.summary, pairs=m.pairs, unsummarised=m.unsummarised, preset="none",
                                 step=0, split=experiment.split, seed=0, task=task.name,
                                 data=str(Path(task.path).absolute()) if task.path else task.name, **m.meta)
            if m.samples:
                _write_samples(rec, m.samples)


def _recorded(rec: Path, split: str, steps: int | None, task: str | None = None) -> bool:
    """Whether ``rec`` holds a record of ``split`` at ``steps`` (any, if None) on the task named
    ``task``: a record of another task (the task grew, e.g. more held-out instances) is stale, and its
    row is scored again (`train_row` resumes the finished run, so only the scoring is redone)."""
    f = rec / "metrics.json"
    if not f.is_file():
        return False
    d = json.loads(f.read_text())
    return (d.get("split", split) == split and (steps is None or d.get("step") == steps)
            and (task is None or d.get("task", task) == task))


def jobs(experiment: Experiment, rows: Sequence[str] | None = None, seeds: Sequence[int] | None = None):
    """Every (seed, task, row) of the experiment in training order: seed-major, then task, then row."""
    names = [r.name for r in experiment.rows] if rows is None else list(rows)
    return [(s, t, r) for s in (experiment.seeds if seeds is None else seeds) for t in experiment.tasks
            for r in experiment.rows if r.name in names]


def lanes_of(job_list, lanes: int) -> list[int]:
    """The lane of each job of `jobs` (a stable split, the same whatever is recorded): within each (seed,
    task) block the rows go round the lanes, starting one lane further on in each block, so a row whose
    runs are costly (DeepVoxels beside its cheap baselines) alternates between the lanes from task to task
    instead of landing on one lane for every task. A row another experiment trains (``records``) is
    never trained here: it goes to lane 0, which reports its state, and takes no turn."""
    blocks: dict = {}
    out = []
    for seed, task, row in job_list:
        if getattr(row, "records", None) is not None:
            out.append(0)
            continue
        b = blocks.setdefault((seed, task.name), [len(blocks), 0])
        out.append((b[0] + b[1]) % lanes)
        b[1] += 1
    return out


def run(experiment: Experiment, *, out=None, workdirs=None, rows: Sequence[str] | None = None,
        seeds: Sequence[int] | None = None, steps: int | None = None, lanes: int = 1, lane: int | None = None,
        background: bool = False, progress: bool = False, spec_path: str | None = None) -> list:
    """Train and record every job without a record (`jobs`). ``lanes`` > 1 starts that many processes
    of ``spec_path`` (the experiment file), lane i pinned to core i and taking the jobs `lanes_of` gives
    it (a stable split: the same whatever is recorded); ``background``: do not wait for
    them (each writes ``WORKDIRS/lane<i>.log``). ``lane``: be that lane (the processes' own call).
    Returns the records written (empty for the parent of lanes)."""
    out = Path(out or experiment.out)
    workdirs = Path(workdirs or experiment.workdirs)
    steps = experiment.steps if steps is None else steps
    if lanes > 1 and lane is None:
        if spec_path is None:
            raise ValueError("lanes > 1 needs spec_path, the experiment file each lane runs")
        for task in experiment.tasks:
            task.ensure(progress)
        write_references(experiment, out)
        workdirs.mkdir(parents=True, exist_ok=True)
        procs = []
        for i in range(lanes):
            cmd = [sys.executable, str(spec_path), "run", "--lane", str(i), "--lanes", str(lanes), "--out", str(out),
                   "--workdirs", str(workdirs), "--steps", str(steps)]
            cmd += ["--rows", ",".join(rows)] if rows is not None else []
            cmd += ["--seeds", ",".join(map(str, seeds))] if seeds is not None else []
            log = open(workdirs / f"lane{i}.log", "a")
            procs.append(subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=background))
            print(f"lane {i}: pid {procs[-1].pid}, log {workdirs / f'lane{i}.log'}", flush=True)
        if not background:
            codes = [p.wait() for p in procs]
            if any(codes):
                raise RuntimeError(f"lanes exited with {codes}; see {workdirs}/lane*.log")
        return []
    if lane is not None:
        cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
        if cores:
            os.sched_setaffinity(0, {cores[lane % len(cores)]})
    for task in experiment.tasks:
        task.ensure(progress)
    if lane in (None, 0):
        write_references(experiment, out)
    from nvs_jax import train

    written = []
    job_list = jobs(experiment, rows, seeds)
    for (seed, task, row), job_lane in zip(job_list, lanes_of(job_list, lanes)):
        if lane is not None and job_lane != lane:
            continue
        rec = record_dir(out, task, row.name, seed)
        where = f"{task.folder + ' ' if task.folder else ''}{row.name} seed {seed}"
        row_steps = row.steps or steps
        if row.records is not None:
            state = "recorded" if _recorded(record_dir(row.records, task, row.name, seed), experiment.split,
                                            row_steps, task.name) else "not recorded yet"
            print(f"== {where}: trained by the experiment in {row.records} ({state})", flush=True)
            continue
        if _recorded(rec, experiment.split, row_steps, task.name):
            print(f"== {where}: recorded", flush=True)
            continue
        if (rec / "diverged.json").is_file():
            print(f"== {where}: diverged before ({rec / 'diverged.json'})", flush=True)
            continue
        print(f"== {where}", flush=True)
        work = workdirs / task.folder / row.name / f"seed{seed}"
        try:
            written.append(train_row(experiment, task, row, seed, out=out, workdir=work, progress=progress,
                                     steps=row_steps))
        except train.NonFiniteError as e:  # a result, recorded: the other rows go on
            _write(rec / "diverged.json", json.dumps({"row": row.name, "task": task.name, "seed": seed,
                                                      "error": str(e)}, indent=1))
            print(f"   diverged: {e}", flush=True)
    return written


# ------------------------------------------------------------------------------------------ report


def load_records(experiment: Experiment, out=None, steps: int | None = None) -> dict:
    """``{(task name, row): [record of each seed, by seed]}`` of the experiment's split (learned rows at
    ``steps`` only)."""
    out = Path(out or experiment.out)
    steps = experiment.steps if steps is None else steps
    learned = {r.name: r.steps or steps for r in experiment.rows}
    elsewhere = {r.name: Path(r.records) for r in experiment.rows if r.records is not None}
    found = {}
    for task in experiment.tasks:
        for name in experiment.labels:
            folder = elsewhere.get(name, out) / "runs" / task.folder / name
            recs = []
            for d in sorted(folder.glob("seed*")) if folder.is_dir() else []:
                if _recorded(d, experiment.split, learned.get(name), task.name):
                    r = results.read_record(d)
                    r["_dir"] = d
                    recs.append(r)
            if recs:
                found[(task.name, name)] = sorted(recs, key=lambda r: r.get("seed", 0))
    return found


def _pooled(experiment: Experiment, records: dict, row: str) -> list[dict] | None:
    """Per seed, the row's per-example values over every task (task j's indices offset by j·POOL); only
    seeds recorded on every task; None when a task has none."""
    per_task = [records.get((t.name, row)) for t in experiment.tasks]
    if any(p is None for p in per_task):
        return None
    seeds = sorted(set.intersection(*[{r.get("seed") for r in p} for p in per_task]))
    out = []
    for s in seeds:
        parts = [next(r for r in p if r.get("seed") == s)["per_example_values"] for p in per_task]
        cols = set.intersection(*[set(p) for p in parts]) - {"src", "tgt"}
        merged = {k: np.concatenate([np.asarray(p[k]) + (POOL * j if k == "index" else 0) for j, p in enumerate(parts)])
                  for k in cols}
        out.append(merged)
    return out or None


def groups(experiment: Experiment, records: dict) -> list[tuple[str, dict, dict]]:
    """The tables: ``(group name, {row: per-example values of each seed}, {row: records})``, one per task
    (named by it; one task: the experiment's name) and, with ``pool``, "all" over every task first."""
    out = []
    if experiment.pool and len(experiment.tasks) > 1:
        per, recs = {}, {}
        for row in experiment.labels:
            p = _pooled(experiment, records, row)
            if p is not None:
                per[row] = p
                recs[row] = [r for t in experiment.tasks for r in records[(t.name, row)]]
        out.append(("all", per, recs))
    for t in experiment.tasks:
        recs = {row: records[(t.name, row)] for row in experiment.labels if (t.name, row) in records}
        out.append((t.name, {row: [r["per_example_values"] for r in rs] for row, rs in recs.items()}, recs))
    for label, keep in experiment.subsets:
        for group, per, recs in list(out):
            sub = {row: [restrict(p, keep) for p in ps] for row, ps in per.items()}
            sub = {row: ps for row, ps in sub.items() if all(p["index"].size for p in ps)}
            out.append((f"{group}, {label}", sub, {row: recs[row] for row in sub}))
    return out


def restrict(per_example: Mapping[str, np.ndarray], keep: Callable) -> dict:
    """``per_example``'s rows whose dataset index is in the subset ``keep`` (index [N] -> bool mask [N])."""
    index = np.asarray(per_example["index"])
    mask = np.asarray(keep(index), bool)
    if mask.shape != index.shape:
        raise ValueError(f"a subset's mask has shape {mask.shape}, the examples' index {index.shape}")
    return {k: np.asarray(v)[mask] if np.shape(v) == index.shape else v for k, v in per_example.items()}


def _directions(recs: dict) -> dict:
    d = {}
    for rs in recs.values():
        for r in rs:
            d.update(r.get("directions", {}))
    return d


def table(experiment: Experiment, per: dict, recs: dict) -> list[dict]:
    """The rows of one table: each metric's mean and standard deviation over the seeds that carry it and
    each seed's value, with the row's timing and the paper's numbers."""
    learned = {r.name for r in experiment.rows}
    metrics = [c.metric for c in experiment.columns]
    rows = []
    for name in experiment.labels:
        if name not in per:
            continue
        stats = {}
        for m in metrics:
            carrying = [p for p in per[name] if m in p]
            if carrying:
                t = results.seed_table(carrying, [m])[m]
                stats[m] = t | {"of_seeds": len(carrying)}
            else:  # a whole-split value (summary only, e.g. SWD)
                vals = [r["metrics"].get(m, {}).get("mean") for r in recs[name]]
                vals = [v for v in vals if v is not None]
                if vals:
                    stats[m] = {"mean": float(np.mean(vals)), "std_seeds": float(np.std(vals, ddof=1)) if len(vals) > 1
                                else 0.0, "seeds": vals, "of_seeds": len(vals)}
        sps = [r.get("steps_per_second") for r in recs[name] if r.get("steps_per_second")]
        tts = [r.get("train_time_s") for r in recs[name] if r.get("train_time_s")]
        rows.append({"row": name, "label": experiment.labels[name], "learned": name in learned,
                     "seeds": len(per[name]), "examples": int(np.asarray(per[name][0]["index"]).size), "metrics": stats, "paper": dict(experiment.paper.get(name, {})),
                     "training_views": recs[name][0].get("training_views"),
                     "step_time_s": float(np.median([1.0 / s for s in sps])) if sps else None,
                     "train_time_s": float(np.median(tts)) if tts else None,
                     "resumed": sum(1 for r in recs[name] if (r.get("resumed_from") or 0) > 0)})
    return rows


def _fmt(x, digits=2) -> str:
    return "—" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


def table_markdown(experiment: Experiment, rows: list[dict], directions: Mapping[str, str]) -> list[str]:
    """A markdown table of `table`'s rows; the best mean of each column bold (by the metric's direction,
    learned and reference rows alike, within this table only)."""
    cols = experiment.columns
    best = {}
    for c in cols:
        vals = [r["metrics"][c.metric]["mean"] for r in rows if c.metric in r["metrics"]
                and r["metrics"][c.metric]["mean"] is not None and np.isfinite(r["metrics"][c.metric]["mean"])]
        if vals and c.metric in directions and c.best:
            best[c.metric] = round(max(vals) if directions[c.metric] == "max" else min(vals), c.digits)
    header = {c.metric: c.header for c in cols}
    on_paper = list(dict.fromkeys(k for c in cols for r in rows if c.metric in r["paper"] for k in [c.metric]))
    on_paper += list(dict.fromkeys(k for r in rows for k in r["paper"] if k not in header))
    has_paper = bool(on_paper)
    counts = {r.get("examples") for r in rows}
    scored = len(counts) > 1  # rows scored on part of the task: say on how much
    head = (["row", "seeds"] + (["examples"] if scored else []) + [c.header for c in cols] + ["step time", "train time"] +
            ([f"paper: {' / '.join(header.get(k, k) for k in on_paper)}"] if has_paper else []))
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = []
        for c in cols:
            t = r["metrics"].get(c.metric)
            if t is None:
                cells.append("—")
                continue
            k = t["of_seeds"]
            cell = f"{_fmt(t['mean'], c.digits)} ± {_fmt(t['std_seeds'], c.digits)}" if k > 1 else _fmt(t["mean"], c.digits)
            if c.metric in best and t["mean"] is not None and round(t["mean"], c.digits) == best[c.metric]:
                cell = f"**{cell}**"
            cells.append(cell + (f" ({k})" if r["learned"] and k < r["seeds"] else ""))
        step = "—" if r["step_time_s"] is None else f"{r['step_time_s']:.{experiment.step_digits}f} s"
        tt = "—" if r["train_time_s"] is None else f"{r['train_time_s'] / 60:.1f} min" + "†" * bool(r.get("resumed"))
        cells += [step, tt]
        if has_paper:
            cells.append(" / ".join(f"{r['paper'][k]:g}" if k in r["paper"] else "—" for k in on_paper)
                         if r["paper"] else "—")
        lines.append(f"| {r['label']} | {r['seeds'] if r['learned'] else '—'} | "
                     + (f"{r.get('examples')} | " if scored else "") + " | ".join(cells) + " |")
    if any(r.get("resumed") and r["train_time_s"] is not None for r in rows):
        lines += ["", "† resumed runs among the seeds: a record's train time is its last sitting's, not the run's."]
    return lines


def seeds_markdown(experiment: Experiment, rows: list[dict]) -> list[str]:
    """Each seed's value of the first column's metric, one line per learned row."""
    c = experiment.columns[0]
    lines = [f"| row | {c.header}, each seed |", "|---|---|"]
    for r in rows:
        t = r["metrics"].get(c.metric)
        if r["learned"] and t is not None:
            lines.append(f"| {r['label']} | " + " / ".join(_fmt(v, c.digits) for v in t["seeds"]) + " |")
    return lines


def findings(experiment: Experiment, per: dict, recs: dict, group: str, *, per_task_only: bool = False,
             skip=frozenset()) -> list[dict]:
    """Every claim on every metric over one table's rows (`nvs_jax.results.claim_findings`), with the
    experiment's clusters and strata; chance claims per seed too where asked; ``skip``: (claim text,
    metric) pairs left out (tested on a larger table already)."""
    directions = _directions(recs)
    kw = {"clusters": experiment.clusters, "strata": experiment.strata, "learned": {r.name for r in experiment.rows}}
    out = []
    for c in experiment.claims:
        if per_task_only and not c.per_task:
            continue
        for m in c.metrics:
            if (c.text, m) in skip:
                continue
            mb = c.chance[m] if c.chance else m
            d = directions.get(m, "max")
            rows, seeds = per, {name: [r.get("seed", i) for i, r in enumerate(recs[name])] for name in recs}
            if c.chance and c.a in per:  # a run's two readings: over the seeds whose records carry both
                keep = [i for i, x in enumerate(per[c.a]) if m in x and mb in x]
                rows = {c.a: [per[c.a][i] for i in keep]}
                seeds = {c.a: [seeds[c.a][i] for i in keep] if len(seeds[c.a]) == len(per[c.a]) else keep}
            found = results.claim_findings([(c.text, c.a, m, c.b, mb, d)], rows, **kw)
            out += [f | {"group": group} for f in found]
            if c.per_seed and c.a in rows:
                for i, pa in enumerate(rows[c.a]):
                    one = {c.a: [pa]} if c.a == c.b else {c.a: [pa], c.b: [rows[c.b][i]]}
                    label = seeds[c.a][i] if len(seeds.get(c.a, [])) == len(rows[c.a]) else i
                    found = results.claim_findings([(f"{c.text}, seed {label}", c.a, m, c.b, mb, d)], one, **kw)
                    out += [f | {"group": group, "seed": label} for f in found]
    return out


def findings_markdown(experiment: Experiment, found: list[dict]) -> list[str]:
    labels = experiment.labels
    lines = [f"{len(found)} claims in this table (each claim on each metric, every group); p_Holm is Holm's "
             "adjustment over all of them. Interval: 95 %, paired by example and by seed index, examples "
             "clustered as the experiment states (`nvs_jax.results.compare`); a chance claim is a sign-flip "
             "permutation test conditional on the trained runs (`nvs_jax.results.chance_test`).", "",
             "| group | claim | A (metric) | B (metric) | A − B | 95 % interval | p | p_Holm | n / clusters | "
             "seeds A / B | verdict | after Holm |", "|" + "---|" * 12]
    for f in found:
        lines.append(f"| {f['group']} | {f['claim']} | {labels[f['a']]} ({f['metric_a']}) | {labels[f['b']]} "
                     f"({f['metric_b']}) | {f['mean']:+.3g} | [{f['lo']:+.3g}, {f['hi']:+.3g}] | {f['p']:.2g} | "
                     f"{f['p_holm']:.2g} | {f['n']} / {f['clusters']} | {f['seeds_a']} / {f['seeds_b']} | "
                     f"**{f['verdict']}** | {f['holm_verdict']} |")
    return lines


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items() if not str(k).startswith("_")}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, Path):
        return str(x)
    return x


def report(experiment: Experiment, *, out=None, steps: int | None = None, figures: bool = True) -> dict:
    """Tables, findings and figures of the experiment from its records alone (see the module docstring).
    Returns ``{"tables": {group: rows}, "findings": [...]}``."""
    out = Path(out or experiment.out)
    records = load_records(experiment, out, steps)
    lines = [f"# {experiment.title}", ""] + ([experiment.note, ""] if experiment.note else [])
    tables, found = {}, []
    grouped = groups(experiment, records)
    whole = [g for g, _, _ in grouped[:len(grouped) // (1 + len(experiment.subsets))]]
    base_of = {f"{g}, {label}": g for label, _ in experiment.subsets for g in whole} | {g: g for g in whole}
    for group, per, recs in grouped:
        rows = table(experiment, per, recs)
        if not rows:
            continue
        tables[group] = rows
        lines += [f"## {group}", ""] + table_markdown(experiment, rows, _directions(recs)) + [""]
        lines += seeds_markdown(experiment, rows) + [""]
        base = base_of[group]
        pooled_task = experiment.pool and len(experiment.tasks) > 1 and base != "all"
        skip = {(f["claim"], f["metric_a"]) for f in found if f["group"] == base} if base != group else frozenset()
        found += findings(experiment, per, recs, group, per_task_only=pooled_task, skip=skip)
    diverged = sorted(out.glob("runs/**/diverged.json"))
    if diverged:
        lines += ["**Runs that diverged** (the trainer stopped at a non-finite loss; no record):", ""]
        for f in diverged:
            d = json.loads(f.read_text())
            lines.append(f"- {d.get('task', d.get('object', ''))}, {experiment.labels.get(d['row'], d['row'])}, "
                         f"seed {d['seed']}: {d['error'].split(';')[0]}")
        lines.append("")
    found = results.adjust(found)
    _write(out / "results.md", "\n".join(lines).rstrip() + "\n")
    _write(out / "findings.md", "\n".join(findings_markdown(experiment, found)) + "\n")
    _write(out / "findings.json", json.dumps(_jsonable(found), indent=1) + "\n")
    _write(out / "results.json", json.dumps(_jsonable({"experiment": experiment.name, "steps": steps or experiment.steps,
                                                       "split": experiment.split, "tables": tables}), indent=1) + "\n")
    if figures:
        write_figures(experiment, records, out)
        if experiment.figures is not None:
            experiment.figures(experiment, records, out)
    return {"tables": tables, "findings": found}


def write_figures(experiment: Experiment, records: dict, out: Path) -> None:
    """``grid.png`` from the records' ``samples.npz`` (first task, first seed: its targets, then each
    row's predictions) and ``curves.png`` from their ``curve.csv``; a figure is left as it is (and the
    report says so) unless every learned row's records carry what it needs, so that a figure drawn from
    part of the table never replaces one drawn from all of it."""
    task = experiment.tasks[0].name
    learned = {r.name for r in experiment.rows}
    first = [rs[0]["_dir"] for (t, name), rs in records.items() if t == task and name in learned and rs]
    lacking = [d for d in first if not (d / "samples.npz").is_file()]
    grid = {}
    for name in experiment.labels:
        recs = records.get((task, name), [])
        f = recs[0]["_dir"] / "samples.npz" if recs else None
        if f is not None and f.is_file():
            with np.load(f) as z:
                for k in ("input", "target"):
                    if k in z and k not in grid:
                        grid[k] = z[k].astype(np.float32) / 255
                if "prediction" in z:
                    grid[experiment.labels[name]] = z["prediction"].astype(np.float32) / 255
    if lacking:
        print(f"grid.png: {len(lacking)} of {len(first)} rows carry no samples.npz (e.g. {lacking[0]}); "
              f"{out / 'grid.png'} left as it is", flush=True)
    elif len(grid) > 1:
        from nvs_jax import visual

        visual.save_png(out / "grid.png", visual.image_grid(grid))
        _write(out / "grid_rows.txt", ", ".join(grid) + f" ({task}, seed {experiment.seeds[0]})\n")
    else:
        print(f"grid.png: no record carries samples.npz; {out / 'grid.png'} left as it is", flush=True)
    runs = [(name, r, r["_dir"] / "curve.csv") for (t, name), rs in records.items() if name in learned for r in rs]
    curves = [c for c in runs if c[2].is_file()]
    if not curves or len(curves) < len(runs):
        print(f"curves.png: {len(runs) - len(curves)} of {len(runs)} runs carry no curve.csv; "
              f"{out / 'curves.png'} left as it is", flush=True)
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from nvs_jax.visual import save_figure

    keys = experiment.curve
    fig, axes = plt.subplots(1, len(keys), figsize=(5 * len(keys), 3.8), squeeze=False)
    colours: dict = {}
    for name, r, path in curves:
        cols = _read_curve(path)
        for ax, k in zip(axes[0], keys):
            ok = np.isfinite(cols.get(k, np.array([])))
            if ok.any():
                kw = {"color": colours[name]} if name in colours else {"label": experiment.labels[name]}
                (line,) = ax.plot(cols["step"][ok], cols[k][ok], lw=1.0, alpha=0.8, **kw)
                colours.setdefault(name, line.get_color())
    for ax, k in zip(axes[0], keys):
        ax.set(xlabel="step", title=k)
        ax.grid(True, alpha=0.3)
    if axes[0][0].get_legend_handles_labels()[0]:
        axes[0][0].legend(fontsize=7)
    save_figure(fig, out / "curves.png")


def _read_curve(path: Path) -> dict:
    lines = path.read_text().splitlines()
    head = lines[0].split(",")
    body = [line.split(",") for line in lines[1:]]
    return {h: np.array([float(r[j]) if r[j] not in ("", "nan") else np.nan for r in body]) for j, h in enumerate(head)}


# --------------------------------------------------------------------------------------- command line


def load_module(path):
    """The module of the experiment file ``path`` (its rows, references and helpers, for a spec that
    builds on another's)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no experiment file")
    spec = importlib.util.spec_from_file_location(f"experiment_{path.parent.name}_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def load(path) -> Experiment:
    """The `Experiment` named ``EXPERIMENT`` in the experiment file ``path``."""
    path = Path(path)
    module = load_module(path)
    if not isinstance(getattr(module, "EXPERIMENT", None), Experiment):
        raise ValueError(f"{path}: defines no EXPERIMENT (an nvs_jax.experiment.Experiment)")
    return module.EXPERIMENT


def main(experiment: Experiment, argv=None, *, spec_path: str | None = None) -> int:
    """``run`` / ``report`` of an experiment file (see the module docstring)."""
    p = argparse.ArgumentParser(description=f"{experiment.title} (nvs_jax.experiment)")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="train and record every row and seed that has no record, then report")
    r.add_argument("--rows", default=None, help="comma-separated rows (default: all)")
    r.add_argument("--main", action="store_true", help="only the main comparison: " +
                   ", ".join(x.name for x in experiment.rows if x.main))
    r.add_argument("--seeds", default=None, help="comma-separated seeds (default: " +
                   ",".join(map(str, experiment.seeds)) + ")")
    r.add_argument("--lanes", type=int, default=1, help="processes, each pinned to one core")
    r.add_argument("--lane", type=int, default=None, help=argparse.SUPPRESS)
    r.add_argument("--background", action="store_true", help="start the lanes and return")
    r.add_argument("--progress", action="store_true")
    for q in (r, sub.add_parser("report", help="tables, findings and figures from the records alone")):
        q.add_argument("--out", default=experiment.out, help="records, tables, findings and figures")
        q.add_argument("--workdirs", default=experiment.workdirs, help="one work dir per task, row and seed")
        q.add_argument("--steps", type=int, default=experiment.steps, help="steps of the learned rows")
    args = p.parse_args(argv)
    if args.command == "report":
        report(experiment, out=args.out, steps=args.steps)
        print((Path(args.out) / "results.md").read_text())
        return 0
    names = {x.name for x in experiment.rows}
    rows = ([x.name for x in experiment.rows if x.main] if args.main else
            results.parse_names(args.rows, names, "--rows") if args.rows else None)
    seeds = results.parse_seeds(args.seeds) if args.seeds else None
    if args.steps < 1 or args.lanes < 1:
        raise SystemExit("--steps and --lanes must be >= 1")
    run(experiment, out=args.out, workdirs=args.workdirs, rows=rows, seeds=seeds, steps=args.steps,
        lanes=args.lanes, lane=args.lane, background=args.background, progress=args.progress,
        spec_path=spec_path or sys.argv[0])
    if args.lane is None and not args.background:
        report(experiment, out=args.out, steps=args.steps)
    return 0


if __name__ == "__main__":
    if len(sys.argv) < 3:
        raise SystemExit("usage: python -m nvs_jax.experiment EXPERIMENT_FILE {run,report} [options]")
    sys.exit(main(load(sys.argv[1]), sys.argv[2:], spec_path=sys.argv[1]))
