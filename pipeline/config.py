"""The campaign YAML as pydantic models; errors name the file, the line and the field.

Core sections (camera, tilt, lvdt) own a few keys; every other key of a sensor section belongs
to its plugin and is validated by that plugin's own ``Config`` model. A top-level key that is a
mapping with a ``plugin`` key is a third-party sensor section; any other unknown key is an error.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

from pipeline.core import Board, Intrinsics, PixelBox, UserError, color_filter_of, is_secret_key
from pipeline.estimation import YAW_SIGMA_DEG, get_method
from plugins.registry import PluginError, get_plugin


class ConfigError(UserError, ValueError):
    """A user error in a campaign file: ``file:line: field: what was expected``."""

    def __init__(self, file: str, field: str, message: str, line: int | None = None):
        self.file, self.field, self.line = file, field, line
        where = f"{file}:{line}" if line else file
        text = f"{where}: {field}: {message}" if field else f"{where}: {message}"
        # user text (a key, a value) may hold line breaks: the message stays one line
        super().__init__(text.replace("\r", "\\r").replace("\n", "\\n"))


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class IntrinsicsModel(_Strict):
    fx: float = Field(gt=0)
    fy: float = Field(gt=0)
    cx: float
    cy: float
    dist: list[float] = Field(default_factory=lambda: [0.0] * 5)

    @field_validator("dist")
    @classmethod
    def _five_terms(cls, v: list[float]) -> list[float]:
        if len(v) not in (4, 5):
            raise ValueError("expected [k1, k2, p1, p2] or [k1, k2, p1, p2, k3] (OpenCV order)")
        return list(v) + [0.0] * (5 - len(v))

    def to_intrinsics(self) -> Intrinsics:
        return Intrinsics(self.fx, self.fy, self.cx, self.cy, tuple(self.dist))


class CalibrationBoardModel(_Strict):
    """The board photographed in the calibration images, when it is none of the targets."""

    cols: int = Field(ge=2)
    rows: int = Field(ge=2)
    square_mm: float = Field(gt=0)


class BurstModel(_Strict):
    frames: int = Field(10, ge=1)
    fps: float = Field(10.0, gt=0)


class _Section(BaseModel):
    """A sensor section: core keys here, the rest validated by the plugin's Config."""

    model_config = ConfigDict(extra="allow", frozen=False)
    plugin: str
    plugin_config: Any = Field(default=None, exclude=True)

    def plugin_keys(self) -> dict:
        return dict(self.model_extra or {})


class CameraSection(_Section):
    plugin: str = "replay"
    width: int = Field(gt=0)
    height: int = Field(gt=0)
    intrinsics: IntrinsicsModel | None = None
    intrinsics_sigma: dict[str, float] | None = None
    calibration: str | None = None        # folder of calibration images (archive: calibration/)
    # the board in those images: a target's name or {cols, rows, square_mm}; default the moving target's
    calibration_board: str | CalibrationBoardModel | None = None
    burst: BurstModel = BurstModel()
    # mono, or a colour camera's Bayer mosaic (bayer_rg = RGGB from the top-left pixel, ...):
    # a key of pipeline.core.COLOR_FILTERS, the one table of camera colours
    color: str = "mono"

    @field_validator("color")
    @classmethod
    def _known_color(cls, v: str) -> str:
        color_filter_of(v)                        # ValueError naming the known colours
        return v


class TiltSection(_Section):
    mounting: list[list[float]] = Field(
        default_factory=lambda: [[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]
    )
    # one-sigma of a burst-mean reading; None (default): from the sensor's own series (Allan
    # deviation at the burst length and its drift, docs/estimation.md "Noise model from the data")
    sigma_deg: float | None = Field(None, gt=0)

    @field_validator("mounting")
    @classmethod
    def _rotation(cls, v: list[list[float]]) -> list[list[float]]:
        R = np.asarray(v, dtype=float)
        if R.shape != (3, 3):
            raise ValueError("expected a 3×3 rotation matrix R_cs (v_camera = R_cs @ v_sensor)")
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-3) or np.linalg.det(R) < 0:
            raise ValueError("expected a proper rotation matrix (orthonormal, determinant +1)")
        return v

    @property
    def R_cs(self) -> np.ndarray:
        return np.asarray(self.mounting, dtype=float)


