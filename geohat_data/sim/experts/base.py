"""The one interface every expert implements (MS-HAB PPO/SAC, Stable-Baselines3, scripted).

The collector owns the env; an expert sees the raw observation dict of a (possibly batched)
ManiSkill env exactly as `env.reset()` / `env.step()` return it (torch tensors with a leading
num_envs axis) and may read privileged simulator state through `env` (scripted experts do).
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Expert(Protocol):
    """A policy that produces actions for a batch of envs.

    `name` and `describe()` go into every episode's metadata, so an episode says which expert
    (algorithm, checkpoint path and digest, parameters) made it.
    """

    name: str

    def reset(self, env: Any, obs: dict[str, Any], env_ids: np.ndarray) -> None:
        """Forget per-episode state (frame stacks, phases) of the envs `env_ids`, which were
        just reset and whose first observation is in `obs`."""

    def act(self, env: Any, obs: dict[str, Any]) -> np.ndarray:
        """(num_envs, action_dim) float32 actions for the current observations. May leave
        [-1, 1]; the collector clips and records what is executed."""

    def describe(self) -> dict[str, Any]:
        """JSON-serializable description for episode metadata."""
