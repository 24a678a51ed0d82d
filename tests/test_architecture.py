"""The import graph: no cycles, the library never imports the binaries, and the experiment
recipes (passive, active, shadow) import the shared layers, never each other."""

import ast
import os

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PACKAGES = ("envs", "preco_jax", "experiments")


def _modules() -> dict[str, str]:
    """Dotted module name -> file, for every module of the project's packages."""
    out = {}
    for pkg in PACKAGES:
        for folder, _, files in os.walk(os.path.join(ROOT, pkg)):
            for f in files:
                if f.endswith(".py"):
                    rel = os.path.relpath(os.path.join(folder, f), ROOT)[:-3]
                    name = rel.replace(os.sep, ".").removesuffix(".__init__")
                    out[name] = os.path.join(folder, f)
    return out


def _imports(path: str, name: str, modules: dict[str, str]) -> set[str]:
    """Project modules that ``path`` imports anywhere (top level or inside functions)."""
    is_pkg = path.endswith("__init__.py")
    base = name if is_pkg else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(open(path).read())):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            mod = node.module or ""
            if node.level:
                parts = base.split(".")
                mod = ".".join(parts[: len(parts) - node.level + 1] + ([mod] if mod else []))
            names = [mod] + [f"{mod}.{a.name}" for a in node.names]
        else:
            continue
        for n in names:
            while n and n not in modules:  # `import a.b.c` also imports a.b and a
                n = n.rpartition(".")[0]
            if n and n != name:
                found.add(n)
    return found


def _graph():
    modules = _modules()
    return {m: _imports(p, m, modules) for m, p in modules.items()}


def _find_cycle(graph):
    state, stack = {}, []

    def visit(m):
        state[m] = "active"
        stack.append(m)
        for n in sorted(graph[m]):
            # A package's __init__ importing its own submodule is not a cycle through them.
            if m.startswith(n + "."):
                continue
            if state.get(n) == "active":
                return stack[stack.index(n) :] + [n]
            if n not in state and (c := visit(n)):
                return c
        stack.pop()
        state[m] = "done"
        return None

    for m in sorted(graph):
        if m not in state and (c := visit(m)):
            return c
    return None


def test_finds_a_planted_cycle():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert _find_cycle(graph) == ["a", "b", "c", "a"]
    assert _find_cycle({"a": {"b"}, "b": set()}) is None


def test_no_import_cycle():
    cycle = _find_cycle(_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_library_never_imports_the_binaries():
    bad = {
        (m, n)
        for m, deps in _graph().items()
        if not m.startswith("experiments")
        for n in deps
        if n.startswith("experiments")
    }
    assert not bad, f"library modules import experiments: {sorted(bad)}"


RECIPES = ("preco_jax.passive", "preco_jax.active", "preco_jax.shadow")


def _recipe(module: str) -> str | None:
    return next((r for r in RECIPES if module == r or module.startswith(r + ".")), None)


def _crossings(graph) -> set[tuple[str, str]]:
    """Library module -> recipe, or recipe -> another recipe: the imports the layering forbids."""
    return {
        (m, n)
        for m, deps in graph.items()
        if not m.startswith("experiments")
        for n in deps
        if _recipe(n) is not None and _recipe(n) != _recipe(m)
    }


def test_finds_a_planted_crossing():
    graph = {
        "preco_jax.shadow.stages": {"preco_jax.passive.stages", "preco_jax.data"},
        "preco_jax.diagnostics.diagnose": {"preco_jax.passive.sizes"},
        "preco_jax.passive.pipeline": {"preco_jax.passive.stages"},
        "experiments.diagnose": {"preco_jax.passive.sizes"},
    }
    assert _crossings(graph) == {
        ("preco_jax.shadow.stages", "preco_jax.passive.stages"),
        ("preco_jax.diagnostics.diagnose", "preco_jax.passive.sizes"),
    }


def test_recipes_import_the_shared_layers_never_each_other():
    bad = _crossings(_graph())
    assert not bad, f"imports across experiment recipes or up into one: {sorted(bad)}"


def test_sharding_is_a_leaf():
    deps = _graph()["preco_jax.sharding"]
    assert not deps, f"preco_jax.sharding imports {sorted(deps)}"


def test_the_code_is_formatted_and_lint_clean():
    """``ruff format`` and ``ruff check`` (configured in pyproject.toml) leave it as it is."""
    import subprocess
    import sys

    for args in (["format", "--check"], ["check"]):
        r = subprocess.run(
            [sys.executable, "-m", "ruff", *args, "-q", *PACKAGES, "tests"],
            cwd=ROOT,
            capture_output=True,
            text=True,
        )
        assert r.returncode == 0, f"ruff {' '.join(args)}:\n{r.stdout[-3000:]}{r.stderr[-1000:]}"


def test_importing_the_package_starts_no_jax():
    import subprocess
    import sys

    code = "import sys, preco_jax, preco_jax.config; assert 'jax' not in sys.modules, 'jax'"
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
