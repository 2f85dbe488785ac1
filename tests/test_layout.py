"""The package's layers: every module imports, no module imports a higher floor, and no imports go in a circle."""

from __future__ import annotations

import ast
import importlib
import pkgutil
from pathlib import Path

import pytest

import dynflowdrive

# lowest first; a module belongs to the floor of its longest matching prefix (README "Where things are")
LAYERS: tuple[tuple[str, ...], ...] = (
    ("dynflowdrive", "errors", "numpy_dispatch", "io", "geometry"),
    ("config", "compose", "data.sample"),
    ("flow", "losses", "selection"),
    ("metrics",),
    ("data",),
    ("model",),
    ("train",),
    ("evaluation",),
    ("viz",),
    ("experiments",),
    ("cli",),
)
ROOT = Path(dynflowdrive.__file__).parent


def modules() -> dict[str, Path]:
    """Every module of the package by dotted name, from the files on disk."""
    out = {}
    for path in ROOT.rglob("*.py"):
        parts = ("dynflowdrive", *path.relative_to(ROOT).with_suffix("").parts)
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def floor(name: str) -> int:
    """The layer index of a module."""
    short = name.removeprefix("dynflowdrive").removeprefix(".") or "dynflowdrive"
    best, level = "", None
    for index, prefixes in enumerate(LAYERS):
        for prefix in prefixes:
            if (short == prefix or short.startswith(prefix + ".")) and len(prefix) > len(best):
                best, level = prefix, index
    if level is None:
        raise AssertionError(f"{name} belongs to no layer; add it to LAYERS")
    return level


def imports(known: dict[str, Path]) -> dict[str, set[str]]:
    """The package modules each module imports, at the top or inside a function (lazy imports count)."""

    def resolve(target: str) -> str | None:
        while target not in known and "." in target:
            target = target.rsplit(".", 1)[0]
        return target if target in known else None

    graph: dict[str, set[str]] = {}
    for name, path in known.items():
        found = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").startswith("dynflowdrive"):
                targets = [node.module, *(f"{node.module}.{alias.name}" for alias in node.names)]
            elif isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names if alias.name.startswith("dynflowdrive")]
            else:
                continue
            found |= {module for module in map(resolve, targets) if module and module != name}
        graph[name] = found
    return graph


def test_every_module_imports():
    failed = []
    for info in pkgutil.walk_packages(dynflowdrive.__path__, "dynflowdrive."):
        try:
            importlib.import_module(info.name)
        except Exception as error:  # report them all at once
            failed.append(f"{info.name}: {error}")
    assert not failed


def test_no_module_imports_a_higher_floor():
    known = modules()
    upward = [f"{name} (floor {floor(name)}) imports {target} (floor {floor(target)})"
              for name, targets in imports(known).items() for target in sorted(targets)
              if floor(target) > floor(name)]
    assert not upward


def test_no_imports_go_in_a_circle():
    graph = imports(modules())
    state: dict[str, int] = {}  # 1 on the current path, 2 done
    cycles: list[list[str]] = []

    def visit(node: str, path: list[str]) -> None:
        state[node] = 1
        for target in sorted(graph[node]):
            if state.get(target) == 1:
                cycles.append(path[path.index(target):] + [target])
            elif target not in state:
                visit(target, [*path, target])
        state[node] = 2

    for name in sorted(graph):
        if name not in state:
            visit(name, [name])
    assert not cycles


@pytest.mark.parametrize("floor_zero", ["errors", "io.files", "io.outputs", "geometry.planar", "geometry.cameras"])
def test_the_floor_imports_nothing_but_the_errors_and_itself(floor_zero):
    package = "dynflowdrive." + floor_zero.split(".")[0]
    targets = imports(modules())[f"dynflowdrive.{floor_zero}"]
    assert {t for t in targets if t != "dynflowdrive.errors" and not t.startswith(package + ".")} == set()


def test_the_package_never_imports_the_lab():
    """research/ imports the package; no module of the package imports research/ (or results/)."""
    offending = []
    for name, path in modules().items():
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([node.module or ""] if isinstance(node, ast.ImportFrom)
                     else [alias.name for alias in node.names] if isinstance(node, ast.Import) else [])
            offending += [f"{name} imports {n}" for n in names if n.split(".")[0] in ("research", "results")]
    assert not offending


def test_the_configs_are_package_data_and_every_group_file_is_shipped():
    """Every YAML file under dynflowdrive/configs is matched by the package-data globs of pyproject.toml, so an
    installed package composes from any working directory."""
    import fnmatch
    import tomllib

    from dynflowdrive.compose import CONFIG_DIR, GROUPS

    project = tomllib.loads((ROOT.parents[1] / "pyproject.toml").read_text())
    globs = project["tool"]["setuptools"]["package-data"]["dynflowdrive"]
    files = [str(p.relative_to(ROOT)) for p in CONFIG_DIR.rglob("*.yaml")]
    assert len(files) > 50 and all((CONFIG_DIR / group).is_dir() for group in GROUPS)
    assert [f for f in files if not any(fnmatch.fnmatch(f, g) and f.count("/") == g.count("/") for g in globs)] == []
    assert not (ROOT.parents[1] / "configs").exists()  # one home for configs: the package
