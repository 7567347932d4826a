"""Tests for geohat_data.geometry: expected values are derived in the tests from the pinhole model,
slow loop references or sampling statistics, never copied from the implementation's output."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from geohat_data import geometry as geo
from geohat_data.crops import CROP_SIZE, center_crop_offsets, random_crop_offsets
from geohat_data.crops import crop_view as crop
from geohat_data.geometry import (
    MAX_DEPTH_M,
    PATCH_SIZE,
    POINTMAP_SCALE,
    dropout_mask,
    intrinsics_after_crop_resize,
    opengl_to_opencv,
    patch_statistics,
    perturb_depth,
    perturb_pointmap,
    pointmap_from_depth,
    resize_depth_nearest_valid,
    resize_rgb_area,
)

# Non-square pixels, off-centre principal point, non-square image: catches swapped axes.
H, W = 40, 64
K = np.array([[50.5, 0.0, 30.25], [0.0, 62.0, 21.75], [0.0, 0.0, 1.0]])


def expected_points(depth_m: np.ndarray, K: np.ndarray, scale: float = POINTMAP_SCALE):
    """Pinhole back-projection in float64 with pixel centres at (u + 0.5, v + 0.5)."""
    h, w = depth_m.shape[-2:]
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    z = depth_m.astype(np.float64)
    x = (u + 0.5 - K[0, 2]) * z / K[0, 0]
    y = (v + 0.5 - K[1, 2]) * z / K[1, 1]
    return np.stack([x, y, z], axis=-1) * scale


def test_constants():
    assert (POINTMAP_SCALE, MAX_DEPTH_M, PATCH_SIZE, CROP_SIZE) == (0.2, 3.0, 14, 126)
    assert CROP_SIZE % PATCH_SIZE == 0 and (CROP_SIZE // PATCH_SIZE) ** 2 == 81


# --------------------------------------------------------------------------------------------
# pointmap_from_depth
# --------------------------------------------------------------------------------------------
BAD_INT = {(0, 0): 0, (3, 5): 3001, (39, 63): 30000, (17, 40): 0}
BAD_INT_SIGNED = {(5, 7): -5, (6, 8): -32768}
BAD_FLOAT = {
    (0, 0): np.nan,
    (1, 1): np.inf,
    (2, 2): -np.inf,
    (3, 3): -0.5,
    (4, 4): 3.5,
    (5, 5): 0.0,
    (39, 63): np.nan,
}


@pytest.mark.parametrize(
    "dtype, value, bad",
    [
        (np.uint16, 1234, BAD_INT),
        (np.int16, 1234, {**BAD_INT, **BAD_INT_SIGNED}),
        (np.int32, 1234, {**BAD_INT, **BAD_INT_SIGNED}),
        (np.float32, 1.234, BAD_FLOAT),
        (np.float64, 1.234, BAD_FLOAT),
    ],
)
def test_fronto_parallel_plane(dtype, value, bad):
    depth = np.full((H, W), value, dtype=dtype)
    for (r, c), b in bad.items():
        depth[r, c] = b
    pm, valid = pointmap_from_depth(depth, K)
    assert pm.dtype == np.float32 and pm.shape == (H, W, 3)
    assert valid.dtype == bool and valid.shape == (H, W)
    assert np.isfinite(pm).all()

    expected_valid = np.ones((H, W), bool)
    for rc in bad:
        expected_valid[rc] = False
    np.testing.assert_array_equal(valid, expected_valid)
    exp = expected_points(np.full((H, W), 1.234), K)
    np.testing.assert_allclose(pm[valid], exp[valid], rtol=1e-6, atol=1e-7)
    assert np.all(pm[~valid] == 0.0)


def test_depth_unit_override_and_scale():
    depth_mm = np.full((H, W), 1234.0, dtype=np.float32)  # float millimetres (MS-HAB style)
    pm_mm, v_mm = pointmap_from_depth(depth_mm, K, depth_unit="mm")
    pm_int, v_int = pointmap_from_depth(depth_mm.astype(np.uint16), K)
    np.testing.assert_allclose(pm_mm, pm_int, rtol=1e-6)
    np.testing.assert_array_equal(v_mm, v_int)
    pm1, _ = pointmap_from_depth(depth_mm, K, depth_unit="mm", scale=1.0)
    np.testing.assert_allclose(pm1, expected_points(np.full((H, W), 1.234), K, 1.0), rtol=1e-6)
    with pytest.raises(ValueError):
        pointmap_from_depth(depth_mm, K, depth_unit="cm")


def test_validity_boundaries():
    d = np.array([[3000, 3001, 0, 1, 2999, 65535]], dtype=np.uint16)
    _, valid = pointmap_from_depth(d, np.eye(3))
    np.testing.assert_array_equal(valid, [[True, False, False, True, True, False]])
    d_m = np.array([[3.0, np.nextafter(3.0, 4.0), 0.0, 1e-9, -0.0]], dtype=np.float64)
    _, valid = pointmap_from_depth(d_m, np.eye(3))
    np.testing.assert_array_equal(valid, [[True, False, False, True, False]])
    d16 = np.array([[1500, 1501]], dtype=np.int16)
    _, valid = pointmap_from_depth(d16, np.eye(3), max_depth_m=1.5)
    np.testing.assert_array_equal(valid, [[True, False]])
    # a max range beyond the int16 range must not overflow the comparison
    _, valid = pointmap_from_depth(np.array([[32767, 5]], np.int16), np.eye(3), max_depth_m=50)
    np.testing.assert_array_equal(valid, [[True, True]])


@pytest.mark.parametrize("b, c", [(0.3, 0.0), (-0.4, 0.25)])
def test_tilted_plane(b, c):
    # Plane z = a + b x + c y (camera frame, metres). Along the ray of pixel (u, v) with
    # normalised coordinates (xn, yn): z = a + b xn z + c yn z  =>  z = a / (1 - b xn - c yn).
    a = 1.1
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    xn = (u + 0.5 - K[0, 2]) / K[0, 0]
    yn = (v + 0.5 - K[1, 2]) / K[1, 1]
    z = a / (1.0 - b * xn - c * yn)
    assert np.all((z > 0) & (z < MAX_DEPTH_M))
    pm, valid = pointmap_from_depth(z, K)
    assert valid.all()
    p = pm.astype(np.float64) / POINTMAP_SCALE
    residual = p[..., 2] - (a + b * p[..., 0] + c * p[..., 1])
    # float32 output: relative error ~1e-7 of ~2 m coordinates
    assert np.abs(residual).max() < 2e-6
    # the residual a half-pixel error would leave, for scale: the test can see it
    assert np.abs(b) * 0.5 / K[0, 0] * z.min() > 100 * 2e-6


def test_batch_shapes_and_per_batch_k():
    rng = np.random.default_rng(0)
    B, T = 3, 4
    depth = rng.integers(0, 3500, size=(B, T, H, W)).astype(np.uint16)
    Ks = np.stack([K * [[1.0 + 0.1 * i], [1.0 - 0.05 * i], [1.0]] for i in range(B)])
    Ks[:, 2] = [0, 0, 1]
    pm, valid = pointmap_from_depth(depth, Ks[:, None])  # per-episode K: (B, 1, 3, 3)
    assert pm.shape == (B, T, H, W, 3) and valid.shape == (B, T, H, W)
    for i in range(B):
        for t in range(T):
            exp = expected_points(depth[i, t] / 1000.0, Ks[i])
            ev = (depth[i, t] > 0) & (depth[i, t] <= 3000)
            np.testing.assert_array_equal(valid[i, t], ev)
            np.testing.assert_allclose(pm[i, t][ev], exp[ev], rtol=1e-6, atol=1e-7)
            assert np.all(pm[i, t][~ev] == 0)

    # (B, H, W, 1) with per-frame K (B, 3, 3), frames of different cameras interleaved
    d4 = depth[:, 0, :, :, None]
    pm4, v4 = pointmap_from_depth(d4, Ks)
    assert pm4.shape == (B, H, W, 3) and v4.shape == (B, H, W)
    np.testing.assert_array_equal(pm4, pm[:, 0])
    # one K for all of (B, T, H, W)
    pm_single, _ = pointmap_from_depth(depth, K)
    np.testing.assert_allclose(
        pm_single[2, 3],
        expected_points(depth[2, 3] / 1000.0, K) * valid[2, 3][..., None],
        rtol=1e-6,
        atol=1e-7,
    )


def test_many_frames_mixed_cameras_and_large_frames():
    rng = np.random.default_rng(1)
    # 100 small frames alternating between two cameras: several frames per internal chunk.
    depth = rng.uniform(0.1, 2.9, size=(100, 12, 10))
    Ks = np.stack([K, K * [[0.5], [2.0], [1.0]]])[np.arange(100) % 2]
    Ks[:, 2] = [0, 0, 1]
    pm, _ = pointmap_from_depth(depth, Ks)
    for i in (0, 1, 57, 98, 99):
        np.testing.assert_allclose(pm[i], expected_points(depth[i], Ks[i]), rtol=1e-6, atol=1e-7)
    # one frame larger than the internal chunk: processed in row blocks
    big = rng.uniform(0.1, 2.9, size=(2, 300, 260))
    pm, valid = pointmap_from_depth(big, K)
    assert valid.all()
    np.testing.assert_allclose(pm, expected_points(big, K), rtol=1e-6, atol=1e-7)


def test_out_buffers_reused():
    rng = np.random.default_rng(2)
    depth = rng.integers(0, 4000, size=(5, H, W)).astype(np.int16)
    bufs = (np.full((5, H, W, 3), np.nan, np.float32), np.zeros((5, H, W), bool))
    pm, valid = pointmap_from_depth(depth, K, out=bufs)
    assert pm is bufs[0] and valid is bufs[1]
    ref_pm, ref_valid = pointmap_from_depth(depth, K)
    np.testing.assert_array_equal(pm, ref_pm)
    np.testing.assert_array_equal(valid, ref_valid)
    with pytest.raises(ValueError):
        pointmap_from_depth(depth, K, out=(np.empty((5, H, W, 3)), np.empty((5, H, W), bool)))


def test_torch_matches_numpy():
    rng = np.random.default_rng(3)
    d_int = rng.integers(-100, 3500, size=(2, 3, H, W)).astype(np.int16)
    d_f = rng.uniform(-0.5, 3.5, size=(2, 3, H, W)).astype(np.float32)
    d_f[0, 0, :3] = np.nan
    d_f[1, 2, 5] = np.inf
    Ks = np.stack([K, K * [[1.1], [0.9], [1.0]]])[:, None]
    Ks[..., 2, :] = [0, 0, 1]
    for d in (d_int, d_f):
        pm_np, v_np = pointmap_from_depth(d, Ks)
        t_in = torch.from_numpy(d)
        # public entry (CPU tensors without grad share the NumPy kernel) ...
        pm_t, v_t = pointmap_from_depth(t_in, torch.from_numpy(Ks))
        assert isinstance(pm_t, torch.Tensor) and pm_t.dtype == torch.float32
        assert v_t.dtype == torch.bool
        np.testing.assert_allclose(pm_t.numpy(), pm_np, atol=1e-6, rtol=0)
        np.testing.assert_array_equal(v_t.numpy(), v_np)
        # ... and the pure torch-ops kernel (autograd / accelerator path)
        factor = 1e-3 if d.dtype == np.int16 else 1.0
        pm_k, v_k = geo._pointmap_torch(t_in, torch.from_numpy(Ks), factor, 0.2, 3.0)
        assert pm_k.dtype == torch.float32 and not torch.isnan(pm_k).any()
        np.testing.assert_allclose(pm_k.numpy(), pm_np, atol=1e-6, rtol=0)
        np.testing.assert_array_equal(v_k.numpy(), v_np)


def test_torch_autograd_path():
    d = torch.full((H, W), 1.234, dtype=torch.float64)
    d[0, 0] = float("nan")
    d[1, 1] = 5.0
    d.requires_grad_(True)
    pm, valid = pointmap_from_depth(d, torch.tensor(K))
    pm.sum().backward()
    g = d.grad
    assert torch.isfinite(g).all()
    assert g[0, 0] == 0 and g[1, 1] == 0
    # d(sum of scaled x + y + z)/dd at pixel (v, u) is scale * (xn + yn + 1)
    v, u = 7, 11
    xn = (u + 0.5 - K[0, 2]) / K[0, 0]
    yn = (v + 0.5 - K[1, 2]) / K[1, 1]
    assert g[v, u].item() == pytest.approx(POINTMAP_SCALE * (xn + yn + 1), rel=1e-6)
    exp = expected_points(np.full((H, W), 1.234), K)
    np.testing.assert_allclose(pm.detach().numpy()[valid.numpy()], exp[valid.numpy()], rtol=1e-6)


def test_opengl_to_opencv():
    p_gl = np.array([[0.1, 0.2, -1.5], [-0.3, -0.4, -2.0]], np.float32)
    exp = np.array([[0.1, -0.2, 1.5], [-0.3, 0.4, 2.0]], np.float32)
    out = opengl_to_opencv(p_gl)
    np.testing.assert_array_equal(out, exp)
    assert out is not p_gl and p_gl[0, 2] == -1.5  # input untouched
    np.testing.assert_array_equal(opengl_to_opencv(torch.from_numpy(p_gl)).numpy(), exp)
    p16 = np.array([[1, 2, -3]], np.int16)
    assert opengl_to_opencv(p16).dtype == np.int16
    np.testing.assert_array_equal(opengl_to_opencv(p16), [[1, -2, 3]])
    with pytest.raises(ValueError):
        opengl_to_opencv(np.zeros((4, 2)))


# --------------------------------------------------------------------------------------------
# crops and patch statistics
# --------------------------------------------------------------------------------------------
def patch_stats_loop(pm: np.ndarray, valid: np.ndarray, p: int):
    """Slow reference: one patch at a time, row-major."""
    h, w = valid.shape[-2:]
    batch = valid.shape[:-2]
    means, ratios = [], []
    for i in range(h // p):
        for j in range(w // p):
            blk = pm[..., i * p : (i + 1) * p, j * p : (j + 1) * p, :].reshape(*batch, p * p, 3)
            vb = valid[..., i * p : (i + 1) * p, j * p : (j + 1) * p].reshape(*batch, p * p)
            cnt = vb.sum(-1)
            s = (blk.astype(np.float64) * vb[..., None]).sum(-2)
            means.append(np.where(cnt[..., None] > 0, s / np.maximum(cnt, 1)[..., None], 0.0))
            ratios.append(cnt / (p * p))
    return np.stack(means, -2), np.stack(ratios, -1)


def random_pointmap(rng, shape):
    pm = rng.normal(size=(*shape, 3)).astype(np.float32)  # garbage at invalid pixels on purpose
    valid = rng.random(shape) < rng.uniform(0.2, 0.9)
    return pm, valid


def test_patch_statistics_matches_loop_reference():
    rng = np.random.default_rng(4)
    pm, valid = random_pointmap(rng, (2, 3, 126, 126))
    valid[0, 0, :14, :28] = False  # two empty patches (0 and 1)
    valid[1, 2, 112:, 112:] = False  # last patch empty
    valid[1, 1, 14:28, 14:28] = True  # one full patch (index 10)
    mean, ratio = patch_statistics(pm, valid)
    assert mean.shape == (2, 3, 81, 3) and ratio.shape == (2, 3, 81)
    assert mean.dtype == np.float32 and ratio.dtype == np.float32
    ref_mean, ref_ratio = patch_stats_loop(pm, valid, 14)
    np.testing.assert_allclose(mean, ref_mean, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(ratio, ref_ratio, rtol=0, atol=1e-7)
    assert np.all(mean[0, 0, :2] == 0) and np.all(ratio[0, 0, :2] == 0)
    assert np.all(mean[1, 2, 80] == 0) and ratio[1, 2, 80] == 0 and ratio[1, 1, 10] == 1.0
    assert (ratio >= 0).all() and (ratio <= 1).all()
    # torch: same numbers, both the CPU shortcut and the torch-ops path (grad required)
    pm_t = torch.from_numpy(pm)
    for t in (pm_t, pm_t.clone().requires_grad_(True)):
        m_t, r_t = patch_statistics(t, torch.from_numpy(valid))
        np.testing.assert_allclose(m_t.detach().numpy(), ref_mean, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(r_t.numpy(), ref_ratio, atol=1e-7)


def test_patch_order_is_row_major():
    # Patch (i, j) filled with the value i * 9 + j: the means must read 0, 1, ..., 80.
    idx = np.arange(81, dtype=np.float32).reshape(9, 9)
    pm = np.repeat(np.repeat(idx, 14, 0), 14, 1)[..., None].repeat(3, -1)
    mean, ratio = patch_statistics(pm, np.ones((126, 126), bool))
    np.testing.assert_array_equal(mean[:, 0], np.arange(81))
    np.testing.assert_array_equal(ratio, np.ones(81))
    # and the same order as a ViT's conv-patchify + flatten(2).transpose(1, 2)
    conv = torch.nn.Conv2d(1, 1, 14, stride=14, bias=False)
    with torch.no_grad():
        conv.weight.fill_(1.0 / 196)
        tok = conv(torch.from_numpy(pm[..., 0])[None, None]).flatten(2).transpose(1, 2)
    np.testing.assert_allclose(tok[0, :, 0].numpy(), mean[:, 0], rtol=1e-5, atol=1e-5)


def test_patch_statistics_crop_and_errors():
    rng = np.random.default_rng(5)
    pm, valid = random_pointmap(rng, (2, 128, 128))
    m_c, r_c = patch_statistics(pm, valid, crop=126)
    ref_m, ref_r = patch_stats_loop(pm[:, 1:127, 1:127], valid[:, 1:127, 1:127], 14)
    np.testing.assert_allclose(m_c, ref_m, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(r_c, ref_r, atol=1e-7)
    m_r, _ = patch_statistics(pm, valid, crop=(2, 0, 126))
    ref_m, _ = patch_stats_loop(pm[:, 2:128, 0:126], valid[:, 2:128, 0:126], 14)
    np.testing.assert_allclose(m_r, ref_m, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="multiple"):
        patch_statistics(pm, valid)  # 128 is not a multiple of 14
    m7, r7 = patch_statistics(pm, valid, patch_size=8)  # other patch sizes work too
    assert m7.shape == (2, 256, 3) and r7.shape == (2, 256)


def test_crop_helpers():
    assert center_crop_offsets(128, 126) == (1, 1)
    assert center_crop_offsets((480, 640), 480) == (0, 80)
    assert center_crop_offsets((5, 8), (2, 3)) == (1, 2)
    with pytest.raises(ValueError):
        center_crop_offsets(100, 126)
    rng = np.random.default_rng(6)
    seen = {random_crop_offsets(128, 126, rng) for _ in range(400)}
    assert seen == {(t, left) for t in range(3) for left in range(3)}

    img = np.arange(2 * 10 * 12 * 3).reshape(2, 10, 12, 3)
    out = crop(img, 1, 2, (6, 7))
    assert out.shape == (2, 6, 7, 3)
    np.testing.assert_array_equal(out, img[:, 1:7, 2:9])
    mask = img[..., 0] > 10
    np.testing.assert_array_equal(crop(mask, 1, 2, 5), mask[:, 1:6, 2:7])
    np.testing.assert_array_equal(crop(img[0, ..., 0], 3, 4, 2), img[0, 3:5, 4:6, 0])
    stack_w3 = np.zeros((4, 5, 3))  # a (B, H, W) stack whose W is 3: say so explicitly
    assert crop(stack_w3, 1, 0, (2, 3), channels=False).shape == (4, 2, 3)
    t = torch.from_numpy(img)
    np.testing.assert_array_equal(crop(t, 1, 2, (6, 7)).numpy(), img[:, 1:7, 2:9])
    with pytest.raises(ValueError):
        crop(img, 5, 0, 6)
    with pytest.raises(ValueError):
        crop(img, -1, 0, 2)


# --------------------------------------------------------------------------------------------
# intrinsics and resampling
# --------------------------------------------------------------------------------------------
def project(K: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Continuous image coordinates (x, y) of camera-frame points P (N, 3) under K."""
    q = P @ K.T
    return q[:, :2] / q[:, 2:3]


