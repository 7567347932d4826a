"""LeRobot dataset v3.0 facts shared by the export (`export/lerobot.py`) and the import
(`sources/lerobot.py`): the file layout, its size limits, and LeRobot's depth-map encoding.

Depth maps (lerobot PR #3644): z in metres, 12-bit log-quantized,

    code = rint(4095 (log(d + shift) - log(min + shift)) / (log(max + shift) - log(min + shift)))

with depth_min 0.01 m, depth_max 10 m, shift 3.5 by default (each video feature's `info` says
which it used), stored as `gray12le` video. LeRobot's reader decodes code 0 as depth_min; a
sensor's invalid depth (0) is clipped to depth_min on the way in and so becomes code 0, and this
project writes code 0 exactly where a pixel is invalid (valid pixels get codes >= 1).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_FILES_SIZE_IN_MB = 100
VIDEO_FILES_SIZE_IN_MB = 200
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
# What this project adds beside LeRobot's own metadata (the store, episode order, meta).
GEOHAT_EXPORT_PATH = "meta/geohat_export.json"
# LeRobot's depth-map encoding (lerobot.configs.video: DEFAULT_DEPTH_*, DEPTH_QMAX).
DEPTH_MIN, DEPTH_MAX, DEPTH_SHIFT, DEPTH_QMAX = 0.01, 10.0, 3.5, 4095
INTRINSICS_NAMES = [f"k{r}{c}" for r in range(3) for c in range(3)]
# observation.cam_pose_wrt_base.<cam>: the camera-to-base transform, row-major.
POSE_NAMES = [f"t{r}{c}" for r in range(4) for c in range(4)]


def _log_range(depth_min: float, depth_max: float, shift: float) -> tuple[float, float]:
    return math.log(depth_min + shift), math.log(depth_max + shift)


def quantize_depth(
    depth_m: np.ndarray,
    valid: np.ndarray,
    depth_min: float = DEPTH_MIN,
    depth_max: float = DEPTH_MAX,
    shift: float = DEPTH_SHIFT,
) -> np.ndarray:
    """Metres -> LeRobot's 12-bit log codes (uint16); 0 where invalid, >= 1 where valid."""
    log_min, log_max = _log_range(depth_min, depth_max, shift)
    d = np.where(valid, depth_m, depth_min).astype(np.float64)
    norm = (np.log(d + shift) - log_min) / (log_max - log_min)
    q = np.rint(norm * DEPTH_QMAX).clip(1, DEPTH_QMAX).astype(np.uint16)
    q[~valid] = 0
    return q


def dequantize_depth(
    codes: np.ndarray,
    depth_min: float = DEPTH_MIN,
    depth_max: float = DEPTH_MAX,
    shift: float = DEPTH_SHIFT,
) -> np.ndarray:
    """LeRobot's inverse (metres, float32); code 0 gives depth_min as in LeRobot's reader."""
    log_min, log_max = _log_range(depth_min, depth_max, shift)
    d = np.exp(codes.astype(np.float64) * (log_max - log_min) / DEPTH_QMAX + log_min) - shift
    return np.clip(d, depth_min, depth_max).astype(np.float32)


def depth_error_bound(
    depth_m: np.ndarray | float,
    depth_min: float = DEPTH_MIN,
    depth_max: float = DEPTH_MAX,
    shift: float = DEPTH_SHIFT,
) -> np.ndarray | float:
    """Largest |decoded - true| of a valid depth: half a quantization step at that depth."""
    log_min, log_max = _log_range(depth_min, depth_max, shift)
    step = (log_max - log_min) / DEPTH_QMAX
    return (np.asarray(depth_m) + shift) * (math.exp(step / 2) - 1) + 1e-6


def require_av_pyarrow(what: str, error: type[Exception]) -> tuple[Any, Any, Any]:
    """(av, pyarrow, pyarrow.parquet), or `error` naming `what` and the extra that installs them."""
    try:
        import av
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as exc:
        raise error(
            f"the {what} needs pyarrow and av (pip install 'geohat-data[export]'): {exc}"
        ) from None
    return av, pa, pq
