"""The layers' rules (docs/architecture.md), held to the code:

- the layer picture's arrows are the code's imports (those into the base row left out);
- the import table is the code's: for every unit (a subpackage, or a top-level module) the
  magicclay units it imports at load and those it imports only when a function runs (imports
  under `if TYPE_CHECKING:` are left out of the table, and only there);
- no circles, between units or between modules, type-hint imports included;
- guidance sees renders and cameras: it imports only itself, `render.camera`, `settings`,
  `errors` and `atomic`;
- the CLI imports only `api`, `errors`, `threads` (and the root's `__version__`);
- one atomic-file module: nothing else renames a file into place or keeps a twin of its helpers;
- benchmarks live in `magicclay/bench/`, or beside the kernels they time as `<package>/bench.py`.
"""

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
            if modules == ["magicclay"]:  # `from magicclay import api` imports the unit api
                modules = [f"magicclay.{alias.name}" for alias in node.names if (PACKAGE / alias.name).exists()
                           or (PACKAGE / f"{alias.name}.py").exists()]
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


# The base row of docs/architecture.md's picture: any unit may import these, and they import only each other.
BASE = {"errors", "threads", "timing", "atomic", "settings"}
ARROW = re.compile(r"^\s*(\w+)(?:\[.*?\])?\s*(-->|-\.->)\s*(\w+)(?:\[.*?\])?\s*$")


def documented_arrows() -> set[tuple[str, str, bool]]:
    """(unit, unit it imports, at load) of every arrow of the picture (solid at load, dotted when called)."""
    text = (REPO_ROOT / "docs" / "architecture.md").read_text()
    picture = text.split("```mermaid\n", 1)[1].split("```", 1)[0]
    return {(m.group(1), m.group(3), m.group(2) == "-->") for line in picture.splitlines() if (m := ARROW.match(line))}


def test_the_layer_picture_has_the_codes_arrows():
    code = {(unit, target, at_load) for unit, (load, lazy) in code_imports().items()
            for at_load, targets in ((True, load), (False, lazy)) for target in targets}
    assert documented_arrows() == {arrow for arrow in code if arrow[1] not in BASE}
    assert not {arrow for arrow in code if arrow[0] in BASE and arrow[1] not in BASE}, "the base row imports only itself"


def module_imports() -> dict[str, set[str]]:
    """module (dotted, `magicclay.x.y`) -> the magicclay modules it imports anywhere in it,
    `TYPE_CHECKING` blocks included; `magicclay` itself is the root's `__init__`."""
    paths = _module_paths()
    return {name: _imported_modules(ast.parse(path.read_text()), set(paths)) - {name} for name, path in paths.items()}


def _module_paths() -> dict[str, Path]:
    return {".".join(("magicclay",) + path.relative_to(PACKAGE).with_suffix("").parts).removesuffix(".__init__"): path
            for path in PACKAGE.rglob("*.py")}


def _imported_modules(tree: ast.Module, known: set[str]) -> set[str]:
    targets = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module and node.module.split(".")[0] == "magicclay":
            # `from magicclay.field import native` imports the module native, not the package.
            modules = {f"{node.module}.{alias.name}" for alias in node.names} & known
            targets |= modules or {node.module}
        elif isinstance(node, ast.Import):
            targets |= {alias.name for alias in node.names if alias.name.split(".")[0] == "magicclay"}
    return targets & known


def _cycle(graph: dict[str, set[str]]) -> list[str]:
    """One circle of `graph` (its nodes in order, the first repeated last), or [] when there is none."""
    done, path = set(), []

    def visit(node: str) -> list[str]:
        if node in path:
            return path[path.index(node):] + [node]
        if node in done:
            return []
        path.append(node)
        for target in sorted(graph.get(node, ())):
            if found := visit(target):
                return found
        path.pop()
        done.add(node)
        return []

    for start in sorted(graph):
        if found := visit(start):
            return found
    return []


def test_no_module_imports_itself_through_others():
    """A lower module holds what two modules both need (usd.read and usd.shading, field.hashgrid
    and field.native were such pairs)."""
    assert not (found := _cycle(module_imports())), " -> ".join(found)


