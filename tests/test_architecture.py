"""docs/architecture.md's import table is the code's: for every unit (a subpackage, or a
top-level module) the magicclay units it imports at load and those it imports only when a
function runs. Imports under `if TYPE_CHECKING:` (type hints) are not dependencies."""

from __future__ import annotations

import ast
import re
from collections import defaultdict
from pathlib import Path

from tests.conftest import REPO_ROOT

PACKAGE = REPO_ROOT / "magicclay"
BENCHMARKS = "bench"
# A package's own micro-benchmark (`<package>/bench.py`) belongs with the benchmarks: it may time
# what the package's layer must not import (the field's bench renders through `render`).
MICRO_BENCHMARK = "bench.py"
ROW = re.compile(r"^\| `([\w/.]+)` \|.*\| (.*) \| (.*) \|$")


def unit_of(path: Path) -> str:
    relative = path.relative_to(PACKAGE)
    if relative.name == MICRO_BENCHMARK:
        return BENCHMARKS
    return relative.parts[0] if len(relative.parts) > 1 else relative.stem


def _type_checking_nodes(tree: ast.Module) -> set[int]:
    hidden = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            hidden |= {id(child) for child in ast.walk(node)}
    return hidden


def code_imports() -> dict[str, tuple[set[str], set[str]]]:
    """unit -> (units imported at load, units imported only inside functions)."""
    found: dict[str, tuple[set[str], set[str]]] = defaultdict(lambda: (set(), set()))
    for path in PACKAGE.rglob("*.py"):
        tree = ast.parse(path.read_text())
        unit, top, hidden = unit_of(path), {id(node) for node in tree.body}, _type_checking_nodes(tree)
        for node in ast.walk(tree):
            if id(node) in hidden:
                continue
            modules = [node.module] if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module else []
            modules += [alias.name for alias in node.names] if isinstance(node, ast.Import) else []
            for module in modules:
                parts = module.split(".")
                if parts[0] != "magicclay" or len(parts) < 2:
                    continue
                target = unit_of(PACKAGE.joinpath(*parts[1:]).with_suffix(".py")) if len(parts) == 2 else parts[1]
                if target != unit:
                    found[unit][0 if id(node) in top else 1].add(target)
    return {unit: (at_load, lazy - at_load) for unit, (at_load, lazy) in found.items()}


def documented_imports() -> dict[str, tuple[set[str], set[str]]]:
    table = {}
    for line in (REPO_ROOT / "docs" / "architecture.md").read_text().splitlines():
        match = ROW.match(line)
        if match:
            name = match.group(1).removeprefix("magicclay/").removesuffix("/").removesuffix(".py")
            table[name] = tuple({word.strip("` ") for word in cell.split(",") if word.strip("`— ")} for cell in match.groups()[1:])
    return table


def test_the_import_table_matches_the_code():
    code, documented = code_imports(), documented_imports()
    assert set(code) <= set(documented), f"units missing from the table: {sorted(set(code) - set(documented))}"
    units = {unit_of(path) for path in PACKAGE.rglob("*.py")} - {"__init__"}  # the root's names load by name on first use
    for unit in units:
        at_load, lazy = code.get(unit, (set(), set()))
        assert documented.get(unit) == (at_load, lazy), f"{unit}: the code imports {sorted(at_load)} at load, {sorted(lazy)} when called"


def module_imports() -> dict[str, set[str]]:
    """module (dotted, `magicclay.x.y`) -> the magicclay modules it imports anywhere in it,
    `TYPE_CHECKING` blocks included."""
    paths = {".".join(("magicclay",) + path.relative_to(PACKAGE).with_suffix("").parts).removesuffix(".__init__"): path
             for path in PACKAGE.rglob("*.py")}
    found: dict[str, set[str]] = {}
    for name, path in paths.items():
        targets = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module and node.module.startswith("magicclay."):
                # `from magicclay.field import native` imports the module native, not the package.
                modules = {f"{node.module}.{alias.name}" for alias in node.names} & set(paths)
                targets |= modules or {node.module}
            elif isinstance(node, ast.Import):
                targets |= {alias.name for alias in node.names if alias.name.startswith("magicclay.")}
        found[name] = targets & set(paths) - {name}
    return found


def test_no_two_modules_import_each_other():
    """A lower module holds what two modules both need (usd.read and usd.shading, field.hashgrid
    and field.native were such pairs)."""
    imports = module_imports()
    pairs = sorted({tuple(sorted((a, b))) for a, targets in imports.items() for b in targets if a in imports.get(b, ())})
    assert not pairs, pairs
