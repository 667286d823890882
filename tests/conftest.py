"""Shared test helpers.

``run_scripts``: run Python snippets in fresh interpreters (concurrently) and return the JSON each
prints on its last line that starts with ``RESULT_PREFIX``. Simulators that allow one engine per
process (MetaDrive) are tested this way.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

REPO_ROOT = Path(__file__).resolve().parent.parent
RESULT_PREFIX = "@@RESULT "


def run_scripts(*codes: str, timeout: float = 120.0, env: dict[str, str] | None = None) -> list[Any]:
    """Run each snippet in its own fresh ``python -c`` process, all at once; return their results.

    A snippet reports by printing ``RESULT_PREFIX + json.dumps(obj)``; the last such line counts.
    A failing process or a missing result fails the test with the process's output tail.
    """
    penv = {**os.environ, "PYTHONPATH": str(REPO_ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
            "OMP_NUM_THREADS": "1", **(env or {})}
    procs = [subprocess.Popen([sys.executable, "-c", code], cwd=REPO_ROOT, env=penv, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for code in codes]
    results = []
    for i, proc in enumerate(procs):
        try:
            out, err = proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            for p in procs:
                p.kill()
            pytest.fail(f"script {i} did not finish within {timeout} s")
        lines = [ln for ln in out.splitlines() if ln.startswith(RESULT_PREFIX)]
        if proc.returncode != 0 or not lines:
            pytest.fail(f"script {i} exited with {proc.returncode} and no result; output tail:\n"
                        f"{out[-2000:]}\n--- stderr ---\n{err[-4000:]}")
        results.append(json.loads(lines[-1][len(RESULT_PREFIX):]))
    return results


@pytest.fixture(scope="session")
def isolated() -> Any:
    """The :func:`run_scripts` helper as a fixture."""
    return run_scripts


@pytest.fixture(scope="module")
def one_thread():
    """Tiny graphs run ~10x faster on one torch thread on a shared 2-core machine."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
