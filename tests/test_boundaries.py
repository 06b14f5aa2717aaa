"""Dependencies point one way, each folder standing only on the ones below it (:data:`LAYERS`):
``msgs_schema`` (the contract) <- ``cav_core`` (the pure agent core) <- ``sim_bridge`` and
``cav_nodes`` <- ``viz`` <- ``stack`` and ``bags`` <- ``training`` <- ``experiments`` <-
``bench``; no import cycle anywhere, and no import of the project's own modules inside a function
unless a comment on it says why.

Two kinds of check:

- runtime, in a fresh interpreter per module (``sys.executable -c``): what importing a module
  pulls into ``sys.modules``, transitive imports included. The pure agent core and the pure half
  of the contract must load without ROS, SUMO or torch;
- static, with :mod:`ast` over the packages' source files: which packages each file imports
  anywhere (module level, inside functions, ``importlib.import_module("...")``), so a lazy import
  that the runtime check cannot see is caught as well.
"""

from __future__ import annotations

import ast
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

ROS = (
    "rclpy",
    "rosidl_runtime_py",
    "builtin_interfaces",
    "diagnostic_msgs",
    "geometry_msgs",
    "nav_msgs",
    "rosgraph_msgs",
    "sensor_msgs",
    "std_msgs",
    "visualization_msgs",
)
SUMO = ("libsumo", "traci", "sumolib")
TORCH = ("torch",)
UPPER_LAYERS = ("sim_bridge", "cav_nodes", "training", "viz", "stack", "bags", "experiments",
                "bench")
"""The project's packages above the pure core and the contract."""
LAYERS: dict[str, frozenset[str]] = {
    "msgs_schema": frozenset(),
    "cav_core": frozenset({"msgs_schema"}),
    "sim_bridge": frozenset({"msgs_schema", "cav_core"}),
    "cav_nodes": frozenset({"msgs_schema", "cav_core"}),
    "viz": frozenset({"msgs_schema", "cav_core", "sim_bridge"}),
    "stack": frozenset({"msgs_schema", "cav_core", "sim_bridge", "cav_nodes", "viz"}),
    "bags": frozenset({"msgs_schema", "cav_core", "sim_bridge", "viz"}),
    "training": frozenset({"msgs_schema", "cav_core", "sim_bridge", "cav_nodes", "bags"}),
    "experiments": frozenset({"msgs_schema", "cav_core", "sim_bridge", "cav_nodes", "bags",
                              "training", "stack"}),
    "bench": frozenset({"msgs_schema", "cav_core", "sim_bridge", "cav_nodes", "bags",
                        "training"}),
}
"""What each folder may import of the project: a vehicle (``cav_nodes``) needs no simulator; the
road side (``sim_bridge``) no agent network; the launcher (``stack``) no trainer; the trainer no
experiment, launcher or benchmark; the experiments the launcher's run set-up
(``stack.run_setup``, shared with ``cav-launch``); nothing imports the benchmarks or the
experiments except what sits above them."""

MSGS_SCHEMA_ROS_MODULES = frozenset({"codec", "ros_types"})
"""The only modules of ``msgs_schema`` that build ROS messages (everything else is pure)."""


def _modules(package: str) -> list[str]:
    folder = ROOT / package
    names = [package]
    names += sorted(
        f"{package}.{path.stem}" for path in folder.glob("*.py") if path.stem != "__init__"
    )
    return names


CAV_CORE_MODULES = _modules("cav_core")
MSGS_SCHEMA_PURE_MODULES = [
    m for m in _modules("msgs_schema") if m.rpartition(".")[2] not in MSGS_SCHEMA_ROS_MODULES
]


_PROBE = """
import importlib, json, os, sys

root, module, watched = sys.argv[1], sys.argv[2], set(sys.argv[3].split(","))
first_importer = {}


class Probe:
    \"\"\"Records, for each watched top-level package, the project file line that imported it
    first (the innermost frame of the stack in the repository's own sources, not in the
    virtual environment); finds nothing itself.\"\"\"

    def find_spec(self, fullname, path=None, target=None):
        top = fullname.partition(".")[0]
        if top in watched and top not in first_importer:
            frame = sys._getframe(1)
            while frame is not None:
                name = frame.f_code.co_filename
                ours = name.startswith(root + os.sep) and "site-packages" not in name
                if ours and not name.startswith(os.path.join(root, top) + os.sep):
                    first_importer[top] = f"{os.path.relpath(name, root)}:{frame.f_lineno}"
                    break
                frame = frame.f_back
        return None


sys.meta_path.insert(0, Probe())
importlib.import_module(module)
print(json.dumps({"modules": sorted(sys.modules), "importers": first_importer}))
"""


