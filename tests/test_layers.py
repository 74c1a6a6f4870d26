"""The house's layering: ``envs`` < ``moec_jax`` < ``experiments``, ``benchmarks``; inside
``moec_jax`` the sub-packages are layered too (infra < core < nets < rl < scripted < control <
adapt).  Checked on the sources with ``ast`` (every import, also those inside functions), with a
cycle check over the module graph, and importing ``envs`` / ``moec_jax`` must not start XLA."""
from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("envs", "moec_jax", "experiments", "benchmarks")
# A package may import from those of the same or a lower rank.
RANK = {"envs": 0, "moec_jax": 1, "experiments": 2, "benchmarks": 2}
SUB_RANK = {"infra": 0, "core": 1, "nets": 2, "rl": 3, "scripted": 4, "control": 5, "adapt": 6}


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def _sources() -> dict[str, Path]:
    return {_module_name(p): p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")}


def _imports(path: Path, module: str) -> list[tuple[str, int]]:
    """Every module an import statement in ``path`` names (ours only), with its line."""
    tree = ast.parse(path.read_text(), str(path))
    is_pkg = path.name == "__init__.py"
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative import
                base = module.split(".")
                base = base[: len(base) - node.level + (1 if is_pkg else 0)]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            # `from pkg import module` depends on pkg.module; `from mod import name` on mod.
            out += [((name, f"{name}.{a.name}"), node.lineno) for a in node.names]
    return [(n, line) for n, line in out if (n if isinstance(n, str) else n[0]).split(".")[0] in PACKAGES]


def _resolve(name, modules: dict) -> str | None:
    if isinstance(name, tuple):  # (from-module, from-module.name)
        return name[1] if name[1] in modules else _resolve(name[0], modules)
    while name and name not in modules:
        name = name.rpartition(".")[0]
    return name or None


def _graph() -> dict[str, set[str]]:
    mods = _sources()
    graph = {}
    for mod, path in mods.items():
        graph[mod] = {r for n, _ in _imports(path, mod) if (r := _resolve(n, mods)) and r != mod}
    return graph


def _layer_violation(src: str, dst: str) -> str | None:
    a, b = src.split("."), dst.split(".")
    if RANK[b[0]] > RANK[a[0]] or (RANK[a[0]] == RANK[b[0]] == 2 and a[0] != b[0] and a[0] == "experiments"):
        return f"{src} imports {dst} (a higher layer)"
    if a[0] == b[0] == "moec_jax" and len(a) > 1 and len(b) > 1 and a[1] in SUB_RANK and b[1] in SUB_RANK:
        if SUB_RANK[b[1]] > SUB_RANK[a[1]]:
            return f"{src} imports {dst} (moec_jax.{b[1]} sits above moec_jax.{a[1]})"
    return None


def test_imports_only_point_down():
    mods = _sources()
    bad = []
    for mod, path in mods.items():
        for name, line in _imports(path, mod):
            dst = _resolve(name, mods)
            if dst and dst != mod and (v := _layer_violation(mod, dst)):
                bad.append(f"{path.relative_to(ROOT)}:{line}: {v}")
    assert not bad, "\n".join(sorted(set(bad)))


def test_no_import_cycles():
    graph = _graph()
    state, stack, cycles = {}, [], []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for n in sorted(graph.get(m, ())):
            if state.get(n) == 1:
                cycles.append(" -> ".join(stack[stack.index(n):] + [n]))
            elif n not in state:
                visit(n)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)
    assert not cycles, "\n".join(cycles)


def test_the_checker_sees_a_violation():
    """The rule itself: an upward import is reported (so the tests above can fail)."""
    assert _layer_violation("envs.env", "moec_jax.core.memory")
    assert _layer_violation("moec_jax.core.memory", "experiments.run")
    assert _layer_violation("moec_jax.core.growth", "moec_jax.control.controller")
    assert _layer_violation("experiments.run", "benchmarks.common")
    assert _layer_violation("moec_jax.adapt.pipeline", "moec_jax.core.memory") is None
    assert _imports(ROOT / "experiments" / "run.py", "experiments.run")


@pytest.mark.parametrize("package", ["envs", "moec_jax"])
def test_import_does_no_device_work(package):
    """In a fresh interpreter, importing the package and every sub-module starts no XLA backend."""
    code = f"""
import importlib, pkgutil
from jax._src import xla_bridge as xb
m = importlib.import_module({package!r})
names = [i.name for i in pkgutil.walk_packages(m.__path__, {package!r} + '.')]
for n in names:
    importlib.import_module(n)
    assert not xb._backends, 'XLA backend started by importing ' + n
print('ok', len(names))
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode == 0 and r.stdout.strip().splitlines()[-1].startswith("ok"), r.stdout + r.stderr


def _private_uses(path: Path) -> list[str]:
    """Private names (``_x``, not dunders) of our modules that ``path`` imports or reads as an attribute of
    a module of ours it imported (``from experiments.seeds import _load``; ``report._p``)."""
    tree = ast.parse(path.read_text(), str(path))
    private = lambda n: n.startswith("_") and not n.startswith("__")  # noqa: E731
    ours, out = set(), []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and not node.level and (node.module or "").split(".")[0] in PACKAGES:
            for a in node.names:
                if private(a.name):
                    out.append(f"{node.lineno}: from {node.module} import {a.name}")
                ours.add(a.asname or a.name)
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] in PACKAGES:
                    ours.add(a.asname or a.name.split(".")[0])
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and private(node.attr):
            base = node.value
            while isinstance(base, ast.Attribute):
                base = base.value
            if isinstance(base, ast.Name) and base.id in ours:
                out.append(f"{node.lineno}: {ast.unparse(node)}")
    return out


def test_no_private_name_crosses_a_module():
    """What one module needs of another is public: no ``_name`` of ours is imported or reached elsewhere."""
    bad = [f"{p.relative_to(ROOT)}:{u}" for p in _sources().values() for u in _private_uses(p)]
    assert not bad, "\n".join(bad)


def test_the_private_name_checker_sees_a_use(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("from experiments.seeds import _load, load\nfrom experiments import report\n"
                 "import moec_jax.core.memory as mem\nx = report._p(1) + mem._helper + report.fmt_p(2)\n")
    assert sorted(u.split(": ")[1] for u in _private_uses(f)) == [
        "from experiments.seeds import _load", "mem._helper", "report._p"]
