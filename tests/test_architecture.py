"""The package's structure: no import cycle anywhere, the packages in floors that only import downwards,
stages that never import each other and all share one shape, and the stage table naming real modules."""

from __future__ import annotations

import ast
import inspect
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "pipeline"
# The floors of the house, lowest first: a module imports only from its own package or a lower floor.
FLOORS: tuple[tuple[str, ...], ...] = (
    ("infra",),
    ("io",),
    ("config", "layout"),
    ("sfm", "topicfm", "metrics"),
    ("matchers", "labels", "synth"),
    ("pairing", "ray", "outputs"),
    ("stages", "imc2025"),
    ("run",),
    ("commands",),
    ("cli",),
    ("__main__",),
)


def module_name(path: Path) -> str:
    """Dotted module name of a file of the package."""
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def package_imports() -> dict[str, set[str]]:
    """Every module of ``pipeline`` -> the package modules it imports (anywhere in the file, not only at the top)."""
    modules = {module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        deps: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                targets = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            for t in targets:
                if t.startswith("pipeline"):
                    # the deepest package module the import names (a name imported from a module is not one)
                    while t not in modules and "." in t:
                        t = t.rsplit(".", 1)[0]
                    if t in modules and t != name:
                        deps.add(t)
        graph[name] = deps
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of ``graph`` as a list of modules, or None."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for dep in sorted(graph.get(node, ())):
            if state.get(dep) == 1:
                return stack[stack.index(dep):] + [dep]
            if dep not in state and (cycle := visit(dep)):
                return cycle
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)):
            return cycle
    return None


def test_the_cycle_finder_finds_a_cycle() -> None:
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None


def test_no_import_cycle_in_the_package() -> None:
    graph = package_imports()
    assert "pipeline.run.scene" in graph and graph["pipeline.run.scene"]  # the parser sees imports
    cycle = find_cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


def _part(module: str) -> str:
    """The package (or top-level module) of ``pipeline`` a module belongs to."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "pipeline"


def test_every_package_stands_on_one_floor_and_imports_only_downwards() -> None:
    floor = {part: n for n, parts in enumerate(FLOORS) for part in parts}
    graph = package_imports()
    parts = {_part(m) for m in graph} - {"pipeline"}
    assert parts <= set(floor), f"packages on no floor: {sorted(parts - set(floor))}"
    upward = sorted((m, d) for m, deps in graph.items() for d in deps
                    if _part(m) != "pipeline" and _part(d) != _part(m) and floor[_part(d)] >= floor[_part(m)])
    assert upward == [], f"imports that do not go down a floor: {upward}"


def test_stages_never_import_each_other() -> None:
    from pipeline.stages import TABLE

    stage_modules = {s.module for s in TABLE}
    graph = package_imports()
    for stage in stage_modules:
        others = graph[stage] & (stage_modules - {stage})
        assert not others, f"{stage} imports the stage(s) {sorted(others)}"


def test_every_stage_has_the_one_shape_and_the_table_names_them_all() -> None:
    from pipeline.stages import BY_NAME, SCENE_FILE, TABLE

    modules = {f"pipeline.stages.{p.stem}" for p in (PACKAGE / "stages").glob("*.py") if p.stem not in ("__init__", "cache")}
    assert {s.module for s in TABLE} == modules  # every stage module is in the table, and only those
    for stage in TABLE:
        run = stage.load().run
        signature = inspect.signature(run)
        assert list(signature.parameters) == ["conf", "inputs", "out"], stage.name
        assert [p.annotation for p in signature.parameters.values()] == ["dict", "StageInputs", "Path"], stage.name
        assert signature.return_annotation == "Path", stage.name
        for name in stage.inputs:  # a stage reads only the outputs of stages before it
            assert name == "scene" or list(BY_NAME).index(name) < list(BY_NAME).index(stage.name), (stage.name, name)
    assert len({s.output for s in TABLE} | {SCENE_FILE}) == len(TABLE) + 1  # one output each, none shared


@pytest.mark.slow
def test_every_module_imports_cleanly_in_a_fresh_interpreter() -> None:
    import subprocess
    import sys

    names = sorted(n for n in package_imports() if not n.endswith("__main__"))  # __main__ runs the CLI
    code = f"import importlib\nfor n in {names!r}:\n    importlib.import_module(n)\n"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=PACKAGE.parent)
    assert proc.returncode == 0, proc.stderr


def test_every_package_is_listed_for_the_wheel() -> None:
    import tomllib

    listed = set(tomllib.loads((PACKAGE.parent / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {module_name(p.parent / "__init__.py") for p in PACKAGE.rglob("__init__.py")}
    assert found | {"pipeline.configs"} == listed


@pytest.mark.slow
def test_the_wheel_ships_the_default_config(tmp_path) -> None:
    """An installed wheel (as on Kaggle) finds configs/default.yaml inside the package."""
    import subprocess
    import sys

    subprocess.run([sys.executable, "-m", "pip", "wheel", str(PACKAGE.parent), "--no-deps", "-q", "-w", str(tmp_path)],
                   check=True, capture_output=True)
    (wheel,) = tmp_path.glob("*.whl")
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(tmp_path / "site"), str(wheel)],
                   check=True, capture_output=True)
    code = "from pipeline.config import CONFIG_DIR, load_config; load_config('kaggle.yaml'); print(CONFIG_DIR)"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path,
                          env={"PYTHONPATH": str(tmp_path / "site"), "PATH": "/usr/bin:/bin"})
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == str(tmp_path / "site" / "pipeline" / "configs")