def test_no_unit_imports_itself_through_others():
    """Units form layers: guidance -> hybrid -> guidance was such a circle. Type-hint imports count."""
    units: dict[str, set[str]] = defaultdict(set)
    for module, targets in module_imports().items():
        for target in targets:
            source, sink = _unit_of_module(module), _unit_of_module(target)
            if source != sink and "__init__" not in (source, sink):
                units[source].add(sink)
    assert not (found := _cycle(units)), " -> ".join(found)


def _unit_of_module(module: str) -> str:
    return unit_of(_module_paths()[module]) if module != "magicclay" else "__init__"


GUIDANCE_MAY_IMPORT = ("magicclay.guidance", "magicclay.render.camera", "magicclay.settings", "magicclay.errors",
                       "magicclay.atomic")


def test_guidance_sees_only_renders_and_cameras():
    """Guidance never imports the loop, the USD boundary or the recipes that build it (`EditInput`,
    `EditPlan`, `EditConfig`), not even for type hints; the settings it shares with the loop live
    below both (`magicclay.settings`)."""
    found = {module: sorted(t for t in targets if not t.startswith(GUIDANCE_MAY_IMPORT))
             for module, targets in module_imports().items() if module.startswith("magicclay.guidance")}
    assert not {module: targets for module, targets in found.items() if targets}


# The CLI's only doors into the library; the root gives it its `__version__` and nothing else.
CLI_MAY_IMPORT = {"magicclay.api", "magicclay.errors", "magicclay.threads"}


def test_the_cli_sees_only_the_api():
    tree = ast.parse((PACKAGE / "cli.py").read_text())
    root_names = {alias.name for node in ast.walk(tree) if isinstance(node, ast.ImportFrom) and node.module == "magicclay"
                  for alias in node.names}
    modules = _imported_modules(tree, set(_module_paths())) - {"magicclay"}
    assert modules <= CLI_MAY_IMPORT and root_names <= {"__version__", "api", "errors", "threads"}, (modules, root_names)


ATOMIC = PACKAGE / "atomic.py"
# What renames a file into place (os.replace, Path.replace and the like) or makes a temporary file to
# rename; `tempfile.TemporaryDirectory` is scratch space that nothing is moved out of.
RENAMES = {"replace", "rename", "move", "mkstemp", "mkdtemp", "NamedTemporaryFile"}
ATOMIC_HELPERS = {"temporary_path", "temporary_folder", "move_into", "replace_file", "write_bytes"}


def test_one_module_writes_files_atomically():
    """Every file written whole goes through `magicclay.atomic`: no other module renames into place
    (a rename takes one argument, the target; `str.replace(old, new)` two, `datetime.replace` keywords)
    or defines a twin of its helpers."""
    found = []
    for path in sorted(set(PACKAGE.rglob("*.py")) - {ATOMIC}):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.name in ATOMIC_HELPERS:
                found.append(f"{path.relative_to(PACKAGE)}:{node.lineno} defines {node.name}")
            if isinstance(node, ast.Call) and _renames(node):
                found.append(f"{path.relative_to(PACKAGE)}:{node.lineno} {ast.unparse(node.func)}")
    assert not found, found


def _renames(call: ast.Call) -> bool:
    name = call.func.attr if isinstance(call.func, ast.Attribute) else getattr(call.func, "id", "")
    if name not in RENAMES:
        return False
    return name not in ("replace", "rename") or (len(call.args), len(call.keywords)) == (1, 0) or _names_os(call.func)


def _names_os(func: ast.expr) -> bool:
    return isinstance(func, ast.Attribute) and isinstance(func.value, ast.Name) and func.value.id == "os"


def test_benchmarks_live_in_the_bench_package():
    """A module that times something (its name says bench, or it has `run_benchmarks`) is in
    magicclay/bench/, or is one package's micro-benchmark beside its kernels (`<package>/bench.py`),
    and `magicclay-usd bench` runs every one of them."""
    from magicclay.bench import SUITES

    timing = {path for path in PACKAGE.rglob("*.py") if "bench" in path.stem or any(
        isinstance(node, ast.FunctionDef) and node.name == "run_benchmarks" for node in ast.parse(path.read_text()).body)}
    misplaced = [path for path in timing if unit_of(path) != BENCHMARKS or (path.name == MICRO_BENCHMARK and path.parent.parent != PACKAGE)]
    assert not misplaced, misplaced
    suites = {PACKAGE.joinpath(*module.split(".")[1:]).with_suffix(".py") for module in SUITES.values()}
    assert {path for path in timing if path.name != "__init__.py"} <= suites
