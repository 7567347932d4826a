"""ManiSkill RecordEpisode / MS-HAB h5 recordings -> dataset episodes (streaming).

`convert_h5(h5, out)` converts a recording (`<name>.h5` plus its `<name>.json` sidecar) into a
store; `iter_h5_episodes(h5)` streams its Episodes one trajectory at a time. Modules: `options`
(the conversion options), `read` (file, sidecar and datasets), `truncate` (the first-success
cut), `build` (arrays -> Episode), `convert` (the stream and the conversion into a store).
"""

from geohat_data.sources.maniskill_h5.build import SOURCE_NAME
from geohat_data.sources.maniskill_h5.convert import (
    H5ConvertReport,
    H5EpisodeStream,
    convert_h5,
    iter_h5_episodes,
)
from geohat_data.sources.maniskill_h5.options import (
    DEFAULT_CONFIG,
    OPTIONS_SCHEMA,
    H5ConvertOptions,
    load_options,
)
from geohat_data.sources.maniskill_h5.read import H5ConvertError, recording_digest, sidecar_path

__all__ = [
    "DEFAULT_CONFIG",
    "OPTIONS_SCHEMA",
    "SOURCE_NAME",
    "H5ConvertError",
    "H5ConvertOptions",
    "H5ConvertReport",
    "H5EpisodeStream",
    "convert_h5",
    "iter_h5_episodes",
    "load_options",
    "recording_digest",
    "sidecar_path",
]