class SeriesSection(_Section):
    pass




class TargetModel(_Strict):
    cols: int = Field(ge=2)
    rows: int = Field(ge=2)
    square_mm: float = Field(gt=0)
    roi: PixelBox | None = None
    role: Literal["stationary", "moving"] | None = None

    def board(self) -> Board:
        return Board(self.cols, self.rows, self.square_mm)


_DURATION = re.compile(r"^\s*(\d+(?:\.\d+)?)\s*(ms|s|sec|min|m|h|d)?\s*$")
_UNIT_S = {"ms": 1e-3, "s": 1.0, "sec": 1.0, None: 1.0, "min": 60.0, "m": 60.0, "h": 3600.0, "d": 86400.0}


def parse_duration_s(value: str | float) -> float:
    """'10min', '30 s', '1h', 600 → seconds."""
    if isinstance(value, (int, float)):
        return float(value)
    m = _DURATION.match(str(value))
    if not m:
        raise ValueError(f"expected a duration like '10min', '30s', '1h', got {value!r}")
    return float(m.group(1)) * _UNIT_S[m.group(2)]


class ScheduleModel(_Strict):
    every: str | float = "10min"
    # serve: the slow interval schedule catching captures whose event was missed (default 10 × every)
    process_every: str | float | None = None
    duration: str | float | None = None        # campaign length, for `campaign status` days left
    debounce: str | float = "2s"               # serve: a burst of capture events within this is one run
    batch_resolve_at: str | None = "02:00"     # serve: nightly full re-solve, host-local HH:MM; null: none

    @field_validator("every", "process_every", "duration", "debounce")
    @classmethod
    def _duration(cls, v):
        if v is not None:
            parse_duration_s(v)
        return v

    @field_validator("batch_resolve_at")
    @classmethod
    def _clock_time(cls, v):
        if v is not None:
            hh_mm = re.fullmatch(r"([01]?\d|2[0-3]):([0-5]\d)", str(v).strip())
            if not hh_mm:
                raise ValueError(f"expected a host-local time like '02:00', got {v!r}")
        return v

    @property
    def every_s(self) -> float:
        return parse_duration_s(self.every)

    @property
    def process_every_s(self) -> float:
        if self.process_every is None:
            return 10.0 * self.every_s
        return parse_duration_s(self.process_every)

    @property
    def debounce_s(self) -> float:
        return parse_duration_s(self.debounce)

    @property
    def batch_resolve_cron(self) -> str | None:
        """The nightly re-solve as a cron line ("MM HH * * *"), None when disabled."""
        if self.batch_resolve_at is None:
            return None
        hh, mm = str(self.batch_resolve_at).strip().split(":")
        return f"{int(mm)} {int(hh)} * * *"


# The slow part of shimmer (common to a burst's frames, so no burst averages it) relative to the
# per-frame board-scale scatter: the default of processing.slow_shimmer_ratio. Measured on
# rendered bursts by benchmarks/burst_sigma.py: ~0.5 on the `default` profile (long waves),
# ~0.3 on `paper` (short waves); a site property (docs/estimation.md).
SLOW_SHIMMER_RATIO = 0.5


