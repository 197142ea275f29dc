"""The layers hold: each package imports only from the layers below it, the pure ones import neither Zenoh nor
Rerun, the node declarations need no bus, and everything imports from a plain checkout."""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import ROOT

PKG = ROOT / "lmsim_zenoh"
# The package's layers, lowest first: a module imports only from its own layer and the ones below. The node
# modules (nodes/, installed as lmsim_zenoh.nodes) sit above all of them and are reached only through
# lmsim_zenoh.runtime.registry, never imported by the package.
LAYERS: tuple[tuple[str, ...], ...] = (("core",), ("wire",), ("filters", "planning"), ("runtime",), ("tools",),
                                       ("launch",), ("sweeps",), ("cli", "__main__", "__init__"))
RANK = {p: i for i, ps in enumerate(LAYERS) for p in ps}
PURE = ("core", "wire", "filters", "planning")  # plain numpy: neither Zenoh nor Rerun, even indirectly


def _modules(where: Path = PKG, prefix: str = "lmsim_zenoh") -> list[str]:
    out = []
    for f in sorted(where.rglob("*.py")):
        parts = f.relative_to(where).with_suffix("").parts
        out.append(".".join((prefix, *parts[:-1])) if parts[-1] == "__init__" else ".".join((prefix, *parts)))
    return out


def _package_imports(f: Path) -> list[tuple[int, str]]:
    """(line, module) for every import of lmsim_zenoh in ``f``, function-local ones included."""
    out = []
    for node in ast.walk(ast.parse(f.read_text())):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [f"{node.module}.{a.name}" for a in node.names] if node.module == "lmsim_zenoh" else []
            out += [(node.lineno, m) for m in [node.module, *names]]
    return [(ln, m) for ln, m in out if m.split(".")[0] == "lmsim_zenoh" and len(m.split(".")) > 1]


def test_every_package_is_in_a_layer():
    tops = {p.name.removesuffix(".py") for p in PKG.iterdir() if p.suffix == ".py" or (p / "__init__.py").is_file()}
    assert tops - {"data"} == set(RANK), tops ^ set(RANK)


@pytest.mark.parametrize("module", _modules(), ids=str)
def test_a_module_imports_only_its_layer_and_those_below(module):
    f = PKG.joinpath(*module.split(".")[1:]).with_suffix(".py")
    f = f if f.is_file() else f.with_suffix("") / "__init__.py"
    own = module.split(".")[1] if "." in module else "__init__"
    bad = [f"line {ln}: {m}" for ln, m in _package_imports(f)
           if m.split(".")[1] != "__version__" and RANK.get(m.split(".")[1], 99) > RANK[own]]
    assert not bad, f"{module} ({own}) imports from a higher layer: {bad}"


def _imports(module: str) -> set[str]:
    code = (f"import sys, importlib; importlib.import_module({module!r}); "
            "print(' '.join(m for m in sys.modules if m.split('.')[0] in ('zenoh', 'rerun', 'rerun_bindings')))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    return set(r.stdout.split())


# The pipeline nodes' modules declare options, ports and logic: importing them needs no Zenoh either.
NODES = [f"lmsim_zenoh.nodes.{n}" for n in ("sim", "trajectory", "filter", "planner", "goal", "click_goal", "viewer")]
PURE_MODULES = [m for m in _modules() if m.split(".")[1:2] and m.split(".")[1] in PURE]


@pytest.mark.parametrize("module", PURE_MODULES + ["lmsim_zenoh.runtime.node", "lmsim_zenoh.launch.launchfile",
                                                   "lmsim_zenoh.launch.headless",
                                                   "lmsim_zenoh.tools.scoring"] + NODES)
def test_module_imports_neither_zenoh_nor_rerun(module):
    assert _imports(module) == set(), f"{module} pulls in {sorted(_imports(module))}"


def test_every_module_imports_from_a_plain_checkout():
    """With the repository on PYTHONPATH and no install (``-S``: no .pth file, so no editable-install finder),
    every module of the package and of nodes/ imports."""
    site_dirs = [p for p in sys.path if p.endswith("site-packages")]
    mods = _modules() + [m for m in _modules(ROOT / "nodes", "lmsim_zenoh.nodes")]
    code = ("import sys, importlib; sys.path[:0] = sys.argv[1:]; "
            "from lmsim_zenoh.runtime.registry import nodes_package; "
            f"[importlib.import_module(m) for m in {[m for m in mods if not m.endswith('__main__')]!r} "
            "if not m.startswith('lmsim_zenoh.nodes') or nodes_package()]; "
            "print(importlib.import_module('lmsim_zenoh.nodes').__path__[0])")
    r = subprocess.run([sys.executable, "-S", "-c", code, str(ROOT), *site_dirs], capture_output=True, text=True,
                       timeout=120, cwd="/")
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.strip() == str(ROOT / "nodes")


def _blas_env(env_extra: dict[str, str]) -> tuple[str, bool]:
    """(OPENBLAS_NUM_THREADS, whether numpy came after lmsim_zenoh.runtime.blas_threads) in an lmsim process."""
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS",
                                                            "MKL_NUM_THREADS")}
    code = ("import sys, os, lmsim_zenoh.cli; m = list(sys.modules); "
            "print(os.environ['OPENBLAS_NUM_THREADS'], m.index('lmsim_zenoh.runtime.blas_threads') < m.index('numpy'))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT,
                       env={**env, **env_extra})
    assert r.returncode == 0, r.stderr
    value, order = r.stdout.split()
    return value, order == "True"


def test_the_lmsim_command_sets_one_blas_thread_before_numpy_unless_the_environment_says_otherwise():
    assert _blas_env({}) == ("1", True)  # set before numpy starts OpenBLAS (it reads the variable once)
    assert _blas_env({"OPENBLAS_NUM_THREADS": "4"}) == ("4", True)
