"""Imports run one way: routing <- policies <- tools, and the generic trainer knows no LayerRoute.

Each package is imported in a fresh interpreter of its own (one per package, all of them
started at once by a module fixture, so they run side by side); the tests list the project
modules (and LeRobot) that came with it. The module graph is also read from the source (issue 22, must
show): every ``import`` / ``from`` statement anywhere in a module (lazy imports inside
functions and ``TYPE_CHECKING`` blocks included) is an edge, relative imports resolved and a
package's ``__init__`` a module of its own; the graph has no cycle. No module outside
``policies/`` compares policy types.
"""

from __future__ import annotations

import ast
import json
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

PROJECT = "lerobot_layerroute"
PACKAGE_DIR = Path(__file__).resolve().parents[1] / PROJECT
#: The neutral module of the multi-source batch contract: policies and training both import it.
BATCH_CONTRACT = f"{PROJECT}.batch_contract"


#: Every package a test below imports in a fresh interpreter.
IMPORTED = tuple(f"{PROJECT}.{name}" for name in ("routing", "diagnostics", "training", "envs", "policies"))


class FreshImports:
    """One fresh interpreter per package of :data:`IMPORTED`, all started at once (their output
    in files under ``directory``); :meth:`get` waits for one and gives the ``lerobot`` / project
    modules loaded after importing it."""

    def __init__(self, directory: Path) -> None:
        self.directory = directory
        self.procs: dict[str, subprocess.Popen] = {}
        self.results: dict[str, set[str]] = {}
        for module in IMPORTED:
            code = (
                f"import json, sys; import {module}; "
                "print(json.dumps(sorted(m for m in sys.modules if m.split('.')[0] in ('lerobot', 'lerobot_layerroute'))))"
            )
            with open(directory / f"{module}.out", "w") as out, open(directory / f"{module}.err", "w") as err:
                self.procs[module] = subprocess.Popen([sys.executable, "-c", code], stdout=out, stderr=err)

    def get(self, module: str) -> set[str]:
        if module not in self.results:
            proc = self.procs[module]
            proc.wait(timeout=300)
            stdout = (self.directory / f"{module}.out").read_text()
            if proc.returncode != 0:
                stderr = (self.directory / f"{module}.err").read_text()
                raise subprocess.CalledProcessError(proc.returncode, proc.args, stdout, stderr)
            self.results[module] = set(json.loads(stdout.strip().splitlines()[-1]))
        return self.results[module]

    def close(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait()


@pytest.fixture(scope="module")
def fresh_imports(tmp_path_factory) -> Iterator[FreshImports]:
    imports = FreshImports(tmp_path_factory.mktemp("fresh_imports"))
    try:
        yield imports
    finally:
        imports.close()


def _project_packages(modules: set[str]) -> set[str]:
    """Second-level project packages (``lerobot_layerroute.<name>``) among ``modules``."""
    return {m.split(".")[1] for m in modules if m.startswith(PROJECT + ".")}


@pytest.mark.parametrize(
    ("module", "allowed"),
    [
        ("lerobot_layerroute.routing", {"routing"}),
        ("lerobot_layerroute.diagnostics", {"diagnostics", "routing"}),
        ("lerobot_layerroute.training", {"training", "batch_contract"}),
        # envs is a tool: it checks checkpoints with the policies' feature comparison.
        ("lerobot_layerroute.envs", {"envs", "policies", "routing", "batch_contract"}),
    ],
)
def test_package_pulls_in_only_what_it_builds_on(fresh_imports, module, allowed):
    modules = fresh_imports.get(module)
    assert _project_packages(modules) <= allowed, sorted(m for m in modules if m.startswith(PROJECT + "."))


@pytest.mark.parametrize("module", ["lerobot_layerroute.routing", "lerobot_layerroute.diagnostics"])
def test_core_packages_need_no_lerobot(fresh_imports, module):
    assert not {m for m in fresh_imports.get(module) if m.split(".")[0] == "lerobot"}


def test_policies_build_on_routing_only(fresh_imports):
    packages = _project_packages(fresh_imports.get("lerobot_layerroute.policies"))
    assert packages <= {"policies", "routing", "batch_contract"}, packages


# -- the module graph from the source --------------------------------------------------------
def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE_DIR.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in sorted(PACKAGE_DIR.rglob("*.py"))}


