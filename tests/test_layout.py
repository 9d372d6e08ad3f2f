"""The package's layout, measured: imports run one way, modules stay small.

Every module of acoid_jax/ is parsed with `ast` (nothing is imported). Two import graphs
are built: the import-time one (module-level statements, including those inside a
top-level `if`/`try`/`with` or class body, but not `if __name__ == "__main__"` or
`if TYPE_CHECKING` blocks, nor function bodies), and the full one that also counts the
imports inside functions (deferred on purpose: heavy or optional modules). A script
block is in neither: it runs only when the module is the program (`python -m
acoid_jax.sweep` reaching its command in `_sweep_cli`). The import-time graph must have
no cycle, the core (CORE) may import only the core and `config`, no module may import a
command module (COMMANDS), and the full graph must have no cycle either.

Size: every module over SOFT_LIMIT lines outside acoid_jax/sim/ is printed, and none may
exceed CEILING: 400 lines, the issue-16 target, reached in session 5 by splitting
evaluate (was 631), config, data, io/coid_scene, train (training) and baselines/common
(spline). The ceiling can only go down; never raise it.
"""

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "acoid_jax"
ROOT = PACKAGE.name
SOFT_LIMIT = 400  # lines; STYLE.md: modules of one concept, roughly 100-400 lines
CEILING = 400  # no module outside sim/ is longer (was 565 until session 5); only lower it

# The layers of docs/architecture.md. Core: pure JAX over one example; it may import the
# core and `config` (frozen dataclasses, no I/O; their checks in `config_rules`, which
# imports nothing of the package at import time). Commands: imported by no module.
CORE = {
    f"{ROOT}.{m}"
    for m in (
        "graph nn model losses optim sharing matching metrics pose fusion sweep tracing".split()
    )
}
COMMANDS = {f"{ROOT}.{m}" for m in ("simulate", "dataset", "_sweep_cli", "evaluate")}


def _modules() -> dict[str, Path]:
    """{dotted name: file} of every module of the package (a package is its __init__)."""
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _is_script_or_typing_block(node: ast.If) -> bool:
    src = ast.unparse(node.test)
    return "__name__" in src or "TYPE_CHECKING" in src


def _import_nodes(tree: ast.Module, *, deferred: bool):
    """The Import/ImportFrom nodes run at import time (deferred: also those inside
    functions; never those of a script block, which runs only as the program)."""
    stack = list(tree.body)
    while stack:
        node = stack.pop()
        if isinstance(node, ast.Import | ast.ImportFrom):
            yield node
        elif deferred and isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            yield from (n for n in ast.walk(node) if isinstance(n, ast.Import | ast.ImportFrom))
        elif isinstance(node, ast.If):
            if not _is_script_or_typing_block(node):
                stack += node.body + node.orelse
        elif isinstance(node, ast.Try):
            stack += node.body + node.orelse + node.finalbody
            stack += [s for h in node.handlers for s in h.body]
        elif isinstance(node, ast.With | ast.ClassDef):
            stack += node.body


def _targets(name: str, path: Path, node, modules: dict) -> set[str]:
    """The package modules an import statement of module `name` (file `path`) loads."""
    if isinstance(node, ast.Import):
        bases = [a.name for a in node.names]
        found = set()
        for base in bases:
            while base and base not in modules:
                base = base.rpartition(".")[0]
            if base:
                found.add(base)
        return found
    if node.level:  # relative: from the module's package
        pkg = name if path.name == "__init__.py" else name.rpartition(".")[0]
        for _ in range(node.level - 1):
            pkg = pkg.rpartition(".")[0]
        base = f"{pkg}.{node.module}" if node.module else pkg
    else:
        base = node.module or ""
    if base.split(".")[0] != ROOT:
        return set()
    found = set()
    for alias in node.names:
        sub = f"{base}.{alias.name}"
        if sub in modules:  # `from acoid_jax import evaluate`: the submodule
            found.add(sub)
        else:  # `from acoid_jax.sweep import make_sweep_fn`: the module itself
            mod = base
            while mod and mod not in modules:
                mod = mod.rpartition(".")[0]
            if mod:
                found.add(mod)
    return found


def import_graph(*, deferred: bool) -> dict[str, set[str]]:
    modules = _modules()
    graph = {}
    for name, path in modules.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
        edges = set()
        for node in _import_nodes(tree, deferred=deferred):
            edges |= _targets(name, path, node, modules)
        graph[name] = edges - {name}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index, low, on_stack, stack, out = {}, {}, set(), [], []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_graph_sees_known_edges():
    """The parser finds the imports it is meant to (a guard against a vacuous pass)."""
    g = import_graph(deferred=False)
    assert "acoid_jax.sweep" in g["acoid_jax.coid_eval"]
    assert "acoid_jax.sweep_inputs" in g["acoid_jax.evaluate"]
    assert "acoid_jax.config_rules" in g["acoid_jax.config"]
    assert "acoid_jax.eval_inputs" in g["acoid_jax._sweep_cli"]
    assert "acoid_jax._sweep_cli" not in g["acoid_jax.sweep"]  # only in its script block
    full = import_graph(deferred=True)
    assert all(g[m] <= full[m] for m in g)
    assert "acoid_jax.dataset" in full["acoid_jax.pipeline"]  # inside a function
    assert "acoid_jax.dataset" not in g["acoid_jax.pipeline"]
    assert "acoid_jax._sweep_cli" not in full["acoid_jax.sweep"]  # a script block
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_import_cycle_at_import_time():
    found = cycles(import_graph(deferred=False))
    assert not found, f"import-time cycles: {found}"


def test_core_imports_only_core():
    g = import_graph(deferred=False)
    bad = {m: sorted(g[m] - CORE - {f"{ROOT}.config"}) for m in CORE}
    assert not any(bad.values()), f"core modules importing the layers above: {bad}"


def test_commands_are_imported_by_no_module():
    g = import_graph(deferred=False)
    bad = {m: sorted(g[m] & COMMANDS) for m in g if g[m] & COMMANDS}
    assert not bad, f"modules importing command modules at import time: {bad}"


def test_no_import_cycle_through_deferred_imports():
    found = cycles(import_graph(deferred=True))
    assert not found, f"cycles through function-level imports: {found}"


def test_module_sizes(capsys):
    big = {}
    for name, path in _modules().items():
        if path.is_relative_to(PACKAGE / "sim"):
            continue
        n = len(path.read_text(encoding="utf-8").splitlines())
        if n > SOFT_LIMIT:
            big[name] = n
    with capsys.disabled():
        print(f"\nmodules over {SOFT_LIMIT} lines outside sim/ (ceiling {CEILING}):")
        for name, n in sorted(big.items(), key=lambda kv: -kv[1]):
            print(f"  {n:5d}  {name}")
    over = {m: n for m, n in big.items() if n > CEILING}
    assert not over, f"modules above the ceiling of {CEILING} lines: {over}"
