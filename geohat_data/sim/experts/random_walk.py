"""A smooth random-walk 'expert': a baseline and a load generator, never a demonstrator."""

from __future__ import annotations

from typing import Any

import numpy as np


class RandomWalkExpert:
    """Actions follow a per-env random walk in [-scale, scale], seeded per episode."""

    name = "random_walk"

    def __init__(self, action_dim: int = 13, scale: float = 0.3, seed: int = 0) -> None:
        self.action_dim = action_dim
        self.scale = scale
        self.seed = seed
        self._rngs: dict[int, np.random.Generator] = {}
        self._state: dict[int, np.ndarray] = {}

    def reset(self, env: Any, obs: dict[str, Any], env_ids: np.ndarray) -> None:
        # Seeded by the env's episode seed, so a replayed episode gets the same actions.
        episode_seeds = np.atleast_1d(getattr(env.unwrapped, "_episode_seed", 0))
        for i in np.asarray(env_ids).tolist():
            episode_seed = int(episode_seeds[i]) if i < len(episode_seeds) else 0
            self._rngs[i] = np.random.default_rng([self.seed, episode_seed])
            self._state[i] = np.zeros(self.action_dim, dtype=np.float32)

    def act(self, env: Any, obs: dict[str, Any]) -> np.ndarray:
        n = len(self._state)
        out = np.zeros((n, self.action_dim), dtype=np.float32)
        for i in range(n):
            step = self._rngs[i].normal(0.0, 0.3, self.action_dim)
            self._state[i] = np.clip(0.8 * self._state[i] + step, -1.0, 1.0).astype(np.float32)
            out[i] = self.scale * self._state[i]
        return out

    def describe(self) -> dict[str, Any]:
        return {"type": "random", "name": self.name, "scale": self.scale, "seed": self.seed}


def expert_from_spec(spec: dict[str, Any]) -> RandomWalkExpert:
    return RandomWalkExpert(scale=float(spec.get("scale", 0.3)), seed=int(spec.get("seed", 0)))
