"""Decode ROS image messages (every encoding a RealSense recording can hold), camera info and
header stamps, and resample 640x480 frames to the dataset's image size.

Colour: `sensor_msgs/Image` rgb8, bgr8, rgba8, bgra8, mono8; `CompressedImage` JPEG or PNG.
Depth: `Image` 16UC1 / mono16 (millimetres), 32FC1 (metres, NaN = no return);
`CompressedImage` compressedDepth (12-byte ConfigHeader + 16-bit PNG, or inverse-depth quantized
PNG for 32FC1) and plain 16-bit PNG. Lossy (JPEG) depth and RVL are refused with a message that
says why. `step` padding and `is_bigendian` are honoured.

Crop and resize (documented in the README): the largest centred crop with the output's aspect
ratio (640x480 -> the 480x480 square at column 80), then an area (box) filter for colour and a
resize that never mixes valid and invalid depth (`geometry.resize_depth_nearest_valid`), with the
intrinsics moved by `geometry.intrinsics_after_crop_resize`, so PointMaps computed from the small
depth with the small K match the full-resolution geometry.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

from geohat_data.geometry import (
    center_crop_offsets,
    intrinsics_after_crop_resize,
    resize_depth_nearest_valid,
    resize_rgb_area,
)

try:  # OpenCV comes with SAPIEN; its codecs and INTER_AREA are ~4x faster than the fallbacks.
    import cv2

    _CV2: Any = cv2
except ImportError:  # pragma: no cover - exercised by forcing _CV2 = None in a test
    _CV2 = None

COLOR_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8", "8UC1", "8UC3")
DEPTH_ENCODINGS = ("16UC1", "mono16", "32FC1")
IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_JPEG_MAGIC = b"\xff\xd8"
_BYTES_PER_PIXEL = {
    "rgb8": 3,
    "bgr8": 3,
    "8UC3": 3,
    "rgba8": 4,
    "bgra8": 4,
    "mono8": 1,
    "8UC1": 1,
    "16UC1": 2,
    "mono16": 2,
    "32FC1": 4,
}


def use_one_thread() -> None:
    """Keep OpenCV's codecs and resizes on one thread (a worker process per core: no nested
    thread pools)."""
    if _CV2 is not None:
        _CV2.setNumThreads(1)


class DecodeError(ValueError):
    """A message cannot be decoded; the message names the topic and what is wrong."""


# -------------------------------------------------------------------------------- stamps
def stamp_from_raw(raw: bytes | memoryview, ros1: bool) -> int:
    """Header stamp in ns of a serialized message whose first field is a std_msgs/Header,
    read from the raw bytes (so frames that are never decoded are never deserialized).

    ROS1: uint32 seq, uint32 sec, uint32 nsec. CDR: 4-byte encapsulation header (byte 1: 0 big,
    1 little endian), then int32 sec, uint32 nanosec.
    """
    if ros1:
        sec, nsec = struct.unpack_from("<II", raw, 4)
    else:
        endian = "<" if raw[1] & 1 else ">"
        sec, nsec = struct.unpack_from(endian + "iI", raw, 4)
    return int(sec) * 1_000_000_000 + int(nsec)


def header_stamp_ns(msg: Any) -> int:
    """Stamp in ns of a deserialized message with a header (0 if it has none)."""
    header = getattr(msg, "header", None)
    if header is None:
        return 0
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


# ------------------------------------------------------------------------------ raw images
def _raw_pixels(msg: Any, topic: str) -> tuple[np.ndarray, str]:
    """(H, W, C) or (H, W) array view of an Image's pixels (padding dropped, native byte order)."""
    enc = str(msg.encoding)
    bpp = _BYTES_PER_PIXEL.get(enc)
    if bpp is None:
        raise DecodeError(
            f"topic {topic}: unsupported image encoding '{enc}' (supported: colour "
            f"{', '.join(COLOR_ENCODINGS)}; depth {', '.join(DEPTH_ENCODINGS)}; or a "
            "CompressedImage)"
        )
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if h <= 0 or w <= 0:
        raise DecodeError(f"topic {topic}: image of size {w}x{h}")
    if step < w * bpp:
        raise DecodeError(
            f"topic {topic}: step {step} bytes is less than width {w} x {bpp} bytes ({enc})"
        )
    data = np.asarray(msg.data, dtype=np.uint8).reshape(-1)
    if data.size < h * step:
        raise DecodeError(
            f"topic {topic}: image data has {data.size} bytes, {h} rows of {step} need {h * step}"
        )
    rows = data[: h * step].reshape(h, step)[:, : w * bpp]
    if enc in ("16UC1", "mono16", "32FC1"):
        base = np.dtype(np.uint16 if bpp == 2 else np.float32)
        dt = base.newbyteorder(">" if int(msg.is_bigendian) else "<")
        # A view where possible (aligned, contiguous rows); else one copy.
        pix = np.ascontiguousarray(rows).view(dt).reshape(h, w)
        if dt.byteorder not in ("=", "|") and dt != base:
            pix = pix.astype(base)
        return pix, enc
    channels = bpp
    pix = rows.reshape(h, w, channels) if channels > 1 else rows.reshape(h, w)
    return pix, enc


