import subprocess
import sys
from pathlib import Path

import pytest

from sweet_pipeline.cli import build_parser

SWEET = Path(sys.executable).with_name("sweet")


@pytest.mark.parametrize("verb", [[], ["import"], ["import", "robomimic"], ["annotations"], ["lineage"], ["rebuild"],
                                  ["annotations", "import-release"], ["plan"]])
def test_every_verb_has_help(verb):
    out = subprocess.run([str(SWEET), *verb, "--help"], capture_output=True, text=True, check=True).stdout
    assert "usage: sweet" in out


def test_every_option_is_explained():
    parser = build_parser()
    stack = [parser]
    while stack:
        p = stack.pop()
        for action in p._actions:
            if action.__class__.__name__ == "_SubParsersAction":
                stack.extend(action.choices.values())
            elif action.dest != "help":
                assert action.help, f"{p.prog}: option {action.dest} has no help"


def test_rebuild_needs_a_selection_and_dry_runs_on_an_empty_instance(tmp_path):
    env = {**__import__("os").environ, "DAGSTER_HOME": str(tmp_path / "dagster"), "SWEET_HOME": str(tmp_path),
           "SWEET_PROFILE": "tiny"}
    (tmp_path / "dagster").mkdir()
    bare = subprocess.run([str(SWEET), "rebuild"], capture_output=True, text=True, env=env)
    assert bare.returncode == 2 and "--stale" in bare.stderr
    dry = subprocess.run([str(SWEET), "rebuild", "--stale", "--dry-run"], capture_output=True, text=True, env=env)
    assert dry.returncode == 0 and "nothing is stale" in dry.stdout, dry.stderr[-500:]
