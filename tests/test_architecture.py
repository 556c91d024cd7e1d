"""Imports run one way: sim never imports torch, viser or the app; only app imports viser;
nn never imports sim; data never imports torch or viser."""

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "ndst_app"

RULES = {
    "sim": {"torch", "viser", "ndst_app.app", "ndst_app.nn", "ndst_app.drivers", "ndst_app.data"},
    "nn": {"viser", "pybullet", "ndst_app.sim", "ndst_app.app", "ndst_app.drivers"},
    "data": {"torch", "viser", "pybullet", "ndst_app.sim", "ndst_app.nn", "ndst_app.app"},
    "analysis": {"torch", "viser", "pybullet", "ndst_app.app"},
    "drivers": {"viser", "ndst_app.app"},
    "interop": {"torch", "viser", "pybullet", "ndst_app.app", "ndst_app.nn"},
    "workflows": {"viser", "ndst_app.app", "ndst_app.cli"},
    "": {"viser"},  # top-level modules (cli, config, types, ...) except app
}


def imported_modules(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


def files_of(part: str) -> list[Path]:
    if part:
        return sorted((PKG / part).rglob("*.py"))
    return sorted(PKG.glob("*.py"))


@pytest.mark.parametrize("part", sorted(RULES))
def test_import_direction(part):
    bad = []
    for f in files_of(part):
        for name in imported_modules(f):
            for banned in RULES[part]:
                if name == banned or name.startswith(banned + "."):
                    bad.append(f"{f.relative_to(PKG)} imports {name}")
    assert not bad, "\n".join(bad)


def test_only_app_imports_viser():
    offenders = [
        str(f.relative_to(PKG))
        for f in PKG.rglob("*.py")
        if "app" not in f.relative_to(PKG).parts[:1]
        and any(n == "viser" or n.startswith("viser.") for n in imported_modules(f))
    ]
    assert not offenders


def test_pybullet_only_in_the_renderer():
    users = {
        str(f.relative_to(PKG))
        for f in PKG.rglob("*.py")
        if any(n == "pybullet" or n.startswith("pybullet") for n in imported_modules(f))
    }
    assert users <= {"sim/render.py"}
