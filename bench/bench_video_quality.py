"""RGB video quality of the LeRobot export: PSNR and bytes per frame of each codec setting on a
store's own frames (use one collected from a rendered scene: synthetic colour blocks say little).

    geohat-data collect --task builtin_pick_cube --episodes 4 -o /tmp/pick.zarr --workers 0
    python bench/bench_video_quality.py /tmp/pick.zarr

Each setting encodes every frame of each camera into an in-memory mp4 with the export's own
encoder options (`geohat_data.export.lerobot.RGB_CODECS`, plus a crf sweep), decodes it with
PyAV and prints per-frame PSNR (min, median) and bytes per frame beside the store's RGB bytes.
"""

from __future__ import annotations

import argparse
import io
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("SVT_LOG", "1")

from geohat_data.export.lerobot import DEFAULT_VIDEO_CODEC, RGB_CODECS  # noqa: E402
from geohat_data.store.info import _dir_bytes  # noqa: E402
from geohat_data.store.reader import open_store  # noqa: E402

SWEEP = [
    ("av1 crf 20", ("libsvtav1", "av1", "yuv420p", {"g": "2", "crf": "20", "preset": "12"})),
    ("av1 crf 5", ("libsvtav1", "av1", "yuv420p", {"g": "2", "crf": "5", "preset": "12"})),
    ("h264 4:4:4 crf 23", ("libx264", "h264", "yuv444p", {"g": "2", "crf": "23"})),
    ("h264 4:4:4 crf 15", ("libx264", "h264", "yuv444p", {"g": "2", "crf": "15"})),
    ("h264 4:2:0 crf 10", ("libx264", "h264", "yuv420p", {"g": "2", "crf": "10"})),
]


def encode_decode(av, frames: np.ndarray, codec: tuple) -> tuple[np.ndarray, int]:
    """(decoded frames, encoded bytes) of frames (T, H, W, 3) uint8 through one codec setting."""
    encoder, _, pix_fmt, options = codec
    buf = io.BytesIO()
    with av.open(buf, "w", format="mp4") as out:
        stream = out.add_stream(encoder, rate=10)
        stream.height, stream.width = frames.shape[1:3]
        stream.pix_fmt = pix_fmt
        stream.options = dict(options)
        for i, img in enumerate(frames):
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
            frame.pts = i
            for packet in stream.encode(frame):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)
    size = buf.tell()
    buf.seek(0)
    with av.open(buf) as inp:
        decoded = np.stack([f.to_ndarray(format="rgb24") for f in inp.decode(video=0)])
    return decoded, size


def psnr_per_frame(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    mse = ((a.astype(np.float64) - b.astype(np.float64)) ** 2).mean(axis=(1, 2, 3))
    return 10 * np.log10(255.0**2 / np.maximum(mse, 1e-12))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("store", type=Path)
    parser.add_argument("--max-frames", type=int, default=600, help="Frames per camera.")
    args = parser.parse_args()
    import av

    av.logging.set_level(av.logging.ERROR)
    ds = open_store(args.store)
    n = min(ds.num_steps, args.max_frames)
    settings = [(f"{name} (export option)", c) for name, c in RGB_CODECS.items()] + SWEEP
    print(
        f"{ds.path}: {n} frames a camera; default codec {DEFAULT_VIDEO_CODEC}; load average "
        f"{os.getloadavg()[0]:.1f}"
    )
    for cam in ds.cameras:
        frames = ds.read(f"{cam}/rgb", 0, n)
        store_bytes = _dir_bytes(ds.path / "data" / cam / "rgb") * n / ds.num_steps
        h, w = frames.shape[1:3]
        print(f"\n{cam} {h}x{w}: the store's RGB {store_bytes / n:.0f} B/frame")
        for name, codec in settings:
            wall, cpu = time.perf_counter(), time.process_time()
            decoded, size = encode_decode(av, frames, codec)
            wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
            p = psnr_per_frame(frames, decoded)
            print(
                f"  {name:32s} PSNR min {p.min():5.1f} median {np.median(p):5.1f} dB  "
                f"{size / n:6.0f} B/frame ({size / store_bytes:4.2f}x the store)  "
                f"{n / wall:5.0f} frames/s ({cpu:.1f} s CPU)"
            )


if __name__ == "__main__":
    main()
