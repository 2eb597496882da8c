"""The package's import graph has no circles (issue #26 §5).

The graph is read statically (``ast``) from every module of ``retinatorch``: module-level imports and imports inside
functions both count (a lazy import is still a dependency), those under ``if TYPE_CHECKING:`` do not (annotations
only). ``from pkg import name`` is an edge to the submodule ``pkg.name`` when there is one, else to ``pkg``.
"""

import ast
from pathlib import Path

import retinatorch

ROOT = Path(retinatorch.__file__).parent

#: The one edge that is not a dependency: ``retinatorch.spectral.__getattr__`` forwards four names that moved to
#: colorimetry (deprecated, with a DeprecationWarning; removed with them in 0.3). Nothing in spectral uses them.
DEPRECATED_FORWARDS = {("retinatorch.spectral", "retinatorch.colorimetry")}


def _modules() -> dict:
    out = {}
    for path in ROOT.rglob("*.py"):
        parts = path.relative_to(ROOT.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = path
    return out


def _is_type_checking(node) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _imports(name: str, path: Path, modules: dict) -> set:
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    edges = set()

    def visit(node):
        if isinstance(node, ast.If) and _is_type_checking(node):
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.Import):
            edges.update(a.name for a in node.names if a.name.startswith("retinatorch"))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.startswith("retinatorch"):
                for a in node.names:
                    sub = f"{target}.{a.name}"
                    edges.add(sub if sub in modules else target)
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(ast.parse(path.read_text()))
    return {e for e in edges if e in modules and e != name}


def _graph() -> dict:
    modules = _modules()
    graph = {name: _imports(name, path, modules) for name, path in modules.items()}
    for a, b in DEPRECATED_FORWARDS:
        graph[a].discard(b)
    return graph


def _cycles(graph: dict) -> list:
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def strong(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                strong(w)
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

    for v in graph:
        if v not in index:
            strong(v)
    return out


def _drop_package_inits(graph: dict) -> dict:
    """Edges into a package's ``__init__`` from its own submodules are how Python imports a subpackage, not a design
    dependency; keep every other edge."""
    pkgs = {m for m in graph if (ROOT.parent / m.replace(".", "/") / "__init__.py").exists()}
    return {m: {e for e in es if not (e in pkgs and m.startswith(e + "."))} for m, es in graph.items()}


def test_the_reader_sees_a_known_edge():
    # the check can fail: colorimetry imports spectral (a real, wanted edge) and the reader must see it
    assert "retinatorch.spectral" in _graph()["retinatorch.colorimetry"]


def test_no_import_circles():
    cycles = _cycles(_drop_package_inits(_graph()))
    assert cycles == [], f"import circles: {cycles}"


def test_the_deprecated_forward_warns_and_works():
    import warnings

    import pytest

    from retinatorch import colorimetry, spectral

    with pytest.warns(DeprecationWarning, match=r"retinatorch\.colorimetry"):
        f = spectral.luminance_cd_m2
    assert f is colorimetry.luminance_cd_m2
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert spectral.wavelengths_nm is not None  # the module's own names do not warn
