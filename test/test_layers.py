# SPDX-License-Identifier: BSD-3-Clause
"""The package's layers hold: each module imports only its own layer and those below, with no circles.

The layers, from the ground up (README.md, "Layout"): the shared names (``flexbase_control``,
``paths``, ``topics``); ``core`` (the mathematics: numpy, scipy, pinocchio, numba and filterpy
only); ``bag``; the simulated plant (``sim_bridge`` without its node); ``ros`` (the nodes); the sim
bridge's node and its pacing; ``study``; ``cli``, which nothing imports. Every import counts, also one inside a
function, since such an import ties two modules together as much as one at the top. No module
takes a private name (``_name``) from another.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("flexbase_control", "sim_bridge")
#: third-party packages the mathematics may use
CORE_THIRD_PARTY = {"numpy", "scipy", "pinocchio", "numba", "filterpy"}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _layer(module: str) -> int:
    """The layer of a module of the package (higher imports lower)."""
    if module in ("flexbase_control", "flexbase_control.paths", "flexbase_control.topics"):
        return 0
    for prefix, rank in (("flexbase_control.core", 1), ("flexbase_control.bag", 2), ("flexbase_control.ros", 4),
                         ("sim_bridge.node", 5), ("sim_bridge.pacing", 5), ("flexbase_control.study", 6),
                         ("flexbase_control.cli", 7)):
        if module == prefix or module.startswith(prefix + "."):
            return rank
    if module == "sim_bridge" or module.startswith("sim_bridge."):
        return 3
    raise AssertionError(f"{module}: in no layer; add it to the layers of this test and README.md")


MODULES = {_module_name(p): p for package in PACKAGES for p in sorted((ROOT / package).rglob("*.py"))}


def _imports(module: str) -> list[tuple[str, list[str], int]]:
    """(imported module, names taken from it, line) for every import statement of the module."""
    path = MODULES[module]
    tree = ast.parse(path.read_text(), str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(alias.name, [], node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: resolve against this module's package
                package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
                package = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1])
                base = f"{package}.{base}" if base else package
            names = [alias.name for alias in node.names]
            # "from package import submodule" imports the submodule
            submodules = [f"{base}.{name}" for name in names if f"{base}.{name}" in MODULES]
            found += [(sub, [], node.lineno) for sub in submodules]
            found.append((base, [n for n in names if f"{base}.{n}" not in MODULES], node.lineno))
    return found


def _internal(name: str) -> str | None:
    """The module of the package an import names (itself or its nearest package), or None."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


@pytest.mark.parametrize("module", sorted(MODULES))
def test_a_module_imports_only_its_own_layer_and_those_below(module):
    layer = _layer(module)
    for imported, _names, line in _imports(module):
        target = _internal(imported)
        if target is None:
            continue
        assert _layer(target) <= layer, (f"{MODULES[module].relative_to(ROOT)}:{line} imports {imported} from a "
                                         f"higher layer")
        assert not target.startswith("flexbase_control.cli") or module.startswith("flexbase_control.cli"), (
            f"{MODULES[module].relative_to(ROOT)}:{line}: nothing outside cli imports the command lines")


@pytest.mark.parametrize("module", sorted(m for m in MODULES if _layer(m) == 1))
def test_the_mathematics_uses_no_ros_and_only_its_numeric_libraries(module):
    for imported, _names, line in _imports(module):
        top = imported.split(".")[0]
        if top in PACKAGES:
            assert _layer(_internal(imported)) <= 1, f"{module}:{line} imports {imported}"
        else:
            assert top in sys.stdlib_module_names or top in CORE_THIRD_PARTY, f"{module}:{line} imports {imported}"


@pytest.mark.parametrize("module", sorted(MODULES))
def test_no_module_takes_a_private_name_from_another(module):
    for imported, names, line in _imports(module):
        if _internal(imported) not in (None, module):
            private = [n for n in names if n.startswith("_") and not n.startswith("__")]
            assert not private, f"{MODULES[module].relative_to(ROOT)}:{line} takes {private} from {imported}"


def test_there_is_no_import_circle():
    graph = {m: {t for name, _n, _l in _imports(m) if (t := _internal(name)) not in (None, m)} for m in MODULES}
    # a package's __init__ that hands on its submodules' names is not a circle with them
    for module, targets in graph.items():
        graph[module] = {t for t in targets if not module.startswith(t + ".")}
    state: dict[str, int] = {}
    path: list[str] = []

    def visit(module: str) -> None:
        state[module] = 1
        path.append(module)
        for target in sorted(graph[module]):
            if state.get(target) == 1:
                circle = [*path[path.index(target):], target]
                raise AssertionError("import circle: " + " -> ".join(circle))
            if target not in state:
                visit(target)
        path.pop()
        state[module] = 2

    for module in sorted(graph):
        if module not in state:
            visit(module)
