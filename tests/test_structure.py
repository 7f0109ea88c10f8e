"""The package's structure, read from its source with ``ast`` (nothing is imported):

- no import cycle between files of hybridmech/, function-local imports included;
- imports run one way through the layers: core → sim → data → gen → learn / export → bench / view → cli
  (the two of a pair never import each other);
- h5py is named (outside comments) only in the dataset layer, hybridmech/data/;
- no file over 500 lines, no function over 100.

A package's ``__init__.py`` is its public face: its re-exports are not edges of their own, but a
name imported through one counts as an import of the file that defines it."""

import ast
import re
from functools import cache
from pathlib import Path

from tests.helpers.cli import ROOT

PACKAGE = ROOT / "hybridmech"
LAYERS = ["core", "sim", "data", "gen", ("learn", "export"), ("bench", "view"), "cli"]  # each may import only the ones before it (and itself)
MAX_FILE_LINES = 500
MAX_FUNCTION_LINES = 100


def _modules() -> dict[str, Path]:
    """Dotted module name → file; a package is named by its __init__.py."""
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        name = ".".join(path.relative_to(ROOT).with_suffix("").parts)
        out[name.removesuffix(".__init__")] = path
    return out


MODULES = _modules()


def _is_init(name: str) -> bool:
    return MODULES[name].name == "__init__.py"


@cache
def _tree(name: str) -> ast.Module:
    return ast.parse(MODULES[name].read_text(encoding="utf-8"), filename=str(MODULES[name]))


def _owner(dotted: str) -> str | None:
    """The module of hybridmech that ``dotted`` (a module, or a name inside one) lives in."""
    while dotted and dotted not in MODULES:
        dotted = dotted.rpartition(".")[0]
    return dotted or None


def _imports(name: str):
    """(module, imported name or None) for every import statement of the file, at any depth."""
    package = name.split(".") if _is_init(name) else name.split(".")[:-1]
    for node in ast.walk(_tree(name)):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, None
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package[: len(package) - node.level + 1] + ([base] if base else []))
            for alias in node.names:
                yield base, alias.name


def _resolve(module: str, attr: str | None, seen=frozenset()) -> set[str]:
    """The files of hybridmech an import reaches: a package's re-export is followed to the file
    that defines the name; a package's own namespace (``import hybridmech.sim``) is no edge."""
    if attr is not None and _owner(f"{module}.{attr}") == f"{module}.{attr}" and f"{module}.{attr}" in MODULES:
        target = f"{module}.{attr}"  # from package import submodule
        return {target} if not _is_init(target) else set()
    owner = _owner(module)
    if owner is None:
        return set()
    if not _is_init(owner):
        return {owner}
    if attr is None or owner in seen:
        return set()
    found = set()
    for source, name in _imports(owner):  # where the package's __init__ takes ``attr`` from
        if name == attr:
            found |= _resolve(source, name, seen | {owner})
    return found


def _edges() -> dict[str, set[str]]:
    edges = {name: set() for name in MODULES if not _is_init(name)}
    for name in edges:
        for module, attr in _imports(name):
            edges[name] |= _resolve(module, attr) - {name}
    return edges


EDGES = _edges()


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one file (Tarjan, iterative)."""
    index, low, stack, on_stack, found, counter = {}, {}, [], set(), [], 0
    for root in edges:
        if root in index:
            continue
        work = [(root, iter(sorted(edges[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            v, children = work[-1]
            w = next(children, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(edges.get(w, ())))))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                component = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    component.append(w)
                    if w == v:
                        break
                if len(component) > 1:
                    found.append(sorted(component))
    return found


def _rank(name: str) -> int | None:
    parts = name.split(".")
    sub = parts[1] if len(parts) > 1 else None
    if sub == "__main__":
        sub = "cli"
    for rank, layer in enumerate(LAYERS):
        if sub == layer or (isinstance(layer, tuple) and sub in layer):
            return rank
    return None


def _sideways(a: str, b: str) -> bool:
    """Two different layers of one rank (learn and export, bench and view)."""
    return a != b and any(isinstance(layer, tuple) and {a, b} <= set(layer) for layer in LAYERS)


def test_the_checks_read_the_package():
    """The checks above see what they should: every layer's files, and the edges of known imports."""
    assert {_rank(name) for name in EDGES} >= set(range(len(LAYERS)))
    assert _resolve("hybridmech.data", "open_dataset") == {"hybridmech.data.reader"}
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_import_cycle_between_files():
    cycles = _cycles(EDGES)
    assert not cycles, "import cycles (function-local imports included): " + "; ".join(" ↔ ".join(c) for c in cycles)


def test_imports_run_one_way_through_the_layers():
    upward = sorted(
        f"{name} imports {target}"
        for name, targets in EDGES.items()
        for target in targets
        if None not in (_rank(name), _rank(target)) and _rank(target) > _rank(name)
    )
    sideways = sorted(
        f"{name} imports {target}"
        for name, targets in EDGES.items()
        for target in targets
        if len(name.split(".")) > 1 < len(target.split(".")) and _sideways(name.split(".")[1], target.split(".")[1])
    )
    assert not upward + sideways, "imports against the layers (core → sim → data → gen → learn / export → bench / view → cli):\n" + "\n".join(
        upward + sideways
    )


def _names_h5py(path: Path) -> bool:
    source = path.read_text(encoding="utf-8")
    return re.search(r"\bh5py\b", re.sub(r"(?m)#.*$", "", source)) is not None


def test_h5py_is_named_only_in_the_dataset_layer():
    data = PACKAGE / "data"
    outside = sorted(str(path.relative_to(ROOT)) for path in MODULES.values() if data not in path.parents and _names_h5py(path))
    assert not outside, f"h5py named outside hybridmech/data/: {', '.join(outside)}"
    assert any(_names_h5py(path) for path in data.rglob("*.py")), "the dataset layer is the door to HDF5"


def test_no_file_over_600_lines():
    long = sorted((path.read_text(encoding="utf-8").count("\n"), str(path.relative_to(ROOT))) for path in MODULES.values())
    over = [f"{where} ({n} lines)" for n, where in long if n > MAX_FILE_LINES]
    assert not over, f"files over {MAX_FILE_LINES} lines: {', '.join(over)}"


def test_no_function_over_120_lines():
    over = []
    for name, path in MODULES.items():
        for node in ast.walk(_tree(name)):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef) and (n := node.end_lineno - node.lineno + 1) > MAX_FUNCTION_LINES:
                over.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name}() ({n} lines)")
    assert not over, f"functions over {MAX_FUNCTION_LINES} lines: {', '.join(sorted(over))}"