def _loaded_after_import(module: str, watched: tuple[str, ...]) -> tuple[list[str], dict]:
    """Names in ``sys.modules`` after importing ``module`` in a fresh interpreter, and for each
    ``watched`` package that got loaded, where in the project it was first imported."""
    result = subprocess.run(
        [sys.executable, "-c", _PROBE, str(ROOT), module, ",".join(watched)],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )
    assert result.returncode == 0, f"importing {module} failed:\n{result.stderr}"
    report = json.loads(result.stdout.strip().splitlines()[-1])
    return report["modules"], report["importers"]


def _check_pulls_in_none(module: str, forbidden: tuple[str, ...]) -> list[str]:
    loaded, importers = _loaded_after_import(module, forbidden)
    assert module in loaded
    bad = _top_packages(loaded, forbidden)
    where = ", ".join(f"{p} first imported at {importers.get(p, '?')}" for p in bad)
    assert not bad, f"importing {module} pulls in {bad} ({where})"
    return loaded


def _offenders(loaded: list[str], forbidden: tuple[str, ...]) -> list[str]:
    return sorted(
        name for name in loaded if any(name == f or name.startswith(f + ".") for f in forbidden)
    )


def _top_packages(loaded: list[str], forbidden: tuple[str, ...]) -> list[str]:
    return sorted({name.split(".")[0] for name in _offenders(loaded, forbidden)})


@pytest.mark.parametrize("module", CAV_CORE_MODULES)
def test_cav_core_pulls_in_no_ros_sumo_torch_or_upper_layer(module: str) -> None:
    _check_pulls_in_none(module, (*ROS, *SUMO, *TORCH, *UPPER_LAYERS))


@pytest.mark.parametrize("module", MSGS_SCHEMA_PURE_MODULES)
def test_pure_msgs_schema_pulls_in_no_ros_sumo_torch_or_upper_layer(module: str) -> None:
    _check_pulls_in_none(module, (*ROS, *SUMO, *TORCH, *UPPER_LAYERS, "cav_core"))


def test_the_cav_node_loads_without_the_simulator_or_the_trainer() -> None:
    """What a vehicle process loads: ROS and torch yes, SUMO and the upper layers no."""
    loaded = _check_pulls_in_none("cav_nodes.cav_node", (*SUMO, "sim_bridge", "training"))
    assert "rclpy" in loaded  # the check sees the node's real imports


def test_the_named_pure_contract_modules_are_checked() -> None:
    """The modules the decoders and the core rely on are among the runtime-checked ones (a
    rename must not silently drop them from the check)."""
    for module in ("msgs_schema", "msgs_schema.records", "msgs_schema.topics",
                   "msgs_schema.actions", "msgs_schema.observation"):
        assert module in MSGS_SCHEMA_PURE_MODULES
    for module in ("cav_core", "cav_core.masks", "cav_core.observe", "cav_core.fallback",
                   "cav_core.spec", "cav_core.shield", "cav_core.kinematics"):
        assert module in CAV_CORE_MODULES


# ---------------------------------------------------------------------- static (ast) checks


