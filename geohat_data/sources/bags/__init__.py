"""ROS bag recordings (ROS1 .bag, ROS2 sqlite3 / mcap, read with rosbags) -> dataset episodes.

`convert_bags(folder, out)` converts a folder of teleoperation recordings; `inspect_recording`
lists a bag's topics so a topic map (`pipelines/real/*.yaml`) can be written for it.
"""

from geohat_data.sources.bags.convert import (
    BagConvertError,
    BagConvertReport,
    RecordingResult,
    convert_bags,
    convert_recording,
)
from geohat_data.sources.bags.reader import (
    BagError,
    Recording,
    find_recordings,
    format_inspect,
    inspect_recording,
    recording_digest,
)
from geohat_data.sources.bags.topic_map import BagMap, load_bag_map

__all__ = [
    "BagConvertError",
    "BagConvertReport",
    "BagError",
    "BagMap",
    "Recording",
    "RecordingResult",
    "convert_bags",
    "convert_recording",
    "find_recordings",
    "format_inspect",
    "inspect_recording",
    "load_bag_map",
    "recording_digest",
]