class ProcessingModel(_Strict):
    """Optional processing settings (documented extension of the contract)."""

    methods: list[str] = ["graph"]                            # names in the method registry
    corner_sigma_px: float | None = Field(None, gt=0)
    pier_rotation: bool = False
    # graph: the camera's yaw about gravity vs the reference capture (the tilt sensor cannot see
    # it); null releases it to the boards alone (docs/estimation.md "The graph")
    yaw_sigma_deg: float | None = Field(YAW_SIGMA_DEG, gt=0)
    camera_drift_sigma_mm: float | None = Field(None, gt=0)   # graph: camera between-factor
    # graph: refine the intrinsics on the monitoring frames (true), hold them at the
    # calibration and carry its covariance (false), or refine only the aspect fx − fy
    # ("aspect"); null: held with a calibration (camera.intrinsics_sigma, which import
    # writes), refined without one (docs/estimation.md)
    refine_intrinsics: bool | Literal["aspect"] | None = None
    # burst-common / per-frame corner error; None (default): start at SLOW_SHIMMER_RATIO and let
    # the graph's variance components scale each board's corner sigmas (docs/estimation.md)
    slow_shimmer_ratio: float | None = Field(None, ge=0, le=5)
    window_captures: int | None = Field(1000, ge=10)          # graph: captures per solved window
    keep_versions: int = Field(20, ge=0)   # unnamed result versions kept per method (named, current: always)
    incremental: bool = True              # solve only new captures when the current result allows
    overlap_captures: int = Field(8, ge=0)   # incremental: solved captures re-solved with the new
    detect_range_captures: int = Field(20, ge=1)   # captures per detection range (docs/cluster.md)
    executor: Literal["local", "dask"] = "local"   # where detection ranges run: this process, or Dask
    dask_address: str | None = Field(None, min_length=1)   # a running scheduler, tcp://host:8786
    dask_workers: int = Field(2, ge=1)    # without dask_address: a temporary LocalCluster of these
    dask_processes: bool = True           # LocalCluster workers as processes (false: threads)

    @model_validator(mode="after")
    def _dask_keys(self):
        if self.executor != "dask" and self.dask_address is not None:
            raise ValueError("dask_address: only with executor: dask")
        return self

    @field_validator("methods")
    @classmethod
    def _registered(cls, v: list[str]) -> list[str]:
        for name in v:
            get_method(name)          # an unknown name: "unknown method 'x'; known: ..."
        return v


# --- alerts (docs/alerts.md) ---------------------------------------------------------------

AXES = ("dx", "dy", "dz", "level_dx", "level_dy", "level_dz")   # results/<method> <axis>_mm


class _Rule(_Strict):
    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)
    name: str = Field(min_length=1, pattern=r"^[^:\n\r]+$")   # events start '<name>: '
    repeat: str | float | None = None       # this rule's repeat interval; null: never (default alerts.repeat)

    @field_validator("repeat")
    @classmethod
    def _duration(cls, v):
        if v is not None:
            parse_duration_s(v)
        return v


class ThresholdRule(_Rule):
    """An axis of one target beyond a limit on ``consecutive`` captures in a row."""

    kind: Literal["threshold"]
    target: str | None = None               # default: the one monitored target
    axis: Literal[AXES]
    abs_above_mm: float | None = Field(None, ge=0)
    above_mm: float | None = None
    below_mm: float | None = None
    consecutive: int = Field(3, ge=1)

    @model_validator(mode="after")
    def _one_limit(self):
        if self.abs_above_mm is None and self.above_mm is None and self.below_mm is None:
            raise ValueError("abs_above_mm: give abs_above_mm, or above_mm and/or below_mm")
        if self.abs_above_mm is not None and (self.above_mm is not None or self.below_mm is not None):
            raise ValueError("abs_above_mm: give abs_above_mm or above_mm/below_mm, not both")
        return self


class RateRule(_Rule):
    """The least-squares rate of an axis over the last ``over`` above a limit (either sign)."""

    kind: Literal["rate"]
    target: str | None = None
    axis: Literal[AXES]
    above_mm_per_day: float = Field(gt=0)
    over: str | float = "1d"

    @field_validator("over")
    @classmethod
    def _over(cls, v):
        if parse_duration_s(v) <= 0:
            raise ValueError("expected a positive duration like '1d'")
        return v


class TargetLostRule(_Rule):
    """A target not found (no corners used) for at least ``for``."""

    kind: Literal["target_lost"]
    target: str | None = None
    for_: str | float = Field("1h", alias="for")

    @field_validator("for_")
    @classmethod
    def _for(cls, v):
        parse_duration_s(v)
        return v


class NoCaptureRule(_Rule):
    """No capture committed to the store for at least ``for``."""

    kind: Literal["no_capture"]
    for_: str | float = Field("30min", alias="for")

    @field_validator("for_")
    @classmethod
    def _for(cls, v):
        parse_duration_s(v)
        return v


class RunFailedRule(_Rule):
    """The last processing run failed or crashed (resolved by the next completed run)."""

    kind: Literal["run_failed"]


AlertRule = Annotated[ThresholdRule | RateRule | TargetLostRule | NoCaptureRule | RunFailedRule,
                      Field(discriminator="kind")]
RULE_KINDS = ("threshold", "rate", "target_lost", "no_capture", "run_failed")


