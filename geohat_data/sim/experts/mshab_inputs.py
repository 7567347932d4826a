"""Observation plumbing for MS-HAB's experts: the 42-dim state and the depth frame stacks.

MS-HAB's RL experts never see RGB. They read

- a 42-dim state, concatenated from the raw env observation in the order of `MSHAB_STATE_LAYOUT`:
  `agent/qpos` (12 rad / m, Fetch's three virtual base joints removed), `agent/qvel` (12, rad/s or
  m/s), `extra/tcp_pose_wrt_base` (7: xyz m + wxyz quaternion), `extra/obj_pose_wrt_base` (7),
  `extra/goal_pos_wrt_base` (3, m) and `extra/is_grasped` (1, 0/1);
- per camera, the last 3 depth frames in millimetres (float32, oldest first), shaped
  (B, 3, 1, H, W) and keyed `<camera>_depth` (`fetch_head_depth`, `fetch_hand_depth`). At an
  episode's reset its first frame fills all 3 slots.

Raw observations are what a batched ManiSkill env returns (torch tensors with a leading num_envs
axis, possibly on a GPU); numpy arrays work too.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from geohat_data.robots import fetch

# (obs group, key, width) in the order MS-HAB concatenates them into the 42-dim state.
MSHAB_STATE_LAYOUT: tuple[tuple[str, str, int], ...] = (
    ("agent", "qpos", 12),
    ("agent", "qvel", 12),
    ("extra", "tcp_pose_wrt_base", 7),
    ("extra", "obj_pose_wrt_base", 7),
    ("extra", "goal_pos_wrt_base", 3),
    ("extra", "is_grasped", 1),
)
MSHAB_STATE_DIM = sum(width for _, _, width in MSHAB_STATE_LAYOUT)
# The two Fetch cameras the experts read, in MS-HAB's observation order.
MSHAB_CAMERAS: tuple[str, ...] = tuple(fetch.CAMERAS)
MSHAB_FRAME_STACK = 3
_N_VIRTUAL = fetch.NUM_VIRTUAL_JOINTS


class MSHABObsError(ValueError):
    """A raw observation lacks a term the experts need or has the wrong shape."""


def pixel_key(camera: str) -> str:
    """The expert's input key for a camera's depth stack: `fetch_head` -> `fetch_head_depth`."""
    return f"{camera}_depth"


def _as_tensor(x: Any, device: torch.device | str | None) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x.to(device=device) if device is not None else x
    return torch.as_tensor(np.asarray(x), device=device)


def _term(obs: Mapping[str, Any], group: str, key: str) -> Any:
    sub = obs.get(group)
    if not isinstance(sub, Mapping) or key not in sub:
        have = sorted(sub) if isinstance(sub, Mapping) else sorted(obs)
        where = f"obs['{group}']" if isinstance(sub, Mapping) else "obs"
        raise MSHABObsError(
            f"raw observation has no obs['{group}']['{key}'] ({where} has {have}); MS-HAB "
            "experts need a dict observation (obs_mode with depth, no flattening wrappers)"
        )
    return sub[key]


def mshab_state(
    obs: Mapping[str, Any], *, device: torch.device | str | None = None
) -> torch.Tensor:
    """The (B, 42) float32 state MS-HAB's experts read, from a raw (batched) env observation.

    `agent/qpos` and `agent/qvel` may hold 12 joints (MS-HAB, virtual base joints removed) or
    Fetch's full 15 (the first three, root x / y / yaw, are dropped). `extra/is_grasped` may be
    bool or float, shaped (B,) or (B, 1). Units are the env's: m, rad, m/s, rad/s, quaternions
    wxyz. The result lies on `device` (default: where qpos lies).
    """
    qpos = _as_tensor(_term(obs, "agent", "qpos"), device)
    if qpos.ndim != 2:
        raise MSHABObsError(
            f"obs['agent']['qpos'] is {tuple(qpos.shape)}; expected (num_envs, 12) or "
            "(num_envs, 15) with a leading env axis"
        )
    batch = qpos.shape[0]
    device = qpos.device
    parts: list[torch.Tensor] = []
    for group, key, width in MSHAB_STATE_LAYOUT:
        value = qpos if key == "qpos" else _as_tensor(_term(obs, group, key), device)
        value = value.to(torch.float32)
        if value.ndim == 0 or value.shape[0] != batch:
            raise MSHABObsError(
                f"obs['{group}']['{key}'] is {tuple(value.shape)}; expected a leading env axis "
                f"of {batch} (as agent/qpos)"
            )
        value = value.reshape(batch, -1)
        if group == "agent" and value.shape[1] == width + _N_VIRTUAL:
            value = value[:, _N_VIRTUAL:]
        if value.shape[1] != width:
            extra = (
                f" (or {width + _N_VIRTUAL} with the virtual base joints)"
                if group == "agent"
                else ""
            )
            raise MSHABObsError(
                f"obs['{group}']['{key}'] has {value.shape[1]} values per env; MS-HAB's state "
                f"needs {width}{extra}"
            )
        parts.append(value)
    return torch.cat(parts, dim=1)


def split_mshab_state(state: torch.Tensor | np.ndarray) -> dict[str, dict[str, Any]]:
    """Inverse of `mshab_state`: (B, 42) -> {"agent": {"qpos", "qvel"}, "extra": {...}}, each
    term (B, width) of the input's type (is_grasped stays (B, 1) and is not rounded)."""
    if state.shape[-1] != MSHAB_STATE_DIM:
        raise MSHABObsError(f"state has {state.shape[-1]} dims, expected {MSHAB_STATE_DIM}")
    out: dict[str, dict[str, Any]] = {"agent": {}, "extra": {}}
    start = 0
    for group, key, width in MSHAB_STATE_LAYOUT:
        out[group][key] = state[..., start : start + width]
        start += width
    return out


