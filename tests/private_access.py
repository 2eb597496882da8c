"""A source check for the rule "stages meet only through public interfaces" (issue #13)."""

import ast
import importlib
import inspect


def private_accesses(source: str, package: str) -> list:
    """Lines of ``source`` (a module of ``package``) that read another object's private member: ``x._name`` where
    ``x`` is not ``self``/``cls``/``super()``, ``getattr(x, "_name")``, or a relative import of a name that its
    module does not publish (``_checks``, the package's shared argument checks, is allowed)."""
    bad = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ImportFrom) and node.level > 0:
            module = importlib.import_module("." * node.level + (node.module or ""), package)
            for alias in node.names:
                obj = getattr(module, alias.name)
                if inspect.ismodule(obj):
                    if alias.name.startswith("_") and alias.name != "_checks":
                        bad.append(f"line {node.lineno}: imports private module {alias.name}")
                elif alias.name.startswith("_") or alias.name not in getattr(module, "__all__", [alias.name]):
                    bad.append(f"line {node.lineno}: imports {alias.name}, not public in {module.__name__}")
        if isinstance(node, ast.Attribute):
            name = node.attr
            if not name.startswith("_") or (name.startswith("__") and name.endswith("__")):
                continue
            v = node.value
            own = (isinstance(v, ast.Name) and v.id in ("self", "cls")) or (
                isinstance(v, ast.Call) and isinstance(v.func, ast.Name) and v.func.id == "super"
            )
            if not own:
                bad.append(f"line {node.lineno}: {ast.unparse(node)}")
        if (
            isinstance(node, ast.Call)
            and isinstance(node.func, ast.Name)
            and node.func.id in ("getattr", "hasattr")
            and len(node.args) > 1
            and isinstance(node.args[1], ast.Constant)
            and str(node.args[1].value).startswith("_")
        ):
            bad.append(f"line {node.lineno}: {ast.unparse(node)}")
    return bad
