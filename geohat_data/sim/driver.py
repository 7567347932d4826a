"""DAgger's actor: a trained policy that drives a collection while the expert only labels.

In a DAgger collection (Ross et al. 2011) the env executes the policy's actions and the store
records, at every visited state, the action the expert would have taken there: the labels a
policy needs in the states its own mistakes lead to, which no expert demonstration visits.
Per episode the expert itself drives with probability `beta` (drawn from the episode's seed),
so beta = 1 is a plain expert collection and beta = 0 pure DAgger.

`PolicyDriver` holds the policy (a checkpoint from `geohat-data train`, with its EMA weights,
on the sim's device) and acts with the receding horizon and per-episode diffusion-noise seeds
of `geohat-data evaluate`; the collector decides, per env, whose action is executed.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

# Seed-stream tags: the actor draw and the policy's diffusion noise draw independent streams.
_ACTOR_STREAM = 0xDA
_NOISE_STREAM = 0xD1


def parse_driver(checkpoint: str | None, beta: float = 0.0) -> dict[str, Any] | None:
    """The RolloutSpec.driver entry of a DAgger collection (None without a checkpoint);
    ValueError unless 0 <= beta <= 1 or when the checkpoint file does not exist."""
    from pathlib import Path

    if checkpoint is None:
        return None
    if not 0.0 <= float(beta) <= 1.0:
        raise ValueError(f"--dagger-beta {beta}: the expert's share of episodes is in [0, 1]")
    path = Path(checkpoint)
    if not path.is_file():
        raise ValueError(f"--dagger-policy {path}: no such checkpoint file")
    return {"checkpoint": str(path.resolve()), "beta": float(beta)}


def episode_actor(seed: int, beta: float) -> str:
    """Who drives the episode of `seed`: "expert" with probability beta, else "policy"."""
    if beta >= 1.0:
        return "expert"
    if beta <= 0.0:
        return "policy"
    return (
        "expert" if np.random.default_rng([int(seed), _ACTOR_STREAM]).random() < beta else "policy"
    )


class PolicyDriver:
    """A checkpoint's policy acting in a collection's (batched) env: `start(env_ids, seeds)`
    at each reset, `act(obs, active)` -> (num_envs, A) raw actions, receding horizon."""

    def __init__(
        self, driver: Mapping[str, Any], spec: Any, num_envs: int, device: str = "cpu"
    ) -> None:
        import torch

        from geohat_data.training.checkpoint import load_policy

        self.beta = float(driver.get("beta", 0.0))
        self.policy = load_policy(driver["checkpoint"], device=device, use_ema=True)
        names = list(spec.cameras.values())
        missing = [c for c in self.policy.camera_names if c not in names]
        if missing:
            raise ValueError(
                f"--dagger-policy {driver['checkpoint']}: needs cameras {missing}; task "
                f"'{spec.task}' records {names}"
            )
        # The policy's state is built from its own state names, not the recorded state: a
        # policy trained with an extra as an auxiliary target only does not see it.
        try:
            converter = self.policy.make_converter(spec.cameras)
        except ValueError:  # state names outside the term convention: the recorded state's
            converter = self.policy.make_converter(
                spec.cameras,
                state_terms=list(spec.state_terms),
                privileged_extras=list(spec.privileged_extras),
            )
        self.policy.set_converter(converter)
        self.policy.reset(num_envs=num_envs)
        self.generator = torch.Generator(device=self.policy.device)

    def describe(self) -> dict[str, Any]:
        return {"checkpoint": str(self.policy.checkpoint_path), "beta": self.beta,
                "global_step": self.policy.global_step}  # fmt: skip

    def start(self, env_ids: Sequence[int], seeds: Sequence[int]) -> None:
        """Envs `env_ids` begin episodes of `seeds`: forget their queued actions; with one env
        the diffusion noise is re-seeded from the seed, as `evaluate` does."""
        self.policy.reset(env_ids=list(env_ids))
        if seeds:
            self.generator.manual_seed(int(seeds[0]) * 2 + _NOISE_STREAM)

    def act(self, obs: Any, active: Sequence[int]) -> np.ndarray:
        return self.policy.act(obs, generator=self.generator, active=list(active))
