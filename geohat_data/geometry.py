"""Depth -> PointMap, validity, per-patch statistics, intrinsics under crop/resize, depth perturbations.

Conventions used throughout this module
---------------------------------------
* Camera frame: OpenCV axes (x right, y down, z forward), as ManiSkill/SAPIEN's ``intrinsic_cv``
  and ``extrinsic_cv``. ManiSkill's ``position`` texture is in OpenGL axes (x right, y up,
  -z forward); :func:`opengl_to_opencv` converts.
* Pixel centres: pixel (row v, column u) covers the continuous image square
  [u, u + 1) x [v, v + 1) and has its centre at (u + 0.5, v + 0.5). ``K`` maps camera-frame points
  to these continuous coordinates: (x_img, y_img) = (fx X / Z + s Y / Z + cx, fy Y / Z + cy).
  (Measured against ManiSkill's position texture: dropping the 0.5 costs ~36 mm at 128x128.)
* Depth: z-depth along the optical axis (not ray length). Integer dtypes are millimetres (ROS
  16UC1, ManiSkill int16), float dtypes are metres (ROS 32FC1); 0, negative, NaN and inf are "no
  measurement".
* PointMap: camera-frame XYZ in metres times ``POINTMAP_SCALE``, float32, exactly 0.0 wherever the
  depth is invalid, plus a boolean validity mask. Valid iff 0 < depth_m <= ``MAX_DEPTH_M``.
* Image sizes given as ``out_size`` / ``crop_box`` follow OpenCV's order (width first); sizes
  given as ``size`` for crop offsets follow the array shape order (height first).

Every array function accepts NumPy arrays; those marked "numpy and torch" also accept torch
tensors and then return tensors on the input's device. torch is only imported if the caller
already did, so NumPy-only users do not pay for it.
"""  # noqa: E501 (the summary line is the project's fixed module description)

from __future__ import annotations

import math
import sys
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from geohat_data.crops import center_crop_offsets, crop_view, size_pair

if TYPE_CHECKING:
    import torch

    Array = np.ndarray | torch.Tensor
else:
    Array = Any

POINTMAP_SCALE = 0.2
"""PointMap coordinates are camera-frame metres times this factor (paper)."""
MAX_DEPTH_M = 3.0
"""Depth beyond this range (metres) is treated as invalid (paper: valid depth is (0, 3] m)."""
PATCH_SIZE = 14
"""DINOv2 ViT-B/14 patch size in pixels."""

# Output chunk of the NumPy PointMap path, in pixels. 64 K pixels = 768 KB of float32 XYZ, so the
# three strided component writes stay in L2 and the output goes to memory once (measured ~1.6x
# faster than whole-batch passes for 256 x 128 x 128; 16 K - 256 K pixels all within 10 %).
_CHUNK_PIXELS = 1 << 16
_RAY_CACHE_MAX = 256
_ray_cache: dict[tuple, tuple[np.ndarray, np.ndarray, np.float32]] = {}


# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------
def _is_torch(x: object) -> bool:
    torch_mod = sys.modules.get("torch")
    return torch_mod is not None and isinstance(x, torch_mod.Tensor)


def _is_integer_dtype(x: Array) -> bool:
    if _is_torch(x):
        return not (x.dtype.is_floating_point or x.dtype.is_complex or x.dtype == _torch().bool)
    return np.issubdtype(x.dtype, np.integer)


def _torch():
    import torch

    return torch


def _depth_unit_factor(depth: Array, depth_unit: str | None) -> float:
    """Metres per depth unit: 0.001 for millimetres, 1.0 for metres."""
    if depth_unit is None:
        depth_unit = "mm" if _is_integer_dtype(depth) else "m"
    if depth_unit == "mm":
        return 1e-3
    if depth_unit == "m":
        return 1.0
    raise ValueError(f"depth_unit must be 'mm', 'm' or None, got {depth_unit!r}")


def _squeeze_channel(depth: Array) -> Array:
    # (..., H, W, 1) -> (..., H, W). A trailing axis of size 1 on a >= 3-D array is taken as the
    # channel axis: an image one pixel wide is not a use case.
    if depth.ndim >= 3 and depth.shape[-1] == 1:
        return depth[..., 0]
    if depth.ndim < 2:
        raise ValueError(f"depth must be (..., H, W) or (..., H, W, 1), got shape {depth.shape}")
    return depth


