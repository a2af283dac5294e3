"""The packages point one way: ``limt_lerobot`` (the method) imports none of the project's other packages;
the LeRobot plugin (``policies/``) and ``dataset_tools`` import only the method. Every import counts, also
the ones inside functions and ``importlib.import_module("...")`` with a literal name."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE_DIRS = {
    "limt_lerobot": "limt_lerobot",
    "lerobot_policy_limt": "policies/lerobot_policy_limt",
    "dataset_tools": "dataset_tools",
    "bench": "bench",
}
ALLOWED = {  # package -> the project's packages it may import
    "limt_lerobot": set(),
    "lerobot_policy_limt": {"limt_lerobot"},
    "dataset_tools": {"limt_lerobot"},
}


def imported_names(tree: ast.AST) -> list[tuple[int, str]]:
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.append((node.lineno, node.module))
        elif (
            isinstance(node, ast.Call)
            and getattr(node.func, "attr", getattr(node.func, "id", None)) in ("import_module", "__import__")
            and node.args
            and isinstance(node.args[0], ast.Constant)
            and isinstance(node.args[0].value, str)
        ):
            out.append((node.lineno, node.args[0].value))
    return out


def forbidden_imports(package: str) -> list[str]:
    others = set(PACKAGE_DIRS) - {package} - ALLOWED[package]
    bad = []
    for path in sorted((ROOT / PACKAGE_DIRS[package]).rglob("*.py")):
        for line, name in imported_names(ast.parse(path.read_text(), str(path))):
            if name.split(".")[0] in others:
                bad.append(f"{path.relative_to(ROOT)}:{line} imports {name}")
    return bad


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_imports_point_one_way(package):
    assert not forbidden_imports(package), "\n".join(forbidden_imports(package))


def test_the_walk_sees_imports_inside_functions(tmp_path):
    tree = ast.parse(
        "def f():\n    from lerobot_policy_limt.modeling_limt import LIMTPolicy\n"
        "    importlib.import_module('dataset_tools.cli')\n"
    )
    assert [n for _, n in imported_names(tree)] == ["lerobot_policy_limt.modeling_limt", "dataset_tools.cli"]


def test_every_project_policy_lives_in_the_plugin():
    plugin = ROOT / PACKAGE_DIRS["lerobot_policy_limt"]
    for name in ("limt", "mtsac", "mbrl_st", "lcbc"):
        for kind in ("configuration", "modeling", "processor"):
            assert (plugin / f"{kind}_{name}.py").is_file(), f"{kind}_{name}.py missing from {plugin}"
    stray = [
        str(p.relative_to(ROOT))
        for p in (ROOT / "limt_lerobot").rglob("*.py")
        if p.name.startswith(("configuration_", "modeling_", "processor_"))
    ]
    assert not stray, f"LeRobot policy modules outside the plugin: {stray}"
