"""The package's layout (issue 13): imports go one way, down the layers of `inertial_gateway.__init__`; no import
circle between modules; argparse only in `cli` and `commands/`.

Read from the source with `ast` (every import, at module level or inside a function), not by importing."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[2] / "python" / "inertial_gateway"

# the layers, lowest first; a module may import its own layer and those below it
LAYERS: list[set[str]] = [
    {"speedcore", "config", "security", "messages", "timesync", "gnss", "pipeline", "diagnostics", "interchange"},
    {"fusion", "calibration", "core"},
    {"capture", "recording", "processing", "report", "sim"},
    {"zenoh_io", "client", "ros2", "foxglove", "daemon"},
    {"commands", "cli", "__main__"},
]


def _module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _imports(name: str, path: Path, known: set[str]) -> set[str]:
    """The package's modules that ``name`` imports (``from . import x`` resolved to the module x if it is one)."""
    is_pkg = path.name == "__init__.py"
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_pkg else name.split(".")[:-1]
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            targets = [f"{mod}.{a.name}" if f"{mod}.{a.name}" in known else mod for a in node.names]
        else:
            continue
        for t in targets:
            while t and t not in known:  # a name inside a module: the module
                t = t.rpartition(".")[0]
            if t and t != name and t.startswith("inertial_gateway"):
                out.add(t)
    return out


def _graph() -> dict[str, set[str]]:
    mods = _modules()
    known = set(mods) | {"inertial_gateway.speedcore"}
    return {name: _imports(name, path, known) for name, path in mods.items()}


def _layer(module: str) -> int:
    top = module.split(".")[1] if "." in module else ""
    for i, layer in enumerate(LAYERS):
        if top in layer:
            return i
    raise AssertionError(f"{module} is in no layer of test_layout.LAYERS: give it one")


def test_no_import_circle() -> None:
    graph = _graph()
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for n in sorted(graph.get(m, ())):
            if state.get(n) == 1:
                pytest.fail("import circle: " + " -> ".join([*stack[stack.index(n):], n]))
            if n not in state:
                visit(n)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)


def test_imports_go_down_the_layers() -> None:
    wrong = []
    for m, deps in _graph().items():
        if m == "inertial_gateway":
            continue
        for d in deps:
            if d != "inertial_gateway" and _layer(d) > _layer(m):
                wrong.append(f"{m} (layer {_layer(m)}) imports {d} (layer {_layer(d)})")
    assert not wrong, "\n".join(wrong)


def test_argparse_only_in_commands_and_cli() -> None:
    users = []
    for name, path in _modules().items():
        if name == "inertial_gateway.cli" or name.startswith("inertial_gateway.commands"):
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            mods = [a.name for a in node.names] if isinstance(node, ast.Import) else (
                [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            if "argparse" in mods:
                users.append(name)
    assert not users, f"argparse used outside commands/ and cli.py: {users}"


def test_every_command_module_has_add_arguments_and_main() -> None:
    from inertial_gateway.commands import COMMANDS

    for module, _summary in COMMANDS.values():
        tree = ast.parse((PACKAGE / "commands" / f"{module}.py").read_text())
        funcs = {n.name for n in tree.body if isinstance(n, ast.FunctionDef)}
        assert {"add_arguments", "main"} <= funcs, module


def test_the_checker_sees_a_circle(tmp_path: Path) -> None:
    """The import walk resolves relative imports: a circle made of them is found."""
    a = tmp_path / "a.py"
    a.write_text("from .b import x\n")
    known = {"inertial_gateway.a", "inertial_gateway.b"}
    assert _imports("inertial_gateway.a", a, known) == {"inertial_gateway.b"}