def _resolve(module: str | None, level: int, current: str, is_package: bool) -> str:
    """The absolute name of ``from <level dots><module> import ...`` written in ``current``."""
    if level == 0:
        return module or ""
    base = current.split(".") if is_package else current.split(".")[:-1]
    base = base[: len(base) - (level - 1)]
    return ".".join([*base, *([module] if module else [])])


def _nearest_module(name: str, modules: dict[str, Path]) -> str | None:
    while name and name not in modules:
        name = name.rpartition(".")[0]
    return name or None


def _imports(path: Path, current: str, modules: dict[str, Path]) -> set[str]:
    """The project modules ``path`` imports, by any statement anywhere in it."""
    is_package = path.name == "__init__.py"
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = _resolve(node.module, node.level, current, is_package)
            # ``from pkg import sub``: the submodule where it is one, else the package itself
            names = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
        else:
            continue
        for name in names:
            if name.split(".")[0] == PROJECT and (target := _nearest_module(name, modules)) is not None:
                found.add(target)
    found.discard(current)
    return found


def module_graph() -> dict[str, set[str]]:
    """``{module: the project modules it imports}`` of every module of the package."""
    modules = _modules()
    return {name: _imports(path, name, modules) for name, path in modules.items()}


def _cycles(graph: dict[str, set[str]]) -> Iterator[list[str]]:
    """One cycle of each strongly connected component with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                components.append(sorted(component))

    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10 * len(graph) + 100))
    for v in sorted(graph):
        if v not in index:
            visit(v)
    for component in components:  # a shortest path back to the start, inside the component
        members, start = set(component), component[0]
        paths = {start: [start]}
        frontier = [start]
        while frontier and start not in {w for v in frontier for w in graph[v]}:
            nxt = []
            for v in frontier:
                for w in sorted(graph[v] & members):
                    if w not in paths:
                        paths[w] = [*paths[v], w]
                        nxt.append(w)
            frontier = nxt
        last = next(v for v in frontier if start in graph[v])
        yield [*paths[last], start]


def graph_summary(graph: dict[str, set[str]]) -> str:
    """Modules, edges, and the edges between second-level packages (the closing note)."""
    packages: dict[tuple[str, str], int] = {}
    for v, targets in graph.items():
        for w in targets:
            a, b = v.split(".")[1] if "." in v else "<root>", w.split(".")[1] if "." in w else "<root>"
            if a != b:
                packages[(a, b)] = packages.get((a, b), 0) + 1
    lines = [f"{len(graph)} modules, {sum(len(t) for t in graph.values())} import edges (lazy ones included)"]
    lines += [f"  {a} -> {b}: {n}" for (a, b), n in sorted(packages.items())]
    return "\n".join(lines)


def test_the_graph_reader_sees_lazy_and_relative_imports(tmp_path, monkeypatch):
    package = tmp_path / PROJECT
    (package / "sub").mkdir(parents=True)
    (package / "__init__.py").write_text("")
    (package / "sub" / "__init__.py").write_text("from . import a\n")
    (package / "sub" / "a.py").write_text("def f():\n    from ..b import g\n    return g\n")
    (package / "b.py").write_text("import lerobot_layerroute.sub.a as a\ndef g():\n    return a\n")
    monkeypatch.setattr(sys.modules[__name__], "PACKAGE_DIR", package)
    graph = module_graph()
    assert graph == {
        PROJECT: set(),
        f"{PROJECT}.b": {f"{PROJECT}.sub.a"},
        f"{PROJECT}.sub": {f"{PROJECT}.sub.a"},
        f"{PROJECT}.sub.a": {f"{PROJECT}.b"},
    }
    assert list(_cycles(graph)) == [[f"{PROJECT}.b", f"{PROJECT}.sub.a", f"{PROJECT}.b"]]


def test_no_import_cycles():
    graph = module_graph()
    print(graph_summary(graph))
    cycles = [" -> ".join(cycle) for cycle in _cycles(graph)]
    assert not cycles, "import cycles (lazy imports included):\n  " + "\n  ".join(cycles)


def test_batch_contract_is_neutral():
    """Policies and training may share the batch contract; it imports neither."""
    graph = module_graph()
    if BATCH_CONTRACT not in graph:
        pytest.skip(f"{BATCH_CONTRACT} does not exist yet")
    assert not {m for m in graph[BATCH_CONTRACT] if m.split(".")[1] in ("policies", "training")}


def test_the_generic_trainer_imports_no_policy():
    graph = module_graph()
    reached = {(v, w) for v, targets in graph.items() if v.startswith(f"{PROJECT}.training") for w in targets}
    assert not {(v, w) for v, w in reached if w.startswith(f"{PROJECT}.policies")}, sorted(reached)


# -- no policy-type branches outside policies/ -----------------------------------------------
POLICY_TYPES = ("pi05", "starvla", "pi05_layerroute", "starvla_layerroute")
POLICY_CLASS = re.compile(r"^(PI05|StarVLA)")


def _is_policy_type(node: ast.AST) -> bool:
    return isinstance(node, ast.Constant) and isinstance(node.value, str) and node.value in POLICY_TYPES


def _policy_type_branches(path: Path) -> Iterator[tuple[int, str]]:
    """``(line, code)`` of every comparison with a policy-type name, ``isinstance(x, PI05...)``
    and ``startswith("pi05")``-like tests in ``path``."""
    source = path.read_text()
    for node in ast.walk(ast.parse(source, filename=str(path))):
        if isinstance(node, ast.Compare):
            operands = [node.left, *node.comparators]
            if any(_is_policy_type(o) for o in operands) or any(
                isinstance(o, ast.Tuple | ast.List | ast.Set) and any(_is_policy_type(e) for e in o.elts)
                for o in operands
            ):
                yield node.lineno, ast.get_source_segment(source, node) or ""
        elif isinstance(node, ast.Call):
            func = node.func
            if isinstance(func, ast.Name) and func.id in ("isinstance", "issubclass") and len(node.args) == 2:
                classes = node.args[1].elts if isinstance(node.args[1], ast.Tuple) else [node.args[1]]
                names = [c.attr if isinstance(c, ast.Attribute) else getattr(c, "id", "") for c in classes]
                if any(POLICY_CLASS.match(n) for n in names):
                    yield node.lineno, ast.get_source_segment(source, node) or ""
            elif (
                isinstance(func, ast.Attribute)
                and func.attr in ("startswith", "endswith")
                and node.args
                and isinstance(node.args[0], ast.Constant)
                and isinstance(node.args[0].value, str)
                and node.args[0].value.removesuffix("_") in POLICY_TYPES
            ):
                yield node.lineno, ast.get_source_segment(source, node) or ""


def test_the_branch_finder_sees_each_form(tmp_path):
    path = tmp_path / "tool.py"
    path.write_text(
        "def f(cfg, policy, model):\n"
        "    if cfg.type == 'pi05_layerroute':\n"
        "        return 1\n"
        "    if policy in ('pi05', 'x'):\n"
        "        return 2\n"
        "    if isinstance(model, PI05LayerRoutePolicy):\n"
        "        return 3\n"
        "    if cfg.policy.startswith('starvla'):\n"
        "        return 4\n"
        "    return {'pi05_layerroute': 5}[cfg.type]\n"
    )
    assert [line for line, _ in _policy_type_branches(path)] == [2, 4, 6, 8]


def _tool_sources() -> list[Path]:
    """Every module of the package outside ``policies/``, and the programs under ``scripts/``."""
    package = [p for p in PACKAGE_DIR.rglob("*.py") if p.relative_to(PACKAGE_DIR).parts[0] != "policies"]
    return sorted([*package, *(PACKAGE_DIR.parent / "scripts").rglob("*.py")])


def test_no_policy_type_branches_outside_policies():
    found = [
        f"{path.relative_to(PACKAGE_DIR.parent)}:{line}: {code.splitlines()[0]}"
        for path in _tool_sources()
        for line, code in _policy_type_branches(path)
    ]
    assert not found, "policy-type branches outside policies/:\n  " + "\n  ".join(found)
