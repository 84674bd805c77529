"""The layer rule of docs/ARCHITECTURE.md, checked on the source.

Every module of placerec (``placerec/``, ``cli/`` installed as ``placerec.cli``, ``index/`` as
``placerec.index``) belongs to one layer; a module may import its own layer and the layers below, never
one above, and no set of modules may import each other in a circle. Imports inside functions count:
they are how the old tree hid its cycles. Private names (``_x``) stay inside their module.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# lowest first; a layer may import itself and anything to its left
LAYERS = ["core", "data", "models", "synth", "index", "inference", "training", "evaluation", "tracking",
          "sensors", "odometry", "apps", "cli"]
MAX_LINES = 60


def _modules() -> dict[str, Path]:
    mods = {}
    for base, pkg in (("placerec", "placerec"), ("cli", "placerec.cli"), ("index", "placerec.index")):
        for f in (ROOT / base).rglob("*.py"):
            parts = list(f.relative_to(ROOT / base).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            mods[".".join([pkg, *parts])] = f
    return mods


MODULES = _modules()
TREES = {m: ast.parse(f.read_text(encoding="utf-8")) for m, f in MODULES.items()}


def _layer(mod: str) -> str | None:
    parts = mod.split(".")
    return parts[1] if len(parts) > 1 else None


def _target(name: str) -> str | None:
    """The placerec module an import of ``name`` loads (a module, or the module holding the name)."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _imports(tree: ast.AST) -> list[tuple[str, int, list[str]]]:
    """(module imported, line, names) for every import of placerec, at any depth."""
    out = []
    for n in ast.walk(tree):
        if isinstance(n, ast.ImportFrom) and n.level == 0 and n.module and n.module.startswith("placerec"):
            for a in n.names:
                out.append((_target(f"{n.module}.{a.name}") or n.module, n.lineno, [a.name]))
        elif isinstance(n, ast.Import):
            out += [(a.name, n.lineno, []) for a in n.names if a.name.startswith("placerec")]
    return out


def _graph() -> dict[str, set[str]]:
    g: dict[str, set[str]] = {m: set() for m in MODULES}
    for m, t in TREES.items():
        for tgt, _, _ in _imports(t):
            tgt = _target(tgt) or tgt
            if tgt in MODULES and tgt != m and tgt != "placerec":
                g[m].add(tgt)
    return g


def test_every_package_has_a_layer_and_says_what_it_owns():
    """A new subpackage must be given a place in the order (and its rule in its docstring)."""
    pkgs = {m.split(".")[1] for m in MODULES if m.count(".") >= 1}
    assert pkgs <= set(LAYERS), f"packages without a layer: {sorted(pkgs - set(LAYERS))}"
    for layer in LAYERS:
        doc = ast.get_docstring(TREES[f"placerec.{layer}"]) or ""
        assert "import" in doc and "TODO" not in doc, f"placerec.{layer}: its docstring must say what it may import"


def test_imports_point_down_the_layers():
    rank = {name: i for i, name in enumerate(LAYERS)}
    bad = []
    for m, t in TREES.items():
        here = _layer(m)
        for tgt, line, _ in _imports(t):
            there = _layer(tgt)
            if here and there and there in rank and rank[there] > rank[here]:
                bad.append(f"{MODULES[m].relative_to(ROOT)}:{line}: {here} imports {tgt} ({there} is above it)")
    assert not bad, "\n".join(bad)


def _cycles(g: dict[str, set[str]]) -> list[list[str]]:
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(g[v]):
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

    for v in sorted(g):
        if v not in index:
            visit(v)
    return out


def test_no_import_cycles():
    cycles = _cycles(_graph())
    assert not cycles, "import cycles: " + "; ".join(" <-> ".join(c) for c in cycles)


def test_the_cycle_check_sees_imports_inside_functions():
    """The check itself: a circle made only through a function-level import is found."""
    g = {"a": {"b"}, "b": set()}
    t = ast.parse("def f():\n    from placerec.core.io import write_json\n")
    assert ("placerec.core.io", 2, ["write_json"]) in _imports(t)
    g["b"].add("a")
    assert _cycles(g) == [["a", "b"]]


def test_no_private_names_across_modules():
    bad = []
    for m, t in TREES.items():
        aliases = {}
        for n in ast.walk(t):
            if isinstance(n, ast.ImportFrom) and n.module and n.module.startswith("placerec"):
                for a in n.names:
                    full = f"{n.module}.{a.name}"
                    if a.name.startswith("_") and not a.name.startswith("__"):
                        bad.append(f"{MODULES[m].relative_to(ROOT)}:{n.lineno}: imports {full}")
                    if full in MODULES:
                        aliases[a.asname or a.name] = full
            elif isinstance(n, ast.Import):
                for a in n.names:
                    if a.name in MODULES and a.asname:
                        aliases[a.asname] = a.name
        for n in ast.walk(t):
            if (isinstance(n, ast.Attribute) and isinstance(n.value, ast.Name) and n.value.id in aliases
                    and n.attr.startswith("_") and not n.attr.startswith("__")):
                bad.append(f"{MODULES[m].relative_to(ROOT)}:{n.lineno}: uses {aliases[n.value.id]}.{n.attr}")
    assert not bad, "\n".join(bad)


def _long_functions() -> list[str]:
    out = []
    for m, t in TREES.items():
        for n in ast.walk(t):
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)):
                first = n.body[0]
                start = first.end_lineno + 1 if (isinstance(first, ast.Expr) and isinstance(
                    first.value, ast.Constant) and isinstance(first.value.value, str)) else first.lineno
                length = n.end_lineno - start + 1
                if length > MAX_LINES:
                    out.append(f"{MODULES[m].relative_to(ROOT)}:{n.lineno}: {n.name} has {length} lines")
    return out


def test_no_function_over_60_lines():
    """Counted from the first statement after the docstring to the end, so docs never count against code."""
    long = _long_functions()
    assert not long, "\n".join(long)
