"""Imports run one way: sim never imports torch, viser or the app; only app imports viser;
nn never imports sim; data never imports torch or viser; nothing but the CLI imports the CLI;
no relative imports; no import cycles between ndst_app's modules; viser's private API is used
only in app/viser_hooks.py.

The checks are functions of a package tree (`check_tree`), so the tests below also plant a
violation in a copy of the package and see it reported.
"""

from __future__ import annotations

import ast
import shutil
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "ndst_app"
CLI = ("ndst_app.cli",)  # the CLI's modules are ndst_app.cli and ndst_app.cli_*

RULES = {
    "sim": {"torch", "viser", "ndst_app.app", "ndst_app.nn", "ndst_app.drivers", "ndst_app.data"},
    "nn": {"viser", "pybullet", "ndst_app.sim", "ndst_app.app", "ndst_app.drivers"},
    "data": {"torch", "viser", "pybullet", "ndst_app.sim", "ndst_app.nn", "ndst_app.app"},
    "analysis": {"torch", "viser", "pybullet", "ndst_app.app"},
    "drivers": {"viser", "ndst_app.app"},
    "interop": {"torch", "viser", "pybullet", "ndst_app.app", "ndst_app.nn"},
    "workflows": {"viser", "pybullet", "ndst_app.app"},
    "reproduce": {"viser", "pybullet", "ndst_app.app"},
    "": {"viser"},  # top-level modules (cli, config, types, ...) except app
}


# Function-level imports count too (a lazy import only hides a cycle); imports for type
# checking only do not. Known cycles allowed by name: none.
LAZY_CYCLE_EDGES: set[tuple[str, str]] = set()


def module_name(root: Path, path: Path) -> str:
    parts = list(path.relative_to(root.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports_of(source: str, module: str, is_package: bool) -> list[tuple[str, int, bool]]:
    """(imported module, line, relative?) for every import in `source`, relative ones
    resolved against `module`. `from a import b` yields a.b as well as a (b may be a module)."""
    out: list[tuple[str, int, bool]] = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno, False) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".")
                base = base if is_package else base[:-1]
                base = base[: len(base) - (node.level - 1)]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            out.append((name, node.lineno, bool(node.level)))
            out += [(f"{name}.{a.name}", node.lineno, bool(node.level)) for a in node.names]
    return out


def type_only_lines(source: str) -> set[int]:
    """Lines of the imports under `if TYPE_CHECKING:`: they never run, so they make no cycle
    (the banned-import rules still apply to them)."""
    lines: set[int] = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            for sub in node.body:
                for inner in ast.walk(sub):
                    if isinstance(inner, ast.Import | ast.ImportFrom):
                        lines.add(inner.lineno)
    return lines


# viser's private API: modules named viser._*, and the attributes the app's hooks reach into.
# Only app/viser_hooks.py may use them, so that a viser upgrade has one file to check.
VISER_HOOKS = "app/viser_hooks.py"
PRIVATE_VISER_ATTRS = {"_websock_connection", "_impl"}


def private_viser_uses(source: str) -> list[tuple[int, str]]:
    """(line, what) for every use of viser's private API in `source`."""
    out: list[tuple[int, str]] = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names if a.name.startswith("viser._")]
        elif isinstance(node, ast.ImportFrom) and not node.level:
            mod = node.module or ""
            if mod.startswith("viser._"):
                out.append((node.lineno, mod))
            elif mod == "viser":
                names = [f"viser.{a.name}" for a in node.names if a.name.startswith("_")]
                out += [(node.lineno, n) for n in names]
        elif isinstance(node, ast.Attribute):
            if node.attr in PRIVATE_VISER_ATTRS:
                out.append((node.lineno, f".{node.attr}"))
            elif (
                isinstance(node.value, ast.Name)
                and node.value.id == "viser"
                and node.attr.startswith("_")
            ):
                out.append((node.lineno, f"viser.{node.attr}"))
    return out


def _banned(name: str, banned: set[str]) -> str | None:
    return next((b for b in banned if name == b or name.startswith(b + ".")), None)


def _is_cli(module: str) -> bool:
    return module == "ndst_app.cli" or module.startswith("ndst_app.cli_")


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of the import graph as [a, b, ..., a], or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return path[path.index(nxt) :] + [nxt]
            if nxt not in state and (found := visit(nxt)) is not None:
                return found
        path.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)) is not None:
            return found
    return None


