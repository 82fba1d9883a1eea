"""The import graph of nvs_jax points one way (``docs/architecture.md``, "Layers"): the model modules sit
below the trainer and the registry, and no module imports one above it.

The graph is read from the source (every ``import`` statement, function-local ones too, parsed with
`ast`), plus the registry's dynamic imports of `nvs_jax.models.MODEL_MODULES`; nothing is imported.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "nvs_jax"
# Modules at or above the trainer: a model module imports none of them.
ABOVE_MODELS = ("nvs_jax.train", "nvs_jax.models", "nvs_jax.commands", "nvs_jax.cli", "nvs_jax.results")


def module_names(root: Path = PACKAGE) -> dict[str, Path]:
    out = {}
    for path in sorted(root.rglob("*.py")):
        parts = path.relative_to(root.parent).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def imports_of(path: Path, name: str, known) -> set[str]:
    """The nvs_jax modules that the file ``path`` (module ``name``) imports, anywhere in it."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1] + ([base] if base else []))
            for a in node.names:  # `from nvs_jax import camera` imports the module nvs_jax.camera
                found.add(f"{base}.{a.name}" if f"{base}.{a.name}" in known else base)
    return {m for m in found if m in known and m != "nvs_jax" and m != name}


def import_graph(root: Path = PACKAGE) -> dict[str, set[str]]:
    """{module: nvs_jax modules it imports}; `nvs_jax.models` also "imports" its MODEL_MODULES."""
    known = module_names(root)
    graph = {name: imports_of(path, name, known) for name, path in known.items()}
    tree = ast.parse(known["nvs_jax.models"].read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "MODEL_MODULES" for t in node.targets):
            graph["nvs_jax.models"] |= set(ast.literal_eval(node.value))
    return graph


def model_modules(graph) -> set[str]:
    """The modules the registry imports, and every module that builds a model from the interface."""
    registered = {m for m in graph["nvs_jax.models"] if m != "nvs_jax.model_interface"}
    builders = {m for m, deps in graph.items() if "nvs_jax.model_interface" in deps}
    return (registered | builders) - {m for m in graph if m.startswith(ABOVE_MODELS)}


def levels(graph) -> dict[str, int]:
    """Each module's level: 0 for a module that imports no nvs_jax module, else 1 + its highest import.
    Raises ValueError naming a cycle."""
    level, visiting = {}, []

    def visit(m):
        if m in level:
            return level[m]
        if m in visiting:
            raise ValueError("import cycle: " + " -> ".join(visiting[visiting.index(m):] + [m]))
        visiting.append(m)
        level[m] = 1 + max((visit(d) for d in graph[m]), default=-1)
        visiting.pop()
        return level[m]

    for m in sorted(graph):
        visit(m)
    return level


def test_no_model_module_imports_the_trainer():
    graph = import_graph()
    mods = model_modules(graph)
    assert {"nvs_jax.synsin", "nvs_jax.deepvoxels", "nvs_jax.rgbdgan", "nvs_jax.synsin_baselines",
            "nvs_jax.deepvoxels_baselines"} <= mods
    bad = {m: sorted(d for d in graph[m] if d.startswith(ABOVE_MODELS)) for m in mods}
    assert not any(bad.values()), {m: d for m, d in bad.items() if d}


def test_the_import_graph_has_no_cycle_and_the_trainer_sits_above_the_models():
    graph = import_graph()
    level = levels(graph)
    top_model = max(level[m] for m in model_modules(graph))
    assert level["nvs_jax.models"] > top_model
    assert level["nvs_jax.train.loop"] > level["nvs_jax.models"]
    for low in ("nvs_jax.camera", "nvs_jax.render.splat", "nvs_jax.render.warp", "nvs_jax.model_interface"):
        assert not any(d.startswith(ABOVE_MODELS) for d in graph[low]), low


def test_the_checks_see_a_model_module_that_imports_the_trainer(tmp_path):
    """The graph reader itself: a copy of the package where one model imports `nvs_jax.train` inside a
    function is caught by both checks."""
    root = tmp_path / "nvs_jax"
    for name, path in module_names().items():
        dest = root / path.relative_to(PACKAGE)
        dest.parent.mkdir(parents=True, exist_ok=True)
        dest.write_text(path.read_text())
    bad = root / "rgbdgan.py"
    bad.write_text(bad.read_text() + "\n\ndef _late():\n    from nvs_jax.train import loop\n    return loop\n")
    graph = import_graph(root)
    assert "nvs_jax.train.loop" in graph["nvs_jax.rgbdgan"]
    with pytest.raises(ValueError, match="import cycle"):
        levels(graph)


if __name__ == "__main__":  # print the graph by level
    g = import_graph()
    lv = levels(g)
    for n in range(max(lv.values()) + 1):
        print(f"{n}: " + ", ".join(m.removeprefix("nvs_jax.") for m in sorted(g) if lv[m] == n))
