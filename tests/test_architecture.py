"""The house: the package's folders are the pipeline's stages, and imports run forward.

Each module sits on a floor (`FLOORS`, docs/architecture.md); a module may import modules of
its own floor or below, never above, and no import circle is allowed, inside a floor either.
Read from the source (every `import` and `from ... import`, also inside functions), so a
late import cannot hide an arrow back up.
"""

from __future__ import annotations

import ast
import hashlib
import importlib
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "drake_gnc"

# Floors, lowest first: the shared vocabulary, then the stages in the order data flows.
FLOORS = (
    ("drake_gnc.errors", "drake_gnc.signals", "drake_gnc.interrupts", "drake_gnc.math"),
    ("drake_gnc.world",),
    ("drake_gnc.config",),
    ("drake_gnc.planning",),
    ("drake_gnc.systems",),
    ("drake_gnc.sim",),
    ("drake_gnc.outputs",),
    ("drake_gnc.campaign",),
    ("drake_gnc.cli", "drake_gnc.__main__"),
)
SUBPACKAGES = ("math", "world", "planning", "systems", "sim", "outputs", "campaign")


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def modules():
    return {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def floor_of(name: str) -> int:
    if name == "drake_gnc":
        return -1  # the package's own __init__: the numba cache, below everything
    for k, members in enumerate(FLOORS):
        if any(name == m or name.startswith(m + ".") for m in members):
            return k
    raise AssertionError(f"{name} is on no floor: add it to FLOORS and docs/architecture.md")


def imports(path: Path, known) -> set:
    """The package's modules that `path` imports (`from a.b import c` counts a.b.c when c is
    a module)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.startswith("drake_gnc")}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if not node.module.startswith("drake_gnc"):
                continue
            for a in node.names:
                full = f"{node.module}.{a.name}"
                out.add(full if full in known else node.module)
    return {m for m in out if m in known and m != "drake_gnc"}


def graph():
    mods = modules()
    return {name: imports(path, mods) for name, path in mods.items()}


def back_arrows(g):
    """Imports from a module into one on a higher floor."""
    return [
        f"{a} (floor {floor_of(a)}) imports {b} (floor {floor_of(b)})"
        for a, deps in g.items()
        for b in sorted(deps)
        if floor_of(b) > floor_of(a)
    ]


def circles(g):
    """Import circles, each as 'a -> b -> a' (depth-first search over the graph)."""
    state, stack, found = {}, [], []

    def visit(a):
        state[a] = "open"
        stack.append(a)
        for b in sorted(g.get(a, ())):
            if state.get(b) == "open":
                found.append(" -> ".join(stack[stack.index(b) :] + [b]))
            elif b not in state:
                visit(b)
        stack.pop()
        state[a] = "done"

    for a in sorted(g):
        if a not in state:
            visit(a)
    return found


def test_every_module_is_on_a_floor_and_imports_nothing_above_it():
    back = back_arrows(graph())
    assert not back, "arrows back up the pipeline:\n" + "\n".join(back)


def test_no_import_circle():
    found = circles(graph())
    assert not found, "import circles:\n" + "\n".join(found)


def test_the_checks_see_a_circle_and_an_arrow_back_up():
    """The two checks are only worth their failure: fed a graph with one arrow back up and
    one circle inside a floor, they must find exactly those."""
    fake = {
        "drake_gnc.world.a": {"drake_gnc.sim.b"},
        "drake_gnc.sim.b": {"drake_gnc.sim.c"},
        "drake_gnc.sim.c": {"drake_gnc.sim.b", "drake_gnc.world.a"},
    }
    assert back_arrows(fake) == ["drake_gnc.world.a (floor 1) imports drake_gnc.sim.b (floor 5)"]
    found = {frozenset(c.split(" -> ")) for c in circles(fake)}
    assert found == {
        frozenset({"drake_gnc.sim.b", "drake_gnc.sim.c"}),
        frozenset({"drake_gnc.world.a", "drake_gnc.sim.b", "drake_gnc.sim.c"}),
    }


def test_each_subpackage_says_what_it_owns_and_holds_two_modules_or_more():
    for name in SUBPACKAGES:
        init = PACKAGE / name / "__init__.py"
        doc = ast.get_docstring(ast.parse(init.read_text())) or ""
        assert "May import" in doc, f"{name}/__init__.py: say what it may import"
        assert len(doc.split()) >= 20, f"{name}/__init__.py: say what it owns"
        assert len([p for p in (PACKAGE / name).glob("*.py") if p.name != "__init__.py"]) >= 2


def test_every_module_imports():
    for name in modules():
        if name != "drake_gnc.__main__":
            importlib.import_module(name)


def _cache_key(env):
    code = "import drake_gnc, os; print(os.environ['NUMBA_CACHE_DIR'])"
    out = subprocess.run(
        [sys.executable, "-c", code],
        env=env,
        cwd=env["PYTHONPATH"],
        capture_output=True,
        text=True,
        check=True,
    )
    return Path(out.stdout.strip()).name


def test_editing_a_nested_module_changes_the_numba_cache_key(tmp_path):
    """numba drops a cached function when its own file changes, not when a function it calls
    in another file does: the cache folder is named by a digest of every source file, nested
    ones included. A copy of the package with one nested file edited must get another."""
    import shutil

    copy = tmp_path / "drake_gnc"
    shutil.copytree(PACKAGE, copy, ignore=shutil.ignore_patterns("__pycache__"))
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env["PYTHONPATH"] = str(tmp_path)
    before = _cache_key(env)
    nested = copy / "math" / "rotations.py"
    nested.write_text(nested.read_text() + "\n# an edit\n")
    after = _cache_key(env)
    assert before != after
    digest = hashlib.sha256()
    for p in sorted(copy.rglob("*.py"), key=lambda p: p.relative_to(copy).as_posix()):
        digest.update(p.relative_to(copy).as_posix().encode() + b"\0" + p.read_bytes())
    assert after == digest.hexdigest()[:16]


MAX_FUNCTION_LINES = 60  # issue 27: a long function is split into named steps


def test_every_function_reads_as_steps():
    """No function or method in the package runs past MAX_FUNCTION_LINES lines (its
    signature, docstring and body, as Python's own parser spans it)."""
    long = []
    for path in sorted(PACKAGE.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                lines = node.end_lineno - node.lineno + 1
                if lines > MAX_FUNCTION_LINES:
                    long.append(f"{path.relative_to(PACKAGE)}:{node.lineno} {node.name} {lines}")
    assert not long, long