def _imported_modules(path: Path) -> list[tuple[int, str]]:
    """``(line, module)`` for every import in ``path``: ``import a.b``, ``from a.b import c``
    (as ``a.b`` and ``a.b.c``), relative imports resolved against the file's package, and
    ``importlib.import_module``/``__import__`` calls with a constant name."""
    package = path.parent.name
    tree = ast.parse(path.read_text(), filename=str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level == 1:  # ``from . import x`` / ``from .mod import x``: this package
                base = f"{package}.{base}" if base else package
            elif node.level > 1:  # above a top-level package: kept visibly relative
                base = "." * node.level + base
            found.append((node.lineno, base))
            found += [(node.lineno, f"{base}.{alias.name}") for alias in node.names]
        elif isinstance(node, ast.Call) and node.args:
            func = node.func
            name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", "")
            first = node.args[0]
            if name in ("import_module", "__import__") and isinstance(first, ast.Constant):
                found.append((node.lineno, str(first.value)))
    return found


def _violations(package: str, forbidden: tuple[str, ...], skip: frozenset[str] = frozenset()):
    files = sorted((ROOT / package).glob("*.py"))
    assert files, f"no source files in {package}/"
    out = []
    for path in files:
        if path.name in skip:
            continue
        for line, module in _imported_modules(path):
            if any(module == f or module.startswith(f + ".") for f in forbidden):
                out.append(f"{package}/{path.name}:{line} imports {module}")
    return sorted(set(out))


def test_the_import_scanner_sees_every_kind_of_import(tmp_path: Path) -> None:
    """The scanner itself can fail: it finds each form of import of a forbidden package."""
    package = tmp_path / "pkg"
    package.mkdir()
    (package / "mod.py").write_text(
        "import os\n"
        "import sim_bridge.env\n"
        "from training import train\n"
        "def lazy():\n"
        "    from sim_bridge.config import EnvConfig\n"
        "    import importlib\n"
        "    return importlib.import_module('experiments.evaluate')\n"
        "from . import sibling\n"
    )
    modules = [m for _, m in _imported_modules(package / "mod.py")]
    assert "sim_bridge.env" in modules and "training" in modules
    assert "sim_bridge.config" in modules and "experiments.evaluate" in modules
    assert "pkg.sibling" in modules and "os" in modules


def test_cav_nodes_import_nothing_from_sim_bridge_or_training() -> None:
    """A vehicle runs ``cav_nodes``: it must not need the simulator side or the trainer."""
    bad = _violations("cav_nodes", ("sim_bridge", "training", "stack", "bags", "experiments"))
    assert not bad, "cav_nodes must not depend on sim_bridge or training:\n" + "\n".join(bad)


def test_cav_node_itself_imports_nothing_from_sim_bridge_or_training() -> None:
    """The CAV node's own source, named on its own (it is not covered by any exception)."""
    path = ROOT / "cav_nodes" / "cav_node.py"
    bad = [
        f"cav_nodes/cav_node.py:{line} imports {module}"
        for line, module in _imported_modules(path)
        if module.split(".")[0] in ("sim_bridge", "training")
    ]
    assert not bad, "\n".join(bad)


def test_cav_core_and_msgs_schema_import_no_upper_layer() -> None:
    bad = _violations("cav_core", UPPER_LAYERS)
    bad += _violations("msgs_schema", (*UPPER_LAYERS, "cav_core"))
    assert not bad, "the core and the contract must not import the layers above:\n" + "\n".join(
        bad
    )


def test_cav_core_sources_import_no_ros_sumo_or_torch_anywhere() -> None:
    """Static twin of the runtime check: not even a lazy import inside a function."""
    bad = _violations("cav_core", ROS + SUMO + TORCH)
    assert not bad, "cav_core must stay pure:\n" + "\n".join(bad)


def test_pure_msgs_schema_sources_import_no_ros_sumo_or_torch_anywhere() -> None:
    skip = frozenset(f"{name}.py" for name in MSGS_SCHEMA_ROS_MODULES)
    bad = _violations("msgs_schema", ROS + SUMO + TORCH, skip)
    assert not bad, "the pure contract modules must stay pure:\n" + "\n".join(bad)


def test_sim_bridge_imports_neither_cav_nodes_nor_training() -> None:
    bad = _violations("sim_bridge", ("cav_nodes", "training"))
    assert not bad, "sim_bridge must not depend on cav_nodes or training:\n" + "\n".join(bad)


@pytest.mark.parametrize("package", sorted(LAYERS))
def test_each_folder_imports_only_the_folders_below_it(package: str) -> None:
    others = tuple(p for p in LAYERS if p != package and p not in LAYERS[package])
    bad = _violations(package, others)
    assert not bad, f"{package} may import only {sorted(LAYERS[package])}:\n" + "\n".join(bad)


def test_every_project_folder_has_a_rule() -> None:
    folders = {p.parent.name for p in ROOT.glob("*/__init__.py")} - {"tests"}
    assert folders == set(LAYERS), folders ^ set(LAYERS)


def _project_modules() -> dict[str, Path]:
    return {(f"{path.parent.name}.{path.stem}" if path.stem != "__init__" else path.parent.name):
            path for package in LAYERS for path in sorted((ROOT / package).glob("*.py"))}


def _module_graph() -> dict[str, set[str]]:
    """Each project module and the project modules it imports anywhere (``from pkg import mod``
    counts as importing ``pkg.mod`` when that is a module)."""
    modules = _project_modules()
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        found = set()
        for _, imported in _imported_modules(path):
            while imported and imported not in modules:
                imported = imported.rpartition(".")[0]
            if imported and imported != name:
                found.add(imported)
        graph[name] = found
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for nxt in graph.get(node, ()):
            if nxt not in index:
                visit(nxt)
                low[node] = min(low[node], low[nxt])
            elif nxt in on_stack:
                low[node] = min(low[node], index[nxt])
        if low[node] == index[node]:
            component = []
            while True:
                top = stack.pop()
                on_stack.discard(top)
                component.append(top)
                if top == node:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return found


def test_the_cycle_finder_finds_a_cycle() -> None:
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycle_among_the_project_modules() -> None:
    """Not even through an import inside a function (the static scan sees those too)."""
    graph = _module_graph()
    assert "training.train" in graph and "training.on_policy" in graph["training.train"]
    assert not _cycles(graph), _cycles(graph)


def _function_level_project_imports(path: Path) -> list[tuple[int, str, bool]]:
    """``(line, module, explained)`` for each import of a project module inside a function;
    ``explained``: a comment on the import's line or the line above says why."""
    source = path.read_text()
    lines = source.splitlines()
    tree = ast.parse(source)
    out = []
    for func in ast.walk(tree):
        if not isinstance(func, (ast.FunctionDef, ast.AsyncFunctionDef)):
            continue
        for node in ast.walk(func):
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module]
            elif isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            else:
                continue
            for name in names:
                if name.split(".")[0] in LAYERS:
                    here, above = lines[node.lineno - 1], lines[node.lineno - 2]
                    explained = "#" in here or above.strip().startswith("#")
                    out.append((node.lineno, name, explained))
    return out


