"""A recording's image streams: fitting each camera stream's clock over its first second,
streaming selection of the frame nearest each grid time, decoding only the chosen frames into
dataset-sized images, and the cameras' output intrinsics from their CameraInfo."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from geohat_data.episode import CAMERA_NAMES
from geohat_data.sources.bags import align
from geohat_data.sources.bags.align import NS
from geohat_data.sources.bags.decode import (
    CameraInfo,
    DecodeError,
    Resampler,
    decode_color_native,
    decode_depth,
    stamp_from_raw,
)
from geohat_data.sources.bags.reader import BagError, LazyBlob
from geohat_data.sources.bags.topic_map import BagMap

BOOTSTRAP_NS = NS  # first second of each image stream: fit its clock and frame period
FOREIGN_WAIT_NS = 3 * NS  # longest a foreign-clock stream waits for its siblings' fits

# (raw message, topic, message type) -> the deserialized message, or a BagError
Deserialize = Callable[[bytes, str, str], Any]


@dataclass
class ImageStream:
    """One colour or depth stream: bootstrap buffer, clock, streaming frame selection."""

    camera: str
    kind: str  # color | depth
    topic: str
    msgtype: str
    has_header: bool
    boot: list[tuple[int, int, Any]] = field(default_factory=list)  # (stamp, bag, raw)
    clock: align.StreamClock | None = None
    selector: align.NearestSelector | None = None
    frames: dict[int, tuple[int, np.ndarray]] = field(default_factory=dict)  # k -> (time, img)
    resampler: Resampler | None = None
    src_size: tuple[int, int] | None = None
    count: int = 0
    first_ns: int | None = None
    last_ns: int | None = None
    times: list[int] = field(default_factory=list)  # every message's corrected time
    encodings: set[str] = field(default_factory=set)
    decoded: int = 0

    @property
    def fitted(self) -> bool:
        return self.clock is not None

    @property
    def role(self) -> str:
        return f"{self.camera}.{self.kind}"


class ImageStreams:
    """Every image stream of one recording (role -> ImageStream in `streams`), fed one message
    at a time in bag order (`message`), then `finish`ed; every failure is a BagError."""

    def __init__(self, path: Path, bag_map: BagMap, deserialize: Deserialize) -> None:
        self.path = path
        self.map = bag_map
        self.deserialize = deserialize
        self.period_ns = bag_map.grid_period_ns
        self.streams: dict[str, ImageStream] = {}

    def message(self, st: ImageStream, raw: bytes, bag_ns: int, ros1: bool) -> None:
        st.count += 1
        head = raw.head if isinstance(raw, LazyBlob) else raw
        stamp = stamp_from_raw(head, ros1) if st.has_header else 0
        if st.clock is None:
            st.boot.append((stamp, bag_ns, raw))
            span = bag_ns - st.boot[0][1]
            if span >= BOOTSTRAP_NS:
                self._fit(st)
            self._release_waiting(bag_ns)
            return
        if st.selector is None:  # fitted, waiting for the reference latency
            st.boot.append((stamp, bag_ns, raw))
            self._release_waiting(bag_ns)
            return
        self._select(st, stamp, bag_ns, raw)

    def finish(self) -> None:
        """Fit what is still unfitted, start every waiting selection and decode what is left."""
        for st in self.streams.values():
            if st.clock is None and st.boot:
                self._fit(st)
        self._release_waiting(0, final=True)
        for st in self.streams.values():
            if st.selector is not None:
                for k, chosen_ns, item in align.NearestSelector.unwrap(st.selector.flush()):
                    st.frames[k] = (chosen_ns, self._decode(st, item))

    def _fit(self, st: ImageStream) -> None:
        stamps = np.array([s for s, _, _ in st.boot], dtype=np.int64)
        bags = np.array([b for _, b, _ in st.boot], dtype=np.int64)
        fit = align.fit_clock(
            stamps,
            bags,
            has_header=st.has_header,
            max_clock_offset_ns=self.map.max_clock_offset_ns,
            max_jump_ns=self.map.max_stamp_jump_ns,
            window_ns=BOOTSTRAP_NS,
        )
        st.clock = align.StreamClock(fit)

    def _release_waiting(self, now_ns: int, final: bool = False) -> None:
        """Start selection on fitted streams: synced ones at once, foreign ones once every image
        stream is fitted (their correction needs the synced streams' latency)."""
        images = self.streams
        pending = [s for s in images.values() if s.clock is not None and s.selector is None]
        if not pending:
            return
        all_fitted = all(s.fitted for s in images.values())
        for st in pending:
            fit = st.clock.fit
            waited = now_ns - st.boot[0][1] if st.boot else 0
            if fit.foreign and not (all_fitted or final or waited > FOREIGN_WAIT_NS):
                continue
            if fit.foreign:
                fits = [s.clock.fit for s in images.values() if s.fitted]
                align.set_reference_latency([fit], align.reference_latency(fits))
            period = fit.period_ns or int(NS / 30)
            tol = int(self.map.t("image_tolerance", 0.5) * period)
            st.selector = align.NearestSelector(self.period_ns, tol)
            buffered, st.boot = st.boot, []
            for stamp, bag, raw in buffered:
                self._select(st, stamp, bag, raw)

    def _select(self, st: ImageStream, stamp: int, bag_ns: int, raw: bytes) -> None:
        t = st.clock.time(stamp, bag_ns)
        st.times.append(t)
        st.first_ns = t if st.first_ns is None else min(st.first_ns, t)
        st.last_ns = t if st.last_ns is None else max(st.last_ns, t)
        for k, chosen_ns, item in align.NearestSelector.unwrap(st.selector.offer(t, raw)):
            st.frames[k] = (chosen_ns, self._decode(st, item))

    def _decode(self, st: ImageStream, raw: bytes | LazyBlob) -> np.ndarray:
        if isinstance(raw, LazyBlob):
            try:
                raw = raw.load()
            except Exception as exc:
                raise BagError(self.path, f"reading failed ({exc})", st.topic) from exc
        msg = self.deserialize(raw, st.topic, st.msgtype)
        st.decoded += 1
        spec = self.map.spec
        cam_spec = spec["cameras"][st.camera]
        try:
            if st.kind == "color":
                pix, bgr = decode_color_native(msg, st.msgtype, st.topic)
            else:
                pix = decode_depth(
                    msg, st.msgtype, st.topic, float(cam_spec.get("depth_scale_m", 0.001))
                )
                _check_depth_encoding(st, msg, cam_spec)
                bgr = False
            size = (int(pix.shape[1]), int(pix.shape[0]))
            if st.resampler is None:
                img = spec["image"]
                st.src_size = size
                st.resampler = Resampler.build(
                    size,
                    (self.map.image_size[1], self.map.image_size[0]),
                    img.get("crop", "center"),
                    img.get("depth_resize", "nearest"),
                )
            elif size != st.src_size:
                raise DecodeError(
                    f"topic {st.topic}: frame is {size[0]}x{size[1]}, earlier frames are "
                    f"{st.src_size[0]}x{st.src_size[1]}"
                )
            if st.kind == "color":
                return st.resampler.color(pix, bgr)
            return st.resampler.depth(pix)
        except (DecodeError, ValueError) as exc:
            raise BagError(
                self.path, str(exc).removeprefix(f"topic {st.topic}: "), st.topic
            ) from exc


def _check_depth_encoding(st: ImageStream, msg: Any, cam_spec: dict[str, Any]) -> None:
    want = cam_spec.get("depth_encoding", "auto")
    if st.msgtype.endswith("CompressedImage"):
        have = "compressedDepth" if "compresseddepth" in str(msg.format).lower() else "png"
    else:
        have = str(msg.encoding)
    st.encodings.add(have)
    if want != "auto" and have != want:
        raise DecodeError(
            f"topic {st.topic}: depth encoding is '{have}', the map requires '{want}'"
        )


def intrinsics(
    path: Path,
    images: dict[str, ImageStream],
    infos: dict[str, list[tuple[int, CameraInfo]]],
    info_topics: dict[str, str],
) -> dict[str, np.ndarray]:
    """Per camera the output K, from one CameraInfo that stays the same over the recording
    and describes the images' size."""
    out: dict[str, np.ndarray] = {}
    for cam in CAMERA_NAMES:
        topic = info_topics[cam]
        if not infos[cam]:
            raise BagError(path, "no CameraInfo message", topic)
        first = infos[cam][0][1]
        for _, info in infos[cam][1:]:
            if not info.same_as(first):
                raise BagError(
                    path,
                    f"inconsistent camera info: K {np.round(first.matrix, 3).tolist()} "
                    f"{first.width}x{first.height} changes to "
                    f"{np.round(info.matrix, 3).tolist()} {info.width}x{info.height} within "
                    "the recording",
                    topic,
                )
        for kind in ("color", "depth"):
            st = images[f"{cam}.{kind}"]
            if st.src_size is not None and st.src_size != (first.width, first.height):
                raise BagError(
                    path,
                    f"inconsistent camera info: it describes {first.width}x{first.height} "
                    f"images, {st.topic} holds {st.src_size[0]}x{st.src_size[1]}"
                    + (" (is the depth aligned to colour?)" if kind == "depth" else ""),
                    topic,
                )
        color = images[f"{cam}.color"]
        if color.resampler is None:
            raise BagError(path, "no colour frame near any grid time", color.topic)
        out[cam] = color.resampler.intrinsics(first.matrix)
    return out
