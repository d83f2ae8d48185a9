"""The package's parts import one way: no cycle between them, counting the imports inside
functions, and no part reaches into another's private names."""

from __future__ import annotations

import ast
from pathlib import Path

import ahs

PKG = Path(ahs.__file__).parent


def _modules() -> dict[str, Path]:
    out = {}
    for f in PKG.rglob("*.py"):
        rel = f.relative_to(PKG.parent).with_suffix("")
        out[".".join(rel.parts).removesuffix(".__init__")] = f
    return out


def _part(module: str) -> str:
    """``ahs.fit.lm`` -> ``fit``; ``ahs`` (the package itself) -> ``ahs``."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "ahs"


def _imports(mods: dict[str, Path]):
    """(importing module, imported module, imported name or None) for every import of ahs."""
    for mod, f in mods.items():
        pkg = mod if f.name == "__init__.py" else mod.rsplit(".", 1)[0]
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.Import):
                for a in node.names:
                    if a.name.startswith("ahs"):
                        yield mod, a.name, None
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = pkg.split(".")[: len(pkg.split(".")) - node.level + 1]
                    base = ".".join(up + ([base] if base else []))
                if base.startswith("ahs"):
                    for a in node.names:
                        full = f"{base}.{a.name}"
                        yield mod, (full if full in mods else base), a.name


def test_the_parts_of_the_package_form_no_import_cycle():
    mods = _modules()
    edges: dict[str, set[str]] = {}
    for a, b, _ in _imports(mods):
        pa, pb = _part(a), _part(b)
        if pa != pb and pa != "ahs":  # the package's lazy API may import anything
            edges.setdefault(pa, set()).add(pb)

    def reach(start: str) -> set[str]:
        seen, todo = set(), [start]
        while todo:
            for n in edges.get(todo.pop(), ()):
                if n not in seen:
                    seen.add(n)
                    todo.append(n)
        return seen

    cycles = sorted(p for p in edges if p in reach(p))
    assert not cycles, {p: sorted(edges[p]) for p in cycles}
    # The bottom layers stay at the bottom.
    assert reach("imaging") <= {"errors", "resources"}
    assert reach("io") <= {"errors", "resources", "imaging", "version"}
    assert "ahs" not in reach("model") | reach("io") | reach("fit")


def test_no_part_imports_another_parts_private_names():
    mods = _modules()
    bad = [(a, b, n) for a, b, n in _imports(mods)
           if n and n.startswith("_") and not n.startswith("__") and _part(a) != _part(b)]
    for mod, f in mods.items():  # module._name across parts
        aliases = {}
        tree = ast.parse(f.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("ahs"):
                aliases.update({a.asname or a.name: f"{node.module}.{a.name}" for a in node.names})
            elif isinstance(node, ast.Import):
                aliases.update({a.asname or a.name: a.name for a in node.names if a.name.startswith("ahs")})
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
                    and node.attr.startswith("_") and not node.attr.startswith("__")):
                target = aliases.get(node.value.id)
                if target in mods and _part(target) != _part(mod):
                    bad.append((mod, target, node.attr))
    assert not bad, bad