class AlertsModel(_Strict):
    """``alerts:``: rules on the current result of ``method``, notified through apprise URLs."""

    method: str = "graph"
    repeat: str | float | None = "6h"       # re-notify an active alert this often (null: never)
    notify: list[str] = Field(default_factory=list)   # apprise URLs, ${VAR}, env:VAR, block:NAME
    rules: list[AlertRule] = Field(default_factory=list)

    @field_validator("method")
    @classmethod
    def _registered(cls, v: str) -> str:
        get_method(v)
        return v

    @field_validator("repeat")
    @classmethod
    def _repeat(cls, v):
        if v is not None:
            parse_duration_s(v)
        return v

    @field_validator("notify")
    @classmethod
    def _urls(cls, v: list[str]) -> list[str]:
        for url in v:
            if url.startswith(("block:", "env:")):
                if not re.fullmatch(r"(block|env):[\w.-]+", url):
                    raise ValueError("expected block:NAME (a Prefect Secret block) or env:VARIABLE")
            elif "://" not in url:
                raise ValueError("expected an apprise URL (json://host/path, mailto://..., "
                                 "slack://...), env:VARIABLE or block:NAME")
        return v

    @field_validator("rules")
    @classmethod
    def _unique(cls, v: list) -> list:
        names = [r.name for r in v]
        for name in names:
            if names.count(name) > 1:
                raise ValueError(f"rule name {name!r} is used twice (names key the alert state)")
        return v


class Campaign(_Strict):
    name: str = Field(min_length=1)
    store: str | None = None
    camera: CameraSection
    tilt: TiltSection | None = None
    lvdt: SeriesSection | None = None
    targets: dict[str, TargetModel]
    reference_capture: int = Field(0, ge=0)
    schedule: ScheduleModel = ScheduleModel()
    processing: ProcessingModel = ProcessingModel()
    sensors: dict[str, SeriesSection] = Field(default_factory=dict)  # third-party sections
    alerts: AlertsModel | None = None

    @model_validator(mode="after")
    def _targets(self):
        if len(self.targets) < 2:
            raise ValueError("targets: expected at least a stationary and a moving target")
        roles = self.roles()
        if "stationary" not in roles.values():
            raise ValueError("targets: no stationary target (name one 'stationary' or set role: stationary)")
        if "moving" not in roles.values():
            raise ValueError("targets: no monitored target (role: moving)")
        patterns = [(t.cols, t.rows) for t in self.targets.values()]
        for name, t in self.targets.items():
            if patterns.count((t.cols, t.rows)) > 1 and t.roi is None:
                raise ValueError(f"targets.{name}.roi: required when two targets have the same pattern")
        board = self.camera.calibration_board
        if isinstance(board, str) and board not in self.targets:
            raise ValueError(f"camera.calibration_board: {board!r} is not a target "
                             f"({', '.join(self.targets)}); or give {{cols, rows, square_mm}}")
        self._alert_targets()
        return self

    def _alert_targets(self) -> None:
        """Each target rule names a monitored target (or there is one to default to); a level
        axis needs the tilt section."""
        moving = [n for n, r in self.roles().items() if r == "moving"]
        for i, rule in enumerate(self.alerts.rules if self.alerts else ()):
            if not hasattr(rule, "target"):
                continue
            if rule.target is None and len(moving) > 1:
                raise ValueError(f"alerts.rules.{i}.target: required with several monitored "
                                 f"targets ({', '.join(moving)})")
            if getattr(rule, "axis", "").startswith("level_") and self.tilt is None:
                raise ValueError(f"alerts.rules.{i}.axis: {rule.axis} needs a tilt section "
                                 "(the level frame comes from gravity)")
            if rule.target is not None and rule.target not in moving:
                raise ValueError(f"alerts.rules.{i}.target: {rule.target!r} is not a monitored "
                                 f"target ({', '.join(moving)})")

    def roles(self) -> dict[str, str]:
        return {
            n: t.role or ("stationary" if n == "stationary" else "moving") for n, t in self.targets.items()
        }

    def sensor_sections(self) -> dict[str, _Section]:
        """Every section that names a plugin: camera, tilt, lvdt and third-party ones."""
        out: dict[str, _Section] = {"camera": self.camera}
        if self.tilt is not None:
            out["tilt"] = self.tilt
        if self.lvdt is not None:
            out["lvdt"] = self.lvdt
        out.update(self.sensors)
        return out