def _imdecode_color(data: np.ndarray, topic: str) -> tuple[np.ndarray, bool]:
    if _CV2 is not None:
        img = _CV2.imdecode(data, _CV2.IMREAD_COLOR)
        if img is None:
            raise DecodeError(f"topic {topic}: compressed image could not be decoded")
        return img, True  # OpenCV decodes colour as BGR
    return _pil_decode(data, topic, color=True), False


def _imdecode_gray16(data: np.ndarray, topic: str) -> np.ndarray:
    if _CV2 is not None:
        img = _CV2.imdecode(data, _CV2.IMREAD_UNCHANGED)
        if img is None:
            raise DecodeError(f"topic {topic}: compressed image could not be decoded")
        return img
    return _pil_decode(data, topic, color=False)


def _pil_decode(data: np.ndarray, topic: str, *, color: bool) -> np.ndarray:
    import io

    from PIL import Image as PILImage

    try:
        with PILImage.open(io.BytesIO(data.tobytes())) as im:
            if color:
                return np.asarray(im.convert("RGB"))
            arr = np.asarray(im)
    except OSError as exc:
        raise DecodeError(f"topic {topic}: compressed image could not be decoded: {exc}") from exc
    # PIL reads 16-bit greyscale PNGs as mode "I;16" (uint16) or "I" (int32).
    return arr.astype(np.uint16) if arr.dtype.kind in "iu" and arr.dtype.itemsize > 1 else arr


def decode_color_native(msg: Any, msgtype: str, topic: str) -> tuple[np.ndarray, bool]:
    """(H, W, 3) uint8 pixels of an Image or CompressedImage and whether they are in BGR order.

    The channel order is left as stored so that a BGR frame is flipped after resizing (on
    128x128 pixels, not 640x480); `decode_color` returns RGB."""
    if msgtype.endswith("CompressedImage"):
        data = np.asarray(msg.data, dtype=np.uint8)
        head = data[:8].tobytes()
        if not (head.startswith(_JPEG_MAGIC) or head.startswith(_PNG_MAGIC)):
            raise DecodeError(
                f"topic {topic}: CompressedImage format '{msg.format}' is neither JPEG nor PNG"
            )
        return _imdecode_color(data, topic)
    pix, enc = _raw_pixels(msg, topic)
    if enc in ("rgb8", "8UC3"):
        return pix, False
    if enc == "bgr8":
        return pix, True
    if enc in ("rgba8", "bgra8"):
        return np.ascontiguousarray(pix[..., :3]), enc == "bgra8"
    if enc in ("mono8", "8UC1"):
        return np.repeat(pix[..., None], 3, axis=2), False
    raise DecodeError(
        f"topic {topic}: encoding '{enc}' is a depth encoding, not colour (is the colour topic "
        "mapped to a depth stream?)"
    )


def decode_color(msg: Any, msgtype: str, topic: str) -> np.ndarray:
    """(H, W, 3) uint8 RGB of an Image or CompressedImage."""
    pix, bgr = decode_color_native(msg, msgtype, topic)
    return pix[..., ::-1] if bgr else pix


