"""The layers hold: the core imports neither Zenoh nor Rerun, and the node declarations need no bus."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
from conftest import ROOT

CORE = ["lmsim_zenoh.world", "lmsim_zenoh.motion", "lmsim_zenoh.sensing", "lmsim_zenoh.simulator",
        "lmsim_zenoh.trajectory", "lmsim_zenoh.filters", "lmsim_zenoh.planning", "lmsim_zenoh.planning.planner",
        "lmsim_zenoh.planning.astar", "lmsim_zenoh.planning.pursuit", "lmsim_zenoh.planning.occupancy",
        "lmsim_zenoh.metrics", "lmsim_zenoh.protocol", "lmsim_zenoh.config", "lmsim_zenoh.options",
        "lmsim_zenoh.node", "lmsim_zenoh.recorder", "lmsim_zenoh.supervisor", "lmsim_zenoh.mcap_io",
        "lmsim_zenoh.replay", "lmsim_zenoh.hz", "lmsim_zenoh.click", "lmsim_zenoh.headless"]
# The pipeline nodes' modules declare options, ports and logic: importing them needs no Zenoh either.
NODES = [f"lmsim_zenoh.nodes.{n}" for n in ("sim", "trajectory", "filter", "planner", "goal", "click_goal", "viewer")]


def _imports(module: str) -> set[str]:
    code = (f"import sys, importlib; importlib.import_module({module!r}); "
            "print(' '.join(m for m in sys.modules if m.split('.')[0] in ('zenoh', 'rerun', 'rerun_bindings')))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    return set(r.stdout.split())


@pytest.mark.parametrize("module", CORE + NODES)
def test_module_imports_neither_zenoh_nor_rerun(module):
    assert _imports(module) == set(), f"{module} pulls in {sorted(_imports(module))}"


def _blas_env(env_extra: dict[str, str]) -> tuple[str, bool]:
    """(OPENBLAS_NUM_THREADS, whether numpy came after lmsim_zenoh.blas_threads) in an lmsim process."""
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS",
                                                            "MKL_NUM_THREADS")}
    code = ("import sys, os, lmsim_zenoh.cli; m = list(sys.modules); "
            "print(os.environ['OPENBLAS_NUM_THREADS'], m.index('lmsim_zenoh.blas_threads') < m.index('numpy'))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT,
                       env={**env, **env_extra})
    assert r.returncode == 0, r.stderr
    value, order = r.stdout.split()
    return value, order == "True"


def test_the_lmsim_command_sets_one_blas_thread_before_numpy_unless_the_environment_says_otherwise():
    assert _blas_env({}) == ("1", True)  # set before numpy starts OpenBLAS (it reads the variable once)
    assert _blas_env({"OPENBLAS_NUM_THREADS": "4"}) == ("4", True)