_CORE_KEYS = set(Campaign.model_fields) - {"sensors"}


# --- loading -------------------------------------------------------------------------------

def line_of(root: yaml.Node | None, path: tuple) -> int | None:
    """1-based line of the YAML node at ``path`` (deepest existing ancestor)."""
    node, line = root, (root.start_mark.line + 1 if root is not None else None)
    for key in path:
        if isinstance(node, yaml.MappingNode):
            nxt = next((v for k, v in node.value if k.value == str(key)), None)
            if nxt is None:
                nxt = next((k for k, _ in node.value if k.value == str(key)), None)
        elif isinstance(node, yaml.SequenceNode) and isinstance(key, int) and key < len(node.value):
            nxt = node.value[key]
        else:
            nxt = None
        if nxt is None:
            break
        node, line = nxt, nxt.start_mark.line + 1
    return line


def _explain(err: dict) -> str:
    msg = err["msg"]
    if err["type"] == "extra_forbidden":
        return "unknown key"
    if err["type"] == "missing":
        return "required key is missing"
    got = err.get("input")
    secret = any(is_secret_key(str(part)) for part in err.get("loc", ()))
    if err["type"] not in ("value_error",) and not isinstance(got, (dict, list)) and not secret:
        msg += f" (got {got!r})"
    return msg.removeprefix("Value error, ")


MAX_NODES = 100_000        # YAML nodes after expanding aliases: far above any campaign


def _check_nodes(root: yaml.Node | None, file: str) -> None:
    """Refuse duplicate keys, recursive aliases and alias bombs (billion laughs) before
    anything walks the loaded data, which would expand every alias."""
    sizes: dict[int, int] = {}

    def size(node: yaml.Node) -> int:
        if id(node) in sizes:
            if sizes[id(node)] < 0:
                raise ConfigError(file, "", "recursive YAML alias", node.start_mark.line + 1)
            return sizes[id(node)]
        sizes[id(node)] = -1
        total = 1
        if isinstance(node, yaml.MappingNode):
            seen = set()
            for key, value in node.value:
                if isinstance(key, yaml.ScalarNode) and key.tag != "tag:yaml.org,2002:merge":
                    if (key.tag, key.value) in seen:
                        raise ConfigError(file, str(key.value), "duplicate key",
                                          key.start_mark.line + 1)
                    seen.add((key.tag, key.value))
                total += size(key) + size(value)
        elif isinstance(node, yaml.SequenceNode):
            total += sum(size(item) for item in node.value)
        if total > MAX_NODES:
            raise ConfigError(file, "", f"YAML expands to over {MAX_NODES} nodes (an alias bomb?)",
                              node.start_mark.line + 1)
        sizes[id(node)] = total
        return total

    if root is not None:
        size(root)


def _load_yaml(text: str, file: str):
    """(composed node tree, loaded data); ConfigError on invalid, hostile or too deep YAML."""
    try:
        root = yaml.compose(text, Loader=yaml.SafeLoader)
        _check_nodes(root, file)
        return root, yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ConfigError(file, "", f"not valid YAML: {problem}", mark.line + 1 if mark else None) from None
    except RecursionError:
        raise ConfigError(file, "", "YAML nested too deeply") from None
    except ConfigError:
        raise
    except (ValueError, TypeError) as exc:       # PyYAML's constructors: `!!float abc`
        raise ConfigError(file, "", f"not valid YAML: {exc}") from None


