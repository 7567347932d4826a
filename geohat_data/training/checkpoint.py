"""Training checkpoints -> a runnable policy: rebuild the GeoHATPolicy with its EMA weights and
wrap it with the stored normalizers, embodiment and observation conversion.

A checkpoint is Lightning's own file (`last.ckpt`, resumable) with one extra entry,
`checkpoint["geohat"]` (see `module.GeoHATLitModule.checkpoint_payload`): the run's
`meta.RunMeta.to_dict()` (configs, dimensions, cameras, normalizers, datasets, split) plus
`format`, `version`, `global_step`, `train_elapsed_s` (training wall seconds at the save, summed
over the run's starts; absent in checkpoints written before it was recorded) and `ema`
({"names": trainable parameter names, "state": EMAModel.state_dict()}).

Everything but the tensors is plain data, so the file loads with `torch.load(weights_only=True)`.
"""

from __future__ import annotations

import contextlib
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from geohat_data.arrays import to_numpy
from geohat_data.embodiment import Embodiment, state_composition, state_names
from geohat_data.normalize import ActionNormalizer, Normalizer
from geohat_data.robots import fetch
from geohat_data.sim.policy_input import ObservationConverter
from geohat_data.sim.recorder import state_from_obs
from geohat_data.training.meta import MetaVersionError, RunMeta

CHECKPOINT_KEY = "geohat"
_POLICY_PREFIX = "policy."


class CheckpointError(ValueError):
    """A file is missing, is not a GeoHAT training checkpoint, or does not match the policy."""


@dataclass
class LoadedCheckpoint:
    """The parts of a checkpoint a policy is rebuilt from."""

    path: Path
    meta: dict[str, Any]
    state_dict: dict[str, torch.Tensor]
    global_step: int
    train_elapsed_s: float | None = None


