"""Third-party grammars: the example package through its entry point, and bad grammars refused."""

import json
import os
import subprocess
import sys

import pytest

from conftest import EXAMPLES, ROOT

PACKAGE = EXAMPLES / "grammar-plugin"


def _installed(tmp_path, name: str, module: str) -> dict:
    """An environment in which ``module`` is installed as a distribution with an entry point in
    group ``arxeld``, as pip leaves it (a dist-info folder on the path)."""
    dist = tmp_path / "site" / f"{name.replace('-', '_')}-1.0.0.dist-info"
    dist.mkdir(parents=True)
    (dist / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 1.0.0\n")
    (dist / "entry_points.txt").write_text(f"[arxeld]\n{name} = {module}\n")
    path = [str(tmp_path / "site"), str(PACKAGE), str(ROOT / "tests")]
    return dict(os.environ, COLUMNS="200", PYTHONPATH=os.pathsep.join(path))


def _cli(env, *args):
    return subprocess.run([sys.executable, "-m", "arxeld.cli", *map(str, args)], capture_output=True, text=True,
                          env=env, timeout=120)


def test_example_grammar_package_is_a_separate_distribution_with_an_entry_point():
    text = (PACKAGE / "pyproject.toml").read_text()
    assert '[project.entry-points.arxeld]' in text and 'comb = "arxeld_comb"' in text


def test_example_grammar_plans_end_to_end(tmp_path):
    env = _installed(tmp_path, "arxeld-comb", "arxeld_comb")
    listed = _cli(env, "grammar", "list", "--json")
    assert listed.returncode == 0, listed.stderr
    grammars = json.loads(listed.stdout)
    assert set(grammars) == {"basic", "comb"} and len(grammars["comb"]) == 6
    out = tmp_path / "out"
    result = _cli(env, "plan", PACKAGE / "job.yaml", "--out", out)
    assert result.returncode == 0, result.stderr
    report = json.loads((out / "report.json").read_text())
    assert report["grammar"]["name"] == "comb"
    assert report["audit"] == report["audit"] | {"collisions": 0, "floating": 0, "outside": 0}
    # The comb's shapes are what was printed: its configuration 1 is not the basic one.
    assert sum(report["shapes"]["histogram"].values()) == report["arxels"]["leaves"]
    # Without the plugin the job names a grammar nobody registered: one line, exit 2.
    bare = _cli(dict(os.environ, COLUMNS="200"), "plan", PACKAGE / "job.yaml", "--out", tmp_path / "bare")
    assert bare.returncode == 2 and "Traceback" not in bare.stderr
    assert "grammar.name: no grammar named 'comb'" in bare.stderr


@pytest.mark.parametrize("command", [("grammar", "list"), ("plan", EXAMPLES / "ulna" / "job.yaml", "--out", "OUT")])
def test_a_bad_grammar_is_refused_at_registration(tmp_path, command):
    env = _installed(tmp_path, "steep", "plugins_for_tests.bad_grammar")
    args = [str(tmp_path / "out") if a == "OUT" else a for a in command]
    result = _cli(env, *args)
    assert result.returncode == 2, result.stdout
    assert "Traceback" not in result.stderr and len(result.stderr.strip().splitlines()) == 1
    assert "grammar 'steep' configuration 1 stroke 1" in result.stderr and "steeper than the 45° cone" in result.stderr
