"""`make setup` on a fresh machine: pinned installs, a stamp that notices changes, one-line
failures for an unusable Python, the gige plugin's apt packages, no machine paths.

Every case runs `make` for real, in this repository, against a throw-away VENV (mostly with
-n, or stopping before any venv is made); none installs anything or uses the network.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tomllib
from importlib import metadata
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
MIN_PYTHON = re.fullmatch(r">=\s*(\d+\.\d+)", PYPROJECT["project"]["requires-python"]).group(1)
APT = re.search(r"^APT_PACKAGES := (.*)$", (ROOT / "Makefile").read_text(),
                re.MULTILINE).group(1).split()


def make(*args: str, path_prefix: Path | None = None) -> subprocess.CompletedProcess:
    """`make ARGS` in the repository, stdout and stderr together, as if typed at a shell."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("MAKEFLAGS", "MFLAGS", "MAKELEVEL", "MAKEOVERRIDES", "VENV", "PYTHON")}
    if path_prefix is not None:
        env["PATH"] = f"{path_prefix}{os.pathsep}{env['PATH']}"
    return subprocess.run(["make", "--no-print-directory", *args], cwd=ROOT, env=env, text=True,
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, timeout=60, check=False)


def fake(tmp_path: Path, name: str, body: str) -> Path:
    path = tmp_path / name
    path.write_text("#!/bin/sh\n" + body)
    path.chmod(0o755)
    return path


def pins() -> dict[str, str]:
    out = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            name, sep, version = line.partition("==")
            assert sep and version.strip(), f"constraints.txt: {line!r} is not name==version"
            out[canonicalize_name(name)] = version.strip()
    return out


def stamp(venv: Path, missing: str = "") -> Path:
    """An up-to-date stamp (newer than pyproject.toml and constraints.txt)."""
    venv.mkdir(parents=True, exist_ok=True)
    path = venv / ".hivbdm-installed"
    path.write_text(f"extras: all\ngige-missing: {missing}\n")
    newest = max((ROOT / f).stat().st_mtime for f in ("pyproject.toml", "constraints.txt"))
    os.utime(path, (newest + 1, newest + 1))
    return path


def pip_lines(output: str) -> list[str]:
    return [line for line in output.splitlines() if re.search(r"/bin/pip install ", line)]


def test_setup_installs_everything_with_the_constraints(tmp_path):
    run = make("-n", "setup", f"VENV={tmp_path / 'v'}", f"PYTHON={sys.executable}")
    assert run.returncode == 0, run.stdout
    lines = pip_lines(run.stdout)
    assert len(lines) >= 2, run.stdout                          # pip itself, then hivbdm
    for line in lines:
        assert "-c constraints.txt" in line, line


@pytest.mark.parametrize("changed", ["pyproject.toml", "constraints.txt"])
def test_the_stamp_is_rebuilt_when_pyproject_or_constraints_change(tmp_path, changed):
    venv = tmp_path / "v"
    stamp(venv)
    args = ("-n", "setup", f"VENV={venv}", f"PYTHON={sys.executable}")
    assert pip_lines(make(*args).stdout) == []                  # up to date: nothing to install
    rebuilt = make("-W", changed, *args)                        # as if `changed` were just edited
    assert rebuilt.returncode == 0 and pip_lines(rebuilt.stdout), rebuilt.stdout


def test_without_the_gige_apt_packages_setup_says_so_in_one_line(tmp_path):
    # dpkg says none of the packages is installed; the stamp recorded exactly that, so it is
    # up to date and `make setup` prints only the line naming them
    bin_ = tmp_path / "bin"
    bin_.mkdir()
    fake(bin_, "dpkg-query", 'echo "dpkg-query: no packages found matching $3" >&2; exit 1\n')
    venv = tmp_path / "v"
    (venv / "bin").mkdir(parents=True)
    fake(venv / "bin", "python", f'exec "{sys.executable}" "$@"\n')
    env = {**os.environ, "PATH": f"{bin_}{os.pathsep}{os.environ['PATH']}"}
    missing = subprocess.run(["sh", "tools/gige_missing.sh", str(venv / "bin" / "python"), *APT],
                             cwd=ROOT, env=env, capture_output=True, text=True, check=True).stdout.split()
    assert set(APT) <= set(missing)
    stamp(venv, " ".join(missing))
    run = make("setup", f"VENV={venv}", path_prefix=bin_)
    assert run.returncode == 0, run.stdout
    lines = run.stdout.splitlines()
    assert len(lines) == 1 and "gige" in lines[0], run.stdout
    assert all(package in lines[0] for package in missing)
    # once the packages are there (real dpkg, whatever it says), the recorded list is stale
    # and the next `make setup` installs again, gige included if nothing is missing
    stamp(venv, "hivbdm-no-such-package")
    assert pip_lines(make("-n", "setup", f"VENV={venv}").stdout)


