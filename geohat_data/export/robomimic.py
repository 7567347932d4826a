"""robomimic's hdf5 layout, one file:

    data                      attrs: total (steps), env_args (JSON: env_name, type, env_kwargs)
      demo_<i>                attrs: num_samples, source_episode, geohat_meta (JSON)
        obs/<cam>_image           (T, H, W, 3) uint8 (robomimic's RGB modality, HWC)
        obs/<cam>_depth           (T, H, W, 1) float32 metres, 0 invalid (its depth modality;
                                  a virtual view of the PointMap's z, no extra bytes)
        obs/<cam>_pointmap        (T, H, W, 3) float32 metres, camera OpenCV frame, 0 invalid
        obs/<cam>_pointmap_valid  (T, H, W) bool
        obs/<cam>_intrinsics      (T, 3, 3) float32, pixels
        obs/<cam>_cam_pose_wrt_base  (T, 4, 4) float32, camera-to-base (where the store has poses)
        obs/state                 (T, S) float32
        next_obs/<key>            obs[t + 1]; the last step repeats obs[T - 1] (the store holds
                                  no observation after the last action); virtual datasets over
                                  obs (no extra bytes) unless options next_obs="copy"
        actions                   (T, A) float32
        rewards                   (T,) float64: 1 at the success step when it is known, else 0
        dones                     (T,) int64: 1 at the last step
    mask/train, mask/valid        demo names (bytes) from the store's train/val split

`i` counts the exported episodes from 0 in export order; `demo_<i>.attrs["source_episode"]` is
the store's index. The root attributes `geohat_export` carry the embodiment's names and the
camera facts. Options: `next_obs` ("virtual" | "copy"), `compression` ("gzip" | "lzf" | None,
default gzip level 1 with byte shuffle).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from geohat_data.export.common import (
    ExportError,
    ExportFormat,
    ExportPlan,
    ExportReport,
    register_format,
)

NAME = "robomimic"
# robomimic's EnvType (robomimic/envs/env_base.py): ROBOSUITE 1, GYM 2, IG_MOMART 3. ManiSkill
# envs are gymnasium-registered, so GYM.
GYM_ENV_TYPE = 2
CHUNK_BYTES = 256 * 1024


def env_args(metas: list[dict[str, Any]], task: str | None) -> dict[str, Any]:
    """robomimic's env metadata from the episodes' (the first one that names an env)."""
    first = next((m for m in metas if m.get("env_id")), {})
    kwargs = dict(first.get("env_kwargs") or {})
    if "control_mode" in first and "control_mode" not in kwargs:
        kwargs["control_mode"] = first["control_mode"]
    return {
        "env_name": first.get("env_id") or task or "unknown",
        "type": GYM_ENV_TYPE,
        "env_kwargs": kwargs,
    }


def _dataset_opts(step_shape: tuple[int, ...], dtype: np.dtype, length: int, compression: Any):
    step_bytes = max(int(np.prod(step_shape)) * dtype.itemsize, 1)
    rows = max(1, min(length, CHUNK_BYTES // step_bytes))
    opts: dict[str, Any] = {"chunks": (rows, *step_shape)}
    if compression == "gzip":
        opts.update(compression="gzip", compression_opts=1, shuffle=dtype.itemsize > 1)
    elif compression == "lzf":
        opts.update(compression="lzf", shuffle=dtype.itemsize > 1)
    elif compression is not None:
        raise ExportError(
            f"robomimic: compression must be 'gzip', 'lzf' or None, not {compression!r}"
        )
    return opts


def _virtual(
    group: h5py.Group,
    key: str,
    src_path: str,
    src_shape: tuple[int, ...],
    dtype: Any,
    shift: bool = False,
    z_only: bool = False,
) -> h5py.Dataset:
    """A virtual dataset over `src_path` in this file: rows t + 1 with the last row repeated
    (`shift`, next_obs) and/or the last axis' channel 2 as (..., 1) (`z_only`, depth)."""
    src = h5py.VirtualSource(".", src_path, shape=src_shape)
    shape = (*src_shape[:-1], 1) if z_only else tuple(src_shape)
    layout = h5py.VirtualLayout(shape=shape, dtype=dtype)
    ch = (slice(2, 3),) if z_only else ()
    rest = (slice(None),) * (len(src_shape) - 1 - len(ch))
    t = src_shape[0]
    if not shift:
        layout[...] = src[(slice(None), *rest, *ch)]
    else:
        if t > 1:
            layout[: t - 1] = src[(slice(1, t), *rest, *ch)]
        layout[t - 1 : t] = src[(slice(t - 1, t), *rest, *ch)]
    return group.create_virtual_dataset(key, layout)


