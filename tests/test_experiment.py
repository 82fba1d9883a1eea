"""The experiment harness (nvs_jax.experiment) on the toy model: run, resume, lanes and report in seconds."""

import json
from pathlib import Path

import numpy as np
import pytest

import toy_model
from nvs_jax import experiment as ex
from nvs_jax import results

HERE = Path(__file__).resolve().parent


def load(split):
    return toy_model.frames(10, seed={"train": 0, "val": 1, "test": 2}[split], split=split)


def measure(scored, task, train_ds):
    """Per test image: the distance between its mean colour and the predicted colour."""
    colour = np.asarray(scored.state.params["w_ema"])
    err = np.abs(scored.dataset.images.mean(axis=(1, 2)) - colour).sum(-1)
    pred = np.broadcast_to(colour, scored.dataset.images[:4].shape)
    return ex.Measured({"index": np.arange(len(err)), "colour_err": err}, {"colour_err": "min"},
                       samples={"target": scored.dataset.images[:4], "prediction": pred})


def grey(task, split):
    ds = task.dataset(split)
    err = np.abs(ds.images.mean(axis=(1, 2)) - 0.5).sum(-1)
    return ex.Measured({"index": np.arange(len(err)), "colour_err": err}, {"colour_err": "min"})


def toy_experiment(**kw):
    base = dict(
        name="toy", title="Toy", steps=2, seeds=(0, 1),
        rows=(ex.Row("fast", "toy", "lr 0.05", {"lr": 0.05}, preset="smoke", paper={"colour_err": 0.1}, main=True),
              ex.Row("slow", "toy", "lr 0.001", {"lr": 0.001, "warmup": 1.0}, preset="smoke")),
        references=(ex.Reference("ref_grey", "grey", grey),),
        claims=(ex.Claim("fast beats slow", "fast", "slow", ("colour_err",)),
                ex.Claim("fast beats grey", "fast", "ref_grey", ("colour_err",))),
        tasks=(ex.Task("toy", load=load),), columns=(ex.Column("colour_err", "colour error", 3),),
        clusters=lambda index: index // 2, curve=("loss", "loss/fit"), measure=measure)
    return ex.Experiment(**(base | kw))


def _mtimes(out):
    return {p: p.stat().st_mtime_ns for p in sorted(Path(out).glob("runs/**/metrics.json"))}


def test_run_records_each_row_and_seed_resumes_and_reports(tmp_path):
    e = toy_experiment()
    out, work = tmp_path / "results", tmp_path / "work"
    written = ex.run(e, out=out, workdirs=work)
    assert len(written) == 4
    for row in ("fast", "slow"):
        for s in (0, 1):
            rec = results.read_record(out / "runs" / row / f"seed{s}")
            assert rec["step"] == 2 and rec["seed"] == s and rec["split"] == "test" and rec["registry_model"] == "toy"
            assert (out / "runs" / row / f"seed{s}" / "curve.csv").is_file()
        assert (out / "runs" / row / "seed0" / "samples.npz").is_file()  # the first seed's samples only
        assert not (out / "runs" / row / "seed1" / "samples.npz").exists()
    assert json.loads((out / "runs/slow/seed0/metrics.json").read_text())["overrides"] == {"lr": 0.001, "warmup": 1.0}
    assert (out / "runs/ref_grey/seed0/metrics.json").is_file()
    before = _mtimes(out)
    assert ex.run(e, out=out, workdirs=work) == [] and _mtimes(out) == before  # nothing recorded is retrained
    kept = (out / "runs/slow/seed1/per_example.csv").read_text()
    for f in (out / "runs/slow/seed1").iterdir():
        f.unlink()
    again = ex.run(e, out=out, workdirs=work)
    assert [r["model"] for r in again] == ["slow"] and again[0]["seed"] == 1  # only the missing one
    assert (out / "runs/slow/seed1/per_example.csv").read_text() == kept  # resumed from its work dir: the same

    rep = ex.report(e, out=out)
    rows = {r["row"]: r for r in rep["tables"]["toy"]}
    fast = [results.read_record(out / "runs/fast" / f"seed{s}")["metrics"]["colour_err"]["mean"] for s in (0, 1)]
    assert rows["fast"]["metrics"]["colour_err"]["seeds"] == pytest.approx(fast)
    assert rows["fast"]["metrics"]["colour_err"]["mean"] == pytest.approx(np.mean(fast))
    md = (out / "results.md").read_text()
    best = min(rows, key=lambda k: rows[k]["metrics"]["colour_err"]["mean"])
    assert f"| {e.labels[best]} | " in md and "**" in md.split(f"| {e.labels[best]} |")[1].splitlines()[0]
    assert "paper: colour error" in md and "| 0.1 |" in md  # the paper's number beside ours
    found = json.loads((out / "findings.json").read_text())
    assert [f["claim"] for f in found] == ["fast beats slow", "fast beats grey"]
    assert all("p_holm" in f and f["clusters"] == 5 for f in found)  # index // 2 over 10 test images
    direct = results.compare(results.stack_seeds([results.read_record(out / "runs/fast" / f"seed{s}")["per_example_values"]
                                                  for s in (0, 1)], "colour_err"),
                             results.stack_seeds([results.read_record(out / "runs/slow" / f"seed{s}")["per_example_values"]
                                                  for s in (0, 1)], "colour_err"), clusters=np.arange(10) // 2)
    assert found[0]["lo"] == pytest.approx(direct["lo"]) and found[0]["hi"] == pytest.approx(direct["hi"])
    assert "2 claims" in (out / "findings.md").read_text()
    assert (out / "grid.png").is_file() and (out / "curves.png").is_file()


def test_a_resumed_runs_train_time_is_marked_as_its_last_sitting(tmp_path):
    """A run resumed from its work dir records its last sitting's time alone: the table marks that cell
    (†) and says so under the table; runs trained in one go are not marked (breaks if the mark is dropped
    or put on every row)."""
    out, work = tmp_path / "results", tmp_path / "work"
    short = toy_experiment(seeds=(0,))
    ex.run(short, out=out, workdirs=work)
    ex.report(short, out=out)
    assert "†" not in (out / "results.md").read_text()
    longer = toy_experiment(seeds=(0,), steps=4)
    ex.run(longer, out=out, workdirs=work)
    assert results.read_record(out / "runs/fast/seed0")["resumed_from"] == 2
    ex.report(longer, out=out)
    md = (out / "results.md").read_text()
    line = next(x for x in md.splitlines() if x.startswith(f"| {longer.labels['fast']} |"))
    assert line.rstrip(" |").split("|")[-2].strip().endswith("min†")
    assert "last sitting" in md and not any("†" in x for x in md.splitlines() if x.startswith("| grey |"))


def test_a_grown_task_is_rescored_keeping_what_the_training_measured(tmp_path):
    """A record of another task (the task grew) is stale: the finished run resumes, trains nothing and
    is scored again; its time, rate and resume point stay those the training measured."""
    import dataclasses

    e = toy_experiment(seeds=(0,))
    out, work = tmp_path / "results", tmp_path / "work"
    ex.run(e, out=out, workdirs=work, rows=["fast"])
    first = json.loads((out / "runs/fast/seed0/metrics.json").read_text())
    grown = dataclasses.replace(e, tasks=(dataclasses.replace(e.tasks[0], name="toy, grown"),))
    assert ex.load_records(grown, out) == {}  # the old task's records are not the grown task's
    again = ex.run(grown, out=out, workdirs=work, rows=["fast"])
    assert len(again) == 1
    rec = json.loads((out / "runs/fast/seed0/metrics.json").read_text())
    assert rec["task"] == "toy, grown" and rec["rescored"] == {"task": "toy", "num_examples": 10}
    for k in ex.TRAINING_KEYS:
        assert rec[k] == first[k], k
    assert json.loads((out / "runs/ref_grey/seed0/metrics.json").read_text())["task"] == "toy, grown"
    assert ex.run(grown, out=out, workdirs=work, rows=["fast"]) == []  # now recorded


def test_a_row_shared_with_another_experiment_is_read_there_and_never_trained(tmp_path):
    """``Row.records``: the row's records are those its own experiment wrote; the borrowing experiment
    trains only its other rows, and its claims pair the borrowed records with its own."""
    import dataclasses

    owner = toy_experiment(rows=toy_experiment().rows[:1], claims=())
    ex.run(owner, out=tmp_path / "owner", workdirs=tmp_path / "work_owner")
    shared = dataclasses.replace(owner.rows[0], records=str(tmp_path / "owner"))
    e = toy_experiment(rows=(shared, toy_experiment().rows[1]))
    out = tmp_path / "borrower"
    written = ex.run(e, out=out, workdirs=tmp_path / "work")
    assert sorted((r["model"], r["seed"]) for r in written) == [("slow", 0), ("slow", 1)]
    assert not (out / "runs" / "fast").exists()
    recs = ex.load_records(e, out)
    assert [r["_dir"] for r in recs[("toy", "fast")]] == [tmp_path / "owner/runs/fast" / f"seed{s}" for s in (0, 1)]
    found = ex.report(e, out=out)
    assert {f["claim"] for f in json.loads((out / "findings.json").read_text())} == {"fast beats slow",
                                                                                       "fast beats grey"}
    rows = {r["row"]: r for r in found["tables"]["toy"]}
    own = results.read_record(tmp_path / "owner/runs/fast/seed1")["metrics"]["colour_err"]["mean"]
    assert rows["fast"]["metrics"]["colour_err"]["seeds"][1] == pytest.approx(own)


def test_a_row_on_part_of_the_task_is_compared_on_the_subset(tmp_path):
    """A row that scores only some examples: the whole table says how many each row scored; the table
    is repeated on the subset; a claim between rows that scored different examples is tested there
    alone, and one tested on the whole table is not tested again."""
    def grey_part(task, split):
        m = grey(task, split)
        return ex.Measured({k: v[:6] for k, v in m.per_example.items()}, m.directions)

    e = toy_experiment(seeds=(0,), references=(ex.Reference("ref_grey", "grey", grey),
                                               ex.Reference("ref_part", "grey on 6", grey_part)),
                       claims=(ex.Claim("fast beats grey", "fast", "ref_grey", ("colour_err",)),
                               ex.Claim("fast beats grey on 6", "fast", "ref_part", ("colour_err",))),
                       subsets=(("the first 6", lambda index: index < 6),))
    out = tmp_path / "results"
    ex.run(e, out=out, workdirs=tmp_path / "work", rows=["fast"])
    rep = ex.report(e, out=out)
    assert list(rep["tables"]) == ["toy", "toy, the first 6"]
    whole = {r["row"]: r for r in rep["tables"]["toy"]}
    part = {r["row"]: r for r in rep["tables"]["toy, the first 6"]}
    assert whole["ref_part"]["examples"] == part["fast"]["examples"] == 6 and whole["fast"]["examples"] == 10
    fast = results.read_record(out / "runs/fast/seed0")["per_example_values"]
    assert part["fast"]["metrics"]["colour_err"]["mean"] == pytest.approx(np.mean(fast["colour_err"][:6]))
    assert part["ref_part"]["metrics"]["colour_err"]["mean"] == whole["ref_part"]["metrics"]["colour_err"]["mean"]
    md = (out / "results.md").read_text()
    assert "| row | seeds | examples |" in md.split("## toy, the first 6")[0]
    found = [(f["claim"], f["group"], f["clusters"]) for f in rep["findings"]]
    assert found == [("fast beats grey", "toy", 5), ("fast beats grey on 6", "toy, the first 6", 3)]


def test_report_needs_the_records_alone_and_keeps_figures_it_cannot_draw(tmp_path):
    e = toy_experiment(seeds=(0,))
    out = tmp_path / "results"
    ex.run(e, out=out, workdirs=tmp_path / "work", rows=["fast"])
    for f in out.glob("runs/**/samples.npz"):
        f.unlink()
    (out / "grid.png").write_bytes(b"an earlier figure")
    rep = ex.report(e, out=out)  # no work dir is read: delete them
    assert (out / "grid.png").read_bytes() == b"an earlier figure"
    assert [r["row"] for r in rep["tables"]["toy"]] == ["fast", "ref_grey"]
    assert [f["claim"] for f in rep["findings"]] == ["fast beats grey"]  # the slow row has no record


def test_a_figure_is_not_redrawn_from_part_of_the_table(tmp_path):
    """Records that predate curves and samples beside one that has them: curves.png and grid.png stay as
    they were (breaks if the figures are drawn from the runs that happen to carry their data)."""
    e = toy_experiment(seeds=(0,))
    out = tmp_path / "results"
    ex.run(e, out=out, workdirs=tmp_path / "work", rows=["fast", "slow"])
    for f in (out / "runs/slow/seed0/curve.csv", out / "runs/slow/seed0/samples.npz"):
        f.unlink()  # an older record
    for name in ("grid.png", "curves.png"):
        (out / name).write_bytes(b"the figure of the whole table")
    ex.report(e, out=out)
    for name in ("grid.png", "curves.png"):
        assert (out / name).read_bytes() == b"the figure of the whole table"


def test_experiment_rejects_bad_specs():
    with pytest.raises(ValueError, match="names 'nothing'"):
        toy_experiment(claims=(ex.Claim("x", "fast", "nothing", ("colour_err",)),))
    with pytest.raises(ValueError, match="unique"):
        toy_experiment(references=(ex.Reference("fast", "again"),))
    with pytest.raises(ValueError, match="chance claim"):
        toy_experiment(claims=(ex.Claim("x", "fast", "slow", ("colour_err",), chance={"colour_err": "c"}),))


def test_two_lanes_split_the_jobs_and_pin_one_core_each(tmp_path):
    spec = tmp_path / "experiment.py"
    spec.write_text(f"import sys\nsys.path.insert(0, {str(HERE)!r})\n"
                    "from test_experiment import toy_experiment\nfrom nvs_jax import experiment\n"
                    "EXPERIMENT = toy_experiment(seeds=(0,))\n"
                    "if __name__ == '__main__':\n    sys.exit(experiment.main(EXPERIMENT, spec_path=__file__))\n")
    out, work = tmp_path / "results", tmp_path / "work"
    e = ex.load(spec)
    ex.run(e, out=out, workdirs=work, lanes=2, spec_path=str(spec))
    logs = [(work / f"lane{i}.log").read_text() for i in range(2)]
    assert all("== " in log for log in logs)
    trained = [{line.split("== ")[1] for line in log.splitlines() if line.startswith("== ")} for log in logs]
    assert trained[0].isdisjoint(trained[1]) and len(trained[0] | trained[1]) == 2
    for rec in out.glob("runs/*/seed*/metrics.json"):
        if "ref_" not in str(rec):
            assert json.loads(rec.read_text())["machine"]["usable_cpus"] == 1  # pinned
    with pytest.raises(FileNotFoundError, match="no experiment file"):
        ex.load(tmp_path / "missing.py")


@pytest.mark.parametrize("paper", ["synsin", "deepvoxels", "rgbdgan"])
def test_each_paper_spec_loads_and_measures_the_columns_it_tabulates(paper):
    """Each spec declares rows, claims on its rows and, where its table has columns the model's evaluator
    does not produce (RGBD-GAN's camera-control measures), the measure that produces them (breaks if a
    spec drops its measure: new runs would be recorded without the table's columns)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "experiments" / paper / "experiment.py"
    spec = importlib.util.spec_from_file_location(f"{paper}_spec", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    e = mod.EXPERIMENT
    names = {r.name for r in e.rows} | {r.name for r in e.references}
    assert e.rows and all(c.a in names and c.b in names for c in e.claims)
    if paper == "rgbdgan":
        assert e.measure is mod.measure


def test_feature_resolution_spec_gives_the_wider_row_the_same_wall_time():
    """`experiments/deepvoxels/features.py`: the 32² row's steps are 2,000 × the measured 16² / 32² step
    time (`results/features/step_time.json`), it changes only ``feature_size``, and it is scored on val (a
    choice made on val); DeepVoxels logs its training views there and in `sparse.py`."""
    root = Path(__file__).resolve().parents[1] / "experiments" / "deepvoxels"
    e = ex.load(root / "features.py")
    times = json.loads((root / "results" / "features" / "step_time.json").read_text())["features"]
    base, wide = (next(r for r in e.rows if r.name == n) for n in ("deepvoxels", "deepvoxels_f32"))
    assert e.split == "val" and base.steps is None and e.steps == 2000
    assert wide.steps == round(2000 * times["16"]["step_s"] / times["32"]["step_s"])
    assert {k: v for k, v in wide.overrides.items() if base.overrides.get(k) != v} == {"feature_size": 32}
    sparse = ex.load(root / "sparse.py")
    assert [r.name for r in sparse.rows if r.overrides.get("train_eval")] == ["deepvoxels", "deepvoxels_relu",
                                                                             "deepvoxels_compact"]


def test_deepvoxels_tables_trained_before_the_official_blocks_keep_the_compact_nets():
    """The cpu preset took the official blocks and the tanh GRU candidate (each chosen on val by `blocks.py`);
    the tables whose records were trained before keep the compact nets and ReLU row by row (a row named for
    tanh keeps tanh), so that a rerun reproduces its records, and `sparse.py`'s main DeepVoxels row is the
    preset's (breaks if a pin is dropped or the preset reverts)."""
    from nvs_jax import deepvoxels as dv, models, train

    cpu = dv.variant_config("deepvoxels", "cpu")
    assert (cpu.blocks, cpu.gru_candidate) == ("official", "tanh")
    assert dv.variant_config("deepvoxels", "paper").gru_candidate == "relu"  # the official candidate
    assert train.resolve_config(models.get("deepvoxels"), "smoke", {})[1].blocks == "compact"
    root = Path(__file__).resolve().parents[1] / "experiments"
    for name in ("deepvoxels/experiment.py", "deepvoxels/features.py", "deepvoxels/sparse_ablations.py",
                 "deepvoxels/pose_lr.py", "compare/experiment.py"):
        e = ex.load(root / name)
        preset = ("deepvoxels",) if name.endswith("sparse_ablations.py") else ()  # sparse.py's preset row
        dv_rows = [r for r in e.rows if r.model.startswith("deepvoxels") and not r.name.endswith("_official")
                   and r.name not in preset]
        assert dv_rows and all(r.overrides.get("blocks") == "compact" for r in dv_rows), name
        assert all(r.overrides.get("gru_candidate") == ("tanh" if "tanh" in r.name else "relu") for r in dv_rows), name
    blocks = ex.load(root / "deepvoxels" / "blocks.py")
    assert [r.overrides.get("blocks") for r in blocks.rows] == ["compact", "official", "official", "official"]
    assert [r.overrides.get("gru_candidate") for r in blocks.rows] == ["relu", "relu", "tanh", "relu"]
    sparse = {r.name: r for r in ex.load(root / "deepvoxels" / "sparse.py").rows}
    assert not {"blocks", "gru_candidate"} & set(sparse["deepvoxels"].overrides)
    assert sparse["deepvoxels_relu"].overrides["gru_candidate"] == "relu" and "blocks" not in sparse["deepvoxels_relu"].overrides
    assert sparse["deepvoxels_compact"].overrides["blocks"] == "compact"
    assert sparse["deepvoxels_compact"].overrides["gru_candidate"] == "relu"
    # sparse_ablations.py: its rows named *_official are the preset's, against sparse.py's preset row.
    abl = ex.load(root / "deepvoxels" / "sparse_ablations.py")
    official = [r for r in abl.rows if r.name.endswith("_official")]
    assert len(official) == 5 and "deepvoxels" in {r.name for r in abl.rows}
    assert not any({"blocks", "gru_candidate"} & set(r.overrides) for r in official)
    assert all(c.a in ("deepvoxels",) or c.a.endswith("_official") for c in abl.claims if c.b.endswith("_official"))


def test_lanes_alternate_each_row_between_tasks():
    """`lanes_of`: every job on exactly one lane, the lanes' job counts within one of each other, and a row
    that is costly on every task (the first row here) spread over both lanes -- the plain k mod lanes split
    put it on lane 0 for every task of an even row count (breaks if the block offset is dropped)."""
    tasks = [ex.Task(f"t{i}", path=f"/nowhere/{i}") for i in range(6)]
    rows = ("costly", "b", "c", "d")
    job_list = [(s, t, r) for s in (0, 1) for t in tasks for r in rows]
    lanes = ex.lanes_of(job_list, 2)
    assert len(lanes) == len(job_list) and set(lanes) == {0, 1}
    assert abs(lanes.count(0) - lanes.count(1)) <= 1
    costly = [ln for (_, _, r), ln in zip(job_list, lanes) if r == "costly"]
    assert costly.count(0) == costly.count(1) == 6
    assert ex.lanes_of(job_list, 2) == lanes and set(ex.lanes_of(job_list, 3)) == {0, 1, 2}


def test_rows_trained_elsewhere_take_no_lane_turn():
    """A borrowed row (``records``: another experiment trains it) costs nothing here, so the rows trained
    here split over the lanes as if it were absent (breaks if it takes a turn: with a borrowed row
    between two trained ones, both trained rows of a task land on one lane and the other idles)."""
    borrowed = ex.Row("b", "m", "borrowed", records="/elsewhere")
    first, second = ex.Row("t1", "m", "trained"), ex.Row("t2", "m", "trained")
    task = ex.Task("t0", path="/nowhere/0")
    job_list = [(0, task, r) for r in (first, borrowed, second)]
    assert ex.lanes_of(job_list, 2) == [0, 0, 1]  # the borrowed row on lane 0, which reports it
    tasks = [ex.Task(f"t{i}", path=f"/nowhere/{i}") for i in range(4)]
    job_list = [(s, t, r) for s in (0, 1) for t in tasks for r in (first, borrowed, second)]
    lanes = ex.lanes_of(job_list, 2)
    mine = [ln for (_, _, r), ln in zip(job_list, lanes) if r is not borrowed]
    assert mine.count(0) == mine.count(1)


def test_pggan_camera_gain_is_the_measured_gain_nearest_the_every_level_styling(tmp_path, monkeypatch):
    """`experiments/rgbdgan/experiment.py`'s rule for ``rgbdgan_pggan_camera_gain``: of PGGAN's measured gains,
    the one whose init image motion is nearest the StyleGAN every-level embedding's (not the largest, not
    StyleGAN's own rows), and the row takes it."""
    mod = ex.load_module(Path(__file__).resolve().parents[1] / "experiments" / "rgbdgan" / "experiment.py")
    row = lambda g, gain, levels, ratio: {"generator": g, "camera_gain": gain, "camera_levels": levels,  # noqa: E731
                                          "ratio_mean": ratio}
    f = tmp_path / "camera_motion.json"
    f.write_text(json.dumps({"rows": [row("stylegan", 1.0, 2, 0.5), row("stylegan", 1.0, 4, 1.3),
                                      row("stylegan", 3.0, 2, 1.25), row("pggan", 1.0, 2, 0.5),
                                      row("pggan", 2.0, 2, 0.9), row("pggan", 4.0, 2, 1.4), row("pggan", 16.0, 2, 6.0)]}))
    monkeypatch.setattr(mod, "CAMERA_MOTION", f)
    assert mod.pggan_camera_gain() == 4.0
    monkeypatch.setattr(mod, "CAMERA_MOTION", tmp_path / "missing.json")
    with pytest.raises(SystemExit, match="camera_motion"):
        mod.pggan_camera_gain()
    committed = next(r for r in mod.ROWS if r.name == "rgbdgan_pggan_camera_gain")
    assert committed.model == "rgbdgan_pggan" and set(committed.overrides) == {"tensorboard", "camera_gain"}
    depth_only = next(r for r in mod.ROWS if r.name == "rgbdgan_pggan_camera_gain_depth3d")
    assert depth_only.overrides == {**committed.overrides, "rgb_grad_3d": False}