def test_project_modules_are_imported_at_module_level_unless_a_comment_says_why() -> None:
    bad = [f"{path.relative_to(ROOT)}:{line} imports {module} inside a function"
           for path in _project_modules().values()
           for line, module, explained in _function_level_project_imports(path)
           if not explained]
    assert not bad, "\n".join(bad)


def test_the_function_level_scanner_sees_an_unexplained_import(tmp_path: Path) -> None:
    (tmp_path / "mod.py").write_text(
        "def f():\n    from training import train\n"
        "def g():\n    # lazy: only with --ray\n    from training import collect\n")
    found = _function_level_project_imports(tmp_path / "mod.py")
    assert found == [(2, "training", False), (5, "training", True)]


@pytest.mark.parametrize("module", ["sim_bridge.cav_spec", "stack.run_setup"])
def test_the_spec_and_the_run_set_up_load_without_libsumo(module: str) -> None:
    """Whoever needs only the spec of a configuration (the trainer reading bags, the launcher,
    the evaluation tools' set-up) builds it without loading the simulator."""
    _check_pulls_in_none(module, SUMO)


_DENSITY_LITERAL = re.compile(
    r"(density\w*\s*(:\s*float\s*)?=\s*150(\.0)?\b)|(--density.*default=150)|"
    r"(\{150(\.0)?:)|(CollectorSpec\(150)|(\"density\",\s*150)")


def test_the_default_density_is_written_once() -> None:
    """The default demand (150 veh/h/lane) is one constant,
    :data:`cav_core.layout.DEFAULT_DENSITY_VEH_H_LANE`; every default that means it imports it
    (a second literal drifts the day the default changes)."""
    found = []
    for path in sorted(ROOT.glob("*/**/*.py")):
        rel = path.relative_to(ROOT)
        if rel.parts[0] in (".venv", "tests") or rel == Path("cav_core/layout.py"):
            continue
        for number, line in enumerate(path.read_text().splitlines(), 1):
            if _DENSITY_LITERAL.search(line):
                found.append(f"{rel}:{number}: {line.strip()}")
    assert not found, "the default density written again:\n" + "\n".join(found)
