"""Turn a declarative layout (`pipelines/layouts/*.yaml`) into zarr array definitions.

Keys are paths under the store's `data/` group: `<camera>/<name>` for per-camera arrays,
`<name>` for per-step vectors. Every array is (T, ...) with time on axis 0.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from zarr.codecs import BloscCodec, Crc32cCodec, TransposeCodec

from geohat_data.config import (
    ConfigError,
    load_with_base,
    resolve_pipeline,
    validate_against,
)

DEFAULT_LAYOUT = "geohat_v2"


# The optional per-camera pose array (format version 2): (T, 4, 4) float32 camera-to-base
# transform of each step, p_base = R p_cam + t, camera axes OpenCV (x right, y down, z forward).
CAMERA_POSE = "cam_pose_wrt_base"


@dataclass(frozen=True)
class ArraySpec:
    """One array of the dataset: `data/<key>` with shape (T, *step_shape)."""

    key: str
    dtype: str
    step_shape: tuple[int, ...]
    chunk_steps: int
    shard_steps: int | None
    codec: str


def load_layout(name_or_path: str = DEFAULT_LAYOUT) -> dict[str, Any]:
    """Load and schema-check a layout file (`pipelines/layouts/<name>.yaml` or a path); a
    layout naming a `base` is that layout with its own keys on top."""
    path = resolve_pipeline("layouts", name_or_path)
    layout = load_with_base("layouts", path)
    validate_against(layout, "layout", str(path))
    for group in ("camera_arrays", "optional_camera_arrays", "step_arrays"):
        for key, spec in layout.get(group, {}).items():
            if spec["codec"] not in layout["codecs"]:
                raise ConfigError(
                    f"{path}: {group}/{key}/codec '{spec['codec']}' is not defined under codecs"
                )
    return layout


def has_checksum(layout: dict[str, Any]) -> bool:
    """True when the layout stores a crc32c checksum with every chunk."""
    return layout.get("checksum", "none") == "crc32c"


def _resolve_shape(shape: list[Any], sizes: dict[str, int], where: str) -> tuple[int, ...]:
    out = []
    for dim in shape:
        if isinstance(dim, str):
            if dim not in sizes:
                raise ConfigError(f"layout {where}: unknown size placeholder {dim}")
            out.append(int(sizes[dim]))
        else:
            out.append(int(dim))
    return tuple(out)


def array_specs(
    layout: dict[str, Any],
    cameras: dict[str, dict[str, Any]],
    state_dim: int,
    action_dim: int,
    optional: Sequence[str] = (),
) -> dict[str, ArraySpec]:
    """All arrays a store with these cameras and dimensions holds, keyed by path under data/;
    `optional`: names under the layout's `optional_camera_arrays` it holds too (every camera)."""
    extra = layout.get("optional_camera_arrays", {})
    unknown = [name for name in optional if name not in extra]
    if unknown:
        raise ConfigError(
            f"layout '{layout.get('name')}' has no optional camera array {unknown[0]!r} "
            f"(has: {sorted(extra)})"
        )

    def spec_of(key: str, spec: dict[str, Any], sizes: dict[str, int]) -> ArraySpec:
        shape = _resolve_shape(spec["step_shape"], sizes, key)
        return ArraySpec(
            key, spec["dtype"], shape, spec["chunk_steps"], spec.get("shard_steps"), spec["codec"]
        )

    specs: dict[str, ArraySpec] = {}
    for cam, cam_info in cameras.items():
        sizes = {"{H}": int(cam_info["height"]), "{W}": int(cam_info["width"])}
        for name, spec in layout["camera_arrays"].items():
            specs[f"{cam}/{name}"] = spec_of(f"{cam}/{name}", spec, sizes)
        for name in optional:
            specs[f"{cam}/{name}"] = spec_of(f"{cam}/{name}", extra[name], sizes)
    for name, spec in layout["step_arrays"].items():
        specs[name] = spec_of(name, spec, {"{S}": state_dim, "{A}": action_dim})
    return specs


def zarr_codecs(codec: dict[str, Any], spec: ArraySpec, checksum: bool = False) -> dict[str, Any]:
    """`filters` and `compressors` arguments for `zarr.Group.create_array`; `checksum` ends the
    chain with crc32c (it must come last: it covers the bytes as stored)."""
    from zarr.codecs.numcodecs import Delta, FixedScaleOffset

    filters: list[Any] = []
    if codec.get("transpose_hwc_to_chw"):
        if len(spec.step_shape) != 3:
            raise ConfigError(
                f"layout: transpose_hwc_to_chw needs (T, H, W, C) arrays, not {spec.key}"
            )
        filters.append(TransposeCodec(order=(0, 3, 1, 2)))
    if "fixed_scale" in codec:
        fs = codec["fixed_scale"]
        filters.append(
            FixedScaleOffset(
                offset=0,
                scale=fs["scale"],
                dtype="<f4",
                astype=f"<i{2 if fs['astype'] == 'int16' else 4}",
            )
        )
    if "delta" in codec:
        dt = {"uint8": "|u1", "int16": "<i2", "int32": "<i4"}[codec["delta"]]
        filters.append(Delta(dtype=dt))
    compressors: list[Any] = []
    if "blosc" in codec:
        b = codec["blosc"]
        kwargs = {"cname": b["cname"], "clevel": b["clevel"], "shuffle": b["shuffle"]}
        if "typesize" in b:
            kwargs["typesize"] = b["typesize"]
        compressors.append(BloscCodec(**kwargs))
    if checksum:
        compressors.append(Crc32cCodec())
    return {"filters": filters, "compressors": compressors}


def fixed_scale_limits(codec: dict[str, Any]) -> tuple[float, float] | None:
    """(step, largest |value|) of a fixed-scale (quantizing) codec, or None if it is exact."""
    if "fixed_scale" not in codec:
        return None
    fs = codec["fixed_scale"]
    top = 32767 if fs["astype"] == "int16" else 2**31 - 1
    return 1.0 / float(fs["scale"]), top / float(fs["scale"])
