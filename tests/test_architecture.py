"""The imports match docs/architecture.md: a module imports only modules above it in the note's table,
never another module's underscore names; every module is in the table and declares its public API."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PKG = ROOT / "grainforge"


def _modules() -> dict[str, Path]:
    out = {}
    for p in sorted(PKG.rglob("*.py")):
        parts = list(p.relative_to(PKG).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts) or "grainforge"] = p
    return out


def _order() -> list[str]:
    text = (ROOT / "docs" / "architecture.md").read_text()
    return re.findall(r"^\| `([\w.]+)` \|", text, flags=re.M)


def _imports(name: str, path: Path, modules) -> list[tuple[str, str, int]]:
    """(target module, imported name or '', line) of every grainforge import in the file."""
    pkg = name if path.name == "__init__.py" else name.rpartition(".")[0]
    pkg_parts = [p for p in pkg.split(".") if p and p != "grainforge"]
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg_parts[: len(pkg_parts) - (node.level - 1)] if node.level > 1 else pkg_parts
                target = ".".join(base + ([node.module] if node.module else []))
            elif node.module and node.module.split(".")[0] == "grainforge":
                target = ".".join(node.module.split(".")[1:])
            else:
                continue
            target = target or "grainforge"
            for a in node.names:
                sub = f"{target}.{a.name}" if target != "grainforge" else a.name
                out.append((sub, "", node.lineno) if sub in modules else (target, a.name, node.lineno))
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] == "grainforge":
                    out.append((".".join(a.name.split(".")[1:]) or "grainforge", "", node.lineno))
    return out


def _package_modules():
    return {k: v for k, v in _modules().items() if not k.startswith(("yade_scripts", "liggghts_templates"))}


def test_every_module_is_in_the_note():
    order = _order()
    mods = _package_modules()
    assert len(order) == len(set(order)), "a module is listed twice in docs/architecture.md"
    assert sorted(mods) == sorted(order), (
        f"docs/architecture.md's table and grainforge/ differ: missing from "
        f"the note {sorted(set(mods) - set(order))}, not in the package "
        f"{sorted(set(order) - set(mods))}"
    )


def test_imports_point_up_the_table_and_take_no_private_names():
    order = _order()
    rank = {m: i for i, m in enumerate(order)}
    mods = _package_modules()
    bad = []
    for name, path in mods.items():
        for target, imported, line in _imports(name, path, mods):
            where = f"{path.relative_to(ROOT)}:{line}"
            if target == name:
                continue
            if target not in rank:
                bad.append(f"{where} imports {target!r}, which is not in docs/architecture.md")
            elif rank[target] >= rank[name]:
                bad.append(f"{where}: {name} imports {target}, listed below it")
            if imported.startswith("_") and not imported.startswith("__"):
                bad.append(f"{where}: {name} takes {target}.{imported}, a private name")
    assert not bad, "\n".join(bad)


def test_the_checker_sees_a_bad_import(tmp_path):
    """The checker itself: a module importing one below it, and a private name, are both reported."""
    mods = {"errors": None, "settle": None, "scene": None}
    f = tmp_path / "errors.py"
    f.write_text("from .scene import plan\nfrom .settle import _scaled\n")
    got = _imports("errors", f, mods)
    assert ("scene", "plan", 1) in got and ("settle", "_scaled", 2) in got


def _public_functions(name):
    import importlib
    import inspect

    mod = importlib.import_module("grainforge" if name == "grainforge" else f"grainforge.{name}")
    for n in getattr(mod, "__all__", []):
        v = getattr(mod, n, None)
        if inspect.isfunction(v) and v.__module__ == mod.__name__:
            yield n, v
        elif inspect.isclass(v) and v.__module__ == mod.__name__:
            for m, f in vars(v).items():
                if inspect.isfunction(f) and not m.startswith("_"):
                    yield f"{n}.{m}", f


@pytest.mark.parametrize("name", sorted(_package_modules()))
def test_public_api_is_declared(name):
    import importlib

    mod = importlib.import_module("grainforge" if name == "grainforge" else f"grainforge.{name}")
    assert hasattr(mod, "__all__"), f"grainforge.{name} declares no __all__"
    missing = [n for n in mod.__all__ if not hasattr(mod, n)]
    assert not missing, f"grainforge.{name}.__all__ names what it lacks: {missing}"


@pytest.mark.parametrize("name", sorted(_package_modules()))
def test_public_functions_have_numpydoc_parameters_and_returns(name):
    """Every public function of the module's __all__ has a docstring; one that takes parameters has a
    numpydoc Parameters section naming each, one that returns something a Returns section. Public methods
    of its classes have a docstring."""
    import inspect

    bad = []
    for qual, f in _public_functions(name):
        doc = inspect.getdoc(f) or ""
        sig = inspect.signature(f)
        params = [p for p in sig.parameters.values() if p.name not in ("self", "cls")]
        if not doc:
            bad.append(f"{qual}: no docstring")
            continue
        if "." in qual:  # a method: a docstring is enough (its class documents the attributes)
            continue
        if params:
            if "Parameters\n----------" not in doc:
                bad.append(f"{qual}: no Parameters section")
            else:
                section = doc.split("Parameters\n----------", 1)[1]
                for p in params:
                    shown = {"*" + p.name, "**" + p.name, p.name}
                    if not any(re.search(rf"(^|[\s,]){re.escape(s)}([\s,:]|$)", section, re.M) for s in shown):
                        bad.append(f"{qual}: parameter {p.name} not documented")
        ret = sig.return_annotation
        returns_none = ret is None or ret == "None" or ret is inspect.Signature.empty and _returns_nothing(f)
        if not returns_none and not re.search(r"^(Returns\n-{7}|Yields\n-{5})", doc, re.M):
            bad.append(f"{qual}: no Returns section")
    assert not bad, "\n".join(bad)


def _returns_nothing(f) -> bool:
    """No ``return value`` statement in the function's own body."""
    import ast
    import inspect
    import textwrap

    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(f)))
    except (OSError, TypeError, SyntaxError):
        return False
    fn = tree.body[0]

    def walk(node):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda, ast.ClassDef)):
                continue
            if isinstance(child, ast.Return) and child.value is not None:
                return True
            if isinstance(child, (ast.Yield, ast.YieldFrom)):
                return True
            if walk(child):
                return True
        return False

    return not walk(fn)


