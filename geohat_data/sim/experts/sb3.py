"""Stable-Baselines3 PPO / SAC `.zip` models trained on ManiSkill STATE observations, as experts.

A state-trained policy saw ManiSkill's `obs_mode="state"` vector: `flatten_state_dict(
{"agent": ..., "extra": ...})` (agent proprioception, then the task's extras, each group in its
dict order, 1-D terms such as `is_grasped` as one column). The collector's env renders
(`obs_mode="rgbd"`), so `SB3Expert` rebuilds that vector from the rgbd observation dict with the
same ManiSkill function and feeds it to `model.predict(obs, deterministic=True)`. It also takes
an already flat state (a (B, D) tensor or array, `obs_mode="state"`) and `obs["state"]` (the
`rgb+depth+state` style modes).

The vector only equals the training one when the env's `obs["extra"]` holds the same terms in
every obs mode. ManiSkill's own tasks often add their privileged terms only when "state" is in the
obs mode (PickCube-v1 with Fetch: 54 dims under "state", 41 under "rgbd"), so every `act` checks
the flattened width against the model's observation space and raises `SB3ObsShapeError` naming
the .zip, both shapes and the terms it found.

`load_sb3_expert(path)` loads a .zip (the algorithm from `algo`, else from the .zip's own data,
else the training sidecar `<name>.json`, else trying PPO then SAC); `expert_from_spec(spec)` is
the factory of the expert types `sb3_ppo` / `sb3_sac`.
"""

from __future__ import annotations

import hashlib
import json
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

# Algorithms this loader knows, by the name used in expert types (`sb3_<algo>`).
ALGOS: tuple[str, ...] = ("ppo", "sac")
# Tried in this order when neither the caller, the .zip nor the sidecar names the algorithm.
_TRY_ORDER: tuple[str, ...] = ("ppo", "sac")
# Replaces the pickled schedules on load: an expert only predicts, and a schedule pickled by
# another Python / SB3 version may fail to unpickle.
_INFERENCE_CUSTOM_OBJECTS: dict[str, Any] = {
    "learning_rate": 0.0,
    "lr_schedule": lambda _: 0.0,
    "clip_range": lambda _: 0.0,
    "clip_range_vf": None,
}


class SB3CheckpointError(ValueError):
    """An SB3 .zip cannot be loaded as an expert; the message names the file and the problem."""


class SB3CheckpointNotFoundError(SB3CheckpointError, FileNotFoundError):
    """The .zip does not exist."""


class SB3ObsError(ValueError):
    """An observation holds nothing a state-trained policy can read."""


class SB3ObsShapeError(SB3ObsError):
    """The flattened state of an observation does not have the policy's input shape."""


def algo_class(algo: str) -> type:
    """The SB3 class of an algorithm name (`ppo` -> `stable_baselines3.PPO`)."""
    import stable_baselines3

    algo = algo.lower()
    if algo not in ALGOS:
        raise ValueError(f"algo {algo!r}: expected one of {ALGOS}")
    return getattr(stable_baselines3, algo.upper())


def file_sha256(path: str | Path, chunk_bytes: int = 1 << 20) -> str:
    """Full hex sha256 of a file."""
    sha = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(chunk_bytes), b""):
            sha.update(block)
    return sha.hexdigest()


def sidecar_path(zip_path: str | Path) -> Path:
    """The training metadata file beside a model: `model.zip` -> `model.json`."""
    return Path(zip_path).with_suffix(".json")


