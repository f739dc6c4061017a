"""Imports run one way: ``studies`` -> ``jaxdenoise`` -> ``tracer`` (DESIGN.md, "Layers").

The module import graph of jaxdenoise/, tracer/ and studies/ is read with ``ast`` (imports
inside functions included: a lazy import closes a circle as surely as a top-level one) and
checked: the tracer imports neither jaxdenoise nor JAX, nothing in jaxdenoise or tracer
imports studies, there is no import circle between files, and no private name (``_x``) of one
module is imported or used by another.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("jaxdenoise", "tracer", "studies")



def _modules() -> dict[str, Path]:
    """Dotted module name -> file, for every .py file of the three packages."""
    out = {}
    for pkg in PACKAGES:
        for f in sorted((ROOT / pkg).rglob("*.py")):
            parts = f.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            out[name] = f
    return out


MODULES = _modules()


def _tree(name: str) -> ast.Module:
    return ast.parse(MODULES[name].read_text(), str(MODULES[name]))


def _package(name: str) -> str:
    """The package a module's relative imports start from."""
    return name if MODULES[name].name == "__init__.py" else name.rpartition(".")[0]


def _from_target(name: str, node: ast.ImportFrom) -> str:
    """The module a ``from ... import`` in module ``name`` reads from (relative resolved)."""
    if not node.level:
        return node.module
    base = _package(name).split(".")
    base = base[:len(base) - node.level + 1]
    return ".".join(base + ([node.module] if node.module else []))


def _imports(name: str):
    """(imported module, names taken from it or None, line) for every import in module
    ``name``; ``from X import y`` where X.y is a module counts as an import of X.y."""
    for node in ast.walk(_tree(name)):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, None, node.lineno
        elif isinstance(node, ast.ImportFrom):
            target, taken = _from_target(name, node), []
            for alias in node.names:
                sub = f"{target}.{alias.name}"
                if sub in MODULES:
                    yield sub, None, node.lineno
                else:
                    taken.append(alias.name)
            if taken:
                yield target, taken, node.lineno


def _private_attributes(name: str):
    """(module, attribute, line) for every ``m._x`` where ``m`` is a name that an import in
    module ``name`` binds to a project module."""
    tree, bound = _tree(name), {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            bound.update({a.asname: a.name for a in node.names if a.asname and a.name in MODULES})
        elif isinstance(node, ast.ImportFrom):
            target = _from_target(name, node)
            bound.update({a.asname or a.name: f"{target}.{a.name}" for a in node.names
                          if f"{target}.{a.name}" in MODULES})
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and _is_private(node.attr):
            chain, value = [], node.value  # m.sub._x: the module m.sub
            while isinstance(value, ast.Attribute):
                chain.insert(0, value.attr)
                value = value.value
            if isinstance(value, ast.Name) and value.id in bound:
                module = ".".join([bound[value.id]] + chain)
                if module in MODULES:
                    yield module, node.attr, node.lineno


def _is_private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _graph() -> dict[str, set[str]]:
    """module -> the project modules it imports."""
    return {m: {t for t, _, _ in _imports(m) if t in MODULES and t != m} for m in MODULES}


def _circles(graph: dict[str, set[str]]) -> list[set[str]]:
    """Strongly connected components of more than one module (Tarjan, iterative)."""
    index, low, on, stack, out, counter = {}, {}, set(), [], [], [0]
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter[0]
        counter[0] += 1
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is None:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = set()
                    while True:
                        u = stack.pop()
                        on.discard(u)
                        comp.add(u)
                        if u == v:
                            break
                    if len(comp) > 1:
                        out.append(comp)
            elif w not in index:
                index[w] = low[w] = counter[0]
                counter[0] += 1
                stack.append(w)
                on.add(w)
                work.append((w, iter(sorted(graph[w]))))
            elif w in on:
                low[v] = min(low[v], index[w])
    return out


def _top(module: str) -> str:
    return module.split(".")[0]


def test_the_graph_sees_the_packages():
    graph = _graph()
    assert {"tracer", "tracer.render", "jaxdenoise.frame", "studies.common"} <= set(graph)
    assert "tracer.exr" in graph["jaxdenoise.frame"]  # an absolute import is resolved
    assert "tracer.scene" in graph["tracer.render"]  # a relative one too


def test_tracer_imports_neither_jaxdenoise_nor_jax():
    bad = [f"{m}:{line} imports {t}" for m in MODULES if _top(m) == "tracer"
           for t, _, line in _imports(m)
           if _top(t) in ("jaxdenoise", "studies") or _top(t).startswith("jax")]
    assert not bad, "\n".join(bad)


def _loads_none_of(imports: str, packages: tuple[str, ...]) -> None:
    code = (f"import sys; import {imports}; bad = sorted(m for m in sys.modules "
            f"if m.split('.')[0] in {packages!r}); print(bad); raise SystemExit(1 if bad else 0)")
    run = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                         text=True, timeout=120)
    assert run.returncode == 0, run.stdout + run.stderr


def test_import_tracer_loads_no_jax():
    _loads_none_of("tracer", ("jax", "jaxlib", "jaxdenoise"))


def test_exr_io_and_frames_load_no_jax():
    _loads_none_of("jaxdenoise.io, jaxdenoise.frame", ("jax", "jaxlib"))


def test_importing_the_library_starts_no_jax_runtime():
    """No module creates arrays at import: a process that forks after its imports (the kill
    tests' server, a user's worker pool) must not hold XLA's threads, or its children hang."""
    names = sorted(m for m in MODULES if _top(m) == "jaxdenoise")
    code = ("import importlib; from jax._src import xla_bridge as xb\n"
            f"for m in {names!r}:\n"
            "    importlib.import_module(m)\n"
            "    assert not xb._backends, f'importing {m} started the JAX runtime'")
    run = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                         text=True, timeout=300)
    assert run.returncode == 0, run.stdout + run.stderr


def test_only_studies_import_studies():
    bad = [f"{m}:{line} imports {t}" for m in MODULES if _top(m) != "studies"
           for t, _, line in _imports(m) if _top(t) == "studies"]
    assert not bad, "\n".join(bad)


def test_no_import_circles_between_files():
    circles = list(_circles(_graph()))
    assert not circles, "import circles: " + "; ".join(" <-> ".join(sorted(c)) for c in circles)


def test_circle_detection_finds_a_circle():
    assert _circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [{"a", "b", "c"}]
    assert _circles({"a": {"b"}, "b": set()}) == []


def test_no_private_name_crosses_modules():
    bad = [f"{m}:{line} imports {n} from {t}" for m in MODULES
           for t, names, line in _imports(m) if t in MODULES and t != m
           for n in names or () if _is_private(n)]
    bad += [f"{m}:{line} uses {t}.{a}" for m in MODULES
            for t, a, line in _private_attributes(m)
            if t != m]
    assert not bad, "\n".join(bad)