def test_lazy_table_lists_every_user_module():
    import grainforge

    top = {n.split(".")[0] for n in _package_modules() if n != "grainforge"}
    assert top <= set(grainforge.__all__), f"grainforge.__all__ lacks {sorted(top - set(grainforge.__all__))}"


def test_every_package_ships_in_the_wheel():
    """Every folder of grainforge/ with an __init__.py is listed in pyproject.toml's packages (setuptools
    leaves out a package it is not told of, and the wheel would fail on its first import)."""
    import tomllib

    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {".".join(p.parent.relative_to(ROOT).parts) for p in PKG.rglob("__init__.py")}
    assert found <= listed, f"pyproject.toml's packages lack {sorted(found - listed)}"


def test_rooms_stay_small():
    """No module over 800 lines, no function over 100 lines, none over 10 parameters (an options object
    instead): the house's size limits, measured on the source."""
    big, long_, wide = [], [], []
    for path in sorted(PKG.rglob("*.py")):
        text = path.read_text()
        rel = path.relative_to(ROOT)
        if text.count("\n") > 800:
            big.append(f"{rel}: {text.count(chr(10))} lines")
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                a = node.args
                named = [x.arg for x in a.posonlyargs + a.args + a.kwonlyargs if x.arg not in ("self", "cls")]
                if node.end_lineno - node.lineno + 1 > 100:
                    long_.append(f"{rel}:{node.lineno} {node.name}: {node.end_lineno - node.lineno + 1} lines")
                if len(named) > 10:
                    wide.append(f"{rel}:{node.lineno} {node.name}: {len(named)} parameters")
    assert not (big or long_ or wide), "\n".join(big + long_ + wide)
