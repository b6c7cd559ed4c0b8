"""Import cycles inside one package, from its source: ``python scripts/import_cycles.py lada``.

Every ``import`` and ``from ... import`` statement counts, at module level and inside functions
(a lazy import only hides a cycle from the interpreter). ``from pkg import name`` is an edge to
``pkg.name`` when that is a submodule, else to ``pkg``; importing a package is an edge to its
``__init__``. Relative imports are resolved against the importing module. The cycles are the
strongly connected components of more than one module (or a module importing itself), found by
Tarjan's algorithm. Prints each cycle and exits 1 if there is one, else prints
``no import cycle in N modules``.
"""

from __future__ import annotations

import argparse
import ast
import sys
from pathlib import Path


def module_names(root: Path) -> dict[str, Path]:
    """Dotted module name -> file for every ``.py`` under the package directory ``root``
    (a package's name maps to its ``__init__.py``)."""
    out = {}
    for f in sorted(root.rglob("*.py")):
        parts = list(f.relative_to(root.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = f
    return out


def _resolve(module: str, is_package: bool, level: int, target: str | None) -> str:
    """The absolute name ``from <level dots><target> import ...`` refers to inside ``module``."""
    if level == 0:
        return target or ""
    base = module.split(".")
    base = base if is_package else base[:-1]
    base = base[:len(base) - (level - 1)]
    return ".".join(base + ([target] if target else []))


def imports_of(module: str, path: Path, known: set[str]) -> set[str]:
    """The modules of ``known`` that ``module`` (its source at ``path``) imports."""
    tree = ast.parse(path.read_text(), filename=str(path))
    is_package = path.name == "__init__.py"
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = _resolve(module, is_package, node.level, node.module)
            for a in node.names:
                sub = f"{base}.{a.name}"
                out.add(sub if sub in known else base)
    return {m for m in out if m in known}


def graph(root: Path) -> dict[str, set[str]]:
    """Module -> the modules of the same package it imports."""
    files = module_names(root)
    known = set(files)
    return {m: imports_of(m, f, known) for m, f in files.items()}


def strongly_connected(g: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's strongly connected components of ``g`` (iterative), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    comps: list[list[str]] = []
    counter = 0
    for start in sorted(g):
        if start in index:
            continue
        work = [(start, iter(sorted(g[start])))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            v, children = work[-1]
            w = next(children, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(g[w]))))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                comps.append(sorted(comp))
    return comps


def cycles(g: dict[str, set[str]]) -> list[list[str]]:
    """The components that are cycles: more than one module, or one importing itself."""
    return sorted(c for c in strongly_connected(g) if len(c) > 1 or c[0] in g[c[0]])


def describe(g: dict[str, set[str]], comp: list[str]) -> str:
    """One cycle as its modules and, under each, the imports that stay inside the cycle."""
    inside = set(comp)
    lines = [f"import cycle of {len(comp)} modules:"]
    for m in comp:
        lines.append(f"  {m} -> {', '.join(sorted(g[m] & inside))}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("package", type=Path, help="package directory (with an __init__.py), e.g. lada")
    args = ap.parse_args(argv)
    root = args.package.resolve()
    if not (root / "__init__.py").is_file():
        ap.error(f"{args.package}: not a package directory")
    g = graph(root)
    found = cycles(g)
    for comp in found:
        print(describe(g, comp))
    if found:
        return 1
    print(f"no import cycle in {len(g)} modules")
    return 0


if __name__ == "__main__":
    sys.exit(main())