def read_checkpoint(path: str | Path) -> LoadedCheckpoint:
    """Load a checkpoint's payload and raw policy weights (on CPU)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        # Memory-mapped: reading the payload of a multi-GB checkpoint (optimizer state and all)
        # touches only the pages it needs.
        ckpt = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except Exception as exc:  # torch raises many types for a corrupt or foreign file
        raise CheckpointError(f"{path}: cannot read as a torch checkpoint: {exc}") from exc
    if not isinstance(ckpt, dict) or CHECKPOINT_KEY not in ckpt or "state_dict" not in ckpt:
        raise CheckpointError(
            f"{path}: not a GeoHAT training checkpoint (no '{CHECKPOINT_KEY}' entry); "
            "checkpoints come from `geohat-data train` (<out>/checkpoints/last.ckpt)"
        )
    meta = ckpt[CHECKPOINT_KEY]
    try:
        RunMeta.from_dict(meta)
    except (MetaVersionError, KeyError, ValueError) as exc:
        raise CheckpointError(f"{path}: {exc}") from exc
    state = {
        k[len(_POLICY_PREFIX) :]: v
        for k, v in ckpt["state_dict"].items()
        if k.startswith(_POLICY_PREFIX)
    }
    elapsed = meta.get("train_elapsed_s")
    return LoadedCheckpoint(
        path,
        meta,
        state,
        int(meta.get("global_step", ckpt.get("global_step", 0))),
        None if elapsed is None else float(elapsed),
    )


def build_policy(meta: Mapping[str, Any] | RunMeta, load_pretrained: bool = False) -> Any:
    """The policy a checkpoint payload (or RunMeta) describes (`policy.factory.make_policy`);
    `load_pretrained` also loads the config's backbone weights file (a fresh training run), else
    the weights are random until a state dict is loaded."""
    from geohat_data.policy.factory import make_policy

    run = meta if isinstance(meta, RunMeta) else RunMeta.from_dict(meta)
    return make_policy(run, load_pretrained=load_pretrained)


def policy_from_checkpoint(loaded: LoadedCheckpoint, use_ema: bool = True) -> Any:
    """The GeoHATPolicy of a checkpoint (CPU, eval mode), with the EMA weights by default."""
    policy = build_policy(loaded.meta)
    missing, unexpected = policy.load_state_dict(loaded.state_dict, strict=False)
    if missing or unexpected:
        raise CheckpointError(
            f"{loaded.path}: weights do not match the model config: missing {missing[:5]}, "
            f"unexpected {unexpected[:5]}"
        )
    ema = loaded.meta.get("ema")
    if use_ema and ema is not None:
        params = dict(policy.named_parameters())
        shadow = ema["state"]["shadow_params"]
        if len(shadow) != len(ema["names"]):
            raise CheckpointError(f"{loaded.path}: EMA names and tensors differ in number")
        with torch.no_grad():
            for name, tensor in zip(ema["names"], shadow, strict=True):
                if name not in params or params[name].shape != tensor.shape:
                    raise CheckpointError(f"{loaded.path}: EMA parameter {name!r} does not fit")
                params[name].copy_(tensor)
    policy.eval()
    return policy


def _default_device() -> torch.device:
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


class RunnablePolicy:
    """A trained policy that takes observations and returns executable raw actions.

    `predict_chunk(obs)` returns the full unnormalized action chunk (B, H, A) in the
    embodiment's action layout (13 dims for Fetch / MS-HAB, 9 for the real robot); `act(obs)`
    runs the receding horizon (predict H, execute the first `n_action_steps`, per env). With
    `base_replan_steps` = k set, an env also predicts every k executed steps inside a chunk and
    the new chunk replaces only the base dims of the actions still queued: the base is closed
    over the observations more often while the arm keeps the plan it started.
    Observations are either raw env observations (a dict with `sensor_data`, converted by
    `ObservationConverter`) or dataset-format batches (GeoHATDataset's layout, state already
    normalized).
    """

    def __init__(
        self,
        policy: Any,
        meta: Mapping[str, Any],
        *,
        device: str | torch.device | None = None,
        checkpoint_path: str | Path | None = None,
        global_step: int = 0,
    ) -> None:
        self.meta = dict(meta)
        self.run = RunMeta.from_dict(self.meta)
        self.device = torch.device(device) if device is not None else _default_device()
        self.policy = policy.to(self.device).eval()
        self.checkpoint_path = Path(checkpoint_path) if checkpoint_path is not None else None
        self.global_step = int(global_step)
        norms = self.run.normalizers
        self.embodiment = Embodiment(norms["embodiment"])
        self.state_normalizer = Normalizer.from_dict(norms["state"])
        self.action_normalization = ActionNormalizer.from_dict(norms)
        self.camera_names = list(self.run.camera_names)
        self.horizon = self.run.horizon
        self.n_action_steps = self.run.n_action_steps
        # Scale of the sampler's starting noise (GeoHATPolicy.predict_action's noise_scale).
        self.noise_scale = 1.0
        # None: the base follows the chunk like the arm; k: re-plan the base every k steps.
        self.base_replan_steps: int | None = None
        self.crop_size = self.run.crop_size
        self.rgb_dtype = self.run.rgb_dtype
        bounds = self.embodiment.spec["action"].get("bounds")
        self.action_bounds = tuple(float(b) for b in bounds) if bounds else None
        self._converter: ObservationConverter | None = None
        self._queues: list[list[np.ndarray]] = []
        # per env: steps executed since its last prediction (full chunk or base re-plan)
        self._since_plan: list[int] = []
        # the envs the last act() call predicted for (full chunk or base re-plan)
        self.last_predicted_rows: list[int] = []
        aux = norms.get("aux")
        self.aux_normalizer = Normalizer.from_dict(aux) if aux and self.run.aux_dim else None
        # env index -> the auxiliary head's raw prediction (K,) made by the last act() call;
        # filled only for a policy that feeds it to its decoder (computed anyway, so free).
        self.last_aux: dict[int, np.ndarray] = {}

    # ------------------------------------------------------------------------ description
    @property
    def action_dim(self) -> int:
        return self.embodiment.action_dim

    @property
    def state_names(self) -> list[str]:
        return self.embodiment.state_names

    def describe(self) -> dict[str, Any]:
        """JSON-serializable summary for reports."""
        return {
            "checkpoint": str(self.checkpoint_path) if self.checkpoint_path else None,
            "global_step": self.global_step,
            "embodiment": self.embodiment.name,
            "state_dim": self.embodiment.state_dim,
            "action_dim": self.action_dim,
            "cameras": self.camera_names,
            "horizon": self.horizon,
            "n_action_steps": self.n_action_steps,
            "noise_scale": self.noise_scale,
            "base_replan_steps": self.base_replan_steps,
            "geometry": self.run.model.geometry.input,
            "fusion": self.run.model.fusion,
            "aux_targets": list(self.run.normalizers.get("aux", {}).get("names") or []),
            "aux_fed_to_decoder": bool(self.run.aux_dim and self.run.model.auxiliary.feed_decoder),
            "datasets": [
                {k: d.get(k) for k in ("path", "task", "episodes", "steps")}
                for d in self.run.datasets
            ],
        }

    def training_seeds(self) -> dict[str, set[int]]:
        """Seeds of the training stores' episodes, per task."""
        out: dict[str, set[int]] = {}
        # A fine-tuned run also learned from the data of the checkpoint it started from.
        for d in [*self.run.datasets, *self.run.init_from.get("datasets", [])]:
            out.setdefault(str(d.get("task")), set()).update(int(s) for s in d.get("seeds", []))
        return out

    def validation_dataset(self, store: str | Path | None = None, split: str = "val") -> Any:
        """The held-out episodes of the run's first store (or of `store`) as its validation saw
        them: the run's split (val_fraction, split seed), horizon, crop size, cameras and
        auxiliary targets, centre crop. `split="train"` gives the episodes it trained on, seen
        the same way (to tell what it did not fit from what it did not generalize to)."""
        from geohat_data.dataset import GeoHATDataset

        if split not in ("val", "train"):
            raise ValueError(f"split must be 'val' or 'train', got {split!r}")
        run_split = self.meta.get("split", {})
        return GeoHATDataset(
            store or Path(self.meta["datasets"][0]["path"]),
            horizon=self.horizon,
            split=split,
            val_fraction=run_split.get("val_fraction", 0.1),
            split_seed=run_split.get("split_seed", 0),
            crop_size=self.crop_size,
            random_crop=False,
            cameras=tuple(self.camera_names),
            aux_state=tuple(self.meta["training_config"].get("aux_state") or ()),
        )

    # ------------------------------------------------------------------------ observations
    def make_converter(
        self,
        cameras: Mapping[str, str] | None = None,
        *,
        state_terms: Sequence[str] | None = None,
        privileged_extras: Sequence[str] | None = None,
        depth_noise_mm: float = 0.0,
        depth_dropout: float = 0.0,
    ) -> ObservationConverter:
        """An ObservationConverter for this policy: env sensor uid -> camera name (default
        Fetch's, restricted to the policy's cameras in its order), state terms from the stored
        state names unless given."""
        mapping = dict(cameras) if cameras is not None else dict(fetch.CAMERAS)
        by_name = {name: uid for uid, name in mapping.items()}
        missing = [c for c in self.camera_names if c not in by_name]
        if missing:
            raise ValueError(
                f"the policy needs cameras {self.camera_names}; the env mapping {mapping} has no "
                f"{missing}"
            )
        ordered = {by_name[c]: c for c in self.camera_names}
        if state_terms is None or privileged_extras is None:
            terms, extras = state_composition(self.state_names)
            state_terms = terms if state_terms is None else state_terms
            privileged_extras = extras if privileged_extras is None else privileged_extras
        pm = self.run.pointmap
        kwargs = {}
        if "scale" in pm:
            kwargs["pointmap_scale"] = float(pm["scale"])
        if "max_depth_m" in pm:
            kwargs["max_depth_m"] = float(pm["max_depth_m"])
        if pm.get("quant_scale"):
            kwargs["pointmap_quant_scale"] = float(pm["quant_scale"])
        return ObservationConverter(
            cameras=ordered,
            state_normalizer=self.state_normalizer,
            state_terms=list(state_terms),
            privileged_extras=list(privileged_extras),
            crop_size=self.crop_size,
            rgb_dtype=self.rgb_dtype,
            depth_noise_mm=float(depth_noise_mm),
            depth_dropout=float(depth_dropout),
            **kwargs,
        )

    @property
    def converter(self) -> ObservationConverter:
        """The default converter (Fetch cameras, no depth corruption); `set_converter` replaces it."""
        if self._converter is None:
            self._converter = self.make_converter()
        return self._converter

    def set_converter(self, converter: ObservationConverter) -> None:
        self._converter = converter

    def policy_input(
        self,
        obs: Mapping[str, Any],
        rows: Sequence[int] | None = None,
        rngs: Sequence[np.random.Generator] | None = None,
    ) -> dict[str, Any]:
        """Dataset-format input on the policy's device from a raw env observation or a
        dataset-format batch (a single unbatched sample gets a batch axis)."""
        if "sensor_data" in obs:
            batch = self.converter(obs, rngs=rngs, rows=rows)
        elif "rgb" in obs and "state" in obs:
            batch = {k: obs[k] for k in ("rgb", "pointmap", "pointmap_valid", "state")}
            if batch["state"].ndim == 1:
                batch = _tree(batch, lambda t: t[None])
            if rows is not None:
                idx = torch.as_tensor(list(rows), dtype=torch.long)
                batch = _tree(batch, lambda t: t[idx])
        else:
            raise ValueError(
                "observation is neither a raw env observation (sensor_data, agent, extra) nor a "
                "dataset-format sample (rgb, pointmap, pointmap_valid, state)"
            )
        return _tree(batch, lambda t: torch.as_tensor(t).to(self.device, non_blocking=True))

    # ------------------------------------------------------------------------ actions
    def unnormalize(
        self, arm: np.ndarray | torch.Tensor, base: np.ndarray | torch.Tensor
    ) -> np.ndarray:
        """Policy outputs in [-1, 1] (..., arm) and (..., base) -> raw actions (..., A)."""
        return self.action_normalization.unnormalize(
            to_numpy(arm, np.float32), to_numpy(base, np.float32)
        )

    def env_actions(
        self, arm: np.ndarray | torch.Tensor, base: np.ndarray | torch.Tensor
    ) -> np.ndarray:
        """Policy outputs in [-1, 1] -> the raw actions sent to the env: unnormalized, then
        clipped to the embodiment's action bounds."""
        actions = self.unnormalize(arm, base)
        if self.action_bounds is not None:
            np.clip(actions, self.action_bounds[0], self.action_bounds[1], out=actions)
        return actions

    @torch.no_grad()
    def predict_normalized(
        self,
        obs: Mapping[str, Any],
        generator: torch.Generator | None = None,
        rows: Sequence[int] | None = None,
        rngs: Sequence[np.random.Generator] | None = None,
    ) -> dict[str, Any]:
        """{"action_arm", "action_base"} in [-1, 1], (B, H, .), as the policy predicts them."""
        batch = self.policy_input(obs, rows=rows, rngs=rngs)
        precision = (
            torch.autocast("cuda", dtype=torch.bfloat16)
            if self.device.type == "cuda"
            else contextlib.nullcontext()
        )
        with precision:
            return self.policy.predict_action(
                batch, generator=generator, noise_scale=self.noise_scale
            )

    def predict_chunk(
        self,
        obs: Mapping[str, Any],
        generator: torch.Generator | None = None,
        rows: Sequence[int] | None = None,
        rngs: Sequence[np.random.Generator] | None = None,
    ) -> np.ndarray:
        """(B, H, A) float32 raw actions, clipped to the embodiment's action bounds. The
        auxiliary head's prediction, if the policy has a head (fed to the decoder or not), goes
        to `last_aux` in raw units."""
        out = self.predict_normalized(obs, generator=generator, rows=rows, rngs=rngs)
        if "aux" in out and self.aux_normalizer is not None:
            aux = self.aux_normalizer.unnormalize(to_numpy(out["aux"]).astype(np.float64))
            n = aux.shape[0]
            self.last_aux.update(zip(range(n) if rows is None else rows, aux, strict=True))
        return self.env_actions(out["action_arm"], out["action_base"])

    def aux_truth(self, obs: Mapping[str, Any]) -> np.ndarray | None:
        """(N, K) the raw values the auxiliary head predicts, from a raw env observation's
        extras (None without a head, or when the env does not give its extras)."""
        if self.aux_normalizer is None or not self.aux_normalizer.names or "sensor_data" not in obs:
            return None
        names = list(self.aux_normalizer.names)
        extras = list(dict.fromkeys(re.sub(r"_\d+$", "", n) for n in names))
        try:
            full = state_from_obs(dict(obs), [], extras)
        except KeyError:
            return None
        return full[:, [state_names(self.embodiment, [], extras).index(n) for n in names]]

    def reset(self, num_envs: int | None = None, env_ids: Sequence[int] | None = None) -> None:
        """Forget queued actions: all envs (optionally resizing to `num_envs`) or `env_ids`."""
        if num_envs is not None:
            self._queues = [[] for _ in range(int(num_envs))]
            self._since_plan = [0] * int(num_envs)
        elif env_ids is None:
            self._queues = [[] for _ in self._queues]
            self._since_plan = [0] * len(self._queues)
        else:
            for i in env_ids:
                self._queues[int(i)] = []
                self._since_plan[int(i)] = 0

    def needs_prediction(self) -> list[int]:
        """Envs whose queue of executable actions is empty."""
        return [i for i, q in enumerate(self._queues) if not q]

    def needs_base_replan(self) -> list[int]:
        """Envs inside a chunk whose base is due a re-plan (`base_replan_steps` executed
        since their last prediction); none when base re-planning is off."""
        k = self.base_replan_steps
        if k is None:
            return []
        return [i for i, q in enumerate(self._queues) if q and self._since_plan[i] >= k]

    def act(
        self,
        obs: Mapping[str, Any],
        generator: torch.Generator | None = None,
        rngs: Sequence[np.random.Generator] | None = None,
        active: Sequence[int] | None = None,
    ) -> np.ndarray:
        """(num_envs, A) raw actions for this step: the envs whose queues ran out predict a new
        chunk and queue its first `n_action_steps` actions; with `base_replan_steps` set, the
        envs due a base re-plan predict too and take only the new chunk's base dims for the
        actions they still have queued (one batch for both: only those rows are converted and
        predicted). rngs: one per env (depth corruptions)."""
        n = int((obs["state"] if "state" in obs else obs["agent"]["qpos"]).shape[0])
        if len(self._queues) != n:
            self.reset(num_envs=n)
        wanted = set(range(n)) if active is None else {int(i) for i in active}
        empty = [i for i in self.needs_prediction() if i in wanted]
        replan = [i for i in self.needs_base_replan() if i in wanted]
        rows = sorted(empty + replan)
        self.last_predicted_rows = rows
        self.last_aux = {}
        if rows:
            sub_rngs = [rngs[i] for i in rows] if rngs is not None else None
            chunk = self.predict_chunk(obs, generator=generator, rows=rows, rngs=sub_rngs)
            base_dims = self.action_normalization.base_dims
            for row, i in enumerate(rows):
                if i in empty:
                    self._queues[i] = list(chunk[row, : self.n_action_steps])
                else:
                    for j, queued in enumerate(self._queues[i]):
                        queued[base_dims] = chunk[row, j, base_dims]
                self._since_plan[i] = 0
        out = np.zeros((n, self.action_dim), dtype=np.float32)
        for i in sorted(wanted):
            out[i] = self._queues[i].pop(0)
            self._since_plan[i] += 1
        return out


def _tree(x: Any, fn: Any) -> Any:
    if isinstance(x, Mapping):
        return {k: _tree(v, fn) for k, v in x.items()}
    return fn(x)


def load_policy(
    path: str | Path, device: str | torch.device | None = None, use_ema: bool = True
) -> RunnablePolicy:
    """Rebuild a runnable policy from a training checkpoint alone (EMA weights by default;
    device: CUDA when available, else CPU)."""
    loaded = read_checkpoint(path)
    policy = policy_from_checkpoint(loaded, use_ema=use_ema)
    return RunnablePolicy(
        policy,
        loaded.meta,
        device=device,
        checkpoint_path=loaded.path,
        global_step=loaded.global_step,
    )
