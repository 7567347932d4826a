"""Train a Stable-Baselines3 PPO / SAC expert for a task on ManiSkill STATE observations.

`train_expert(env_id, out, algo=..., total_steps=...)` trains on `obs_mode="state"` with the
task's other env kwargs (control mode `pd_joint_delta_pos` unless the task names one), each env
wrapped as `Monitor(CPUGymWrapper(gym.make(...), record_metrics=False))` (SB3 logging crashes on
ManiSkill's `info["episode"]` with record_metrics=True), several envs in a DummyVecEnv or
SubprocVecEnv. It writes `<out>.zip` and `<out>.json`: the exact command and arguments, versions,
hyperparameters, steps, wall time and the success rate of a deterministic evaluation. The expert
is then used through `experts.sb3.load_sb3_expert` on the collector's rgbd observations.

`evaluate(model_or_expert, env_id, env_kwargs, episodes, seed)` rolls out deterministic episodes
and counts an episode as a success when `info["success"]` holds at any step;
`evaluate_success_rate` returns only the rate.
"""

from __future__ import annotations

import datetime as _dt
import enum
import functools
import importlib
import importlib.metadata
import json
import os
import platform
import shlex
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from geohat_data.arrays import to_numpy

# Registering the built-in GeoHAT scenes (ManiSkill's own envs register on `mani_skill.envs`).
DEFAULT_SETUP_MODULES: tuple[str, ...] = ("mani_skill.envs", "geohat_data.sim.envs")
DEFAULT_CONTROL_MODE = "pd_joint_delta_pos"
# env kwargs that make no sense for state-only training on one CPU env; dropped.
_DROPPED_KWARGS = ("render_mode", "num_envs", "sensor_configs", "human_render_camera_configs")
METADATA_FORMAT = "geohat-sb3-expert/1"
_VERSION_PACKAGES = (
    "geohat-data",
    "stable-baselines3",
    "mani-skill",
    "sapien",
    "torch",
    "gymnasium",
    "numpy",
)


# ------------------------------------------------------------------------------ envs
def _import_setup_modules(modules: Sequence[str]) -> None:
    for module in modules:
        importlib.import_module(module)


def state_env_kwargs(env_kwargs: Mapping[str, Any] | None) -> dict[str, Any]:
    """The gym.make kwargs used for training: the task's kwargs with `obs_mode="state"` (always),
    `control_mode` defaulting to `pd_joint_delta_pos`, rendering / batching kwargs dropped."""
    kwargs = {k: v for k, v in dict(env_kwargs or {}).items() if k not in _DROPPED_KWARGS}
    kwargs["obs_mode"] = "state"
    kwargs.setdefault("control_mode", DEFAULT_CONTROL_MODE)
    return kwargs


def make_state_env(
    env_id: str,
    env_kwargs: Mapping[str, Any] | None = None,
    *,
    monitor: bool = True,
    setup_modules: Sequence[str] = DEFAULT_SETUP_MODULES,
    num_threads: int | None = 1,
) -> Any:
    """One CPU env for SB3: `Monitor(CPUGymWrapper(gym.make(env_id, **state_env_kwargs(...)),
    record_metrics=False))` (no Monitor with `monitor=False`). Top level, so SubprocVecEnv can
    pickle it (with functools.partial) into its workers."""
    if num_threads:
        os.environ.setdefault("OMP_NUM_THREADS", str(num_threads))
        import torch

        torch.set_num_threads(num_threads)
    import gymnasium as gym
    from mani_skill.utils.wrappers.gymnasium import CPUGymWrapper

    _import_setup_modules(setup_modules)
    from geohat_data.sim.runtime import with_render_backend

    kwargs = with_render_backend(state_env_kwargs(env_kwargs))
    env = CPUGymWrapper(gym.make(env_id, **kwargs), record_metrics=False)
    if monitor:
        from stable_baselines3.common.monitor import Monitor

        env = Monitor(env)
    return env


# ------------------------------------------------------------------------ evaluation
@dataclass
class EvalResult:
    """Deterministic evaluation episodes (seeds `seed`, `seed + 1`, ...)."""

    episodes: int
    successes: int
    seeds: list[int] = field(default_factory=list)
    success: list[bool] = field(default_factory=list)
    first_success_step: list[int | None] = field(default_factory=list)
    lengths: list[int] = field(default_factory=list)
    wall_s: float = 0.0

    @property
    def success_rate(self) -> float:
        return self.successes / self.episodes if self.episodes else 0.0

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "success_rate": self.success_rate}


def _first_bool(x: Any) -> bool:
    return bool(to_numpy(x).reshape(-1)[0])