def depth_frames(
    obs: Mapping[str, Any],
    cameras: Sequence[str] = MSHAB_CAMERAS,
    *,
    device: torch.device | str | None = None,
) -> dict[str, torch.Tensor]:
    """One depth frame per camera from a raw observation: `<camera>_depth` -> (B, 1, H, W)
    float32 millimetres (`sensor_data/<camera>/depth` is int16 mm, (B, H, W, 1) or (B, H, W);
    0 = no hit). Values are cast, never rescaled."""
    sensors = obs.get("sensor_data")
    if not isinstance(sensors, Mapping):
        raise MSHABObsError(
            f"raw observation has no obs['sensor_data'] (obs has {sorted(obs)}); MS-HAB experts "
            "need depth from both Fetch cameras (an obs_mode with depth)"
        )
    frames: dict[str, torch.Tensor] = {}
    for cam in cameras:
        cam_obs = sensors.get(cam)
        if not isinstance(cam_obs, Mapping) or "depth" not in cam_obs:
            have = sorted(cam_obs) if isinstance(cam_obs, Mapping) else sorted(sensors)
            raise MSHABObsError(
                f"raw observation has no obs['sensor_data']['{cam}']['depth'] (found {have})"
            )
        depth = _as_tensor(cam_obs["depth"], device)
        if depth.ndim == 4 and depth.shape[-1] == 1:
            depth = depth[..., 0]
        if depth.ndim != 3:
            raise MSHABObsError(
                f"obs['sensor_data']['{cam}']['depth'] is {tuple(depth.shape)}; expected "
                "(num_envs, H, W, 1) or (num_envs, H, W)"
            )
        frames[pixel_key(cam)] = depth.to(torch.float32).unsqueeze(1)
    return frames


def _env_index(env_ids: Any, num_envs: int, device: torch.device) -> torch.Tensor:
    """Integer indices from None (all envs), a bool mask of num_envs or integer ids."""
    if env_ids is None:
        return torch.arange(num_envs, device=device)
    ids = _as_tensor(env_ids, None).reshape(-1)
    if ids.dtype == torch.bool:
        if ids.numel() != num_envs:
            raise ValueError(f"env_ids mask has {ids.numel()} entries for {num_envs} envs")
        ids = torch.nonzero(ids).reshape(-1)
    ids = ids.to(device=device, dtype=torch.long)
    if ids.numel() and (int(ids.min()) < 0 or int(ids.max()) >= num_envs):
        raise ValueError(f"env_ids {ids.tolist()} out of range for {num_envs} envs")
    return ids