def decode_depth(msg: Any, msgtype: str, topic: str, depth_scale_m: float = 0.001) -> np.ndarray:
    """(H, W) depth: uint16 millimetres (0 = no return) or float32 metres (NaN = no return).

    Integer depth in another unit than mm (`depth_scale_m` != 0.001) comes back as float32 m.
    """
    if msgtype.endswith("CompressedImage"):
        depth = _decode_compressed_depth(msg, topic)
    else:
        pix, enc = _raw_pixels(msg, topic)
        if enc not in DEPTH_ENCODINGS:
            raise DecodeError(
                f"topic {topic}: encoding '{enc}' is not a depth encoding (supported: "
                f"{', '.join(DEPTH_ENCODINGS)}, compressedDepth PNG)"
            )
        depth = pix
    if depth.dtype == np.uint16 and abs(depth_scale_m - 0.001) > 1e-12:
        out = depth.astype(np.float32) * np.float32(depth_scale_m)
        out[depth == 0] = np.nan
        return out
    return depth


def _decode_compressed_depth(msg: Any, topic: str) -> np.ndarray:
    fmt = str(msg.format)
    data = np.asarray(msg.data, dtype=np.uint8)
    low = fmt.lower()
    if "jpeg" in low or "jpg" in low or data[:2].tobytes() == _JPEG_MAGIC:
        raise DecodeError(
            f"topic {topic}: depth is JPEG-compressed (format '{fmt}'); JPEG is lossy and cannot "
            "give metric depth. Record aligned depth raw (16UC1) or with compressedDepth (PNG)"
        )
    if "rvl" in low:
        raise DecodeError(
            f"topic {topic}: compressedDepth RVL (format '{fmt}') is not supported; record raw "
            "16UC1 or compressedDepth PNG"
        )
    if "compresseddepth" in low:
        # ConfigHeader {int32 format; float depthQuantA, depthQuantB} precedes the PNG.
        start = data[:64].tobytes().find(_PNG_MAGIC)
        if start < 0:
            raise DecodeError(f"topic {topic}: compressedDepth payload has no PNG (format '{fmt}')")
        params = data[:start].tobytes()
        png = _imdecode_gray16(data[start:], topic)
        if png.dtype != np.uint16 or png.ndim != 2:
            raise DecodeError(
                f"topic {topic}: compressedDepth PNG is {png.dtype} {png.shape}, expected 16-bit "
                "single channel"
            )
        if fmt.split(";")[0].strip() == "32FC1":
            if len(params) < 12:
                raise DecodeError(
                    f"topic {topic}: 32FC1 compressedDepth without quantization header"
                )
            _, quant_a, quant_b = struct.unpack_from("<iff", params, 0)
            inv = png.astype(np.float32)
            with np.errstate(divide="ignore", invalid="ignore"):
                depth = np.float32(quant_a) / (inv - np.float32(quant_b))
            depth[png == 0] = np.nan
            return depth.astype(np.float32)
        return png
    if data[:8].tobytes() == _PNG_MAGIC:  # compressed_image_transport's lossless 16-bit PNG
        png = _imdecode_gray16(data, topic)
        if png.dtype != np.uint16 or png.ndim != 2:
            raise DecodeError(
                f"topic {topic}: depth PNG is {png.dtype} {png.shape}, expected 16-bit single "
                "channel (8-bit depth PNGs lose the metric range)"
            )
        return png
    raise DecodeError(f"topic {topic}: unknown depth CompressedImage format '{fmt}'")


def image_size(msg: Any, msgtype: str, topic: str) -> tuple[int, int]:
    """(width, height) of an image message (decodes a CompressedImage)."""
    if msgtype.endswith("CompressedImage"):
        arr = _imdecode_gray16(np.asarray(msg.data, dtype=np.uint8), topic)
        return int(arr.shape[1]), int(arr.shape[0])
    return int(msg.width), int(msg.height)


# ----------------------------------------------------------------------------- camera info
@dataclass(frozen=True)
class CameraInfo:
    """What a `sensor_msgs/CameraInfo` says about the images (ROS1 `K`, ROS2 `k`)."""

    width: int
    height: int
    K: tuple[float, ...]  # 9 values, row-major
    distortion_model: str
    D: tuple[float, ...]
    binning: tuple[int, int]

    @property
    def matrix(self) -> np.ndarray:
        return np.asarray(self.K, dtype=np.float64).reshape(3, 3)

    def same_as(self, other: CameraInfo, rtol: float = 1e-6) -> bool:
        return (self.width, self.height, self.binning) == (
            other.width,
            other.height,
            other.binning,
        ) and np.allclose(self.K, other.K, rtol=rtol, atol=1e-9)


