"""The import contracts of pyproject.toml hold, and a broken layer is caught."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

from tests.conftest import ROOT

LINT = Path(sys.executable).with_name("lint-imports")


def _lint(cwd: Path) -> subprocess.CompletedProcess:
    # the checked-out packages must win over the editable install of this repository
    env = {"PATH": "/usr/bin:/bin", "PYTHONPATH": str(cwd)}
    return subprocess.run([str(LINT), "--no-cache"], cwd=cwd, capture_output=True, text=True,
                          env=env, check=False)


def test_contracts_are_kept():
    done = _lint(ROOT)
    assert done.returncode == 0, done.stdout[-3000:]
    assert "0 broken" in done.stdout


def _copy(tmp_path: Path) -> Path:
    tree = tmp_path / "tree"
    for name in ("pipeline", "plugins", "stores"):
        shutil.copytree(ROOT / name, tree / name, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tree / "pyproject.toml")
    return tree


def test_core_importing_the_store_breaks_the_leaf_contract(tmp_path):
    tree = _copy(tmp_path)
    geometry = tree / "pipeline" / "core" / "_geometry.py"
    geometry.write_text(geometry.read_text() + "\nimport stores  # noqa: E402,F401\n")
    done = _lint(tree)
    assert done.returncode != 0
    assert "pipeline.core is a leaf" in done.stdout and "BROKEN" in done.stdout


def test_a_private_module_used_across_rooms_breaks_the_faces_contract(tmp_path):
    tree = _copy(tmp_path)
    cli = tree / "pipeline" / "cli.py"
    cli.write_text(cli.read_text() + "\nfrom pipeline.detection._board import grid_indices  # noqa\n")
    done = _lint(tree)
    assert done.returncode != 0
    assert "private modules" in done.stdout and "BROKEN" in done.stdout