class FrameStack:
    """Per-env stacks of the last `num_frames` frames per key, oldest first, with partial resets.

    Frames are tensors (B, *frame_shape); `stacked()` gives (B, num_frames, *frame_shape) per
    key. `reset(frames, env_ids)` fills every slot of those envs with their frame (the first
    frame of a new episode) and marks them fresh; `push(frames)` appends a frame to every env
    except fresh ones, whose stack already holds that first frame (they are refilled from the
    pushed frame instead), then clears the fresh marks. That matches a collector that calls
    `reset` with the first observation and then acts on the same observation.
    """

    def __init__(self, num_frames: int = MSHAB_FRAME_STACK) -> None:
        if num_frames < 1:
            raise ValueError(f"num_frames must be >= 1, got {num_frames}")
        self.num_frames = int(num_frames)
        self._stacks: dict[str, torch.Tensor] | None = None
        self._fresh: torch.Tensor | None = None

    @property
    def num_envs(self) -> int | None:
        """Batch size of the stacks, None before the first frame."""
        if self._stacks is None:
            return None
        return next(iter(self._stacks.values())).shape[0]

    def _init(self, frames: Mapping[str, torch.Tensor]) -> None:
        self._stacks = {
            k: v.unsqueeze(1).repeat(1, self.num_frames, *([1] * (v.ndim - 1))).clone()
            for k, v in frames.items()
        }
        first = next(iter(frames.values()))
        self._fresh = torch.zeros(first.shape[0], dtype=torch.bool, device=first.device)

    def _check(self, frames: Mapping[str, torch.Tensor]) -> None:
        assert self._stacks is not None
        if set(frames) != set(self._stacks):
            raise ValueError(f"frame keys {sorted(frames)} differ from {sorted(self._stacks)}")
        for k, v in frames.items():
            if v.shape[0] != self.num_envs or v.shape[1:] != self._stacks[k].shape[2:]:
                raise ValueError(
                    f"frame '{k}' is {tuple(v.shape)}; the stacks hold {self.num_envs} envs of "
                    f"{tuple(self._stacks[k].shape[2:])} (make a new FrameStack to change them)"
                )

    def reset(self, frames: Mapping[str, torch.Tensor], env_ids: Any = None) -> None:
        """Fill all slots of `env_ids` (None: all envs) with their frame and mark them fresh.

        `frames` holds either every env's frame (leading axis num_envs; rows env_ids are used)
        or only those of `env_ids` (leading axis len(env_ids)). The first call defines num_envs
        and must cover every env."""
        if self._stacks is None:
            first = next(iter(frames.values()))
            ids0 = _env_index(env_ids, first.shape[0], first.device)
            if ids0.numel() != first.shape[0]:
                raise ValueError(
                    "the first reset of a FrameStack must cover all envs (got "
                    f"{ids0.numel()} of {first.shape[0]})"
                )
            self._init(frames)
            assert self._fresh is not None
            self._fresh[:] = True
            return
        n = self.num_envs
        assert n is not None and self._fresh is not None
        device = self._fresh.device
        ids = _env_index(env_ids, n, device)
        for k, stack in self._stacks.items():
            v = frames[k].to(stack.device, stack.dtype)
            if v.shape[0] == n:
                v = v[ids]
            elif v.shape[0] != ids.numel():
                raise ValueError(
                    f"frame '{k}' has {v.shape[0]} rows: neither all {n} envs nor the "
                    f"{ids.numel()} reset envs"
                )
            stack[ids] = v.unsqueeze(1).expand(-1, self.num_frames, *v.shape[1:])
        self._fresh[ids] = True

    def push(self, frames: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Append one frame per env (fresh envs are refilled instead) and return `stacked()`.

        Before any reset, the first push fills every slot (as a reset of all envs would)."""
        if self._stacks is None:
            self._init(frames)
            return self.stacked()
        self._check(frames)
        assert self._fresh is not None
        fresh = self._fresh
        keep = ~fresh
        for k, stack in self._stacks.items():
            v = frames[k].to(stack.device, stack.dtype)
            rolled = torch.cat([stack[:, 1:], v.unsqueeze(1)], dim=1)
            filled = v.unsqueeze(1).expand_as(stack)
            mask = keep.reshape(-1, *([1] * (stack.ndim - 1)))
            self._stacks[k] = torch.where(mask, rolled, filled)
        self._fresh = torch.zeros_like(fresh)
        return self.stacked()

    def stacked(self) -> dict[str, torch.Tensor]:
        """Key -> (B, num_frames, *frame_shape), oldest frame first (copies)."""
        if self._stacks is None:
            raise RuntimeError("FrameStack is empty: call reset() or push() first")
        return {k: v.clone() for k, v in self._stacks.items()}