def camera_info(msg: Any, topic: str) -> CameraInfo:
    """Parse and sanity-check a CameraInfo (calibrated pinhole K, known size, no binning)."""
    k = getattr(msg, "k", None)
    if k is None:
        k = getattr(msg, "K", None)
    d = getattr(msg, "d", None)
    if d is None:
        d = getattr(msg, "D", ())
    if k is None or len(k) != 9:
        raise DecodeError(f"topic {topic}: CameraInfo has no 3x3 K")
    kk = tuple(float(x) for x in np.asarray(k).reshape(-1))
    info = CameraInfo(
        width=int(msg.width),
        height=int(msg.height),
        K=kk,
        distortion_model=str(msg.distortion_model),
        D=tuple(float(x) for x in np.asarray(d).reshape(-1)),
        binning=(int(msg.binning_x), int(msg.binning_y)),
    )
    m = info.matrix
    if not (m[0, 0] > 0 and m[1, 1] > 0 and np.allclose(m[2], (0.0, 0.0, 1.0))):
        raise DecodeError(
            f"topic {topic}: CameraInfo K {np.round(m, 3).tolist()} is not a calibrated pinhole "
            "matrix (fx, fy > 0, last row 0 0 1)"
        )
    if info.width <= 0 or info.height <= 0:
        raise DecodeError(f"topic {topic}: CameraInfo size {info.width}x{info.height}")
    if any(b not in (0, 1) for b in info.binning):
        raise DecodeError(
            f"topic {topic}: CameraInfo binning {info.binning} is not supported (K would need "
            "rescaling); record without binning"
        )
    return info


# ------------------------------------------------------------------------------ resampling
def _group_weights(n_in: int, n_out: int) -> np.ndarray | None:
    """Integer area weights of one group of a downscale by n_in / n_out = p / q (reduced):
    (q, p), row j the overlap of source pixel i with output j's footprint in 1/q pixels
    (each row sums to p); the same for every group of p source pixels. None for upscales and
    for p > 64 or even p (where the rounding below could differ from the float reference)."""
    g = int(np.gcd(n_in, n_out))
    p, q = n_in // g, n_out // g
    if q > p or p > 64 or p % 2 == 0:
        return None
    i = np.arange(p)[None, :] * q
    j = np.arange(q)[:, None] * p
    w = np.minimum(i + q, j + p) - np.maximum(i, j)
    return np.clip(w, 0, None).astype(np.float32)