def _as_expert(model_or_expert: Any) -> Any:
    """An Expert as is; a bare SB3 model wrapped in an SB3Expert."""
    if hasattr(model_or_expert, "act") and hasattr(model_or_expert, "reset"):
        return model_or_expert
    from stable_baselines3 import PPO, SAC

    from geohat_data.sim.experts.sb3 import SB3Expert

    for cls, algo in ((PPO, "ppo"), (SAC, "sac")):
        if isinstance(model_or_expert, cls):
            return SB3Expert(model_or_expert, algo)
    raise TypeError(
        f"{type(model_or_expert).__name__}: expected an Expert or an SB3 PPO / SAC model"
    )


def evaluate(
    model_or_expert: Any,
    env_id: str,
    env_kwargs: Mapping[str, Any] | None = None,
    episodes: int = 10,
    seed: int = 0,
    *,
    max_steps: int | None = None,
    setup_modules: Sequence[str] = DEFAULT_SETUP_MODULES,
) -> EvalResult:
    """Roll out `episodes` deterministic episodes on one env, seeds `seed + k`.

    A bare SB3 model (or SB3Expert) runs on `state_env_kwargs(env_kwargs)` (state obs); any
    other Expert gets `env_kwargs` as given (its own obs mode; `control_mode` defaulting to
    pd_joint_delta_pos). Actions are clipped to [-1, 1] as the collector does. An episode is a
    success when `info["success"]` holds at any step; it ends at termination / truncation (the
    env's time limit) or after `max_steps`.
    """
    import gymnasium as gym

    from geohat_data.sim.experts.sb3 import SB3Expert

    expert = _as_expert(model_or_expert)
    if isinstance(expert, SB3Expert):
        kwargs = state_env_kwargs(env_kwargs)
    else:
        kwargs = {k: v for k, v in dict(env_kwargs or {}).items() if k != "num_envs"}
        kwargs.setdefault("control_mode", DEFAULT_CONTROL_MODE)
    _import_setup_modules(setup_modules)
    limit = max_steps if max_steps is not None else 10_000
    result = EvalResult(episodes=episodes, successes=0)
    t0 = time.perf_counter()
    from geohat_data.sim.runtime import with_render_backend

    env = gym.make(env_id, **with_render_backend(kwargs))
    try:
        for k in range(episodes):
            ep_seed = seed + k
            obs, _ = env.reset(seed=ep_seed)
            expert.reset(env, obs, np.array([0]))
            first: int | None = None
            steps = 0
            while steps < limit:
                action = np.asarray(expert.act(env, obs), dtype=np.float32).reshape(1, -1)
                obs, _, terminated, truncated, info = env.step(np.clip(action, -1.0, 1.0)[0])
                steps += 1
                if first is None and "success" in info and _first_bool(info["success"]):
                    first = steps
                if _first_bool(terminated) or _first_bool(truncated):
                    break
            result.seeds.append(ep_seed)
            result.success.append(first is not None)
            result.first_success_step.append(first)
            result.lengths.append(steps)
            result.successes += int(first is not None)
    finally:
        env.close()
    result.wall_s = time.perf_counter() - t0
    return result


def evaluate_success_rate(
    model_or_expert: Any,
    env_id: str,
    env_kwargs: Mapping[str, Any] | None = None,
    episodes: int = 10,
    seed: int = 0,
    **kwargs: Any,
) -> float:
    """Fraction of `evaluate(...)`'s deterministic episodes with `info["success"]` at any step."""
    return evaluate(model_or_expert, env_id, env_kwargs, episodes, seed, **kwargs).success_rate


# -------------------------------------------------------------------------- training
def _jsonable(value: Any) -> Any:
    if isinstance(value, enum.Enum):
        return _jsonable(value.value)
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, bool | int | float | str) or value is None:
        return value
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, type):
        return f"{value.__module__}.{value.__qualname__}"
    return repr(value)


def _versions() -> dict[str, str | None]:
    out: dict[str, str | None] = {"python": platform.python_version()}
    for pkg in _VERSION_PACKAGES:
        try:
            out[pkg] = importlib.metadata.version(pkg)
        except importlib.metadata.PackageNotFoundError:
            out[pkg] = None
    return out


def _git_commit() -> str | None:
    try:
        here = Path(__file__).resolve().parent
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5
        )
    except (OSError, subprocess.SubprocessError):
        return None
    if out.returncode != 0:
        return None
    return out.stdout.strip() or None


def _zip_and_json(out_path: str | Path) -> tuple[Path, Path]:
    p = Path(out_path).expanduser()
    zip_path = p if p.suffix == ".zip" else p.with_name(p.name + ".zip")
    return zip_path, zip_path.with_suffix(".json")


