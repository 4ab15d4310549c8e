"""Plugin discovery: entry points, lazy imports, broken and unknown plugins, a third-party sensor."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from tests.conftest import ROOT, run_cli

HEAVY = ("gi", "pymodbus", "serial", "gtsam", "prefect", "dask", "distributed", "prefect_dask")
BUILTINS = {"replay", "synthetic", "synthetic-tilt", "synthetic-lvdt", "gige", "cx1", "lvdt-modbus"}


def test_import_pipeline_stays_light():
    code = ("import sys, pipeline, pipeline.config, pipeline.cli, pipeline.core._geometry, "
            "pipeline.processing._compose, pipeline.processing._steps, pipeline.processing._ranges, plugins.registry, plugins.base, stores; "
            "from plugins.registry import available_plugins; available_plugins(); "
            f"print([m for m in {HEAVY!r} if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                         check=False)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_builtins_registered_through_entry_points(fresh_plugins):
    from plugins.registry import available_plugins

    infos = available_plugins()
    assert BUILTINS <= set(infos)
    assert all(infos[n].package == "hivbdm" for n in BUILTINS)


def test_unknown_plugin_error_lists_installed(fresh_plugins):
    from plugins.registry import PluginError, get_plugin

    with pytest.raises(PluginError, match=r"unknown plugin 'laser'.*replay"):
        get_plugin("laser")


@pytest.fixture(scope="module")
def installed_example(tmp_path_factory, example_plugin_site) -> Path:
    """The example thermometer (installed for the session) plus a broken plugin package."""
    target = tmp_path_factory.mktemp("site")
    broken = tmp_path_factory.mktemp("broken_src")
    (broken / "pyproject.toml").write_text(textwrap.dedent("""\
        [build-system]
        requires = ["setuptools>=68"]
        build-backend = "setuptools.build_meta"
        [project]
        name = "hivbdm-broken"
        version = "0.0.1"
        [project.entry-points."hivbdm.sensors"]
        broken = "hivbdm_broken:Nope"
        [tool.setuptools]
        py-modules = ["hivbdm_broken"]
        """))
    (broken / "hivbdm_broken.py").write_text("raise ImportError('needs libfoo')\n")
    out = subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps",
                          "--no-build-isolation", "--target", str(target), str(broken)],
                         capture_output=True, text=True, check=False)
    assert out.returncode == 0, out.stderr
    return Path(f"{target}:{example_plugin_site}")


def test_third_party_plugin_appears_in_listing(installed_example):
    out = run_cli("plugins", env={"PYTHONPATH": f"{installed_example}:{ROOT}"})
    assert out.returncode == 0, out.stderr
    row = next(line for line in out.stdout.splitlines() if line.startswith("thermometer"))
    assert "series" in row and "hivbdm-thermometer" in row and "air temperature" in row
    assert "replay" in out.stdout
    # the broken one warns, naming itself, and is skipped
    assert "broken" in out.stderr and "needs libfoo" in out.stderr
    assert not any(line.startswith("broken") for line in out.stdout.splitlines())


def test_third_party_section_validated_by_its_model(installed_example, tmp_path):
    from tests.test_config import MINIMAL

    env = {"PYTHONPATH": f"{installed_example}:{ROOT}"}
    good = tmp_path / "good.yaml"
    good.write_text(MINIMAL + "air:\n  plugin: thermometer\n  rate_hz: 2\n")
    out = run_cli("validate", str(good), env=env)
    assert out.returncode == 0, out.stderr
    assert "air (thermometer)" in out.stdout
    bad = tmp_path / "bad.yaml"
    bad.write_text(MINIMAL + "air:\n  plugin: thermometer\n  rate_hz: -2\n")
    out = run_cli("validate", str(bad), env=env)
    assert out.returncode == 2
    assert "bad.yaml:11: air.rate_hz" in out.stderr and "plugin thermometer" in out.stderr
