"""The conversion options of an h5 recording (`pipelines/convert/*.yaml`, schema `h5_convert`):
defaults from a config, keyword overrides on top, validated."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from geohat_data.config import ConfigError, load_file, resolve_pipeline, validate_against

DEFAULT_CONFIG = "maniskill_h5"
OPTIONS_SCHEMA = "h5_convert"


@dataclass(frozen=True)
class H5ConvertOptions:
    """Validated conversion options (defaults: `pipelines/convert/maniskill_h5.yaml`)."""

    cameras: dict[str, str]
    state_terms: tuple[str, ...]
    privileged_extras: tuple[str, ...]
    truncate_at_success: bool
    keep_failed: bool
    clip_actions: bool
    zero_head_actions: bool
    head_action_dims: tuple[int, ...]
    image_size: tuple[int, int]
    embodiment: str

    def to_dict(self) -> dict[str, Any]:
        """The options as plain JSON values (stored in every episode's meta)."""
        return {
            "cameras": dict(self.cameras),
            "state_terms": list(self.state_terms),
            "privileged_extras": list(self.privileged_extras),
            "truncate_at_success": self.truncate_at_success,
            "keep_failed": self.keep_failed,
            "clip_actions": self.clip_actions,
            "zero_head_actions": self.zero_head_actions,
            "head_action_dims": list(self.head_action_dims),
            "image_size": list(self.image_size),
            "embodiment": self.embodiment,
        }


def load_options(config: str | Path | None = None, **overrides: Any) -> H5ConvertOptions:
    """Defaults from `config` (a name under `pipelines/convert/` or a path; default
    `maniskill_h5`) with keyword overrides on top. An override of None means "not given" (so a
    CLI can pass every flag); the merged result is validated again, so a misspelt override key
    or a wrong value is an error naming it."""
    path = resolve_pipeline("convert", config or DEFAULT_CONFIG)
    merged = dict(load_file(path, OPTIONS_SCHEMA))
    given = {k: v for k, v in overrides.items() if v is not None}
    for key in ("state_terms", "privileged_extras", "head_action_dims", "image_size"):
        if isinstance(given.get(key), tuple):
            given[key] = list(given[key])
    merged.update(given)
    validate_against(merged, OPTIONS_SCHEMA, f"{path} with overrides {sorted(given)}")
    names = list(merged["cameras"].values())
    if len(set(names)) != len(names):
        raise ConfigError(
            f"{path}: cameras maps two recorded cameras to one name: {merged['cameras']}"
        )
    return H5ConvertOptions(
        cameras=dict(merged["cameras"]),
        state_terms=tuple(merged["state_terms"]),
        privileged_extras=tuple(merged["privileged_extras"]),
        truncate_at_success=bool(merged["truncate_at_success"]),
        keep_failed=bool(merged["keep_failed"]),
        clip_actions=bool(merged["clip_actions"]),
        zero_head_actions=bool(merged["zero_head_actions"]),
        head_action_dims=tuple(int(d) for d in merged["head_action_dims"]),
        image_size=(int(merged["image_size"][0]), int(merged["image_size"][1])),
        embodiment=str(merged["embodiment"]),
    )
