"""`nvs-jax report` ranks like with like: rows grouped by task (dataset and split), the best bold within a task."""

import json
from types import SimpleNamespace

from nvs_jax import commands


def _result(folder, model, data, split, psnr):
    folder.mkdir(parents=True)
    (folder / "metrics.json").write_text(json.dumps({
        "model": model, "preset": "cpu", "step": 10, "split": split, "data": data, "num_examples": 4,
        "metrics": {"psnr": {"mean": psnr, "std": 0.5}}, "directions": {"psnr": "max"}}))
    return str(folder)


def test_report_groups_rows_by_task_and_bolds_the_best_within_each(tmp_path):
    paths = [_result(tmp_path / "a", "deepvoxels", "/x/out/data/object", "spiral", 28.0),
             _result(tmp_path / "b", "dv_worrall", "/x/out/data/object", "spiral", 26.0),
             _result(tmp_path / "c", "synsin", "/y/out/data/room", "test", 18.0),
             _result(tmp_path / "d", "im2im", "/y/out/data/room", "test", 15.0),
             _result(tmp_path / "e", "synsin", "/y/out/data/room", "val", 17.0)]
    out = tmp_path / "report.md"
    assert commands.report_command(SimpleNamespace(out=str(out), results=paths)) == 0
    text = out.read_text()
    sections = {s.split("\n", 1)[0]: s for s in text.split("## ")[1:]}
    assert {"object, spiral", "room, test", "room, val"} <= set(sections)
    assert "**28 ± 0.5**" in sections["object, spiral"] and "| 26 ± 0.5 |" in sections["object, spiral"]
    assert "**18 ± 0.5**" in sections["room, test"] and "| 15 ± 0.5 |" in sections["room, test"]
    assert "**17 ± 0.5**" in sections["room, val"]  # the best of its own task, though below another task's
    table = json.loads(out.with_suffix(".json").read_text())
    assert table["tasks"] == ["object, spiral", "room, test", "room, val"]
    assert [r["task"] for r in table["rows"]][:2] == ["object, spiral", "object, spiral"]
