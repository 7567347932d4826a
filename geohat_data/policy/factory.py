"""The one seam between a run's description and a policy object: `make_policy(meta)` builds the
policy class a run names (`meta.policy`, "geohat" for every run so far), the way LeRobot's
policies/factory.py does; a second policy registers here and nowhere else."""

from __future__ import annotations

import logging
from typing import Any

from geohat_data.config import ConfigError


def _make_geohat(meta: Any, load_pretrained: bool) -> Any:
    from geohat_data.policy.geohat import GeoHATPolicy

    args = (meta.model, meta.state_dim, meta.arm_dim, meta.base_dim)
    kwargs = {
        "camera_names": tuple(meta.camera_names),
        "horizon": meta.horizon,
        "aux_dim": meta.aux_dim,
    }
    if load_pretrained:
        return GeoHATPolicy(*args, **kwargs, load_pretrained=True)
    # Restoring: the state dict holds the backbone, so the policy's "no weights given" warning
    # would be misleading.
    policy_logger = logging.getLogger("geohat_data.policy.geohat")
    level = policy_logger.level
    policy_logger.setLevel(logging.ERROR)
    try:
        return GeoHATPolicy(*args, **kwargs, load_pretrained=False)
    finally:
        policy_logger.setLevel(level)


POLICIES = {"geohat": _make_geohat}


def make_policy(meta: Any, load_pretrained: bool = False) -> Any:
    """The policy a `training.meta.RunMeta` describes. `load_pretrained` also loads the model
    config's backbone weights file (a fresh run); else the weights stay random until a state
    dict is loaded (a checkpoint)."""
    if meta.policy not in POLICIES:
        raise ConfigError(f"unknown policy {meta.policy!r} (known: {sorted(POLICIES)})")
    return POLICIES[meta.policy](meta, load_pretrained)