def _ray_factors(
    K9: np.ndarray, H: int, W: int, factor: float
) -> tuple[np.ndarray, np.ndarray, np.float32]:
    """Per-pixel factors (rx, ry, rz) with point = depth_value * (rx, ry, rz); cached per K.

    ``factor`` folds unit conversion and PointMap scale in, so the hot loop is one multiply per
    component. Returned arrays are read-only because they are shared through the cache.
    """
    key = (K9.tobytes(), H, W, factor)
    hit = _ray_cache.get(key)
    if hit is not None:
        return hit
    fx, s, cx, _, fy, cy = K9[0], K9[1], K9[2], K9[3], K9[4], K9[5]
    v = np.arange(H, dtype=np.float64)[:, None] + 0.5
    u = np.arange(W, dtype=np.float64)[None, :] + 0.5
    yn = (v - cy) / fy
    xn = (u - cx - s * yn) / fx
    rx = np.ascontiguousarray(np.broadcast_to(xn * factor, (H, W)), dtype=np.float32)
    ry = np.ascontiguousarray(np.broadcast_to(yn * factor, (H, W)), dtype=np.float32)
    rx.setflags(write=False)
    ry.setflags(write=False)
    out = (rx, ry, np.float32(factor))
    if len(_ray_cache) >= _RAY_CACHE_MAX:
        _ray_cache.pop(next(iter(_ray_cache)))  # FIFO is enough: callers use few distinct K
    _ray_cache[key] = out
    return out


def _check_k_shape(K_shape: tuple[int, ...]) -> None:
    if len(K_shape) < 2 or K_shape[-2:] != (3, 3):
        raise ValueError(f"K must be (3, 3) or (..., 3, 3), got shape {K_shape}")


