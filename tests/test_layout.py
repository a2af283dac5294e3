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


def module_graph(package_dir: str) -> dict[str, set[str]]:
    """Module -> the package's modules it imports, at the top or inside functions (``from pkg import sub`` counts
    as importing ``pkg.sub`` when that is a module, else ``pkg``)."""
    root = ROOT / package_dir
    mods = {}
    for path in root.rglob("*.py"):
        name = ".".join(path.relative_to(ROOT).with_suffix("").parts)
        mods[name.removesuffix(".__init__")] = path

    def resolve(name: str) -> str | None:
        parts = name.split(".")
        for i in range(len(parts), 0, -1):
            if ".".join(parts[:i]) in mods:
                return ".".join(parts[:i])
        return None

    graph: dict[str, set[str]] = {m: set() for m in mods}
    for mod, path in mods.items():
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets = [resolve(a.name) for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                targets = [resolve(f"{node.module}.{a.name}") for a in node.names]
            else:
                continue
            graph[mod] |= {t for t in targets if t and t != mod}
    return graph


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_import_cycle_inside_the_method_not_even_through_a_function():
    """Inside ``limt_lerobot`` the arrows point one way too: no two modules import each other, directly or
    around a loop, counting the imports inside functions (a function-local import must not hide an upward
    arrow). ``imagination`` lives in ``models/``, whose parts use it."""
    assert not import_cycles(module_graph("limt_lerobot")), import_cycles(module_graph("limt_lerobot"))
    assert not (ROOT / "limt_lerobot" / "imagination.py").exists()


def test_the_cycle_finder_finds_a_loop_through_a_function():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert import_cycles(graph) == [["a", "b", "c"]]


# The method's packages, bottom up: each imports only the ones below it (leaf utilities at the bottom, the
# commands at the top). A new package gets a place here, or this test names it.
LAYERS = (
    ("io", "safe_pickle"),
    ("tasks",),
    ("data",),
    ("models",),
    ("envs",),
    ("factory",),
    ("evaluation",),
    ("online",),
    ("runs",),
    ("cli", "console"),
)


def upward_imports(graph: dict[str, set[str]]) -> list[str]:
    rank = {name: i for i, layer in enumerate(LAYERS) for name in layer}

    def part(module: str) -> str | None:
        parts = module.split(".")
        return parts[1] if len(parts) > 1 else None

    bad = []
    for mod, targets in sorted(graph.items()):
        src = part(mod)
        if src is None:
            continue
        if src not in rank:
            bad.append(f"{mod}: package {src!r} has no place in LAYERS")
            continue
        for t in sorted(targets):
            dst = part(t)
            if dst is not None and dst != src and rank.get(dst, -1) > rank[src]:
                bad.append(f"{mod} imports {t}, a layer above it")
    return bad


def test_the_method_is_layered_bottom_up():
    """tasks (the domain) < data < models < envs < factory < evaluation < online < runs < the commands, counting
    the imports inside functions."""
    assert not upward_imports(module_graph("limt_lerobot")), "\n".join(
        upward_imports(module_graph("limt_lerobot"))
    )


def test_the_layer_check_sees_an_upward_import():
    graph = {
        "limt_lerobot.tasks.registry": {"limt_lerobot.online.trainer"},
        "limt_lerobot.online.trainer": set(),
    }
    assert upward_imports(graph) == [
        "limt_lerobot.tasks.registry imports limt_lerobot.online.trainer, a layer above it"
    ]


def test_every_package_is_installed():
    """pyproject's package list names every package of the method (an install that is not editable would miss
    one that is not listed)."""
    import tomllib

    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    packages = {
        ".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "limt_lerobot").rglob("__init__.py")
    }
    assert packages <= listed, sorted(packages - listed)


def _imported_symbols(path: Path) -> set[str]:
    """Every name a module imports (``from m import a`` gives ``a``; ``import m.n`` gives ``m.n``), also in functions."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            out |= {a.name for a in node.names}
    return out


def test_the_policies_see_only_batches():
    """The plugin's policies read no dataset: the one module that opens lerobot-train's training dataset is the
    preprocessor step ``dataset_windows.py`` (windows from memory, stored flags); a policy gets what it passes on."""
    readers = {"LeRobotDataset", "FrameMemory", "ImitateFlags", "read_columns", "load_meta"}
    plugin = ROOT / "policies" / "lerobot_policy_limt"
    offenders = [
        f"{path.name}: {sorted(_imported_symbols(path) & readers)}"
        for path in sorted(plugin.glob("*.py"))
        if path.name != "dataset_windows.py" and _imported_symbols(path) & readers
    ]
    assert not offenders, offenders
    assert {"LeRobotDataset", "FrameMemory", "ImitateFlags"} <= _imported_symbols(
        plugin / "dataset_windows.py"
    )
