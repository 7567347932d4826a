"""Named state/action dimensions, the arm/base action split and padding semantics.

An embodiment is data (`pipelines/embodiments/*.yaml`, schema `embodiment`) and travels with every
dataset in its root attributes, so a dataset, and a policy trained on it, knows what each number is.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from geohat_data.config import ConfigError, load_file, resolve_pipeline, validate_against


@dataclass(frozen=True)
class Embodiment:
    """What the state and action vectors of a dataset mean."""

    spec: dict[str, Any]

    def __post_init__(self) -> None:
        validate_against(self.spec, "embodiment", f"embodiment '{self.spec.get('name', '?')}'")
        arm, base = self.arm_dims, self.base_dims
        n = self.action_dim
        bad = [i for i in arm + base if i >= n]
        if bad or set(arm) & set(base) or sorted(arm + base) != list(range(n)):
            raise ConfigError(
                f"embodiment '{self.name}': action/subspaces arm {arm} and base {base} must split "
                f"the {n} action dims 0..{n - 1} into two disjoint sets"
            )

    @classmethod
    def load(cls, name_or_path: str | Path) -> Embodiment:
        """Load `pipelines/embodiments/<name>.yaml` or a file path."""
        path = resolve_pipeline("embodiments", name_or_path)
        return cls(load_file(path, "embodiment"))

    @property
    def name(self) -> str:
        return self.spec["name"]

    @property
    def control_hz(self) -> float:
        return float(self.spec["control_hz"])

    @property
    def state_names(self) -> list[str]:
        return list(self.spec["state"]["names"])

    @property
    def action_names(self) -> list[str]:
        return [d["name"] for d in self.spec["action"]["dims"]]

    @property
    def action_kinds(self) -> list[str]:
        """Per action dim: 'delta', 'velocity' or 'absolute'."""
        return [d["kind"] for d in self.spec["action"]["dims"]]

    @property
    def state_dim(self) -> int:
        return len(self.spec["state"]["names"])

    @property
    def action_dim(self) -> int:
        return len(self.spec["action"]["dims"])

    @property
    def arm_dims(self) -> list[int]:
        return list(self.spec["action"]["subspaces"]["arm"])

    @property
    def base_dims(self) -> list[int]:
        return list(self.spec["action"]["subspaces"]["base"])

    @property
    def hold_mask(self) -> np.ndarray:
        """(A,) bool: True where padding past an episode's end repeats the last action (absolute
        targets); False where it is zero (deltas and velocities mean 'no motion' at 0)."""
        return np.array([k == "absolute" for k in self.action_kinds], dtype=bool)

    def pad_actions(self, actions: np.ndarray, length: int) -> np.ndarray:
        """Extend raw (unnormalized) actions (T, A) to `length` steps with 'no motion'/'hold'."""
        t = actions.shape[0]
        if t >= length:
            return actions[:length]
        pad = np.zeros((length - t, actions.shape[1]), dtype=actions.dtype)
        if t > 0:
            pad[:, self.hold_mask] = actions[-1, self.hold_mask]
        return np.concatenate([actions, pad], axis=0)

    def with_state_names(self, names: list[str]) -> Embodiment:
        """The same embodiment describing a state of these dims (e.g. with privileged extras)."""
        if list(names) == self.state_names:
            return self
        return Embodiment({**self.spec, "state": {**self.spec["state"], "names": list(names)}})

    def to_attrs(self) -> dict[str, Any]:
        return dict(self.spec)
