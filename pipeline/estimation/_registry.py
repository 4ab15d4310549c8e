"""The estimator methods: one table of names, each a ``Method`` record with a lazy reference to
its solve function. The command line, the configuration, the processing flow, the report and
the benchmarks read this table; a new method is one module and one ``register_method`` line.

A method's ``solve`` is a ``"module:function"`` string resolved with importlib on the first
call (like an entry point), so registering ``graph`` does not import gtsam.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass

from pipeline.core import CaptureData, MethodResult, UserError
from pipeline.estimation._options import SolveOptions

SolveFunction = Callable[[CaptureData, SolveOptions], MethodResult]


class UnknownMethodError(UserError, ValueError):
    """A method name that is not in the registry."""


class MissingDependencyError(UserError, ImportError):
    """A method whose optional libraries are not installed."""


@dataclass(frozen=True)
class Method:
    """One estimator: its name, a one-line summary for ``--help``, where its solve function
    lives (``"module:function"``, imported on first use), whether it needs tilt readings,
    the optional modules it imports with the pip extra that provides them, and whether a
    processing run may append (``incremental``: a new capture's row solved in a window with
    the reference and the last solved captures equals the batch's; False for a method that
    uses the whole campaign, say its median)."""

    name: str
    summary: str
    solve: str
    needs_tilt: bool
    needs: tuple[str, ...] = ()
    extra: str | None = None
    incremental: bool = True

    def __post_init__(self) -> None:
        module, sep, function = self.solve.partition(":")
        if not (self.name and module and sep and function):
            raise ValueError(f"method {self.name!r}: solve must be 'module:function', "
                             f"got {self.solve!r}")


_METHODS: dict[str, Method] = {}


def register_method(method: Method) -> None:
    """Add ``method`` to the table; a name already taken is a ValueError."""
    if method.name in _METHODS:
        raise ValueError(f"method {method.name!r} is already registered "
                         f"(solve {_METHODS[method.name].solve})")
    _METHODS[method.name] = method


def unregister_method(name: str) -> None:
    """Remove ``name`` from the table (a test that registers a method undoes it with this)."""
    get_method(name)
    del _METHODS[name]


def method_names() -> tuple[str, ...]:
    """The registered names, in registration order (the builtins first)."""
    return tuple(_METHODS)


def get_method(name: str) -> Method:
    """The record of ``name``; an unknown name is a UserError listing the known ones."""
    try:
        return _METHODS[name]
    except KeyError:
        raise UnknownMethodError(f"unknown method {name!r}; known: "
                                 f"{', '.join(_METHODS)}") from None


def solve(method_name: str, data: CaptureData,
          options: SolveOptions | None = None) -> MethodResult:
    """Run one method on a campaign (or a window of it)."""
    return solve_function(method_name)(data, options or SolveOptions())


def solve_function(name: str) -> SolveFunction:
    """A method's solve function, imported on first use (then from ``sys.modules``); a missing
    optional module is a one-line UserError naming the pip extra."""
    method = get_method(name)
    for module in method.needs:
        try:
            importlib.import_module(module)
        except ImportError:
            extra = f": install hivbdm[{method.extra}]" if method.extra else ""
            raise MissingDependencyError(f"method {name!r} needs {module}{extra}") from None
    module, _, function = method.solve.partition(":")
    try:
        return getattr(importlib.import_module(module), function)
    except AttributeError:
        raise ImportError(f"method {name!r}: {module} has no {function!r}") from None


for _builtin in (
    Method("stationary", "camera assumed fixed (Eq. 8)",
           "pipeline.estimation._closed_forms:solve_stationary", needs_tilt=False),
    Method("target", "free poses of both boards per capture (Eqs. 9-18)",
           "pipeline.estimation._closed_forms:solve_target", needs_tilt=False),
    Method("tilt", "the paper's HIVBDM: board rotations from the inclinometer (Eqs. 19-21)",
           "pipeline.estimation._closed_forms:solve_tilt", needs_tilt=True),
    Method("graph", "one GTSAM factor graph over all captures (the default)",
           "pipeline.estimation.graph:solve_graph_windows", needs_tilt=False,
           needs=("gtsam",), extra="graph"),
):
    register_method(_builtin)
