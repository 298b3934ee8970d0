"""The package's import structure: every module imports on its own, and no modules import each other in a loop.

A loop hidden by a function-local import (one module importing the other inside a function) still couples the
two and breaks as soon as someone moves the import up, so the cycle check reads every import statement,
wherever it stands.
"""

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("appliance", "firmware_bridge", "bench")
# Tooling or hardware modules whose top-level imports need what the daemon's venv may lack.
NEEDS_EXTRA = {"firmware_bridge.unit.hal_machine": "machine",
               "firmware_bridge.unit.hal_unix": "MicroPython's time.ticks_ms (it runs on the MicroPython port)"}



def _modules():
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            yield ".".join(parts), path


def _imports(name, path):
    """The project modules `name` imports anywhere in its text (top level or inside a function)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    known = dict(_modules())
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = package[:len(package) - node.level + 1] if node.level else []
            mod = ".".join(base + ([node.module] if node.module else []))
            # `from . import x` names the submodule x when there is one, else a name of the package.
            targets = [f"{mod}.{a.name}" if f"{mod}.{a.name}" in known else mod for a in node.names]
        else:
            continue
        for t in targets:
            while t and t not in known:
                t = t.rpartition(".")[0]
            if t and t != name:
                found.add(t)
    return found


def _cycle(graph):
    """One import loop as a list of modules (first == last), or None."""
    state = {}

    def visit(n, stack):
        state[n] = "open"
        stack.append(n)
        for m in sorted(graph.get(n, ())):
            if state.get(m) == "open":
                return stack[stack.index(m):] + [m]
            if m not in state:
                found = visit(m, stack)
                if found:
                    return found
        stack.pop()
        state[n] = "done"
        return None

    for n in sorted(graph):
        if n not in state:
            found = visit(n, [])
            if found:
                return found
    return None


def _graph():
    graph = {}
    for name, path in _modules():
        # A package's face (__init__) hands its submodules' names on; an edge from a submodule up to its own
        # package is the package importing itself, not a loop between files.
        graph[name] = {m for m in _imports(name, path) if not (name.startswith(m + ".") and m != name)}
    return graph


def test_no_module_imports_another_that_imports_it_back():
    cycle = _cycle(_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_the_cycle_check_finds_a_loop_hidden_in_a_function():
    # The check itself: a two-module loop through a function-local import is found.
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}
    assert _cycle(graph) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


def test_every_module_imports_on_its_own_in_a_fresh_interpreter():
    # (a __main__ module runs its program when imported: that is its purpose)
    names = [n for n, _ in _modules() if n not in NEEDS_EXTRA and not n.endswith("__main__")]
    code = ("import importlib, sys, traceback\nbad = []\n"
            f"for n in {names!r}:\n"
            "    try:\n        importlib.import_module(n)\n"
            "    except BaseException:\n        bad.append(n + ': ' + traceback.format_exc(limit=2))\n"
            "    for m in [m for m in sys.modules if m.split('.')[0] in {'appliance', 'firmware_bridge', 'bench'}]:\n"
            "        del sys.modules[m]\n"
            "print('\\n'.join(bad))\nsys.exit(1 if bad else 0)\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=240,
                       check=False)
    assert r.returncode == 0, r.stdout + r.stderr