def check_tree(root: Path) -> list[str]:
    """Every rule broken by the package at `root` (a folder named like the package), one
    line each: banned imports per part, imports of the CLI, relative imports and one import
    cycle among the modules."""
    problems: list[str] = []
    files = sorted(root.rglob("*.py"))
    modules = {module_name(root, f): f for f in files}
    graph: dict[str, set[str]] = {}
    for module, f in modules.items():
        source = f.read_text(encoding="utf-8")
        rel = f.relative_to(root)
        part = rel.parts[0] if len(rel.parts) > 1 else ""
        for name, line, relative in imports_of(source, module, f.name == "__init__.py"):
            where = f"{rel}:{line}"
            if relative:
                problems.append(f"{where}: relative import of {name} (import ndst_app.… instead)")
            if part in RULES and part != "app" and (b := _banned(name, RULES[part])):
                problems.append(f"{where}: {part or 'top level'} must not import {b} ({name})")
            if part != "app" and _banned(name, {"viser"}):
                problems.append(f"{where}: only app imports viser ({name})")
            if _banned(name, {"pybullet"}) and str(rel) != "sim/render.py":
                problems.append(f"{where}: only sim/render.py imports pybullet")
            if _is_cli(name) and not _is_cli(module):
                problems.append(f"{where}: {module} imports the CLI ({name}); call a workflow")
        if str(rel) != VISER_HOOKS:
            for line, what in private_viser_uses(source):
                problems.append(f"{rel}:{line}: viser's private {what} only in {VISER_HOOKS}")
        type_only = type_only_lines(source)
        for name, line, _ in imports_of(source, module, f.name == "__init__.py"):
            if line in type_only:
                continue
            if name in modules and name != module and (module, name) not in LAZY_CYCLE_EDGES:
                graph.setdefault(module, set()).add(name)
    cycle = find_cycle(graph)
    if cycle is not None:
        problems.append("import cycle: " + " -> ".join(cycle))
    return problems


def test_the_package_keeps_its_import_rules():
    problems = check_tree(PKG)
    assert not problems, "\n".join(problems)


def _copy(tmp_path: Path) -> Path:
    copy = tmp_path / "ndst_app"
    shutil.copytree(PKG, copy, ignore=shutil.ignore_patterns("__pycache__"))
    return copy


def test_a_reproduce_module_importing_the_cli_fails(tmp_path):
    copy = _copy(tmp_path)
    target = copy / "reproduce" / "report.py"
    target.write_text(target.read_text() + "\nfrom ndst_app import cli\n")
    problems = check_tree(copy)
    assert any("reproduce/report.py" in p and "imports the CLI" in p for p in problems), problems


def test_a_planted_cycle_fails(tmp_path):
    copy = _copy(tmp_path)
    (copy / "planted_a.py").write_text("import ndst_app.planted_b\n")
    (copy / "planted_b.py").write_text("from ndst_app import planted_a\n")
    problems = check_tree(copy)
    assert "import cycle: ndst_app.planted_a -> ndst_app.planted_b -> ndst_app.planted_a" in (
        problems
    ), problems


def test_a_relative_import_fails_and_is_resolved(tmp_path):
    copy = _copy(tmp_path)
    target = copy / "sim" / "vehicle.py"
    target.write_text(target.read_text() + "\nfrom ..nn import bdm\n")
    problems = check_tree(copy)
    assert any("sim/vehicle.py" in p and "relative import of ndst_app.nn" in p for p in problems)
    assert any("sim/vehicle.py" in p and "must not import ndst_app.nn" in p for p in problems)


def test_private_viser_use_outside_the_hooks_fails(tmp_path):
    copy = _copy(tmp_path)
    target = copy / "app" / "scene.py"
    target.write_text(
        target.read_text()
        + "\nfrom viser import _messages\nimport viser._gui_handles\n"
        + "def _planted(client, handle):\n"
        + "    return client._websock_connection, handle._impl.uuid, viser._scene_api\n"
    )
    problems = [p for p in check_tree(copy) if p.startswith("app/scene.py")]
    for what in ("viser._messages", "viser._gui_handles", "._websock_connection", "._impl"):
        assert any(f"viser's private {what} only in" in p for p in problems), (what, problems)
    assert any("viser's private viser._scene_api only in" in p for p in problems), problems
