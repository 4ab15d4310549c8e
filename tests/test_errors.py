"""One user-error type: every user-facing error class is a ``pipeline.core.UserError``, and the
command line turns any of them into one line and exit code 2."""

from __future__ import annotations

import ast

import pytest

from pipeline import cli
from pipeline.acquisition import ArchiveError
from pipeline.config import ConfigError
from pipeline.core import UserError
from pipeline.estimation import MissingDependencyError, UnknownMethodError
from pipeline.processing import read_truth
from plugins.base import CameraFormatError
from plugins.gige import AravisMissing, GigEConfigError
from plugins.registry import PluginError
from stores import StoreError, StoreNotFoundError
from tests.conftest import ROOT

USER_ERRORS = {
    ConfigError: ValueError, ArchiveError: ValueError, StoreError: ValueError,
    StoreNotFoundError: FileNotFoundError, PluginError: ValueError, GigEConfigError: ValueError,
    AravisMissing: ImportError, UnknownMethodError: ValueError, MissingDependencyError: ImportError,
    CameraFormatError: ValueError,
}
# Errors that never reach the user as such: a sensor fault is logged, counted and retried;
# a CX-1 line error is one bad sentence.
INTERNAL_ERRORS = {"SensorFault", "LineError", "NotifyError",   # NotifyError: logged and counted, never raised to the user
                   "CorruptFrameError",   # caught by detection: the frame is flagged UNREADABLE
                   "LeaseRefused"}        # stores/_s3: raised to the user as a StoreError


@pytest.mark.parametrize("cls", list(USER_ERRORS), ids=lambda c: c.__name__)
def test_each_user_error_is_a_user_error(cls):
    assert issubclass(cls, UserError)
    assert issubclass(cls, USER_ERRORS[cls])        # callers catching the builtin still do


def test_every_error_class_of_the_project_is_classified():
    """A new exception class is either a UserError (listed above) or known to be internal."""
    known = {c.__name__ for c in USER_ERRORS} | INTERNAL_ERRORS | {"UserError"}
    found = set()
    for path in [*ROOT.glob("pipeline/**/*.py"), *ROOT.glob("plugins/**/*.py"), *ROOT.glob("stores/*.py")]:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ClassDef) and any(
                    isinstance(b, ast.Name) and (b.id.endswith(("Error", "Exception", "Missing"))
                                                 or b.id == "UserError") for b in node.bases):
                found.add(node.name)
    assert found <= known, f"classify these error classes: {sorted(found - known)}"
    assert {c.__name__ for c in USER_ERRORS} <= found


@pytest.mark.parametrize("exc", [ConfigError("campaign.yaml", "camera.width", "expected an integer", 7),
                                 StoreNotFoundError("x.zarr: no campaign store there"),
                                 PluginError("unknown plugin 'laser'; installed plugins: replay")],
                         ids=lambda e: type(e).__name__)
def test_cli_prints_any_user_error_as_one_line_exit_2(monkeypatch, capsys, exc):
    def fail(args):
        raise exc

    monkeypatch.setattr(cli, "cmd_validate", fail)
    assert cli.main(["validate", "campaign.yaml"]) == 2
    err = capsys.readouterr().err
    assert err == f"error: {exc}\n"


def test_cli_other_errors_are_exit_1_with_their_type(monkeypatch, capsys):
    def fail(args):
        raise RuntimeError("boom")

    monkeypatch.setattr(cli, "cmd_validate", fail)
    assert cli.main(["validate", "campaign.yaml"]) == 1
    assert "RuntimeError: boom" in capsys.readouterr().err


def test_a_missing_truth_file_is_a_user_error(tmp_path):
    with pytest.raises(UserError, match="truth.csv: cannot read"):
        read_truth(tmp_path / "truth.csv")
