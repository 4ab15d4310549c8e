"""The simulator: frame renderer, colour filter array, noise profiles, scenario presets with
their truth, the site's error sources (docs/simulation.md), the archive writer of ``hivbdm
simulate`` and exact warp renders for detection tests.
"""

from pipeline.simulation._archive_writer import (
    write_archive,
)
from pipeline.simulation._cfa import (
    INK_RGB,
    PAPER_RGB,
    RESPONSE_RGB,
    channel_maps,
    mosaic,
)
from pipeline.simulation._noise_profiles import (
    PROFILES,
    get_profile,
)
from pipeline.simulation._render import (
    BLACK,
    WHITE,
    background_texture,
    distortion_jacobian_px,
    expose,
    shimmer_field,
    undistort_normalized,
    vignette_map,
)
from pipeline.simulation._scenarios import (
    CALIBRATION_VIEWS,
    CANTILEVER_MM,
    SCENARIOS,
    TABLE_DISPLACEMENTS_MM,
    burst_tilt_sigma_deg,
    cx1_reading,
    lvdt_reading,
    make_scenario,
    oracle_rois,
    tilt_deg_many,
    user_rois,
)
from pipeline.simulation._site_errors import (
    ERROR_SOURCES,
    MAGNITUDES,
    ErrorMagnitudes,
    SiteErrors,
    parse_errors,
)
from pipeline.simulation._warp import (
    SynthBoard,
    pose_homography,
    render_radiance,
    to_uint8,
    two_board_scene,
)

__all__ = [
    "BLACK",
    "CALIBRATION_VIEWS",
    "CANTILEVER_MM",
    "ERROR_SOURCES",
    "INK_RGB",
    "MAGNITUDES",
    "PAPER_RGB",
    "PROFILES",
    "RESPONSE_RGB",
    "SCENARIOS",
    "TABLE_DISPLACEMENTS_MM",
    "WHITE",
    "ErrorMagnitudes",
    "SiteErrors",
    "SynthBoard",
    "background_texture",
    "burst_tilt_sigma_deg",
    "channel_maps",
    "cx1_reading",
    "distortion_jacobian_px",
    "expose",
    "get_profile",
    "lvdt_reading",
    "make_scenario",
    "mosaic",
    "oracle_rois",
    "parse_errors",
    "pose_homography",
    "render_radiance",
    "shimmer_field",
    "tilt_deg_many",
    "to_uint8",
    "two_board_scene",
    "undistort_normalized",
    "user_rois",
    "vignette_map",
    "write_archive",
]