def test_intrinsics_projection_through_crop_resize():
    rng = np.random.default_rng(7)
    Kr = np.array([[605.1, 0.4, 321.7], [0.0, 604.3, 243.9], [0.0, 0.0, 1.0]])  # RealSense-like
    P = np.column_stack(
        [rng.uniform(-1, 1, 200), rng.uniform(-0.8, 0.8, 200), rng.uniform(0.3, 3.0, 200)]
    )
    for box, size in [((80, 0, 480, 480), (128, 128)), ((13, 7, 300, 200), (97, 61))]:
        left, top, bw, bh = box
        sx, sy = size[0] / bw, size[1] / bh
        K2 = intrinsics_after_crop_resize(Kr, box, size)
        # crop = shift of the continuous coordinates, resize = scaling of them
        mapped = (project(Kr, P) - [left, top]) * [sx, sy]
        np.testing.assert_allclose(project(K2, P), mapped, rtol=0, atol=1e-9)
        np.testing.assert_allclose(K2[0], [Kr[0, 0] * sx, Kr[0, 1] * sx, (Kr[0, 2] - left) * sx])
        np.testing.assert_allclose(K2[1], [0, Kr[1, 1] * sy, (Kr[1, 2] - top) * sy])
    # batched and torch
    Kb = np.stack([Kr, Kr * [[2.0], [2.0], [1.0]]])
    Kb2 = intrinsics_after_crop_resize(Kb, (80, 0, 480, 480), (128, 128))
    np.testing.assert_allclose(
        Kb2[1], intrinsics_after_crop_resize(Kb[1], (80, 0, 480, 480), (128, 128))
    )
    Kt = intrinsics_after_crop_resize(torch.from_numpy(Kb), (80, 0, 480, 480), (128, 128))
    assert isinstance(Kt, torch.Tensor)
    np.testing.assert_allclose(Kt.numpy(), Kb2)


