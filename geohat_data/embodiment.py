"""Named state/action dimensions, the arm/base action split and padding semantics, and the state
vocabulary: which terms a recorded state is made of and the names they give.

An embodiment is data (`pipelines/embodiments/*.yaml`, schema `embodiment`) and travels with every
dataset in its root attributes, so a dataset, and a policy trained on it, knows what each number is.

A state vector is the concatenation of state terms (`qpos`, `qvel` from obs["agent"],
`tcp_pose_wrt_base` from obs["extra"]), each named by the embodiment's names with the term's
prefix, then privileged extras (obs["extra"][<extra>], or one DERIVED_EXTRAS computes from
another, named `<extra>_<i>`). `state_names` builds
the names from (terms, extras) and `state_composition` recovers (terms, extras) from the names.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from geohat_data.config import ConfigError, load_file, resolve_pipeline, validate_against
from geohat_data.pose import quat_yaw

# Embodiment state names of each state term (the naming convention of every embodiment file).
STATE_TERM_PREFIX = {"qpos": "qpos_", "qvel": "qvel_", "tcp_pose_wrt_base": "tcp_"}
# MS-HAB's obs["extra"] terms beyond the proprio (REFERENCE.md section 2) and their widths:
# object pose xyz + wxyz, goal position xyz, grasp flag; then the parts of the object pose that
# DERIVED_EXTRAS computes: its position, and its yaw as (cos 4 yaw, sin 4 yaw), the heading of a
# cube up to its 4-fold symmetry (what a camera can tell; the quaternion's yaw is not).
PRIVILEGED_EXTRA_DIMS = {
    "obj_pose_wrt_base": 7,
    "goal_pos_wrt_base": 3,
    "is_grasped": 1,
    "obj_pos_wrt_base": 3,
    "obj_yaw4_wrt_base": 2,
}


def _yaw4(pose: np.ndarray) -> np.ndarray:
    yaw = 4 * quat_yaw(pose[..., 3:7])
    return np.stack([np.cos(yaw), np.sin(yaw)], axis=-1).astype(np.float32)


# Extras made from another obs["extra"] term (name -> (source term, (..., D) -> (..., d))), so the
# envs' observations (and the flat "state" vector experts were trained on) stay as MS-HAB's.
DERIVED_EXTRAS: dict[str, tuple[str, Callable[[np.ndarray], np.ndarray]]] = {
    "obj_pos_wrt_base": ("obj_pose_wrt_base", lambda pose: pose[..., :3]),
    "obj_yaw4_wrt_base": ("obj_pose_wrt_base", _yaw4),
}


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

    def term_names(self, term: str) -> list[str]:
        """The state names of one state term (ValueError for an unknown term or one this
        embodiment has no names for)."""
        if term not in STATE_TERM_PREFIX:
            raise ValueError(f"unknown state term {term!r} (known: {sorted(STATE_TERM_PREFIX)})")
        prefix = STATE_TERM_PREFIX[term]
        names = [n for n in self.state_names if n.startswith(prefix)]
        if not names:
            raise ValueError(
                f"embodiment '{self.name}' has no state names starting with '{prefix}' for "
                f"state term '{term}'"
            )
        return names

    def with_state_terms(self, terms: Sequence[str], extras: Sequence[str] = ()) -> Embodiment:
        """The embodiment describing the state made of `terms` then `extras`."""
        return self.with_state_names(state_names(self, terms, extras))

    def to_attrs(self) -> dict[str, Any]:
        return dict(self.spec)


def state_names(
    embodiment: Embodiment,
    terms: Sequence[str],
    extras: Sequence[str] = (),
    *,
    extra_dims: Mapping[str, int] | None = None,
) -> list[str]:
    """The names of a state made of `terms` (the embodiment's names of each) then the privileged
    `extras` (`<extra>_<i>`), each of the width `extra_dims` gives (default
    PRIVILEGED_EXTRA_DIMS; a recording may hold other obs/extra terms). ValueError names an
    unknown term or extra."""
    dims = PRIVILEGED_EXTRA_DIMS if extra_dims is None else extra_dims
    names: list[str] = []
    for term in terms:
        names += embodiment.term_names(term)
    for extra in extras:
        if extra not in dims:
            raise ValueError(f"unknown privileged extra {extra!r} (known: {sorted(dims)})")
        names += [f"{extra}_{i}" for i in range(int(dims[extra]))]
    return names


def state_composition(names: Sequence[str]) -> tuple[list[str], list[str]]:
    """(terms, extras) whose concatenation gives a state with these names, the inverse of
    `state_names`: `qpos_*`, `qvel_*`, `tcp_*` runs, then `<extra>_<i>` runs. ValueError for
    names outside that convention."""
    terms: list[str] = []
    extras: list[str] = []
    prefix_to_term = {prefix: term for term, prefix in STATE_TERM_PREFIX.items()}
    i = 0
    names = list(names)
    while i < len(names):
        name = names[i]
        extra = next((e for e in PRIVILEGED_EXTRA_DIMS if name == f"{e}_0"), None)
        if extra is not None:
            n = PRIVILEGED_EXTRA_DIMS[extra]
            expected = [f"{extra}_{k}" for k in range(n)]
            if names[i : i + n] != expected:
                raise ValueError(f"state names {names[i : i + n]} are not {expected}")
            extras.append(extra)
            i += n
            continue
        term = next((t for p, t in prefix_to_term.items() if name.startswith(p)), None)
        if term is None or extras:
            raise ValueError(
                f"state name {name!r} (dim {i}) follows no known state term "
                f"({sorted(STATE_TERM_PREFIX)}) or comes after a privileged extra; pass "
                "state_terms / privileged_extras explicitly"
            )
        if term in terms:
            raise ValueError(f"state term {term!r} appears twice (dim {i}, {name!r})")
        terms.append(term)
        prefix = STATE_TERM_PREFIX[term]
        while i < len(names) and names[i].startswith(prefix):
            i += 1
    return terms, extras
