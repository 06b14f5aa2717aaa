"""Dependencies point one way: ``training -> cav_nodes -> sim_bridge -> cav_core -> msgs_schema``.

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
UPPER_LAYERS = ("sim_bridge", "cav_nodes", "training", "viz")
"""The project's packages above the pure core and the contract."""

MSGS_SCHEMA_ROS_MODULES = frozenset({"codec", "ros_types"})
"""The only modules of ``msgs_schema`` that build ROS messages (everything else is pure)."""
CAV_NODES_LAUNCHER = "launch.py"
"""The launcher starts the bridge and is the one file of ``cav_nodes`` allowed to import
``sim_bridge`` (while it is still there: it is moving to a package of its own)."""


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
        "    return importlib.import_module('training.evaluate')\n"
        "from . import sibling\n"
    )
    modules = [m for _, m in _imported_modules(package / "mod.py")]
    assert "sim_bridge.env" in modules and "training" in modules
    assert "sim_bridge.config" in modules and "training.evaluate" in modules
    assert "pkg.sibling" in modules and "os" in modules


def test_cav_nodes_import_nothing_from_sim_bridge_or_training() -> None:
    """A vehicle runs ``cav_nodes``: it must not need the simulator side or the trainer. The
    launcher is the one exception, only while it still lives here."""
    launcher = ROOT / "cav_nodes" / CAV_NODES_LAUNCHER
    skip = frozenset({CAV_NODES_LAUNCHER}) if launcher.exists() else frozenset()
    bad = _violations("cav_nodes", ("sim_bridge", "training"), skip)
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
