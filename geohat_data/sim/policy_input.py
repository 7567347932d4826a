"""Raw simulator observations -> the policy's input, exactly as GeoHATDataset serves a frame.

A `ObservationConverter` takes one (batched) raw ManiSkill / MS-HAB observation dict
(`agent/qpos`, `extra/...`, `sensor_data/<uid>/{rgb,depth}`, `sensor_param/<uid>/intrinsic_cv`)
and returns the dataset's sample layout with a leading batch axis (see `geohat_data.dataset`):
the state goes through `recorder.state_from_obs` (what the collector records), depth through
`geometry.pointmap_from_depth` on the full frame (what the recorder stores), then the centre crop
(`crops.center_crop`, the placement GeoHATDataset uses for validation) and the stored state
normalizer (`normalize.Normalizer`, the dataset's). The paper's test-time depth
corruptions (`geometry.perturb_depth`) are applied to the raw depth before the PointMap.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from geohat_data.arrays import to_numpy
from geohat_data.crops import CROP_SIZE, center_crop
from geohat_data.geometry import MAX_DEPTH_M, POINTMAP_SCALE, perturb_depth, pointmap_from_depth
from geohat_data.normalize import Normalizer
from geohat_data.sim.recorder import state_from_obs


def quantize_pointmap(pointmap: np.ndarray, scale: float) -> np.ndarray:
    """A PointMap as a store with a fixed-scale int16 codec returns it: the same arithmetic as
    numcodecs' FixedScaleOffset (offset 0) encoding then decoding, so values match bit for bit."""
    q = np.around(pointmap * np.float32(scale)).astype(np.int16)
    return (q / scale).astype(np.float32)


@dataclass
class ObservationConverter:
    """Raw env observation (batched over N envs) -> dataset-format policy input.

    cameras: env sensor uid -> dataset camera name, in the policy's camera order.
    depth_noise_mm / depth_dropout: the paper's test-time corruptions of the raw depth
    (Gaussian noise, std in mm; fraction of all pixels dropped in random rectangles), drawn from
    the per-env generators given to `__call__`.
    pointmap_quant_scale: the training stores' PointMap quantization (their layout's
    `fixed_scale`: values kept as round(x * scale) in int16, 5000 = steps of 1 mm), applied here
    the same way so the policy sees what it was trained on (None: exact floats).
    """

    cameras: Mapping[str, str]
    state_normalizer: Normalizer
    state_terms: Sequence[str] = ("qpos", "qvel", "tcp_pose_wrt_base")
    privileged_extras: Sequence[str] = ()
    crop_size: int = CROP_SIZE
    rgb_dtype: str = "uint8"
    pointmap_scale: float = POINTMAP_SCALE
    max_depth_m: float = MAX_DEPTH_M
    depth_noise_mm: float = 0.0
    depth_dropout: float = 0.0
    pointmap_quant_scale: float | None = None

    @property
    def perturbs(self) -> bool:
        return self.depth_noise_mm > 0 or self.depth_dropout > 0

    def state(self, obs: Mapping[str, Any]) -> np.ndarray:
        """(N, S) normalized state of a raw observation."""
        raw = state_from_obs(obs, list(self.state_terms), list(self.privileged_extras))
        if raw.shape[1] != self.state_normalizer.dim:
            raise ValueError(
                f"the env's observation gives a {raw.shape[1]}-dim state (terms "
                f"{list(self.state_terms)}, extras {list(self.privileged_extras)}), the policy "
                f"was trained on {self.state_normalizer.dim} dims"
            )
        return self.state_normalizer.normalize(raw)

    def __call__(
        self,
        obs: Mapping[str, Any],
        rngs: Sequence[np.random.Generator] | None = None,
        rows: Sequence[int] | None = None,
    ) -> dict[str, Any]:
        """The dataset sample layout with a batch axis over `rows` (default: every env).

        rngs: one generator per selected row, required when a depth corruption is on."""
        sensors, params = obs["sensor_data"], obs["sensor_param"]
        state = self.state(obs)
        sel = np.arange(state.shape[0]) if rows is None else np.asarray(rows, dtype=np.int64)
        if self.perturbs and (rngs is None or len(rngs) != len(sel)):
            raise ValueError("depth perturbations need one numpy Generator per converted env")
        out: dict[str, Any] = {"rgb": {}, "pointmap": {}, "pointmap_valid": {}}
        c = self.crop_size
        for uid, name in self.cameras.items():
            if uid not in sensors:
                raise KeyError(f"observation has no sensor_data/{uid} (has: {sorted(sensors)})")
            rgb = to_numpy(sensors[uid]["rgb"])[sel]
            depth = to_numpy(sensors[uid]["depth"])[sel]
            if depth.ndim == 4:
                depth = depth[..., 0]
            K = to_numpy(params[uid]["intrinsic_cv"]).astype(np.float32)
            K = np.broadcast_to(K, (state.shape[0], 3, 3))[sel] if K.ndim == 3 else K
            if self.perturbs:
                depth = np.stack(
                    [
                        perturb_depth(
                            d,
                            rng=g,
                            noise_sigma_mm=self.depth_noise_mm,
                            dropout_fraction=self.depth_dropout,
                        )
                        for d, g in zip(depth, rngs, strict=True)
                    ]
                )
            # The full frame first, as the recorder stores it; the crop of a PointMap needs no
            # intrinsics change because its points are already in the camera frame.
            pm, valid = pointmap_from_depth(
                depth, K, scale=self.pointmap_scale, max_depth_m=self.max_depth_m
            )
            if self.pointmap_quant_scale:
                pm = quantize_pointmap(pm, self.pointmap_quant_scale)
            rgb_c = np.ascontiguousarray(center_crop(rgb, c, channels=True).transpose(0, 3, 1, 2))
            im = torch.from_numpy(rgb_c.astype(np.uint8, copy=False))
            if self.rgb_dtype == "float32":
                im = torch.div(im, 255.0)
            out["rgb"][name] = im
            out["pointmap"][name] = torch.from_numpy(
                np.ascontiguousarray(center_crop(pm, c, channels=True))
            )
            out["pointmap_valid"][name] = torch.from_numpy(
                np.ascontiguousarray(center_crop(valid, c, channels=False))
            )
        out["state"] = torch.from_numpy(np.ascontiguousarray(state[sel]))
        return out