def _default_algo_kwargs(algo: str, total_steps: int, n_envs: int) -> dict[str, Any]:
    """SB3 defaults, shrunk for short runs so a run of N steps takes about N steps: PPO's
    rollout (n_steps 2048) fits in total_steps; SAC's replay buffer holds no more than the run."""
    if algo == "ppo":
        n_steps = max(16, min(2048, total_steps // max(1, n_envs)))
        return {"n_steps": n_steps, "batch_size": min(64, n_steps * n_envs)}
    return {
        "buffer_size": max(1000, min(1_000_000, total_steps)),
        "learning_starts": min(100, max(1, total_steps // 4)),
    }


def _progress_callback(total: int, desc: str) -> Any:
    """A tqdm bar over env steps (SB3's own progress bar needs `rich`, which is not installed)."""
    from stable_baselines3.common.callbacks import BaseCallback
    from tqdm import tqdm

    class _Bar(BaseCallback):
        def _on_training_start(self) -> None:
            self.bar = tqdm(total=total, desc=desc, unit="step", dynamic_ncols=True)

        def _on_step(self) -> bool:
            if self.n_calls % 100 == 0:
                self.bar.n = min(self.num_timesteps, total)
                buf = self.model.ep_info_buffer
                if buf:
                    self.bar.set_postfix(
                        ep_rew=f"{np.mean([e['r'] for e in buf]):.2f}",
                        ep_len=f"{np.mean([e['l'] for e in buf]):.0f}",
                    )
                self.bar.refresh()
            return True

        def _on_training_end(self) -> None:
            self.bar.n = min(self.num_timesteps, total)
            self.bar.close()

    return _Bar()


def train_expert(
    env_id: str,
    out_path: str | Path,
    *,
    algo: str = "ppo",
    total_steps: int,
    seed: int = 0,
    env_kwargs: Mapping[str, Any] | None = None,
    n_envs: int = 1,
    policy_kwargs: Mapping[str, Any] | None = None,
    progress: bool = True,
    algo_kwargs: Mapping[str, Any] | None = None,
    vec_env: str = "auto",
    eval_episodes: int = 10,
    eval_seed: int | None = None,
    device: str = "cpu",
    setup_modules: Sequence[str] = DEFAULT_SETUP_MODULES,
    num_threads: int | None = 1,
) -> Path:
    """Train SB3 `algo` ("ppo" | "sac", MlpPolicy) on `env_id` with state observations and save
    `<out>.zip` + `<out>.json`; returns the .zip path (`out` may end in .zip or not).

    env_kwargs: the task's gym.make kwargs (`state_env_kwargs` forces obs_mode "state" and
    defaults control_mode to pd_joint_delta_pos). n_envs > 1: a SubprocVecEnv (`vec_env`
    "auto" / "subproc") or DummyVecEnv ("dummy"). algo_kwargs override SB3's constructor
    arguments (defaults: SB3's, with PPO's n_steps / batch_size and SAC's buffer /
    learning_starts shrunk to fit short runs). After training, `eval_episodes` deterministic
    episodes from seed `eval_seed` (default seed + 100000) give the recorded success rate.
    num_threads: torch threads here and in the env workers (None: leave as is).
    """
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    from geohat_data.sim.experts.sb3 import ALGOS, algo_class

    t_start = time.perf_counter()
    arguments = {
        "env_id": env_id,
        "out_path": str(out_path),
        "algo": algo,
        "total_steps": total_steps,
        "seed": seed,
        "env_kwargs": dict(env_kwargs or {}),
        "n_envs": n_envs,
        "policy_kwargs": dict(policy_kwargs) if policy_kwargs is not None else None,
        "progress": progress,
        "algo_kwargs": dict(algo_kwargs) if algo_kwargs is not None else None,
        "vec_env": vec_env,
        "eval_episodes": eval_episodes,
        "eval_seed": eval_seed,
        "device": device,
        "setup_modules": list(setup_modules),
        "num_threads": num_threads,
    }
    algo = algo.lower()
    if algo not in ALGOS:
        raise ValueError(f"algo {algo!r}: expected one of {ALGOS}")
    if total_steps < 1 or n_envs < 1:
        raise ValueError(f"total_steps ({total_steps}) and n_envs ({n_envs}) must be >= 1")
    if vec_env not in ("auto", "dummy", "subproc"):
        raise ValueError(f"vec_env {vec_env!r}: expected 'auto', 'dummy' or 'subproc'")
    if num_threads:
        import torch

        torch.set_num_threads(num_threads)
    zip_path, json_path = _zip_and_json(out_path)
    zip_path.parent.mkdir(parents=True, exist_ok=True)
    eval_seed = seed + 100_000 if eval_seed is None else eval_seed
    used_kwargs = state_env_kwargs(env_kwargs)
    hyper = {**_default_algo_kwargs(algo, total_steps, n_envs), **dict(algo_kwargs or {})}

    factory = functools.partial(
        make_state_env,
        env_id,
        dict(env_kwargs or {}),
        setup_modules=tuple(setup_modules),
        num_threads=num_threads,
    )
    use_subproc = vec_env == "subproc" or (vec_env == "auto" and n_envs > 1)
    venv = (
        SubprocVecEnv([factory] * n_envs, start_method="spawn")
        if use_subproc
        else DummyVecEnv([factory] * n_envs)
    )
    try:
        model = algo_class(algo)(
            "MlpPolicy",
            venv,
            seed=seed,
            device=device,
            policy_kwargs=dict(policy_kwargs) if policy_kwargs else None,
            verbose=0,
            **hyper,
        )
        callback = _progress_callback(total_steps, f"{algo} {env_id}") if progress else None
        t0 = time.perf_counter()
        model.learn(total_timesteps=total_steps, callback=callback, progress_bar=False)
        train_s = time.perf_counter() - t0
        obs_dim = int(np.prod(venv.observation_space.shape))
        action_dim = int(np.prod(venv.action_space.shape))
        episodes_done = len(model.ep_info_buffer or [])
        recent = list(model.ep_info_buffer or [])
    finally:
        venv.close()
    model.save(zip_path)

    result = evaluate(
        model,
        env_id,
        env_kwargs,
        episodes=eval_episodes,
        seed=eval_seed,
        setup_modules=setup_modules,
    )
    meta = _sidecar(
        model,
        algo=algo,
        env_id=env_id,
        env_kwargs=env_kwargs,
        used_kwargs=used_kwargs,
        arguments=arguments,
        hyper=hyper,
        policy_kwargs=policy_kwargs,
        shape=(obs_dim, action_dim),
        training=(total_steps, n_envs, use_subproc, seed, train_s, episodes_done, recent),
        result=result,
        zip_path=zip_path,
    )
    meta["total_wall_s"] = round(time.perf_counter() - t_start, 3)
    tmp = json_path.with_name(json_path.name + ".tmp")
    tmp.write_text(json.dumps(meta, indent=2) + "\n")
    tmp.replace(json_path)
    return zip_path


_HYPERPARAMETERS = (
    "learning_rate",
    "gamma",
    "batch_size",
    "n_steps",
    "n_epochs",
    "gae_lambda",
    "ent_coef",
    "vf_coef",
    "max_grad_norm",
    "buffer_size",
    "learning_starts",
    "tau",
    "train_freq",
    "gradient_steps",
)


def _sidecar(
    model: Any,
    *,
    algo: str,
    env_id: str,
    env_kwargs: Mapping[str, Any] | None,
    used_kwargs: Mapping[str, Any],
    arguments: dict[str, Any],
    hyper: dict[str, Any],
    policy_kwargs: Mapping[str, Any] | None,
    shape: tuple[int, int],
    training: tuple[int, int, bool, int, float, int, list[Any]],
    result: Any,
    zip_path: Path,
) -> dict[str, Any]:
    """The `<out>.json` beside a trained model: the exact command and arguments, effective
    hyperparameters, training figures, the evaluation and the file's digest."""
    from geohat_data.sim.experts.sb3 import file_sha256

    total_steps, n_envs, use_subproc, seed, train_s, episodes_done, recent = training
    return {
        "format": METADATA_FORMAT,
        "algo": algo,
        "env_id": env_id,
        "env_kwargs": _jsonable(dict(env_kwargs or {})),
        "env_kwargs_used": _jsonable(used_kwargs),
        "obs_mode": "state",
        "obs_dim": shape[0],
        "action_dim": shape[1],
        "command": shlex.join(sys.argv),
        "cwd": os.getcwd(),
        "arguments": _jsonable(arguments),
        "hyperparameters": {
            k: _jsonable(getattr(model, k)) for k in _HYPERPARAMETERS if hasattr(model, k)
        },
        "algo_kwargs_used": _jsonable(hyper),
        "policy_kwargs": _jsonable(dict(policy_kwargs or {})),
        "total_steps": total_steps,
        "num_timesteps": int(model.num_timesteps),
        "n_envs": n_envs,
        "vec_env": "subproc" if use_subproc else "dummy",
        "seed": seed,
        "train_wall_s": round(train_s, 3),
        "total_wall_s": None,  # set by the caller, after the evaluation
        "steps_per_s": round(model.num_timesteps / train_s, 1) if train_s > 0 else None,
        "train_recent_episodes": episodes_done,  # SB3 keeps the last 100
        "train_recent_ep_return": float(np.mean([e["r"] for e in recent])) if recent else None,
        "train_recent_ep_length": float(np.mean([e["l"] for e in recent])) if recent else None,
        "eval": {
            **result.to_dict(),
            "deterministic": True,
            "success_criterion": "info['success'] at any step",
        },
        "success_rate": result.success_rate,
        "versions": _versions(),
        "git_commit": _git_commit(),
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),  # noqa: UP017
        "zip": zip_path.name,
        "zip_sha256": file_sha256(zip_path),
    }