def test_intrinsics_pixel_level_with_resized_depth():
    # With an odd integer factor (3) the output pixel centre (j + 0.5) * 3 = 3 j + 1.5 is the
    # centre of source pixel 3 j + 1, so nearest resizing picks it and the new K must back-project
    # the output pixel onto exactly the same 3-D point as the source pixel with the old K.
    rng = np.random.default_rng(8)
    Hs, Ws = 150, 200
    depth = rng.uniform(0.3, 2.9, size=(Hs, Ws))
    Ks = np.array([[160.0, 0.0, 97.3], [0.0, 150.0, 78.6], [0.0, 0.0, 1.0]])
    left, top, bw, bh = 10, 6, 126, 138
    out_size = (bw // 3, bh // 3)
    cropped = crop(depth, top, left, (bh, bw))
    small = resize_depth_nearest_valid(cropped, out_size)
    K2 = intrinsics_after_crop_resize(Ks, (left, top, bw, bh), out_size)
    pm_small, _ = pointmap_from_depth(small, K2)
    pm_full, _ = pointmap_from_depth(depth, Ks)
    rows = top + 3 * np.arange(out_size[1]) + 1
    cols = left + 3 * np.arange(out_size[0]) + 1
    np.testing.assert_allclose(pm_small, pm_full[rows[:, None], cols[None, :]], atol=2e-6)
    # the test is sensitive: a "pixel corners at integers" formula cx' = (cx - l + 0.5) s - 0.5
    K_bad = K2.copy()
    K_bad[0, 2] = (Ks[0, 2] - left + 0.5) * out_size[0] / bw - 0.5
    K_bad[1, 2] = (Ks[1, 2] - top + 0.5) * out_size[1] / bh - 0.5
    pm_bad, _ = pointmap_from_depth(small, K_bad)
    assert np.abs(pm_bad - pm_full[rows[:, None], cols[None, :]]).max() > 1e-3


def footprint_ref(n_in: int, n_out: int, j: int) -> list[int]:
    """Source pixels whose centres lie in output pixel j's footprint [j r, (j + 1) r)."""
    r = n_in / n_out
    return [i for i in range(n_in) if j * r <= i + 0.5 < (j + 1) * r]


def nearest_ref(n_in: int, n_out: int, j: int) -> int:
    return min(int(math.floor((j + 0.5) * n_in / n_out)), n_in - 1)


def _is_valid(x) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    return np.isfinite(x) & (x > 0)


@pytest.mark.parametrize(
    "shape, out_size, dtype",
    [
        ((45, 60), (13, 16), np.int16),
        ((64, 64), (32, 16), np.uint16),
        ((45, 60), (12, 9), np.float32),
        ((30, 30), (10, 10), np.float64),
    ],
)
def test_resize_depth_nearest_valid(shape, out_size, dtype):
    rng = np.random.default_rng(9)
    hs, ws = shape
    out_w, out_h = out_size
    if np.issubdtype(dtype, np.integer):
        depth = rng.integers(300, 3000, size=shape).astype(dtype)
        depth[rng.random(shape) < 0.4] = 0
        depth[:15, :15] = 0  # whole footprints without a valid pixel
    else:
        depth = rng.uniform(0.3, 3.0, size=shape).astype(dtype)
        depth[rng.random(shape) < 0.3] = np.nan
        depth[rng.random(shape) < 0.1] = 0.0
        depth[:15, :15] = np.nan
    near = resize_depth_nearest_valid(depth, out_size)
    mv = resize_depth_nearest_valid(depth, out_size, mode="min_valid")
    assert near.shape == mv.shape == (out_h, out_w) and near.dtype == mv.dtype == dtype
    n_empty = 0
    for i in range(out_h):
        fy = footprint_ref(hs, out_h, i)
        for j in range(out_w):
            fx = footprint_ref(ws, out_w, j)
            ni, nj = nearest_ref(hs, out_h, i), nearest_ref(ws, out_w, j)
            assert ni in fy and nj in fx  # the centre's pixel lies in the footprint
            fp = depth[np.ix_(fy, fx)]
            np.testing.assert_array_equal(near[i, j], depth[ni, nj])
            fv = fp[_is_valid(fp)]
            if fv.size:
                assert mv[i, j] == fv.min()  # a source value, the nearest surface, not a mean
            else:
                n_empty += 1
                np.testing.assert_array_equal(mv[i, j], depth[ni, nj])
                assert not _is_valid(mv[i, j])
    assert n_empty > 0
    # batch dims are resized frame by frame
    stack = np.stack([depth, depth[::-1]])
    np.testing.assert_array_equal(
        resize_depth_nearest_valid(stack, out_size, mode="min_valid")[1],
        resize_depth_nearest_valid(depth[::-1], out_size, mode="min_valid"),
    )


def test_resize_depth_upsizing_axis_and_errors():
    d = np.arange(1, 1 + 6 * 8, dtype=np.uint16).reshape(6, 8)
    up = resize_depth_nearest_valid(d, (4, 12), mode="min_valid")  # W down, H up
    assert up.shape == (12, 4)
    np.testing.assert_array_equal(up[::2], up[1::2])  # each source row used twice
    np.testing.assert_array_equal(up[::2], d[:, ::2])  # min of increasing pairs is the first
    with pytest.raises(ValueError):
        resize_depth_nearest_valid(d, (4, 3), mode="bilinear")


def area_ref(img: np.ndarray, out_h: int, out_w: int) -> np.ndarray:
    """Exact box filter: replicate to a common multiple of both sizes, then block-average."""
    hs, ws = img.shape[:2]
    lh, lw = math.lcm(hs, out_h), math.lcm(ws, out_w)
    big = np.repeat(np.repeat(img.astype(np.float64), lh // hs, 0), lw // ws, 1)
    return big.reshape(out_h, lh // out_h, out_w, lw // out_w, -1).mean(axis=(1, 3))


def test_resize_rgb_area():
    rng = np.random.default_rng(10)
    img = rng.integers(0, 256, size=(30, 45, 3)).astype(np.uint8)
    out = resize_rgb_area(img, (12, 8))  # non-integer factors 3.75 and 3.75
    assert out.shape == (8, 12, 3) and out.dtype == np.uint8
    ref = area_ref(img, 8, 12)
    assert np.abs(out.astype(np.float64) - ref).max() <= 0.5 + 1e-3
    outf = resize_rgb_area(img.astype(np.float32), (12, 8))
    np.testing.assert_allclose(outf, ref, atol=1e-3)
    # integer factor: plain block mean
    out2 = resize_rgb_area(img[:30, :45], (15, 10))
    ref2 = img.astype(np.float64).reshape(10, 3, 15, 3, 3).mean(axis=(1, 3))
    assert np.abs(out2 - ref2).max() <= 0.5 + 1e-3
    # batched and 2-D
    batch = np.stack([img, img[::-1]])
    np.testing.assert_array_equal(
        resize_rgb_area(batch, (12, 8))[1], resize_rgb_area(img[::-1], (12, 8))
    )
    assert resize_rgb_area(img[..., 0], (12, 8)).shape == (8, 12)
    # the real-robot path: 640x480 -> centre 480x480 -> 128x128
    frame = np.full((480, 640, 3), 200, np.uint8)
    t, left = center_crop_offsets((480, 640), 480)
    small = resize_rgb_area(crop(frame, t, left, 480), (128, 128))
    assert small.shape == (128, 128, 3) and np.all(small == 200)


# --------------------------------------------------------------------------------------------
# perturbations
# --------------------------------------------------------------------------------------------
def plane_pointmap(depth_m: float, shape=(2, 48, 64)):
    d = np.full(shape, depth_m)
    return pointmap_from_depth(d, K)


def test_perturb_identity():
    rng = np.random.default_rng(11)
    depth = rng.integers(0, 3500, size=(2, 3, H, W)).astype(np.uint16)
    pm, valid = pointmap_from_depth(depth, K)
    pm2, v2 = perturb_pointmap(pm, valid, rng=rng)
    np.testing.assert_array_equal(pm2, pm)
    np.testing.assert_array_equal(v2, valid)
    assert pm2 is not pm and v2 is not valid
    np.testing.assert_array_equal(perturb_depth(depth, rng=rng), depth)


def test_perturb_noise_along_rays_with_right_std():
    rng = np.random.default_rng(12)
    pm, valid = plane_pointmap(1.5)
    sigma_mm = 50.0
    pm2, v2 = perturb_pointmap(pm, valid, rng=rng, noise_sigma_mm=sigma_mm)
    assert v2.all()  # 1.5 m is 30 sigma from 0 and from 3 m: nothing leaves (0, 3]
    p, q = pm.astype(np.float64), pm2.astype(np.float64)
    # same ray: p x q = 0 (relative to |p| |q|)
    cross = np.linalg.norm(np.cross(p, q), axis=-1) / (
        np.linalg.norm(p, axis=-1) * np.linalg.norm(q, axis=-1)
    )
    assert cross.max() < 1e-6
    dz = (q[..., 2] - p[..., 2]).ravel()
    n = dz.size
    expected_std = POINTMAP_SCALE * sigma_mm / 1000.0
    # sample std of n normals has relative std 1/sqrt(2n) (~0.6 % here): allow 5 sigma
    assert abs(dz.std() / expected_std - 1) < 5 / math.sqrt(2 * n)
    assert abs(dz.mean()) < 5 * expected_std / math.sqrt(n)
    # pixels are perturbed independently
    assert abs(np.corrcoef(dz[:-1], dz[1:])[0, 1]) < 5 / math.sqrt(n)


def test_perturb_noise_recomputes_validity():
    rng = np.random.default_rng(13)
    pm, valid = plane_pointmap(2.95)
    pm2, v2 = perturb_pointmap(pm, valid, rng=rng, noise_sigma_mm=50.0)
    d2 = pm2[..., 2] / POINTMAP_SCALE
    assert np.all((d2[v2] > 0) & (d2[v2] <= MAX_DEPTH_M + 1e-6))
    assert np.all(pm2[~v2] == 0)
    # P(N(2.95, 0.05) > 3.0) = P(Z > 1) = 0.1587
    frac = 1 - v2.mean()
    assert abs(frac - 0.15866) < 5 * math.sqrt(0.15866 * 0.84134 / v2.size)


@pytest.mark.parametrize("fraction", [0.1, 0.2, 0.5])
def test_perturb_dropout(fraction):
    rng = np.random.default_rng(14)
    pm, valid = plane_pointmap(1.0, shape=(3, 2, 64, 64))
    pm2, v2 = perturb_pointmap(pm, valid, rng=rng, dropout_fraction=fraction)
    per_frame = 1 - v2.reshape(6, -1).mean(-1)
    assert np.all(per_frame >= fraction)
    # not wildly more than asked: at most one extra rectangle (24 x 24) beyond the target
    assert np.all(per_frame <= fraction + 24 * 24 / (64 * 64))
    assert np.all(pm2[~v2] == 0)
    np.testing.assert_array_equal(pm2[v2], pm[v2])  # untouched where kept
    # dropout never revives invalid pixels, and counts all pixels (not only valid ones)
    valid_half = valid.copy()
    valid_half[..., :32] = False
    pm_half = pm * valid_half[..., None]
    _, v3 = perturb_pointmap(pm_half, valid_half, rng=rng, dropout_fraction=fraction)
    assert not np.any(v3 & ~valid_half)
    # deterministic for a given RNG state
    a = perturb_pointmap(pm, valid, rng=np.random.default_rng(5), dropout_fraction=fraction)
    b = perturb_pointmap(pm, valid, rng=np.random.default_rng(5), dropout_fraction=fraction)
    np.testing.assert_array_equal(a[1], b[1])


def test_dropout_mask_regions():
    rng = np.random.default_rng(15)
    m = dropout_mask((4, 64, 64), rng=rng, fraction=0.2, region_size=(8, 24))
    assert m.shape == (4, 64, 64)
    assert np.all(m.reshape(4, -1).sum(-1) >= math.ceil(0.2 * 64 * 64))
    # rectangles of at least 8 px: every dropped pixel has a dropped 8-run in its row
    row = m[0]
    for r, c in zip(*np.nonzero(row), strict=True):
        starts = [s for s in range(c - 7, c + 1) if s >= 0 and s + 8 <= 64]
        assert any(row[r, s : s + 8].all() for s in starts)
    assert dropout_mask((2, 8, 8), rng=rng, fraction=1.0).all()
    assert not dropout_mask((2, 8, 8), rng=rng, fraction=0.0).any()


def test_perturb_depth_consistent_with_pointmap():
    rng = np.random.default_rng(16)
    # Up to 2.95 m so that noise pushes some points out of range; readings beyond 3 m are left
    # out because only raw depth still knows them (a PointMap has already dropped them).
    depth_mm = rng.uniform(300, 2950, size=(2, H, W))
    depth_mm[rng.random(depth_mm.shape) < 0.2] = 0.0
    pm, valid = pointmap_from_depth(depth_mm, K, depth_unit="mm")
    kw = dict(noise_sigma_mm=100.0, dropout_fraction=0.2)
    d2 = perturb_depth(depth_mm, rng=np.random.default_rng(3), **kw)
    pm_a, v_a = pointmap_from_depth(d2, K, depth_unit="mm")
    pm_b, v_b = perturb_pointmap(pm, valid, rng=np.random.default_rng(3), **kw)
    np.testing.assert_array_equal(v_a, v_b)
    assert (valid & ~v_a & (d2 > 3000)).sum() > 0  # some left the range through noise
    np.testing.assert_allclose(pm_a, pm_b, rtol=2e-6, atol=1e-6)


def test_perturb_depth_int():
    rng = np.random.default_rng(17)
    depth = rng.integers(200, 3000, size=(2, H, W, 1)).astype(np.int16)
    depth[0, :5] = 0
    out = perturb_depth(depth, rng=rng, noise_sigma_mm=200.0)
    assert out.shape == depth.shape and out.dtype == np.int16
    assert np.all(out[0, :5] == 0)  # no measurement stays no measurement
    assert np.all(out >= 0)
    diff = (out.astype(np.float64) - depth)[depth > 0]
    assert abs(diff.std() / 200.0 - 1) < 0.05
    out2 = perturb_depth(depth, rng=rng, dropout_fraction=0.5)
    assert np.all((out2 == 0).reshape(2, -1).mean(-1) >= 0.5)
    np.testing.assert_array_equal(out2[out2 != 0], depth[out2 != 0])