@dataclass(frozen=True)
class _AreaGroups:
    """The area (box) filter as two small matrix products over groups of source pixels (480 ->
    128 is 32 groups of 15 -> 4): the weights are integers, so the sums are exact in float32
    and the mean's rounding is exact (odd p: never a tie), equal to `resize_rgb_area` and
    OpenCV's INTER_AREA (tested), in about half of INTER_AREA's time."""

    rows: np.ndarray  # (q_h, p_h)
    cols: np.ndarray  # (p_w * 3, q_w * 3): the column weights for interleaved RGB
    scale: np.float32  # 1 / (p_h * p_w)
    out_size: tuple[int, int]

    @classmethod
    def build(cls, in_h: int, in_w: int, out_size: tuple[int, int]) -> _AreaGroups | None:
        out_w, out_h = out_size
        rows, cols = _group_weights(in_h, out_h), _group_weights(in_w, out_w)
        if rows is None or cols is None:
            return None
        return cls(
            rows,
            np.kron(cols.T, np.eye(3, dtype=np.float32)),
            np.float32(1.0 / (rows.shape[1] * cols.shape[1])),
            (out_w, out_h),
        )

    def resize(self, rgb: np.ndarray) -> np.ndarray:
        h, w = rgb.shape[:2]
        out_w, out_h = self.out_size
        p_h, p_w3 = self.rows.shape[1], self.cols.shape[0]
        x = rgb.astype(np.float32).reshape(h // p_h, p_h, w * 3)
        t = np.matmul(self.rows, x)  # (groups, q_h, w * 3): rows done
        t = t.reshape(out_h * (w * 3 // p_w3), p_w3) @ self.cols  # columns done
        return np.rint(t * self.scale).astype(np.uint8).reshape(out_h, out_w, 3)


@dataclass(frozen=True)
class Resampler:
    """Crop box (left, top, width, height) in source pixels and output (width, height)."""

    src_size: tuple[int, int]
    crop_box: tuple[int, int, int, int]
    out_size: tuple[int, int]
    depth_mode: str = "nearest"

    @classmethod
    def build(
        cls,
        src_size: tuple[int, int],
        out_size: tuple[int, int],
        crop: str | list[int] | tuple[int, ...] = "center",
        depth_mode: str = "nearest",
    ) -> Resampler:
        """`crop` "center": the largest centred box with the output's aspect ratio; or an
        explicit [left, top, width, height]."""
        src_w, src_h = (int(x) for x in src_size)
        out_w, out_h = (int(x) for x in out_size)
        if crop == "center":
            # Largest w x h inside the source with w / h = out_w / out_h (integers).
            scale = min(src_w / out_w, src_h / out_h)
            w, h = int(round(out_w * scale)), int(round(out_h * scale))
            w, h = min(w, src_w), min(h, src_h)
            top, left = center_crop_offsets((src_h, src_w), (h, w))
            box = (left, top, w, h)
        else:
            left, top, w, h = (int(x) for x in crop)
            if left < 0 or top < 0 or w <= 0 or h <= 0 or left + w > src_w or top + h > src_h:
                raise ValueError(
                    f"crop box [left {left}, top {top}, width {w}, height {h}] does not fit in "
                    f"{src_w}x{src_h} images"
                )
            box = (left, top, w, h)
        if depth_mode not in ("nearest", "min_valid"):
            raise ValueError(f"depth_resize must be 'nearest' or 'min_valid', got {depth_mode!r}")
        return cls((src_w, src_h), box, (out_w, out_h), depth_mode)

    def _crop(self, img: np.ndarray) -> np.ndarray:
        left, top, w, h = self.crop_box
        if (img.shape[1], img.shape[0]) != self.src_size:
            raise DecodeError(
                f"image is {img.shape[1]}x{img.shape[0]}, the stream's first frame and camera "
                f"info say {self.src_size[0]}x{self.src_size[1]}"
            )
        return img[top : top + h, left : left + w]

    def color(self, pixels: np.ndarray, bgr: bool = False) -> np.ndarray:
        """(out_h, out_w, 3) uint8 RGB: area (box) filter of the crop; `bgr` pixels are
        flipped to RGB after resizing."""
        crop = self._crop(pixels)
        area = self._area_groups
        if area is not None and crop.ndim == 3 and crop.shape[2] == 3:
            out = area.resize(crop)
        elif _CV2 is not None:
            # INTER_AREA equals geometry.resize_rgb_area here (tested), ~4x faster.
            out = _CV2.resize(crop, self.out_size, interpolation=_CV2.INTER_AREA)
        else:
            out = resize_rgb_area(np.ascontiguousarray(crop), self.out_size)
        return np.ascontiguousarray(out[..., ::-1]) if bgr else out

    @cached_property
    def _area_groups(self) -> _AreaGroups | None:
        return _AreaGroups.build(self.crop_box[3], self.crop_box[2], self.out_size)

    def depth(self, depth: np.ndarray) -> np.ndarray:
        """(out_h, out_w), same dtype: never a blend of valid and invalid pixels."""
        crop = self._crop(depth)
        if self.depth_mode != "nearest":
            return np.ascontiguousarray(
                resize_depth_nearest_valid(crop, self.out_size, mode=self.depth_mode)
            )
        return np.take(depth.reshape(-1), self._nearest_source)

    @cached_property
    def _nearest_source(self) -> np.ndarray:
        # "nearest" copies one source pixel per output pixel: resampling an image of flat source
        # indices once gives that pixel for every frame, so a frame costs one gather.
        w, h = self.src_size
        flat = np.arange(w * h, dtype=np.int64).reshape(h, w)
        near = resize_depth_nearest_valid(self._crop(flat), self.out_size, mode="nearest")
        return np.ascontiguousarray(near)

    def intrinsics(self, K: np.ndarray) -> np.ndarray:
        """K of the output images (float32)."""
        return np.asarray(
            intrinsics_after_crop_resize(np.asarray(K, np.float64), self.crop_box, self.out_size),
            dtype=np.float32,
        )

    def describe(self) -> dict[str, Any]:
        left, top, w, h = self.crop_box
        return {
            "source_size": list(self.src_size),
            "crop_box_ltwh": [left, top, w, h],
            "output_size": list(self.out_size),
            "color_filter": "area (box)",
            "depth_resize": self.depth_mode,
        }
