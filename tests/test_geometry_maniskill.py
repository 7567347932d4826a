"""Ground truth for pointmap_from_depth: ManiSkill's own rendered `position` texture.

ManiSkill 3.0.1 (render/shaders.py, default shader) derives both textures from the same float
camera-space position: ``position = (pos_gl_m * 1000).to(int16)`` (x right, y up, -z forward,
truncated toward zero) and ``depth = -position[..., 2:3]``. So on a valid pixel

* depth is exactly -position_z (z is not an independent check, x and y are), and
* |x_from_depth - x_position| < 1 mm (truncation of x) + |x / z| * 1 mm (truncation of z, which
  scales the back-projected x), the same for y. That is the per-pixel bound used below; the
  REFERENCE probe saw at most ~1.5 mm, and dropping the +0.5 pixel-centre offset gives ~36 mm.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from geohat_data.geometry import (
    MAX_DEPTH_M,
    POINTMAP_SCALE,
    opengl_to_opencv,
    pointmap_from_depth,
)

pytestmark = [
    pytest.mark.render,
    pytest.mark.slow,
    # ManiSkill 3.0.1 calls np.isnan on a torch action (its own NumPy 2 deprecation)
    pytest.mark.filterwarnings("ignore:__array_wrap__ must accept context:DeprecationWarning"),
]

CAMERAS = ("fetch_head", "fetch_hand")


@pytest.fixture(scope="module")
def fetch_obs() -> dict:
    """One PickCube-v1 + Fetch env (offline assets), reset with a seed, two steps."""
    gym = pytest.importorskip("gymnasium")
    pytest.importorskip("mani_skill")
    import mani_skill.envs  # noqa: F401  (registers the env ids)

    env = gym.make(
        "PickCube-v1",
        robot_uids="fetch",
        obs_mode="rgb+depth+position",
        control_mode="pd_joint_delta_pos",
        sensor_configs=dict(width=128, height=128),
        num_envs=1,
    )
    try:
        env.reset(seed=3)
        action = np.zeros(env.action_space.shape, dtype=np.float32)
        action[9] = 0.5  # tilt the head (body dims: head_pan, head_tilt, torso) to see the table
        for _ in range(2):
            obs, *_ = env.step(action)
        out = {}
        for cam in CAMERAS:
            data = obs["sensor_data"][cam]
            out[cam] = {
                "depth": data["depth"].clone(),
                "position": data["position"].clone(),
                "K": obs["sensor_param"][cam]["intrinsic_cv"].clone(),
            }
        return out
    finally:
        env.close()


@pytest.mark.parametrize("cam", CAMERAS)
def test_pointmap_matches_position_texture(fetch_obs, cam):
    depth_t = fetch_obs[cam]["depth"]
    pos_t = fetch_obs[cam]["position"]
    K_t = fetch_obs[cam]["K"]
    # layouts as documented in ManiSkill's ShaderConfig: batch of 1, int16 millimetres
    assert depth_t.shape == (1, 128, 128, 1) and depth_t.dtype == torch.int16
    assert pos_t.shape == (1, 128, 128, 3) and pos_t.dtype == torch.int16
    assert K_t.shape == (1, 3, 3)

    # the call a pipeline makes: the raw torch observation, K batched like the frames
    pm_t, valid_t = pointmap_from_depth(depth_t, K_t)
    pm, valid = pm_t.numpy()[0].astype(np.float64), valid_t.numpy()[0]
    depth = depth_t.numpy()[0, ..., 0]
    pos = pos_t.numpy()[0]

    np.testing.assert_array_equal(valid, (depth > 0) & (depth <= 3000))
    assert valid.sum() > 1000, f"{cam} sees too little within {MAX_DEPTH_M} m to test anything"
    # depth is the int16 negation of position z (saturated far pixels -32768 stay -32768)
    np.testing.assert_array_equal(depth, (-pos[..., 2]).astype(np.int16))
    assert np.all(pm[~valid] == 0.0)

    truth = opengl_to_opencv(pos.astype(np.float64)) / 1000.0  # OpenCV frame, metres
    ours = pm / POINTMAP_SCALE
    ours_v = ours[valid]
    err = np.abs(ours_v - truth[valid])
    slope = np.abs(ours_v[:, :2] / ours_v[:, 2:3])  # |x / z|, |y / z|
    bound = 1e-3 * (1.0 + slope) + 1e-5
    assert np.all(err[:, :2] <= bound), f"{cam}: max xy error {err[:, :2].max() * 1e3:.2f} mm"
    assert np.all(err[:, 2] <= 1e-6)
    print(f"{cam}: {valid.sum()} valid px, max |xyz error| = {err.max(0) * 1e3} mm")

    # The comparison can see the pixel-centre convention: with pixel centres at integer
    # coordinates (no +0.5, i.e. cx, cy shifted by half a pixel) it fails by tens of mm.
    K_no_half = K_t.clone()
    K_no_half[:, :2, 2] += 0.5
    pm_bad, _ = pointmap_from_depth(depth_t, K_no_half)
    err_bad = np.abs(pm_bad.numpy()[0] / POINTMAP_SCALE - truth)[valid]
    assert err_bad[:, :2].max() > 10e-3