# ----------------------------------------------------------------------- observations
def _as_torch_tree(value: Any) -> Any:
    """Numpy leaves -> torch tensors (so that ManiSkill's flatten widens (B,) terms to (B, 1)
    as it does for torch), dicts recursively; everything else unchanged."""
    if isinstance(value, Mapping):
        return {k: _as_torch_tree(v) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        return torch.from_numpy(value)
    return value


def _term_widths(group: Mapping[str, Any], prefix: str) -> list[str]:
    out = []
    for key, value in group.items():
        if isinstance(value, Mapping):
            out.extend(_term_widths(value, f"{prefix}{key}/"))
        else:
            shape = tuple(getattr(value, "shape", ()))
            width = int(np.prod(shape[1:])) if len(shape) > 1 else 1
            out.append(f"{prefix}{key}:{width}")
    return out


def describe_obs_terms(obs: Any) -> str:
    """A short listing of what an observation holds, e.g. `agent/qpos:15, extra/is_grasped:1`."""
    if isinstance(obs, torch.Tensor | np.ndarray):
        return f"a flat {type(obs).__name__} of shape {tuple(obs.shape)}"
    if isinstance(obs, Mapping):
        if "state" in obs and not isinstance(obs["state"], Mapping):
            return f"obs['state'] of shape {tuple(obs['state'].shape)}"
        parts = []
        for group in ("agent", "extra"):
            if isinstance(obs.get(group), Mapping):
                parts.extend(_term_widths(obs[group], f"{group}/"))
        return ", ".join(parts) if parts else f"keys {sorted(obs)}"
    return type(obs).__name__


def flatten_state_obs(obs: Any) -> torch.Tensor:
    """The (B, D) state vector ManiSkill's `obs_mode="state"` would give for this observation.

    - a dict with `agent` (and `extra`), as every visual obs mode returns it:
      `mani_skill.utils.common.flatten_state_dict({"agent": obs["agent"], "extra":
      obs["extra"]}, use_torch=True)`, exactly what `BaseEnv._flatten_raw_obs` does for "state";
    - a dict with a flat `state` (the `...+state` obs modes): that;
    - a tensor / array (obs_mode "state"): itself, (D,) taken as one env.

    Values stay on their device; bool terms become float like in ManiSkill's own flatten.
    """
    from mani_skill.utils.common import flatten_state_dict

    if isinstance(obs, torch.Tensor | np.ndarray):
        x = torch.as_tensor(obs)
    elif isinstance(obs, Mapping):
        if "state" in obs and not isinstance(obs["state"], Mapping):
            x = torch.as_tensor(obs["state"])
        elif isinstance(obs.get("agent"), Mapping):
            extra = obs.get("extra")
            data = {
                "agent": _as_torch_tree(obs["agent"]),
                "extra": _as_torch_tree(extra) if isinstance(extra, Mapping) else {},
            }
            x = flatten_state_dict(data, use_torch=True)
        else:
            raise SB3ObsError(
                f"observation has neither obs['agent'] (a ManiSkill dict observation) nor a "
                f"flat obs['state'] (keys {sorted(obs)}); an SB3 state expert needs one of them "
                "or the flat obs_mode='state' vector"
            )
    else:
        raise SB3ObsError(
            f"observation of type {type(obs).__name__}: expected a ManiSkill observation dict "
            "or a flat state tensor / array"
        )
    if x.ndim == 1:
        x = x[None]
    return x


# ----------------------------------------------------------------------------- expert
class SB3Expert:
    """A Stable-Baselines3 model trained on ManiSkill state observations, as an `Expert`.

    `act(env, obs)` flattens the raw (batched) observation to the training state vector (see
    `flatten_state_obs`), checks its width against the model's observation space and returns
    `model.predict(state, deterministic=True)` as (num_envs, action_dim) float32 (PPO: the
    Gaussian mean clipped to the action space; SAC: tanh of the actor mean, rescaled). The
    policies are feed-forward, so `reset` keeps nothing.
    """

    def __init__(
        self,
        model: Any,
        algo: str,
        *,
        checkpoint_path: str | Path | None = None,
        checkpoint_sha256: str | None = None,
        training: Mapping[str, Any] | None = None,
        training_path: str | Path | None = None,
    ) -> None:
        if algo not in ALGOS:
            raise ValueError(f"algo {algo!r}: expected one of {ALGOS}")
        shape = getattr(model.observation_space, "shape", None)
        if shape is None or len(shape) != 1:
            raise SB3CheckpointError(
                f"{checkpoint_path or 'model'}: observation space {model.observation_space} is "
                "not a flat Box; SB3 experts here take ManiSkill's flat state (obs_mode 'state')"
            )
        self.model = model
        self.algo = algo
        self.checkpoint_path = str(checkpoint_path) if checkpoint_path else None
        self.checkpoint_sha256 = checkpoint_sha256
        self.training: dict[str, Any] = dict(training or {})
        self.training_path = str(training_path) if training_path else None
        self.obs_shape: tuple[int, ...] = tuple(int(s) for s in shape)
        self.action_dim = int(np.prod(model.action_space.shape))
        self.name = f"sb3_{algo}"

    @property
    def obs_dim(self) -> int:
        """Width of the state vector the policy reads."""
        return self.obs_shape[0]

    def state(self, obs: Any) -> np.ndarray:
        """(B, obs_dim) float32 numpy state for a raw observation; raises SB3ObsShapeError
        naming the .zip and both shapes when the width differs from the model's."""
        x = flatten_state_obs(obs)
        if tuple(x.shape[1:]) != self.obs_shape:
            raise SB3ObsShapeError(
                f"{self.checkpoint_path or 'SB3 model'}: the policy's observation space has "
                f"shape {self.obs_shape}, but the flattened state of this observation has shape "
                f"{tuple(x.shape[1:])} (batch {x.shape[0]}; from {describe_obs_terms(obs)}). "
                "The policy must have been trained on this env's obs_mode='state' observation; "
                "envs whose obs['extra'] gains privileged terms only when 'state' is in the obs "
                "mode (ManiSkill's PickCube-v1: 54 dims under 'state', 41 under 'rgbd') need an "
                "obs mode with '+state' or an env that always adds them"
            )
        return x.detach().to(device="cpu", dtype=torch.float32).numpy()

    # ---- the Expert protocol
    def reset(self, env: Any, obs: dict[str, Any], env_ids: np.ndarray) -> None:
        """Nothing to forget: the policies are feed-forward."""

    def act(self, env: Any, obs: Any) -> np.ndarray:
        """(num_envs, action_dim) float32 deterministic actions for the raw observation."""
        state = self.state(obs)
        action, _ = self.model.predict(state, deterministic=True)
        return np.asarray(action, dtype=np.float32).reshape(state.shape[0], self.action_dim)

    def describe(self) -> dict[str, Any]:
        """JSON-serializable: algo, checkpoint path and sha256 prefix, obs / action dims and the
        training sidecar (`<name>.json`, written by `train_expert`) when there is one."""
        return {
            "expert": "sb3",
            "type": self.name,
            "algo": self.algo,
            "checkpoint": self.checkpoint_path,
            "checkpoint_sha256": self.checkpoint_sha256[:16] if self.checkpoint_sha256 else None,
            "deterministic": True,
            "obs": "ManiSkill obs_mode='state' vector: flatten_state_dict(agent, extra)",
            "obs_dim": self.obs_dim,
            "action_dim": self.action_dim,
            "policy": type(self.model.policy).__name__,
            "training_metadata": self.training_path,
            "training": self.training or None,
        }


# ---------------------------------------------------------------------------- loading
def _read_zip_data(path: Path) -> dict[str, Any]:
    """The JSON `data` member of an SB3 .zip (class names, hyperparameters, spaces)."""
    try:
        with zipfile.ZipFile(path) as zf:
            if "data" not in zf.namelist():
                raise SB3CheckpointError(
                    f"{path}: a zip without the 'data' member of a Stable-Baselines3 model "
                    f"(members {zf.namelist()[:8]})"
                )
            return json.loads(zf.read("data"))
    except zipfile.BadZipFile as exc:
        raise SB3CheckpointError(f"{path}: not a zip file (a Stable-Baselines3 .zip)") from exc
    except json.JSONDecodeError as exc:
        raise SB3CheckpointError(f"{path}: its 'data' member is not JSON: {exc}") from exc


def algo_from_zip_data(data: Mapping[str, Any]) -> str | None:
    """Which algorithm saved an SB3 .zip, from its `data` (None: cannot tell). SAC's policy
    class lives in `stable_baselines3.sac.policies`; PPO's (`ActorCriticPolicy`, shared with
    A2C) in `common.policies`, and PPO alone saves `clip_range` / `n_epochs`."""
    policy = data.get("policy_class")
    module = policy.get("__module__", "") if isinstance(policy, Mapping) else ""
    if module.startswith("stable_baselines3.sac"):
        return "sac"
    if module.startswith("stable_baselines3.common") and "clip_range" in data:
        return "ppo"
    if "clip_range" in data and "n_epochs" in data:
        return "ppo"
    if "tau" in data and "ent_coef" in data and "buffer_size" in data:
        return "sac"
    return None


def _read_sidecar(zip_path: Path) -> tuple[dict[str, Any], Path | None]:
    side = sidecar_path(zip_path)
    if not side.is_file():
        return {}, None
    try:
        meta = json.loads(side.read_text())
    except (OSError, json.JSONDecodeError):
        return {}, None
    return (meta, side) if isinstance(meta, dict) else ({}, None)


def resolve_checkpoint(path: str | Path) -> Path:
    """The existing .zip for `path` (SB3's convention: `model` means `model.zip`); raises
    SB3CheckpointNotFoundError naming the path."""
    p = Path(path).expanduser()
    if p.is_file():
        return p.resolve()
    with_zip = p.with_name(p.name + ".zip")
    if p.suffix != ".zip" and with_zip.is_file():
        return with_zip.resolve()
    tried = f"{p}" if p.suffix == ".zip" else f"{p} (nor {with_zip})"
    raise SB3CheckpointNotFoundError(
        f"{tried}: no such Stable-Baselines3 model; train one with `geohat-data train-expert` "
        "(geohat_data.sim.train_expert.train_expert) or fix the task's expert.checkpoint"
    )


def load_sb3_expert(
    path: str | Path, algo: str | None = None, device: str | torch.device = "cpu"
) -> SB3Expert:
    """Load an SB3 PPO / SAC .zip trained on ManiSkill state observations as an `SB3Expert`.

    `algo` None: the .zip's own data tells (SAC's policy module, PPO's clip range), else the
    training sidecar's `algo`, else PPO then SAC are tried. A given `algo` that contradicts the
    .zip raises. Schedules are not unpickled (`custom_objects`): the model is for prediction.

    Raises SB3CheckpointNotFoundError (no file) or SB3CheckpointError (not an SB3 zip, algo
    mismatch, unloadable, non-flat observation space), naming the file.
    """
    zip_path = resolve_checkpoint(path)
    data = _read_zip_data(zip_path)
    training, training_path = _read_sidecar(zip_path)
    in_zip = algo_from_zip_data(data)
    if algo is not None:
        algo = algo.lower()
        if algo not in ALGOS:
            raise SB3CheckpointError(f"{zip_path}: algo {algo!r}: expected one of {ALGOS}")
        if in_zip is not None and in_zip != algo:
            raise SB3CheckpointError(
                f"{zip_path}: asked to load it as {algo.upper()}, but it was saved by "
                f"{in_zip.upper()} (its policy class / hyperparameters); fix the expert type "
                f"(sb3_{in_zip})"
            )
        candidates: tuple[str, ...] = (algo,)
    elif in_zip is not None:
        candidates = (in_zip,)
    elif str(training.get("algo", "")).lower() in ALGOS:
        candidates = (str(training["algo"]).lower(),)
    else:
        candidates = _TRY_ORDER
    errors = []
    for name in candidates:
        try:
            model = algo_class(name).load(
                zip_path, device=device, custom_objects=_INFERENCE_CUSTOM_OBJECTS
            )
        except Exception as exc:  # SB3 / torch raise many types on a foreign zip
            first = str(exc).splitlines()[0] if str(exc) else ""
            errors.append(f"{name.upper()}: {type(exc).__name__}: {first}")
            continue
        return SB3Expert(
            model,
            name,
            checkpoint_path=zip_path,
            checkpoint_sha256=file_sha256(zip_path),
            training=training,
            training_path=training_path,
        )
    raise SB3CheckpointError(f"{zip_path}: cannot load as " + "; ".join(errors))


def expert_from_spec(spec: dict[str, Any]) -> SB3Expert:
    """The factory `experts.make_expert` uses for `sb3_ppo` / `sb3_sac`: `spec["checkpoint_path"]`
    is the resolved .zip; the algorithm comes from the type; `spec["device"]` (default cpu)."""
    path = spec.get("checkpoint_path") or spec.get("checkpoint")
    if not path:
        raise SB3CheckpointError(f"expert spec {spec} names no checkpoint_path")
    kind = str(spec.get("type", ""))
    algo = kind.removeprefix("sb3_") if kind.startswith("sb3_") else spec.get("algo")
    return load_sb3_expert(path, algo=algo, device=spec.get("device", "cpu"))
