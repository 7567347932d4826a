"""Image encodings, camera info, header stamps and the crop/resize of ROS bag frames.

Messages are built and serialized with rosbags' own typestores (ROS1 Noetic and ROS2 Humble) and
deserialized back, so the decoders see exactly what a bag reader hands them.
"""

from __future__ import annotations

import struct

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from geohat_data.geometry import (
    intrinsics_after_crop_resize,
    pointmap_from_depth,
    resize_depth_nearest_valid,
    resize_rgb_area,
)
from geohat_data.sources.bags import decode
from geohat_data.sources.bags.decode import (
    DecodeError,
    Resampler,
    camera_info,
    decode_color,
    decode_depth,
    header_stamp_ns,
    stamp_from_raw,
)
from tests.helpers.bags import compressed_depth_inverse, compressed_depth_png

TS1 = get_typestore(Stores.ROS1_NOETIC)
TS2 = get_typestore(Stores.ROS2_HUMBLE)
IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
RNG = np.random.default_rng(7)


def _header(ts, stamp_ns: int):
    t = ts.types["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
    hdr = ts.types["std_msgs/msg/Header"]
    return hdr(seq=3, stamp=t, frame_id="cam") if ts is TS1 else hdr(stamp=t, frame_id="cam")


def _roundtrip(ts, msg, msgtype: str):
    if ts is TS1:
        return ts.deserialize_ros1(ts.serialize_ros1(msg, msgtype), msgtype)
    return ts.deserialize_cdr(ts.serialize_cdr(msg, msgtype), msgtype)


def _image(ts, pixels: np.ndarray, encoding: str, *, bigendian: bool = False, pad: int = 0):
    h, w = pixels.shape[:2]
    arr = pixels.astype(pixels.dtype.newbyteorder(">")) if bigendian else pixels
    rows = np.ascontiguousarray(arr).view(np.uint8).reshape(h, -1)
    if pad:
        rows = np.concatenate([rows, np.full((h, pad), 0x5A, np.uint8)], axis=1)
    msg = ts.types[IMAGE](
        header=_header(ts, 5),
        height=h,
        width=w,
        encoding=encoding,
        is_bigendian=int(bigendian),
        step=rows.shape[1],
        data=rows.reshape(-1).copy(),
    )
    return _roundtrip(ts, msg, IMAGE)


def _compressed(ts, fmt: str, payload: bytes):
    msg = ts.types[COMPRESSED](
        header=_header(ts, 5), format=fmt, data=np.frombuffer(payload, np.uint8)
    )
    return _roundtrip(ts, msg, COMPRESSED)


@pytest.mark.parametrize("ts", [TS1, TS2], ids=["ros1", "ros2"])
def test_color_encodings_give_rgb(ts) -> None:
    import cv2

    rgb = RNG.integers(0, 256, (6, 10, 3), dtype=np.uint8)
    assert np.array_equal(decode_color(_image(ts, rgb, "rgb8"), IMAGE, "/c"), rgb)
    assert np.array_equal(decode_color(_image(ts, rgb[..., ::-1].copy(), "bgr8"), IMAGE, "/c"), rgb)
    rgba = np.concatenate([rgb, np.full((6, 10, 1), 255, np.uint8)], axis=2)
    assert np.array_equal(decode_color(_image(ts, rgba, "rgba8"), IMAGE, "/c"), rgb)
    bgra = np.concatenate([rgb[..., ::-1], np.zeros((6, 10, 1), np.uint8)], axis=2)
    assert np.array_equal(decode_color(_image(ts, bgra, "bgra8"), IMAGE, "/c"), rgb)
    mono = rgb[..., 0].copy()
    assert np.array_equal(
        decode_color(_image(ts, mono, "mono8"), IMAGE, "/c"), np.stack([mono] * 3, -1)
    )
    # step padding at the end of every row is skipped
    assert np.array_equal(decode_color(_image(ts, rgb, "rgb8", pad=6), IMAGE, "/c"), rgb)
    ok, png = cv2.imencode(".png", rgb[..., ::-1])
    assert np.array_equal(
        decode_color(_compressed(ts, "rgb8; png compressed bgr8", png.tobytes()), COMPRESSED, "/c"),
        rgb,
    )
    smooth = np.broadcast_to(np.linspace(0, 255, 10).astype(np.uint8)[None, :, None], (8, 10, 3))
    ok, jpg = cv2.imencode(
        ".jpg", np.ascontiguousarray(smooth[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, 98]
    )
    got = decode_color(
        _compressed(ts, "rgb8; jpeg compressed bgr8", jpg.tobytes()), COMPRESSED, "/c"
    )
    assert got.shape == (8, 10, 3) and np.abs(got.astype(int) - smooth).max() <= 6


@pytest.mark.parametrize("ts", [TS1, TS2], ids=["ros1", "ros2"])
def test_depth_encodings_keep_units_and_invalid_pixels(ts) -> None:
    mm = RNG.integers(300, 5000, (7, 9)).astype(np.uint16)
    mm[2, 3] = 0
    for big in (False, True):
        for pad in (0, 4):
            got = decode_depth(_image(ts, mm, "16UC1", bigendian=big, pad=pad), IMAGE, "/d")
            assert got.dtype == np.uint16 and np.array_equal(got, mm), (big, pad)
    m = mm.astype(np.float32) / 1000
    m[2, 3] = np.nan
    got = decode_depth(_image(ts, m, "32FC1", bigendian=True), IMAGE, "/d")
    assert got.dtype == np.float32 and np.allclose(got, m, equal_nan=True)
    got = decode_depth(
        _compressed(ts, "16UC1; compressedDepth png", compressed_depth_png(mm)), COMPRESSED, "/d"
    )
    assert got.dtype == np.uint16 and np.array_equal(got, mm)
    inv = decode_depth(
        _compressed(ts, "32FC1; compressedDepth png", compressed_depth_inverse(m)), COMPRESSED, "/d"
    )
    # inverse-depth quantization: error grows with depth squared, ~1 cm at 5 m for q = 100
    assert np.isnan(inv[2, 3]) and np.allclose(inv, m, rtol=3e-3, equal_nan=True)
    # integer depth in another unit comes back as metres
    tenth = decode_depth(_image(ts, mm, "16UC1"), IMAGE, "/d", depth_scale_m=1e-4)
    assert tenth.dtype == np.float32 and np.isnan(tenth[2, 3])
    assert np.allclose(tenth[mm > 0], mm[mm > 0] * 1e-4)


def test_lossy_and_unknown_encodings_are_refused_with_the_topic() -> None:
    import cv2

    mm = RNG.integers(300, 5000, (8, 8)).astype(np.uint16)
    ok, jpg = cv2.imencode(".jpg", (mm // 20).astype(np.uint8))
    with pytest.raises(DecodeError, match=r"/head/depth.*JPEG.*lossy"):
        decode_depth(
            _compressed(TS2, "16UC1; jpeg compressed mono8", jpg.tobytes()),
            COMPRESSED,
            "/head/depth",
        )
    with pytest.raises(DecodeError, match=r"/d.*RVL"):
        decode_depth(_compressed(TS2, "16UC1; compressedDepth rvl", b"\x00" * 32), COMPRESSED, "/d")
    with pytest.raises(DecodeError, match=r"/c: unsupported image encoding 'bayer_rggb8'"):
        decode_color(_image(TS2, mm.astype(np.uint8), "bayer_rggb8"), IMAGE, "/c")
    with pytest.raises(DecodeError, match="not a depth encoding"):
        decode_depth(_image(TS2, np.zeros((4, 4, 3), np.uint8), "rgb8"), IMAGE, "/d")
    with pytest.raises(DecodeError, match="depth encoding, not colour"):
        decode_color(_image(TS2, mm, "16UC1"), IMAGE, "/c")
    short = _image(TS2, mm, "16UC1")
    short.data = short.data[:-10]
    with pytest.raises(DecodeError, match="image data has"):
        decode_depth(short, IMAGE, "/d")


def test_pil_fallback_decodes_like_opencv(monkeypatch: pytest.MonkeyPatch) -> None:
    import cv2

    mm = RNG.integers(300, 5000, (7, 9)).astype(np.uint16)
    rgb = RNG.integers(0, 256, (6, 10, 3), dtype=np.uint8)
    ok, png = cv2.imencode(".png", rgb[..., ::-1])
    depth_msg = _compressed(TS2, "16UC1; compressedDepth png", compressed_depth_png(mm))
    color_msg = _compressed(TS2, "png", png.tobytes())
    monkeypatch.setattr(decode, "_CV2", None)
    assert np.array_equal(decode_depth(depth_msg, COMPRESSED, "/d"), mm)
    assert np.array_equal(decode_color(color_msg, COMPRESSED, "/c"), rgb)
    big = RNG.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    res = Resampler.build((64, 48), (16, 16))
    assert np.array_equal(res.color(big), resize_rgb_area(big[:, 8:56], (16, 16)))


@pytest.mark.parametrize("ts", [TS1, TS2], ids=["ros1", "ros2"])
def test_stamp_from_raw_bytes_matches_deserialization(ts) -> None:
    stamp = 1_700_000_123_456_789_012
    msg = ts.types[IMAGE](
        header=_header(ts, stamp),
        height=1,
        width=1,
        encoding="mono8",
        is_bigendian=0,
        step=1,
        data=np.zeros(1, np.uint8),
    )
    raw = ts.serialize_ros1(msg, IMAGE) if ts is TS1 else ts.serialize_cdr(msg, IMAGE)
    assert stamp_from_raw(raw, ros1=ts is TS1) == stamp
    assert header_stamp_ns(_roundtrip(ts, msg, IMAGE)) == stamp
    if ts is TS2:  # big-endian CDR
        be = ts.serialize_cdr(msg, IMAGE, little_endian=False)
        assert be[1] == 0 and stamp_from_raw(be, ros1=False) == stamp


@pytest.mark.parametrize("ts", [TS1, TS2], ids=["ros1", "ros2"])
def test_camera_info_reads_k_in_both_ros_versions_and_rejects_bad_ones(ts) -> None:
    k = np.array([[386.0, 0, 321.5], [0, 385.0, 238.2], [0, 0, 1]])
    roi = ts.types["sensor_msgs/msg/RegionOfInterest"](
        x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
    )
    arrays = {"D": np.zeros(5), "K": k.reshape(-1), "R": np.eye(3).reshape(-1), "P": np.zeros(12)}
    if ts is TS2:
        arrays = {n.lower(): v for n, v in arrays.items()}

    def info(binning: int = 0, kk: np.ndarray = k):
        a = dict(arrays)
        a["K" if ts is TS1 else "k"] = kk.reshape(-1)
        msg = ts.types["sensor_msgs/msg/CameraInfo"](
            header=_header(ts, 1),
            height=480,
            width=640,
            distortion_model="plumb_bob",
            binning_x=binning,
            binning_y=binning,
            roi=roi,
            **a,
        )
        return _roundtrip(ts, msg, "sensor_msgs/msg/CameraInfo")

    got = camera_info(info(), "/info")
    assert (got.width, got.height) == (640, 480) and np.allclose(got.matrix, k)
    assert got.same_as(camera_info(info(), "/info"))
    assert not got.same_as(camera_info(info(kk=k * [[1.01], [1], [1]]), "/info"))
    with pytest.raises(DecodeError, match="/info.*binning"):
        camera_info(info(binning=2), "/info")
    with pytest.raises(DecodeError, match="/info.*not a calibrated pinhole"):
        camera_info(info(kk=np.zeros((3, 3))), "/info")


def test_center_crop_resize_and_intrinsics() -> None:
    res = Resampler.build((640, 480), (128, 128))
    assert res.crop_box == (80, 0, 480, 480)
    k = np.array([[386.0, 0, 321.5], [0, 385.0, 238.2], [0, 0, 1]])
    k_small = res.intrinsics(k)
    s = 128 / 480
    assert np.allclose(
        k_small, [[386 * s, 0, (321.5 - 80) * s], [0, 385 * s, 238.2 * s], [0, 0, 1]], atol=1e-4
    )
    assert np.allclose(k_small, intrinsics_after_crop_resize(k, (80, 0, 480, 480), (128, 128)))
    # colour: OpenCV INTER_AREA is exactly the project's area filter; BGR is flipped after
    rgb = RNG.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    out = res.color(rgb)
    assert out.shape == (128, 128, 3) and np.array_equal(
        out, resize_rgb_area(rgb[:, 80:560], (128, 128))
    )
    assert np.array_equal(res.color(rgb[..., ::-1], bgr=True), out)
    # an explicit crop box, and a non-square output
    wide = Resampler.build((640, 480), (160, 120), crop=[0, 0, 640, 480])
    assert wide.crop_box == (0, 0, 640, 480) and wide.color(rgb).shape == (120, 160, 3)
    with pytest.raises(ValueError, match="does not fit"):
        Resampler.build((640, 480), (128, 128), crop=[200, 0, 480, 480])


def test_depth_resize_never_blends_and_pointmap_matches_full_resolution_geometry() -> None:
    # A plane Z = 1.5 - 0.9 Y seen at 640x480 with holes: every small-depth value must be a
    # source value, and its PointMap (small K) must lie on the same plane.
    k = np.array([[386.0, 0, 321.5], [0, 385.0, 238.2], [0, 0, 1]])
    v, u = np.mgrid[0:480, 0:640] + 0.5
    yn = (v - k[1, 2]) / k[1, 1]
    z = 1.5 / (1 + 0.9 * yn)
    mm = np.round(z * 1000).astype(np.uint16)
    holes = RNG.random(mm.shape) < 0.3
    mm[holes] = 0
    for mode in ("nearest", "min_valid"):
        res = Resampler.build((640, 480), (128, 128), depth_mode=mode)
        small = res.depth(mm)
        assert small.dtype == np.uint16 and small.shape == (128, 128)
        assert np.isin(small, mm).all()  # no averaged value anywhere
        pm, valid = pointmap_from_depth(small, res.intrinsics(k))
        pts = pm[valid] / 0.2
        residual = 0.9 * pts[:, 1] + pts[:, 2] - 1.5
        # nearest: sampling is at most half a source pixel off the output ray (~1.5 mm here)
        # plus 0.5 mm quantization; min_valid picks the closest point of the footprint.
        assert valid.mean() > 0.5
        bound = 0.004 if mode == "nearest" else 0.02
        assert np.abs(residual).max() < bound, (mode, np.abs(residual).max())
    near = Resampler.build((640, 480), (128, 128)).depth(mm)
    assert np.array_equal(near, resize_depth_nearest_valid(mm[:, 80:560], (128, 128)))


def test_compressed_depth_header_is_the_transport_layout() -> None:
    payload = compressed_depth_png(np.ones((4, 4), np.uint16))
    fmt, a, b = struct.unpack_from("<iff", payload, 0)
    assert payload[12:20] == b"\x89PNG\r\n\x1a\n" and fmt == 1


@pytest.mark.parametrize(
    ("src", "out"),
    [
        ((640, 480), (128, 128)),
        ((424, 240), (128, 128)),
        ((1280, 720), (128, 128)),
        ((424, 240), (160, 96)),
        ((64, 48), (16, 16)),
    ],
)
def test_grouped_area_resize_equals_the_reference_and_opencv(src, out) -> None:
    """The colour path's grouped matrix products (`_AreaGroups`, where the factor allows) give
    exactly `resize_rgb_area`'s and OpenCV INTER_AREA's pixels, on noise and on flat areas."""
    import cv2

    res = Resampler.build(src, out)
    left, top, w, h = res.crop_box
    for kind in ("noise", "flat"):
        rgb = RNG.integers(0, 256, (src[1], src[0], 3), dtype=np.uint8)
        if kind == "flat":
            rgb = (rgb // 85 * 85).astype(np.uint8)
        want = resize_rgb_area(np.ascontiguousarray(rgb[top : top + h, left : left + w]), out)
        got = res.color(rgb)
        assert got.dtype == np.uint8 and got.shape == (out[1], out[0], 3)
        assert np.array_equal(got, want)
        crop = rgb[top : top + h, left : left + w]
        assert np.array_equal(got, cv2.resize(crop, out, interpolation=cv2.INTER_AREA))
        assert np.array_equal(res.color(rgb[..., ::-1], bgr=True), want)
    assert res._area_groups is not None
    # An even factor could meet a tie that rounds either way: OpenCV's INTER_AREA does it.
    assert Resampler.build((256, 256), (128, 128))._area_groups is None
