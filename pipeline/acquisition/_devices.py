"""Does the camera section describe the frames the camera delivers? Checked at `validate` and
before the first capture of `acquire` / `campaign serve`.

A 640x480 section against a camera that sends 2592x2048 frames would otherwise store a campaign
of UNREADABLE frames; a mono section against a Bayer pixel format would detect on a mosaic. The
comparison is :func:`format_mismatches` (pure); :func:`check_camera` asks the camera plugin's
``delivered_format()`` and turns a disagreement into one ConfigError line naming the file, the
field and both values.
"""

from __future__ import annotations

from pathlib import Path

import yaml

from pipeline.config import ConfigError, line_of
from pipeline.core import COLOR_FILTERS
from plugins.base import CameraFormatError, DeliveredFormat, SensorContext, SensorFault
from plugins.registry import get_plugin


def _describe_color(color: str, pixel_format: str | None) -> str:
    """'BayerRG8 (an RGGB mosaic)', 'mono', ...: what a camera of ``color`` sends."""
    pattern = COLOR_FILTERS[color]
    what = f"an {pattern} mosaic" if pattern else "mono"
    return f"{pixel_format} ({what})" if pixel_format else what


def format_mismatches(width_px: int, height_px: int, color: str, delivered: DeliveredFormat,
                      plugin: str) -> list[tuple[str, str]]:
    """(field, message) for each way the camera section (``width_px`` x ``height_px``, ``color``)
    disagrees with what the ``plugin`` camera delivers; empty when they agree or it cannot tell."""
    problems = []
    delivered_w, delivered_h = delivered.width_px, delivered.height_px
    if delivered_w is not None and delivered_h is not None \
            and (delivered_w, delivered_h) != (width_px, height_px):
        fields = [name for name, asked, got in (("width", width_px, delivered_w),
                                                ("height", height_px, delivered_h)) if asked != got]
        fix = " and ".join(f"camera.{name}: {delivered_w if name == 'width' else delivered_h}"
                           for name in fields)
        message = (f"{width_px}x{height_px} but the {plugin} camera delivers "
                   f"{delivered_w}x{delivered_h} frames ({delivered.source}): set {fix}")
        problems.append((", ".join(f"camera.{name}" for name in fields), message))
    if delivered.color is not None and delivered.color != color:
        message = (f"{color!r} but the {plugin} camera delivers "
                   f"{_describe_color(delivered.color, delivered.pixel_format)} frames "
                   f"({delivered.source}): set camera.color: {delivered.color}")
        problems.append(("camera.color", message))
    return problems


def camera_plugin(campaign):
    """The campaign's camera plugin, built (not opened) as acquisition builds it."""
    section = campaign.camera
    cls = get_plugin(section.plugin)
    config = section.plugin_config or cls.Config.model_validate(section.plugin_keys())
    return cls(config=config, context=SensorContext(section="camera", campaign=campaign))


def check_camera(campaign, config_path: str | Path | None = None, camera=None) -> str | None:
    """ConfigError (one line: file, field, both values) when the camera section disagrees with
    what the camera delivers; else a note when the camera could not be asked, or None.

    ``camera``: the plugin instance to ask (default: one built from the campaign).
    """
    camera = camera if camera is not None else camera_plugin(campaign)
    section = campaign.camera
    file = str(config_path) if config_path else f"campaign {campaign.name!r}"
    try:
        delivered = camera.delivered_format()
    except CameraFormatError as exc:
        raise ConfigError(file, f"camera.{exc.field}", str(exc),
                          _line(config_path, ("camera", exc.field))) from None
    except SensorFault as exc:
        return f"could not check what the {section.plugin} camera delivers: {exc.message}"
    problems = format_mismatches(section.width, section.height, section.color, delivered,
                                 section.plugin)
    if problems:
        first = problems[0][0].split(",")[0].removeprefix("camera.")
        raise ConfigError(file, ", ".join(f for f, _ in problems),
                          "; ".join(m for _, m in problems), _line(config_path, ("camera", first)))
    if delivered.unchecked:
        return f"could not check what the {section.plugin} camera delivers: {delivered.unchecked}"
    return None


def _line(config_path, path: tuple) -> int | None:
    """Line of ``path`` in the campaign file, or None (no file, or it no longer parses)."""
    if not config_path:
        return None
    try:
        return line_of(yaml.compose(Path(config_path).read_text(encoding="utf-8"),
                                    Loader=yaml.SafeLoader), path)
    except (OSError, UnicodeDecodeError, yaml.YAMLError):
        return None
