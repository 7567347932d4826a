"""Export a store to the formats people train with and look at data in: one module per format
(lerobot, diffusion_policy, robomimic, mcap), registered in `common`; `export_store` is the one
entry point."""

from geohat_data.export.common import (
    ExportError,
    ExportFormat,
    ExportPlan,
    ExportReport,
    export_store,
    format_names,
    get_format,
    parse_cameras,
    parse_episodes,
    register_format,
)

__all__ = [
    "ExportError",
    "ExportFormat",
    "ExportPlan",
    "ExportReport",
    "export_store",
    "format_names",
    "get_format",
    "parse_cameras",
    "parse_episodes",
    "register_format",
]
