import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
MESHES = EXAMPLES / "meshes"


def run_cli(*args, cwd=None, timeout=120, env=None):
    """Run arxelctl in a real subprocess, as a user would (``env`` adds to the environment)."""
    env = dict(os.environ, COLUMNS="200", **(env or {}))
    return subprocess.run([sys.executable, "-m", "arxeld.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, timeout=timeout, env=env)


@pytest.fixture(autouse=True)
def forget_measurements():
    """Under mutmut, a mutant's tests run in a fork of a process that has run every test once:
    what plans keep in memory (slab pitches, relation tables) would answer from the unmutated
    code, and a mutant of the code computing them would survive unseen."""
    if os.environ.get("MUTANT_UNDER_TEST"):
        from arxeld.design import slabs, solver

        slabs._measured.clear()
        solver.PairTables._kept.clear()


@pytest.fixture
def write_job(tmp_path):
    """Write a job.yaml (and copy the ulna beside it) and return its path."""
    import shutil

    shutil.copy(MESHES / "ulna.stl", tmp_path / "ulna.stl")

    def _write(text: str, name: str = "job.yaml") -> Path:
        p = tmp_path / name
        p.write_text(text)
        return p

    return _write