# --------------------------------------------------------------------------------------------
# depth -> PointMap
# --------------------------------------------------------------------------------------------
def pointmap_from_depth(
    depth: Array,
    K: Array,
    *,
    depth_unit: Literal["mm", "m"] | None = None,
    scale: float = POINTMAP_SCALE,
    max_depth_m: float = MAX_DEPTH_M,
    out: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[Array, Array]:
    """Back-project z-depth to a scaled camera-frame PointMap and validity mask (numpy and torch).

    Args:
        depth: (..., H, W) or (..., H, W, 1) z-depth. Integer dtypes (uint16, int16, int32) are
            millimetres, float dtypes are metres (NaN / inf allowed); ``depth_unit`` overrides.
        K: (3, 3) or (..., 3, 3) OpenCV intrinsics in pixels. Its batch dims broadcast against
            depth's batch dims by NumPy rules (right-aligned), so per-episode K for (B, T, H, W)
            depth is (B, 1, 3, 3) and per-frame K for (B, H, W) depth is (B, 3, 3).
        depth_unit: "mm" or "m" to override the dtype-based unit.
        scale: factor applied to the metric points (paper: 0.2).
        max_depth_m: largest valid depth in metres (inclusive).
        out: NumPy only, optional preallocated (pointmap float32 (..., H, W, 3), valid bool
            (..., H, W)) C-contiguous buffers to write into, e.g. reused by a data loader; fresh
            50 MB outputs cost ~25 % of the call in page faults alone.

    Returns:
        pointmap: (..., H, W, 3) float32, OpenCV camera frame (x right, y down, z forward),
            metres times ``scale``, exactly 0.0 at invalid pixels (never NaN).
        valid: (..., H, W) bool, True iff depth is finite and 0 < depth_m <= max_depth_m.

    Pixel convention: pixel (row v, column u) has its centre at (u + 0.5, v + 0.5) in the
    continuous image coordinates of ``intrinsic_cv``, so with d the depth in metres

        z = d,  y = (v + 0.5 - cy) z / fy,  x = (u + 0.5 - cx - s y / z) z / fx,

    where s = K[0, 1] is the skew (0 for ManiSkill and RealSense, giving
    x = (u + 0.5 - cx) z / fx). Every output value is that times ``scale``.

    Torch tensors: on an accelerator, or when depth or K requires grad, only differentiable
    tensor ops on depth's device are used; CPU tensors without grad go through the (faster)
    NumPy kernel and come back as tensors sharing its memory. The NumPy kernel caches the
    per-pixel ray factors per distinct K and writes into one preallocated output in
    cache-sized chunks.
    """
    factor = _depth_unit_factor(depth, depth_unit)
    depth = _squeeze_channel(depth)
    if _is_torch(depth):
        if out is not None:
            raise ValueError("out= is only supported for NumPy inputs")
        torch = _torch()
        K_t = torch.as_tensor(K)
        if (
            depth.device.type == "cpu"
            and K_t.device.type == "cpu"
            and not (depth.requires_grad or K_t.requires_grad)
        ):
            # Nothing to differentiate: the NumPy kernel is ~3x faster than torch CPU ops here
            # (torch's broadcast with a length-3 inner axis is slow), and shares memory.
            pm, valid = _pointmap_numpy(
                depth.numpy(), K_t.numpy(), factor, scale, max_depth_m, None
            )
            return torch.from_numpy(pm), torch.from_numpy(valid)
        return _pointmap_torch(depth, K_t, factor, scale, max_depth_m)
    return _pointmap_numpy(np.asarray(depth), np.asarray(K), factor, scale, max_depth_m, out)


def _pointmap_numpy(
    depth: np.ndarray,
    K: np.ndarray,
    factor: float,
    scale: float,
    max_depth_m: float,
    out_bufs: tuple[np.ndarray, np.ndarray] | None,
) -> tuple[np.ndarray, np.ndarray]:
    _check_k_shape(K.shape)
    H, W = depth.shape[-2:]
    batch = np.broadcast_shapes(depth.shape[:-2], K.shape[:-2])
    n = math.prod(batch)
    d = np.broadcast_to(depth, (*batch, H, W)).reshape(n, H, W)
    Ks = np.broadcast_to(K.astype(np.float64), (*batch, 3, 3)).reshape(n, 9)
    if n > 1 and np.all(Ks == Ks[0]):
        Ks = Ks[:1]  # one camera for the whole batch: one set of ray factors, no per-frame loop
    if n == 0 or len(Ks) == 1:
        k_index = None
    else:
        uniq, k_index = np.unique(Ks, axis=0, return_inverse=True)
        Ks = uniq
        k_index = k_index.reshape(-1)
    rays = [_ray_factors(np.ascontiguousarray(k[:6]), H, W, factor * scale) for k in Ks]

    if out_bufs is None:
        out_pm = np.empty((*batch, H, W, 3), dtype=np.float32)
        out_valid = np.empty((*batch, H, W), dtype=bool)
    else:
        out_pm, out_valid = out_bufs
        if (
            out_pm.shape != (*batch, H, W, 3)
            or out_pm.dtype != np.float32
            or out_valid.shape != (*batch, H, W)
            or out_valid.dtype != bool
            or not (out_pm.flags.c_contiguous and out_valid.flags.c_contiguous)
        ):
            raise ValueError(
                f"out must be C-contiguous float32 {(*batch, H, W, 3)} and bool {(*batch, H, W)}"
            )
    out = out_pm.reshape(n, H, W, 3)  # views: contiguity checked above
    valid = out_valid.reshape(n, H, W)
    integer = np.issubdtype(d.dtype, np.integer)
    # Validity is decided in the depth's own unit so that, e.g., 3000 mm is exactly valid and
    # 3001 mm is not, whatever the float rounding of 3000 * 0.001 would be.
    max_in_unit = max_depth_m / factor
    if integer:
        max_in_unit = math.floor(max_in_unit + 1e-9)
    frames_per_chunk = max(1, _CHUNK_PIXELS // (H * W))
    rows_per_chunk = H if frames_per_chunk > 1 else max(1, min(H, _CHUNK_PIXELS // W))
    tmp = np.empty((frames_per_chunk, rows_per_chunk, W), dtype=bool)
    z = np.empty((frames_per_chunk, rows_per_chunk, W), dtype=np.float32)
    for f0 in range(0, n, frames_per_chunk):
        f1 = min(n, f0 + frames_per_chunk)
        if k_index is not None and np.any(k_index[f0:f1] != k_index[f0]):
            groups = [(f, f + 1) for f in range(f0, f1)]  # mixed cameras in this chunk
        else:
            groups = [(f0, f1)]
        for g0, g1 in groups:
            rx, ry, rz = rays[0 if k_index is None else k_index[g0]]
            for r0 in range(0, H, rows_per_chunk):
                r1 = min(H, r0 + rows_per_chunk)
                dd = d[g0:g1, r0:r1]
                vv = valid[g0:g1, r0:r1]
                tt = tmp[: g1 - g0, : r1 - r0]
                zz = z[: g1 - g0, : r1 - r0]
                # NaN compares False, +inf fails <=, -inf fails >: no separate isfinite pass.
                np.greater(dd, 0, out=vv)
                np.less_equal(dd, max_in_unit, out=tt)
                np.logical_and(vv, tt, out=vv)
                if integer:
                    np.multiply(dd, vv, out=zz, dtype=np.float32, casting="unsafe")
                else:
                    # multiplying by the mask would turn NaN * 0 into NaN; select instead.
                    zz.fill(0.0)
                    np.copyto(zz, dd, where=vv, casting="unsafe")
                oo = out[g0:g1, r0:r1]
                np.multiply(zz, rx[r0:r1], out=oo[..., 0])
                np.multiply(zz, ry[r0:r1], out=oo[..., 1])
                np.multiply(zz, rz, out=oo[..., 2])
    return out_pm, out_valid


def _pointmap_torch(
    depth: torch.Tensor, K: torch.Tensor, factor: float, scale: float, max_depth_m: float
) -> tuple[torch.Tensor, torch.Tensor]:
    torch = _torch()
    dev = depth.device
    # float64 rays where the device has it; MPS does not.
    rdt = torch.float32 if dev.type == "mps" else torch.float64
    K = torch.as_tensor(K, device=dev).to(rdt)
    _check_k_shape(tuple(K.shape))
    H, W = depth.shape[-2:]
    fx, s, cx = K[..., 0, 0], K[..., 0, 1], K[..., 0, 2]
    fy, cy = K[..., 1, 1], K[..., 1, 2]
    v = torch.arange(H, device=dev, dtype=rdt)[:, None] + 0.5
    u = torch.arange(W, device=dev, dtype=rdt)[None, :] + 0.5
    yn = (v - cy[..., None, None]) / fy[..., None, None]
    xn = (u - cx[..., None, None] - s[..., None, None] * yn) / fx[..., None, None]
    max_in_unit = max_depth_m / factor
    if _is_integer_dtype(depth):
        max_in_unit = math.floor(max_in_unit + 1e-9)
        valid = (depth > 0) & (depth <= max_in_unit)
        z = depth.to(torch.float32) * valid
    else:
        valid = (depth > 0) & (depth <= max_in_unit) & torch.isfinite(depth)
        z = torch.where(valid, depth, torch.zeros((), dtype=depth.dtype, device=dev))
        z = z.to(torch.float32)
    f = factor * scale
    rays = torch.stack([xn * f, (yn * f).expand_as(xn), torch.full_like(xn, f)], dim=-1)
    # One broadcast multiply: measured faster on CPU than three component products + stack.
    pm = z[..., None] * rays.to(torch.float32)
    valid = valid.expand(pm.shape[:-1])
    return pm, valid


def opengl_to_opencv(points: Array) -> Array:
    """Camera-frame points (..., 3) from OpenGL axes (x right, y up, -z forward) to OpenCV axes
    (x right, y down, z forward) by negating y and z (numpy and torch). Returns a new array of
    the same dtype; for int16 inputs -32768 (ManiSkill's saturated far value) stays -32768, so
    convert to float first when such values matter.
    """
    if points.shape[-1] != 3:
        raise ValueError(f"points must be (..., 3), got shape {tuple(points.shape)}")
    if _is_torch(points):
        return _torch().cat([points[..., :1], -points[..., 1:]], dim=-1)
    out = np.array(points, copy=True)
    np.negative(out[..., 1:], out=out[..., 1:])
    return out


# --------------------------------------------------------------------------------------------
# crops and per-patch statistics
# --------------------------------------------------------------------------------------------
def _resolve_crop(crop_arg: object, H: int, W: int) -> tuple[int, int, int, int] | None:
    if crop_arg is None:
        return None
    if isinstance(crop_arg, (int, np.integer)):
        t, left = center_crop_offsets((H, W), int(crop_arg))
        return t, left, int(crop_arg), int(crop_arg)
    if len(crop_arg) == 3:
        t, left, size = crop_arg
        h, w = size_pair(size)
        return int(t), int(left), h, w
    raise ValueError("crop must be None, an int (centre crop side) or (top, left, size)")


def patch_statistics(
    pointmap: Array,
    valid: Array,
    *,
    patch_size: int = PATCH_SIZE,
    crop: int | tuple[int, int, int | Sequence[int]] | None = None,
) -> tuple[Array, Array]:
    """Per-patch mean of the valid points and fraction of valid pixels (numpy and torch).

    Args:
        pointmap: (..., H, W, 3) PointMap.
        valid: (..., H, W) bool validity.
        patch_size: patch side in pixels; H and W (after cropping) must be multiples of it.
        crop: None, an int (centre crop to that square side first, e.g. 126 for 128 x 128), or
            (top, left, size) for an explicit (e.g. random) crop.

    Returns:
        mean_point: (..., N, 3) float32, mean over the patch's valid pixels only, 0 where a patch
            has none. N = (H / p) * (W / p), patches in row-major order (patch (i, j) at index
            i * (W / p) + j), the same order as a ViT's flattened patch tokens.
        valid_ratio: (..., N) float32 in [0, 1], valid pixels / (p * p).
    """
    H, W = pointmap.shape[-3], pointmap.shape[-2]
    if pointmap.shape[-1] != 3 or tuple(valid.shape[-2:]) != (H, W):
        raise ValueError(
            f"pointmap must be (..., H, W, 3) and valid (..., H, W); got "
            f"{tuple(pointmap.shape)} and {tuple(valid.shape)}"
        )
    box = _resolve_crop(crop, H, W)
    if box is not None:
        t, left, h, w = box
        pointmap = crop_view(pointmap, t, left, (h, w), channels=True)
        valid = crop_view(valid, t, left, (h, w), channels=False)
        H, W = h, w
    p = patch_size
    if H % p or W % p:
        raise ValueError(f"image {(H, W)} is not a multiple of patch_size {p}; crop first")
    nh, nw = H // p, W // p
    if _is_torch(pointmap):
        torch = _torch()
        if pointmap.device.type == "cpu" and not pointmap.requires_grad:
            # Same reasoning as in pointmap_from_depth: the NumPy kernel is ~2x faster on CPU.
            mean, ratio = _patch_statistics_numpy(
                pointmap.numpy(), np.asarray(torch.as_tensor(valid).cpu()), p, H, W
            )
            return torch.from_numpy(mean), torch.from_numpy(ratio)
        vb = torch.as_tensor(valid, device=pointmap.device).to(torch.bool)
        pm = pointmap.to(torch.float32)
        batch = torch.broadcast_shapes(pm.shape[:-3], vb.shape[:-2])
        vb = vb.expand(*batch, H, W)
        # Mask explicitly: a caller's PointMap need not be zero at invalid pixels.
        masked = pm.reshape(*pm.shape[:-2], W * 3) * vb.repeat_interleave(3, dim=-1)
        # Rows of a patch first (contiguous W * 3 runs), then columns: both cheap reductions.
        rows = masked.reshape(*batch, nh, p, W * 3).sum(dim=-2)
        sums = rows.reshape(*batch, nh, nw, p, 3).sum(dim=-2)
        counts = vb.reshape(*batch, nh, p, W).sum(dim=-2).reshape(*batch, nh, nw, p).sum(dim=-1)
        counts = counts.to(torch.float32)
        mean = sums / counts.clamp(min=1.0)[..., None]
        return mean.reshape(*batch, nh * nw, 3), (counts / (p * p)).reshape(*batch, nh * nw)
    return _patch_statistics_numpy(np.asarray(pointmap), np.asarray(valid), p, H, W)


def _patch_statistics_numpy(
    pointmap: np.ndarray, valid: np.ndarray, p: int, H: int, W: int
) -> tuple[np.ndarray, np.ndarray]:
    nh, nw = H // p, W // p
    pm = np.asarray(pointmap, dtype=np.float32)
    vb = np.asarray(valid, dtype=bool)
    batch = np.broadcast_shapes(pm.shape[:-3], vb.shape[:-2])
    vb = np.broadcast_to(vb, (*batch, H, W))
    # Masking as a flat (..., H, W * 3) product with a repeated bool mask avoids NumPy's slow
    # length-3 inner loop of a (..., 1) broadcast; the masking keeps garbage at invalid pixels out.
    masked = pm.reshape(*pm.shape[:-2], W * 3) * np.repeat(vb, 3, axis=-1)
    # Rows of a patch first (sums of contiguous W * 3 runs), then columns. Measured ~8x faster
    # than one sum over axes (-4, -2) of the 6-D view.
    rows = masked.reshape(*batch, nh, p, W * 3).sum(axis=-2)
    sums = rows.reshape(*batch, nh, nw, p, 3).sum(axis=-2)
    counts = vb.reshape(*batch, nh, p, W).sum(axis=-2, dtype=np.int32)
    counts = counts.reshape(*batch, nh, nw, p).sum(axis=-1).astype(np.float32)
    mean = sums / np.maximum(counts, np.float32(1.0))[..., None]
    return mean.reshape(*batch, nh * nw, 3), (counts / np.float32(p * p)).reshape(*batch, nh * nw)


# --------------------------------------------------------------------------------------------
# intrinsics and resampling for crop + resize
# --------------------------------------------------------------------------------------------
def intrinsics_after_crop_resize(
    K: Array, crop_box: Sequence[float], out_size: Sequence[int]
) -> Array:
    """Intrinsics of the image obtained by cropping ``crop_box`` and resizing to ``out_size``.

    Args:
        K: (3, 3) or (..., 3, 3) intrinsics of the input image (numpy or torch).
        crop_box: (left, top, width, height) in input pixels.
        out_size: (out_w, out_h) in pixels.

    Returns:
        K' of the same shape and library: fx' = fx sx, fy' = fy sy, skew' = skew sx,
        cx' = (cx - left) sx, cy' = (cy - top) sy with sx = out_w / width, sy = out_h / height.

    Why this holds under the pixel-centre convention: in continuous image coordinates (pixel u
    covers [u, u + 1)) a crop is the translation x -> x - left, and a resize that maps the crop's
    extent [0, width) onto [0, out_w) is x -> x sx. Output pixel u' then has its centre
    u' + 0.5 at source x = left + (u' + 0.5) / sx, which is what the half-pixel-centre resamplers
    below (and cv2.resize, torch interpolate with align_corners=False) sample. Both maps are
    affine in the continuous coordinate, so K' = S K with S = [[sx, 0, -left sx],
    [0, sy, -top sy], [0, 0, 1]]; the +0.5 needs no correction because it is applied the same
    way before and after.
    """
    left, top, width, height = (float(x) for x in crop_box)
    out_w, out_h = (float(x) for x in out_size)
    if width <= 0 or height <= 0 or out_w <= 0 or out_h <= 0:
        raise ValueError(f"bad crop_box {crop_box} or out_size {out_size}")
    sx, sy = out_w / width, out_h / height
    S = np.array([[sx, 0.0, -left * sx], [0.0, sy, -top * sy], [0.0, 0.0, 1.0]])
    if _is_torch(K):
        return _torch().as_tensor(S, dtype=K.dtype, device=K.device) @ K
    K = np.asarray(K)
    _check_k_shape(K.shape)
    out_dtype = K.dtype if np.issubdtype(K.dtype, np.floating) else np.float64
    return (S @ K.astype(np.float64)).astype(out_dtype)


def _nearest_index(n_in: int, n_out: int) -> np.ndarray:
    # Source pixel containing the output pixel's centre, x_src = (j + 0.5) n_in / n_out, in exact
    # integer arithmetic so that boundaries do not depend on float rounding. A centre exactly on
    # a pixel boundary (even integer factors) takes the pixel to its right / below.
    j = np.arange(n_out, dtype=np.int64)
    return np.minimum(((2 * j + 1) * n_in) // (2 * n_out), n_in - 1)


def _footprint_starts(n_in: int, n_out: int) -> np.ndarray:
    # Output pixel j's footprint is the source pixels whose centres lie in [j r, (j + 1) r) with
    # r = n_in / n_out: i >= ceil(j r - 0.5). For downsizing this partitions the source pixels
    # into non-empty, non-overlapping runs (an integer factor f gives runs of exactly f).
    j = np.arange(n_out, dtype=np.int64)
    num = 2 * j * n_in - n_out
    return np.maximum(-((-num) // (2 * n_out)), 0)


def resize_depth_nearest_valid(
    depth: np.ndarray,
    out_size: Sequence[int],
    *,
    mode: Literal["nearest", "min_valid"] = "nearest",
) -> np.ndarray:
    """Resize depth without ever blending valid and invalid measurements (NumPy).

    Args:
        depth: (..., H, W) depth, integer millimetres (0 = invalid) or float metres (0, negative,
            NaN, inf = invalid). Units and dtype are preserved.
        out_size: (out_w, out_h).
        mode:
            "nearest": each output pixel copies the source pixel that contains its centre
            (x_src = left-edge + (u' + 0.5) * W / out_w, the convention of
            :func:`intrinsics_after_crop_resize`), invalid or not.
            "min_valid": each output pixel takes the minimum valid depth among the source pixels
            whose centres lie in its footprint (area-based; any factor, vectorized by
            ``np.minimum.reduceat``); if the footprint holds no valid pixel the "nearest" value
            (invalid) is kept. The nearest surface wins so thin foreground edges survive
            downsizing. Along an axis that is upsized the footprint is smaller than one pixel
            and "nearest" is used.

    Every output value is therefore a value present in its source footprint; no value is ever
    an average.
    """
    d = np.asarray(depth)
    if d.ndim < 2:
        raise ValueError(f"depth must be (..., H, W), got shape {d.shape}")
    H, W = d.shape[-2:]
    out_w, out_h = (int(x) for x in out_size)
    if out_w <= 0 or out_h <= 0:
        raise ValueError(f"bad out_size {out_size}")
    iy, ix = _nearest_index(H, out_h), _nearest_index(W, out_w)
    near = d[..., iy[:, None], ix[None, :]]
    if mode == "nearest":
        return near
    if mode != "min_valid":
        raise ValueError(f"mode must be 'nearest' or 'min_valid', got {mode!r}")
    integer = np.issubdtype(d.dtype, np.integer)
    valid = d > 0 if integer else np.isfinite(d) & (d > 0)
    big = np.iinfo(d.dtype).max if integer else np.inf
    work = np.where(valid, d, big)
    any_valid = valid
    if out_w <= W:
        starts = _footprint_starts(W, out_w)
        work = np.minimum.reduceat(work, starts, axis=-1)
        any_valid = np.logical_or.reduceat(any_valid, starts, axis=-1)
    else:
        work, any_valid = work[..., ix], any_valid[..., ix]
    if out_h <= H:
        starts = _footprint_starts(H, out_h)
        work = np.minimum.reduceat(work, starts, axis=-2)
        any_valid = np.logical_or.reduceat(any_valid, starts, axis=-2)
    else:
        work, any_valid = work[..., iy, :], any_valid[..., iy, :]
    return np.where(any_valid, work, near).astype(d.dtype, copy=False)


def _area_matrix(n_in: int, n_out: int) -> np.ndarray:
    # Row j: overlap of source pixel [i, i + 1) with the output footprint [j r, (j + 1) r),
    # normalised to sum to 1 -> exact box filter for any (non-integer) factor.
    r = n_in / n_out
    a = np.arange(n_out)[:, None] * r
    b = a + r
    i = np.arange(n_in)[None, :]
    w = np.clip(np.minimum(i + 1, b) - np.maximum(i, a), 0.0, None)
    return (w / w.sum(axis=1, keepdims=True)).astype(np.float32)


def resize_rgb_area(rgb: np.ndarray, out_size: Sequence[int]) -> np.ndarray:
    """Box/area-filter resize of an image (NumPy), for downsizing camera frames.

    Args:
        rgb: (..., H, W, C) or (H, W); uint8 (rounded and clipped back to uint8) or float
            (returned as float32).
        out_size: (out_w, out_h).

    Each output pixel is the area-weighted mean of the source pixels overlapping its footprint
    [u' W / out_w, (u' + 1) W / out_w) (same geometry as :func:`intrinsics_after_crop_resize`).
    Implemented as two separable matrix products, so non-integer factors (480 -> 128) are exact.
    """
    x = np.asarray(rgb)
    gray = x.ndim == 2
    if gray:
        x = x[..., None]
    H, W, C = x.shape[-3:]
    out_w, out_h = (int(v) for v in out_size)
    Aw, Ah = _area_matrix(W, out_w), _area_matrix(H, out_h)
    xf = x.astype(np.float32)
    t = np.matmul(Aw, xf)  # (..., H, out_w, C)
    t = np.matmul(Ah, t.reshape(*t.shape[:-2], out_w * C))  # (..., out_h, out_w * C)
    t = t.reshape(*t.shape[:-2], out_h, out_w, C)
    if gray:
        t = t[..., 0]
    if np.issubdtype(x.dtype, np.integer):
        info = np.iinfo(x.dtype)
        return np.clip(np.rint(t), info.min, info.max).astype(x.dtype)
    return t


# --------------------------------------------------------------------------------------------
# depth perturbations (robustness evaluation)
# --------------------------------------------------------------------------------------------
def _region_bounds(region_size: int | Sequence[int], H: int, W: int) -> tuple[int, int, int, int]:
    lo, hi = size_pair(region_size)
    if lo <= 0 or hi < lo:
        raise ValueError(f"region_size must be (min, max) with 0 < min <= max, got {region_size}")
    return min(lo, H), min(hi, H), min(lo, W), min(hi, W)


def dropout_mask(
    shape: Sequence[int],
    *,
    rng: np.random.Generator,
    fraction: float,
    region_size: int | Sequence[int] = (8, 24),
) -> np.ndarray:
    """Boolean mask (..., H, W) of pixels to drop: random rectangles per frame.

    Each (H, W) frame independently gets axis-aligned rectangles with height and width drawn
    uniformly from [region_size[0], region_size[1]] px (inclusive, clamped to the image) and
    placed uniformly so that they lie fully inside the image, added one at a time until the union
    covers at least ``fraction`` of ALL pixels of the frame (ceil(fraction * H * W)), matching
    "X % of depth values". fraction >= 1 drops everything.
    """
    *batch, H, W = (int(s) for s in shape)
    n = math.prod(batch)
    mask = np.zeros((n, H, W), dtype=bool)
    if fraction <= 0 or n == 0:
        return mask.reshape(*batch, H, W)
    target = math.ceil(fraction * H * W - 1e-9)
    if target >= H * W:
        mask[:] = True
        return mask.reshape(*batch, H, W)
    hlo, hhi, wlo, whi = _region_bounds(region_size, H, W)
    block = 64  # rectangles drawn per RNG call: few calls, little waste
    for f in range(n):
        m = mask[f]
        covered = 0
        while covered < target:
            hs = rng.integers(hlo, hhi + 1, size=block)
            ws = rng.integers(wlo, whi + 1, size=block)
            ts = rng.integers(0, H - hs + 1)
            ls = rng.integers(0, W - ws + 1)
            for t, left, h, w in zip(
                ts.tolist(), ls.tolist(), hs.tolist(), ws.tolist(), strict=True
            ):
                sub = m[t : t + h, left : left + w]
                covered += h * w - int(np.count_nonzero(sub))
                sub[...] = True
                if covered >= target:
                    break
    return mask.reshape(*batch, H, W)


def perturb_pointmap(
    pointmap: np.ndarray,
    valid: np.ndarray,
    *,
    rng: np.random.Generator,
    noise_sigma_mm: float = 0.0,
    dropout_fraction: float = 0.0,
    scale: float = POINTMAP_SCALE,
    max_depth_m: float = MAX_DEPTH_M,
    region_size: int | Sequence[int] = (8, 24),
) -> tuple[np.ndarray, np.ndarray]:
    """Apply the paper's test-time depth corruptions to a PointMap batch (NumPy).

    Args:
        pointmap: (..., H, W, 3) PointMap from :func:`pointmap_from_depth` (metres * ``scale``).
        valid: (..., H, W) bool.
        rng: source of randomness (results are a pure function of its state).
        noise_sigma_mm: std of Gaussian noise added to the raw depth, in millimetres.
        dropout_fraction: fraction of ALL pixels of each frame to invalidate (see
            :func:`dropout_mask`), not of the valid ones: "X % of depth values".
        scale, max_depth_m: as in :func:`pointmap_from_depth`.
        region_size: (min, max) side of the dropout rectangles in pixels.

    Noise: depth d = z / scale (metres), d' = d + N(0, (sigma_mm / 1000)^2) per pixel, the point
    moves along its camera ray p' = p d' / d (so the pixel's ray, and x/z, y/z, are unchanged),
    and validity is recomputed as 0 < d' <= max_depth_m. Invalid pixels never become valid; in
    particular a reading beyond max_depth_m is gone from a PointMap, whereas
    :func:`perturb_depth` on the raw depth may pull it back into range.
    The noise is drawn for every pixel (valid or not) before the dropout mask, the same draws as
    :func:`perturb_depth`, so both give the same corruption for the same RNG state.

    Returns (pointmap, valid) new arrays: float32 with invalid points exactly 0, and bool.
    """
    pm = np.array(pointmap, dtype=np.float32, copy=True)
    v = np.array(valid, dtype=bool, copy=True)
    if pm.shape[:-1] != v.shape or pm.shape[-1] != 3:
        raise ValueError(
            f"pointmap (..., H, W, 3) and valid (..., H, W) expected, got {pm.shape} and {v.shape}"
        )
    if noise_sigma_mm > 0:
        noise_m = rng.standard_normal(v.shape) * (noise_sigma_mm / 1000.0)
        d = pm[..., 2].astype(np.float64) / scale
        d_new = d + noise_m
        v &= (d_new > 0) & (d_new <= max_depth_m)
        ratio = np.divide(d_new, d, out=np.zeros_like(d), where=v)
        pm *= ratio.astype(np.float32)[..., None]
    if dropout_fraction > 0:
        v &= ~dropout_mask(v.shape, rng=rng, fraction=dropout_fraction, region_size=region_size)
    pm *= v[..., None]
    return pm, v


def perturb_depth(
    depth_mm: np.ndarray,
    *,
    rng: np.random.Generator,
    noise_sigma_mm: float = 0.0,
    dropout_fraction: float = 0.0,
    region_size: int | Sequence[int] = (8, 24),
) -> np.ndarray:
    """The corruptions of :func:`perturb_pointmap` applied to a raw depth image (NumPy).

    Args:
        depth_mm: (..., H, W) or (..., H, W, 1) depth in millimetres, integer (ManiSkill int16,
            ROS uint16) or float (e.g. MS-HAB's float mm). 0, negative, NaN, inf are invalid.
        rng, noise_sigma_mm, dropout_fraction, region_size: as in :func:`perturb_pointmap`
            (fraction of ALL pixels per frame).

    Returns a new array of the same shape and dtype: valid pixels get + N(0, sigma_mm^2) (rounded
    to whole millimetres for integer dtypes, saturated at the dtype's maximum), a result <= 0
    becomes 0 (no return), and dropped pixels become 0. Invalid inputs are left as they are. No
    range cut is applied here; :func:`pointmap_from_depth` applies max_depth_m afterwards.
    """
    d = np.asarray(depth_mm)
    squeeze = d.ndim >= 3 and d.shape[-1] == 1
    x = d[..., 0] if squeeze else d
    integer = np.issubdtype(x.dtype, np.integer)
    out = x.astype(np.float64)
    valid = (out > 0) & np.isfinite(out)
    if noise_sigma_mm > 0:
        noise = rng.standard_normal(x.shape) * noise_sigma_mm
        noisy = out + noise
        if integer:
            noisy = np.rint(noisy)
        out = np.where(valid, np.where(noisy > 0, noisy, 0.0), out)
    if dropout_fraction > 0:
        drop = dropout_mask(x.shape, rng=rng, fraction=dropout_fraction, region_size=region_size)
        out[drop] = 0.0
    if integer:
        info = np.iinfo(x.dtype)
        res = np.clip(np.nan_to_num(out, nan=0.0), info.min, info.max).astype(x.dtype)
    else:
        res = out.astype(x.dtype)
    return res[..., None] if squeeze else res