def parse_campaign(text: str, file: str = "<campaign>", base_dir: Path | None = None,
                   validate_plugins: bool = True) -> Campaign:
    """Validate campaign YAML text; raise ConfigError naming file, line and field."""
    root, raw = _load_yaml(text, file)
    if not isinstance(raw, dict):
        raise ConfigError(file, "", "expected a mapping of campaign keys")
    raw = dict(raw)
    sensors = {}
    for key in [k for k in raw if k not in _CORE_KEYS]:
        value = raw.pop(key)
        if isinstance(value, dict) and "plugin" in value:
            sensors[key] = value
        else:
            raise ConfigError(file, str(key), "unknown key (a sensor section needs a 'plugin' key)",
                              line_of(root, (key,)))
    raw["sensors"] = sensors
    try:
        campaign = Campaign.model_validate(raw)
    except ValidationError as exc:
        err = exc.errors()[0]
        loc = tuple(err["loc"])
        if loc and loc[0] == "sensors":
            loc = loc[1:]
        if loc[:2] == ("alerts", "rules") and len(loc) > 3 and loc[3] in RULE_KINDS:
            loc = loc[:3] + loc[4:]           # the discriminator's tag is not a key of the file
        elif loc[:2] == ("alerts", "rules") and err["type"] in ("union_tag_invalid",
                                                                 "union_tag_not_found"):
            loc, err = loc + ("kind",), {**err, "msg": f"expected one of {', '.join(RULE_KINDS)}"}
        field = ".".join(str(p) for p in loc)
        msg = _explain(err)
        if not field and ":" in msg:
            field, msg = (s.strip() for s in msg.split(":", 1))
            loc = tuple(int(p) if p.isdigit() else p for p in field.split("."))
        raise ConfigError(file, field, msg, line_of(root, loc)) from None
    if campaign.camera.intrinsics is None:
        calib = Path(campaign.camera.calibration or "calibration")
        if base_dir is not None and not calib.is_absolute():
            calib = base_dir / calib
        if not calib.is_dir():
            raise ConfigError(file, "camera.intrinsics",
                              "required unless calibration images are given (camera.calibration or "
                              "a calibration/ folder beside the file)", line_of(root, ("camera",)))
    if validate_plugins:
        _validate_plugin_sections(campaign, file, root)
    return campaign


def _validate_plugin_sections(campaign: Campaign, file: str, root) -> None:

    for name, section in campaign.sensor_sections().items():
        try:
            cls = get_plugin(section.plugin)
        except PluginError as exc:
            raise ConfigError(file, f"{name}.plugin", str(exc), line_of(root, (name, "plugin"))) from None
        try:
            section.plugin_config = cls.Config.model_validate(section.plugin_keys())
        except ValidationError as exc:
            err = exc.errors()[0]
            loc = (name, *err["loc"])
            raise ConfigError(file, ".".join(map(str, loc)),
                              f"{_explain(err)} (plugin {section.plugin})", line_of(root, loc)) from None


def _read_text(path: Path) -> str:
    """A config file's text; ConfigError naming the file when it cannot be read as UTF-8."""
    try:
        return path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(str(path), "", f"cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(str(path), "", f"not UTF-8 text (byte {exc.start})") from None


def load_campaign(path: str | Path, validate_plugins: bool = True) -> Campaign:
    """Read and validate a campaign YAML file."""
    path = Path(path)
    text = _read_text(path)
    return parse_campaign(text, str(path), path.parent, validate_plugins)


# --- fleet file (docs/fleet.md) ------------------------------------------------------------

class ExecutorModel(_Strict):
    """Where detection runs, for every store of a fleet (the ``processing`` keys of that name)."""

    executor: Literal["local", "dask"] | None = None
    dask_address: str | None = Field(None, min_length=1)
    dask_workers: int | None = Field(None, ge=1)
    dask_processes: bool | None = None


class FleetModel(_Strict):
    """A fleet file: the campaign stores one ``hivbdm process --fleet`` run processes, in order."""

    stores: list[str] = Field(min_length=1)
    executor: ExecutorModel | None = None


def load_fleet(path: str | Path) -> tuple[list[str], dict]:
    """The stores of a fleet file (a local path relative to the file's folder is resolved
    against it) and its executor keys ({} when none); ConfigError naming file, line, field."""
    path = Path(path)
    text = _read_text(path)
    root, raw = _load_yaml(text, str(path))
    if not isinstance(raw, dict):
        raise ConfigError(str(path), "", "expected a mapping with a 'stores' list")
    try:
        fleet = FleetModel.model_validate(raw)
    except ValidationError as exc:
        err = exc.errors()[0]
        loc = tuple(err["loc"])
        raise ConfigError(str(path), ".".join(map(str, loc)), _explain(err),
                          line_of(root, loc)) from None
    stores = [s if "://" in s or Path(s).is_absolute() else str(path.parent / s)
              for s in fleet.stores]
    executor = {} if fleet.executor is None else fleet.executor.model_dump(exclude_none=True)
    return stores, executor
