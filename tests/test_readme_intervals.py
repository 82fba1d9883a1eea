"""Every interval a README quotes comes from a findings file: each ``±A [±LO, ±HI]`` in an experiment's
README exists in one of that experiment's ``results/**/findings.json`` (the main README: in any
experiment's), formatted as the findings tables format them (three significant digits, signed)."""

import json
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAPERS = ("synsin", "deepvoxels", "rgbdgan", "compare")
NUM = r"[+\-−]\d[\d.]*(?:e[+\-]?\d+)?"
QUOTE = re.compile(rf"({NUM}) \[({NUM}), ({NUM})\]")


def _known(paper: str) -> set[tuple[str, str, str]]:
    out = set()
    for f in (ROOT / "experiments" / paper / "results").rglob("findings.json"):
        for x in json.loads(f.read_text()):
            out.add((f"{x['mean']:+.3g}", f"{x['lo']:+.3g}", f"{x['hi']:+.3g}"))
    return out


def quoted(text: str) -> list[tuple[str, str, str]]:
    return [tuple(g.replace("−", "-") for g in m.groups()) for m in QUOTE.finditer(text)]


def test_the_pattern_reads_quotes_and_not_other_brackets():
    assert quoted("psnr +3.5 [+2.59, +4.42] held; −0.0859 [−1.51, +1.33]; [0, 1]; -2 [-2, +0.718]") == [
        ("+3.5", "+2.59", "+4.42"), ("-0.0859", "-1.51", "+1.33"), ("-2", "-2", "+0.718")]


@pytest.mark.parametrize("paper", PAPERS)
def test_experiment_readme_intervals_exist_in_its_findings(paper):
    known = _known(paper)
    assert known, f"experiments/{paper}/results has no findings.json"
    text = (ROOT / "experiments" / paper / "README.md").read_text()
    found = quoted(text)
    assert found, f"experiments/{paper}/README.md quotes no interval"
    missing = [q for q in found if q not in known]
    assert not missing, f"experiments/{paper}/README.md quotes intervals no findings.json holds: {missing[:5]}"
    assert len(text.splitlines()) <= 200, f"experiments/{paper}/README.md is over 200 lines"


def test_main_readme_intervals_exist_in_the_findings():
    known = set().union(*(_known(p) for p in PAPERS))
    found = quoted((ROOT / "README.md").read_text())
    missing = [q for q in found if q not in known]
    assert found and not missing, f"README.md quotes intervals no findings.json holds: {missing[:5]}"