def write(plan: ExportPlan, where: Path, report: ExportReport) -> None:
    next_mode = plan.options.get("next_obs", "virtual")
    if next_mode not in ("virtual", "copy"):
        raise ExportError(f"robomimic: next_obs must be 'virtual' or 'copy', not {next_mode!r}")
    compression = plan.options.get("compression", "gzip")
    emb = plan.store.embodiment
    is_val = plan.is_val()
    names = [f"demo_{pos}" for pos in range(len(plan.episodes))]
    totals: dict[str, list[Any]] = {}  # key -> [step shape, dtype, bytes]
    metas = []

    def note(key: str, arr: np.ndarray | None, ds: h5py.Dataset, shape=None, dtype=None) -> None:
        entry = totals.setdefault(
            key,
            [tuple(shape if arr is None else arr.shape[1:]), dtype or arr.dtype, 0],
        )
        entry[2] += 0 if ds.is_virtual else int(ds.id.get_storage_size())

    with h5py.File(where, "w") as f:
        data = f.create_group("data")
        for pos, index, ep in plan.iter_episodes(NAME):
            t = ep.length
            demo = data.create_group(names[pos])
            obs = demo.create_group("obs")
            nxt = demo.create_group("next_obs")
            arrays: dict[str, np.ndarray] = {}
            for cam, frames in ep.cameras.items():
                arrays[f"{cam}_image"] = frames.rgb
                arrays[f"{cam}_pointmap"] = plan.metres(frames.pointmap)
                arrays[f"{cam}_pointmap_valid"] = frames.pointmap_valid
                arrays[f"{cam}_intrinsics"] = frames.per_step_intrinsics()
                if frames.cam_pose_wrt_base is not None:
                    arrays[f"{cam}_cam_pose_wrt_base"] = frames.cam_pose_wrt_base
            arrays["state"] = ep.state.astype(np.float32, copy=False)
            for key, arr in arrays.items():
                opts = _dataset_opts(arr.shape[1:], arr.dtype, t, compression)
                ds = obs.create_dataset(key, data=arr, **opts)
                note(f"obs/{key}", arr, ds)
                if next_mode == "copy":
                    shifted = np.concatenate([arr[1:], arr[-1:]])
                    nds = nxt.create_dataset(key, data=shifted, **opts)
                else:
                    nds = _virtual(nxt, key, ds.name, arr.shape, arr.dtype, shift=True)
                note(f"next_obs/{key}", arr, nds)
            for cam in ep.cameras:
                pm = obs[f"{cam}_pointmap"]
                depth_shape = (*pm.shape[1:3], 1)
                for group, shift in ((obs, False), (nxt, True)):
                    ds = _virtual(group, f"{cam}_depth", pm.name, pm.shape, pm.dtype, shift, True)
                    note(
                        f"{group.name.rsplit('/', 1)[1]}/{cam}_depth",
                        None,
                        ds,
                        depth_shape,
                        pm.dtype,
                    )
            actions = ep.action.astype(np.float32, copy=False)
            rewards = np.zeros(t, dtype=np.float64)
            success = ep.meta.get("success_step")
            if success is not None and 0 <= int(success) < t:
                rewards[int(success)] = 1.0
            dones = np.zeros(t, dtype=np.int64)
            dones[-1] = 1
            for key, arr in (("actions", actions), ("rewards", rewards), ("dones", dones)):
                ds = demo.create_dataset(key, data=arr)
                note(key, arr, ds)
            demo.attrs["num_samples"] = t
            demo.attrs["source_episode"] = int(index)
            demo.attrs["geohat_meta"] = json.dumps(ep.meta, default=str)
            metas.append(ep.meta)
        data.attrs["total"] = int(plan.steps)
        data.attrs["env_args"] = json.dumps(env_args(metas, plan.store.attrs.get("task")))
        mask = f.create_group("mask")
        for split, chosen in (("train", ~is_val), ("valid", is_val)):
            mask.create_dataset(
                split,
                data=np.array([n for n, c in zip(names, chosen, strict=True) if c], dtype="S"),
            )
        attrs = plan.export_attrs(NAME)
        attrs["env_args_from"] = "episode meta env_id / env_kwargs / control_mode"
        f.attrs["geohat_export"] = json.dumps(attrs)
        data.attrs["geohat_state_names"] = json.dumps(emb.state_names)
        data.attrs["geohat_action_names"] = json.dumps(emb.action_names)

    for key, (step_shape, dtype, nbytes) in totals.items():
        virtual = key.endswith("_depth") or (key.startswith("next_obs/") and next_mode == "virtual")
        report.add_key(
            f"data/demo_*/{key}",
            (plan.steps, *step_shape),
            dtype,
            nbytes,
            "virtual (no bytes)" if virtual else "",
        )
    for cam in plan.cameras:
        report.keys[f"data/demo_*/obs/{cam}_pointmap"].note = "metres (store scale undone)"
        for group in ("obs", "next_obs"):
            report.keys[
                f"data/demo_*/{group}/{cam}_depth"
            ].note = f"virtual: z of {group}/{cam}_pointmap"
    n_val = int(is_val.sum())
    name_dtype = np.dtype(f"S{max(len(n) for n in names)}")
    report.add_key("mask/train", (len(names) - n_val,), name_dtype, 0, "demo names")
    report.add_key("mask/valid", (n_val,), name_dtype, 0, "demo names")
    report.leave_out(
        "intrinsics",
        "robomimic has no field for them; written as obs/<cam>_intrinsics (T, 3, 3) per step",
    )
    report.leave_out(
        "PointMaps",
        "robomimic has no geometry modality; written as obs/<cam>_pointmap float32 metres and "
        "obs/<cam>_pointmap_valid (low_dim-like keys), plus obs/<cam>_depth for its depth modality",
    )
    report.leave_out(
        "next_obs at the last step",
        "the store has no observation after the last action; repeats the last observation",
    )
    report.leave_out(
        "states (simulator states)",
        "the store holds none; robomimic's playback from states is unavailable",
    )
    report.leave_out(
        "statistics",
        "robomimic computes its own (hdf5_normalize_obs); the store's statistics are not written",
    )
    report.leave_out(
        "state/action names",
        "no field; in data attrs geohat_state_names / geohat_action_names and the root attrs "
        "geohat_export",
    )


FORMAT = register_format(
    ExportFormat(
        NAME,
        write,
        is_dir=False,
        suffix=".hdf5",
        description="robomimic hdf5 (data/demo_<i>/obs, next_obs, actions, rewards, dones; mask)",
    )
)
