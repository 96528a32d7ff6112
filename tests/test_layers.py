"""The package's layers: the traced core never imports the host side, and no module imports
itself back through another.

* Importing each core module (``__main__`` entry points aside) in a fresh interpreter leaves no host-side
  module (``foda_jax.runner``, ``foda_jax.cli``, ``foda_jax.launch``, ``foda_jax.flags``,
  ``foda_jax.flag_types``, ``foda_jax.compare``) in ``sys.modules``.
* Statically (the ``import`` statements of every ``foda_jax`` source file,
  those inside functions included), the module graph has no cycle and no core
  module names a host-side one.
"""
from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
from typing import Dict, List, Set

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PACKAGE = os.path.join(ROOT, "foda_jax")
CORE = ("foda_jax.config", "foda_jax.networks", "foda_jax.sac", "foda_jax.weighting", "foda_jax.branches",
        "foda_jax.replay", "foda_jax.agent", "foda_jax.train", "foda_jax.envs",
        "foda_jax.experimental")
HOST_SIDE = ("foda_jax.runner", "foda_jax.cli", "foda_jax.launch", "foda_jax.flags", "foda_jax.flag_types",
             "foda_jax.compare")


def _under(name: str, prefixes) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


def _is_core(name: str) -> bool:
    """A core module; ``__main__`` entry points (``python -m foda_jax.train``) start the CLI."""
    return _under(name, CORE) and not name.endswith(".__main__")


def source_modules(package_dir: str = PACKAGE) -> Dict[str, str]:
    """Dotted module name -> file path of every .py file of the package."""
    out = {}
    base = os.path.dirname(package_dir)
    for d, _, files in os.walk(package_dir):
        for f in files:
            if f.endswith(".py"):
                rel = os.path.relpath(os.path.join(d, f), base)[:-3].split(os.sep)
                if rel[-1] == "__init__":
                    rel = rel[:-1]
                out[".".join(rel)] = os.path.join(d, f)
    return out


def imports_of(path: str, module: str, known: Set[str]) -> Set[str]:
    """The package modules that ``path`` (module ``module``) imports anywhere in its body."""
    tree = ast.parse(open(path).read(), path)
    is_pkg = path.endswith("__init__.py")
    out = set()
    for node in ast.walk(tree):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative import
                parts = module.split(".") if is_pkg else module.split(".")[:-1]
                base = ".".join(parts[:len(parts) - node.level + 1] + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            names = [base] + [f"{base}.{a.name}" for a in node.names]
        for n in names:
            while n and n not in known:  # the longest known prefix: a module, not an attribute
                n = n.rpartition(".")[0]
            if n and n != module:
                out.add(n)
    return out


def import_graph(package_dir: str = PACKAGE) -> Dict[str, Set[str]]:
    """module -> package modules it imports (a submodule import also imports its parents)."""
    mods = source_modules(package_dir)
    known = set(mods)
    graph = {}
    for m, path in mods.items():
        deps = imports_of(path, m, known)
        for d in list(deps):
            parts = d.split(".")
            deps |= {".".join(parts[:i]) for i in range(1, len(parts))} & known
        deps.discard(m)
        graph[m] = {d for d in deps if not m.startswith(d + ".")}  # a package's child needs its parent anyway
    return graph


def find_cycle(graph: Dict[str, Set[str]]) -> List[str]:
    """One import cycle as a list of modules (first == last), or [] if there is none."""
    state: Dict[str, int] = {}
    stack: List[str] = []

    def visit(m: str) -> List[str]:
        state[m] = 1
        stack.append(m)
        for d in sorted(graph.get(m, ())):
            if state.get(d) == 1:
                return stack[stack.index(d):] + [d]
            if d not in state:
                found = visit(d)
                if found:
                    return found
        stack.pop()
        state[m] = 2
        return []

    for m in sorted(graph):
        if m not in state:
            found = visit(m)
            if found:
                return found
    return []


def core_violations(graph: Dict[str, Set[str]]) -> List[str]:
    """``core -> host-side`` edges of the graph, as "a -> b" strings."""
    return sorted(f"{m} -> {d}" for m, deps in graph.items() if _is_core(m)
                  for d in deps if _under(d, HOST_SIDE))


def core_modules() -> List[str]:
    """Every core module of the source tree: :data:`CORE` and the modules under them."""
    return sorted(m for m in source_modules() if _is_core(m))


def _loaded_by(names: List[str]) -> List[str]:
    """The foda_jax modules a fresh interpreter holds after importing ``names``."""
    code = ("import importlib, json, sys; [importlib.import_module(n) for n in sys.argv[1:]]; "
            "print(json.dumps(sorted(m for m in sys.modules if m.startswith('foda_jax'))))")
    env = dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", code, *names], cwd=ROOT, env=env, text=True,
                          capture_output=True, timeout=300)
    assert proc.returncode == 0, (names, proc.stderr[-2000:])
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_core_modules_load_no_host_side_module():
    names = core_modules()
    assert "foda_jax.train" in names and "foda_jax.envs.metaworld_env" in names
    # one fresh interpreter imports every core module: if none loads a host-side module, the
    # union holds none; if it does, a fresh interpreter per module names the culprits
    if not [m for m in _loaded_by(names) if _under(m, HOST_SIDE)]:
        return
    bad = {n: [m for m in _loaded_by([n]) if _under(m, HOST_SIDE)] for n in names}
    pytest.fail("core modules load host-side modules: " + "; ".join(f"{n} loads {b}" for n, b in bad.items() if b))


def test_no_import_cycle_and_the_core_names_no_host_module():
    graph = import_graph()
    assert "foda_jax.runner.loop" in graph and "foda_jax.train" in graph  # the walk found the package
    assert find_cycle(graph) == [], f"import cycle: {' -> '.join(find_cycle(graph))}"
    assert core_violations(graph) == []


def test_the_checks_see_a_forbidden_import_and_a_cycle(tmp_path):
    """The static check on a copy of the package with one added import: the edge is found."""
    import shutil

    copy = tmp_path / "foda_jax"
    shutil.copytree(PACKAGE, copy, ignore=shutil.ignore_patterns("__pycache__"))
    sac = copy / "sac.py"
    sac.write_text(sac.read_text() + "\n\ndef _late():\n    from foda_jax.runner import loop  # noqa: F401\n")
    graph = import_graph(str(copy))
    assert "foda_jax.sac -> foda_jax.runner.loop" in core_violations(graph)
    assert find_cycle(graph)  # runner.loop imports train, which imports sac