def test_an_old_python_is_one_line_and_a_failure(tmp_path):
    old = fake(tmp_path, "python3.10", "echo 3.10.13\n")   # answers the version question only
    venv = tmp_path / "v"
    run = make("setup", f"PYTHON={old}", f"VENV={venv}", "APT_PACKAGES=")   # no apt-get, ever
    assert run.returncode != 0
    lines = run.stdout.splitlines()
    assert len(lines) == 1, run.stdout
    assert "3.10.13" in lines[0] and f">= {MIN_PYTHON}" in lines[0] and "PYTHON=" in lines[0]
    assert not venv.exists()


def test_a_python_without_venv_is_one_line_and_a_failure(tmp_path):
    # a Python 3.12 whose ensurepip is missing, as on Debian without python3.12-venv
    novenv = fake(tmp_path, "python3", 'case "$2" in *ensurepip*)\n'
                  "  echo \"ModuleNotFoundError: No module named 'ensurepip'\" >&2; exit 1;;\n"
                  "esac\necho 3.12.0\n")
    venv = tmp_path / "v"
    run = make("setup", f"PYTHON={novenv}", f"VENV={venv}", "APT_PACKAGES=")
    assert run.returncode != 0
    lines = run.stdout.splitlines()
    assert len(lines) == 1, run.stdout
    assert "ensurepip" in lines[0] and "python3.12-venv" in lines[0]
    assert not venv.exists()


def test_a_missing_python_is_one_line(tmp_path):
    run = make("setup", f"PYTHON={tmp_path / 'nothing-here'}", f"VENV={tmp_path / 'v'}",
               "APT_PACKAGES=")
    assert run.returncode != 0 and len(run.stdout.splitlines()) == 1, run.stdout


def test_the_check_accepts_this_python():
    run = subprocess.run(["sh", "tools/check_python.sh", sys.executable], cwd=ROOT,
                         capture_output=True, text=True, check=False)
    assert (run.returncode, run.stdout, run.stderr) == (0, "", "")


def test_every_requirement_in_pyproject_is_pinned_within_its_range():
    # a dependency added to or tightened in pyproject.toml without `make lock` fails here
    project = PYPROJECT["project"]
    reqs = list(project["dependencies"])
    for items in project["optional-dependencies"].values():
        reqs += [r for r in items if canonicalize_name(Requirement(r).name) != "hivbdm"]
    pinned = pins()
    for text in reqs:
        req = Requirement(text)
        name = canonicalize_name(req.name)
        assert name in pinned, f"{text}: not in constraints.txt (make lock)"
        assert req.specifier.contains(pinned[name], prereleases=True), \
            f"{text}: constraints.txt pins {pinned[name]} (make lock)"


def test_the_installed_dependencies_are_the_pinned_versions():
    """What this venv holds of hivbdm's dependency tree is what constraints.txt says; if not,
    the venv predates the pins: `rm .venv/.hivbdm-installed && make setup`."""
    try:
        metadata.distribution("hivbdm")
    except metadata.PackageNotFoundError:
        pytest.fail("hivbdm is not installed in this venv: make setup")
    pinned = pins()
    extras = set(PYPROJECT["project"]["optional-dependencies"])
    todo = [("hivbdm", extras)]
    done: dict[str, set[str]] = {}
    installed: dict[str, str] = {}
    while todo:
        name, wanted = todo.pop()
        key = canonicalize_name(name)
        if key in done and wanted <= done[key]:
            continue
        try:
            dist = metadata.distribution(name)
        except metadata.PackageNotFoundError:     # e.g. pygobject when gige was left out
            continue
        done[key] = done.get(key, set()) | wanted
        if key != "hivbdm":
            installed[key] = dist.version
        for text in dist.requires or []:
            req = Requirement(text)
            if req.marker is None or any(req.marker.evaluate({"extra": e})
                                         for e in done[key] | {""}):
                todo.append((req.name, set(req.extras)))
    assert len(installed) > 20                     # the walk found the tree
    wrong = {k: (v, pinned.get(k)) for k, v in installed.items() if pinned.get(k) != v}
    assert not wrong, f"installed vs constraints.txt: {wrong}"


def test_extras_without_gige_are_all_the_others():
    out = subprocess.run([sys.executable, "tools/extras.py", "gige"], cwd=ROOT,
                         capture_output=True, text=True, check=True).stdout.strip().split(",")
    listed = Requirement(next(r for r in PYPROJECT["project"]["optional-dependencies"]["all"]
                              if Requirement(r).name == "hivbdm")).extras
    assert set(out) == listed - {"gige"} and "gige" in listed


def test_no_machine_path_in_code_tests_or_makefile():
    bad = ("/wo" + "rk/", "../sha" + "red")        # spelled apart so this file has neither
    skip = {".git", ".venv", "build", "out", "node_modules"}
    hits = []
    for path in ROOT.rglob("*"):
        rel = path.relative_to(ROOT)
        if skip & set(rel.parts) or any(p.startswith(".") for p in rel.parts) or not path.is_file():
            continue
        if path.suffix in (".py", ".sh") or path.name == "Makefile":
            text = path.read_text(errors="replace")
            hits += [f"{rel}: {b}" for b in bad if b in text]
    assert not hits, hits
