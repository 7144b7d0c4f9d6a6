import os
import subprocess
import sys
from collections.abc import Callable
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


def post(x: float, z0: float, z1: float) -> list[tuple[float, float, float]]:
    """A vertical polyline at (x, 0) from z0 to z1: a post, or a piece of one."""
    return [(x, 0.0, z0), (x, 0.0, z1)]


def segments_of(polylines: list) -> Callable:
    """``segments(p0, p1)`` over pieces given as polylines, as ``toolpath.Pieces.segments``
    answers it: the printed segments of pieces p0 .. p1 - 1 (starts, ends, piece of each)."""
    import numpy as np

    a = [np.array(p[:-1], float) for p in polylines]
    b = [np.array(p[1:], float) for p in polylines]
    owner = np.concatenate([np.full(len(x), i) for i, x in enumerate(a)])
    a, b = np.concatenate(a), np.concatenate(b)

    def segments(p0, p1):
        sel = (owner >= p0) & (owner < p1)
        return a[sel], b[sel], owner[sel]

    return segments


def plan_with_and_without(tmp_path_factory, job: dict, names: tuple[str, str], module, attr: str, stand_in) -> dict:
    """Plan ``job`` twice: as it is (``names[0]``) and with ``module.attr`` replaced by
    ``stand_in`` (``names[1]``); {name: (report, print.gcode's text)}."""
    import yaml

    from arxeld.job import load_job
    from arxeld.pipeline import run
    from arxeld.pluginmanager import make_plugin_manager

    plans = {}
    for name in names:
        folder = tmp_path_factory.mktemp("".join(c if c.isalnum() else "-" for c in name))
        (folder / "job.yaml").write_text(yaml.safe_dump(job))
        patch = pytest.MonkeyPatch()
        if name != names[0]:
            patch.setattr(module, attr, stand_in)
        try:
            report = run(load_job(folder / "job.yaml"), make_plugin_manager(entry_points=False), folder)
        finally:
            patch.undo()
        plans[name] = (report, (folder / "print.gcode").read_text())
    return plans
