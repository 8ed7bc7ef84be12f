"""The package's layers, read from its import statements: the domain packages import no Dagster and nothing above them,
no module imports itself through others, nothing imports a private Dagster module, and the package imports no
research and no development tooling."""

from __future__ import annotations

import ast
import functools
import graphlib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "keepoff_dagster"
# The domain packages from the bottom up: each may import those before it, never one after it.
DOMAIN = ("formats", "trajectory", "sim", "audio", "radar", "segmentation", "mapping")
ORCHESTRATION = ("assets", "resources", "definitions", "demo", "cli", "staleness", "report", "records", "training_process")


@functools.cache
def _modules() -> dict[str, Path]:
    return {
        ".".join(f.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__"): f
        for f in PACKAGE.rglob("*.py")
        if "__pycache__" not in f.parts
    }


def _imports(path: Path) -> list[str]:
    """Every module an import statement of `path` names, at any depth (type-checking and function-level ones too)."""
    names = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names += [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names += [node.module, *(f"{node.module}.{alias.name}" for alias in node.names)]
    return names


@functools.cache
def _graph() -> dict[str, set[str]]:
    """Each module of the package and the modules of the package it imports (`from pkg import module`: the module)."""
    modules = _modules()
    graph = {}
    for name, path in modules.items():
        edges = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module in modules and node.level == 0:
                subs = {f"{node.module}.{a.name}" for a in node.names} & modules.keys()
                edges |= subs if len(subs) == len(node.names) else {node.module, *subs}
            elif isinstance(node, ast.Import):
                edges |= {a.name for a in node.names} & modules.keys()
        graph[name] = edges - {name}
    return graph


def _package(module: str) -> str:
    """`keepoff_dagster.segmentation.unet` -> `segmentation`; the package's own `__init__` -> ``."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def test_no_module_imports_itself_through_others() -> None:
    try:
        graphlib.TopologicalSorter(_graph()).prepare()
    except graphlib.CycleError as cycle:
        pytest.fail(f"an import loop: {' -> '.join(cycle.args[1])}")


@pytest.mark.parametrize("layer", DOMAIN)
def test_a_domain_package_imports_no_dagster_and_nothing_above_it(layer: str) -> None:
    for name, edges in _graph().items():
        if _package(name) != layer:
            continue
        above = {*DOMAIN[DOMAIN.index(layer) + 1 :], *ORCHESTRATION}
        wrong = sorted(e for e in edges if _package(e) in above)
        assert not wrong, f"{name} imports {wrong} (layers: {' < '.join(DOMAIN)} < the orchestration)"
        dagster = [m for m in _imports(_modules()[name]) if m.split(".")[0] in ("dagster", "dagster_pipes")]
        assert not dagster, f"{name} imports {dagster}: the domain code knows no Dagster"


def test_nothing_imports_a_private_dagster_module_or_the_research() -> None:
    for folder in ("keepoff_dagster", "tests", "bench", "research", "deploy"):
        for path in (ROOT / folder).rglob("*.py"):
            private = [m for m in _imports(path) if m.startswith("dagster._")]
            assert not private, f"{path.relative_to(ROOT)} imports {private}: Dagster's private API"
    for name, path in _modules().items():
        outside = [m for m in _imports(path) if m.split(".")[0] in ("study", "lakes", "local_cluster", "research")]
        assert not outside, f"{name} imports {outside}: the package imports no research and no dev tooling"


# What only some steps need: every process that loads the graph (each step of the multiprocess executor, the UI's code
# server, `dagster asset materialize`) would pay for it at start; the steps that need it import it where they use it.
STEP_ONLY = ("torch", "mlflow", "matplotlib", "filterpy", "sklearn")
STEP_ONLY += ("scipy.fft", "scipy.signal", "scipy.stats", "scipy.interpolate")


def test_loading_the_graph_imports_nothing_only_some_steps_need() -> None:
    """The one rule of what loads with the graph (a fresh process: nothing imported before it)."""
    import subprocess
    import sys

    probe = f"import sys, keepoff_dagster.definitions; print(sorted(m for m in {STEP_ONLY!r} if m in sys.modules))"
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "[]", f"loading the graph imports {done.stdout.strip()}: import them in the step's body"
