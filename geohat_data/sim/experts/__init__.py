"""Experts: a batch of raw env observations in, a batch of 13-dim actions out."""

from __future__ import annotations

from importlib import import_module
from typing import Any

from geohat_data.sim.experts.base import Expert

# expert type (as declared in pipelines/tasks) -> "module:factory"; each factory takes the
# expert spec dict and returns an Expert. Imported lazily: torch/SB3 load only when used.
EXPERT_FACTORIES = {
    "scripted": "geohat_data.sim.experts.scripted:make_scripted_expert",
    "mshab_ppo": "geohat_data.sim.experts.mshab:expert_from_spec",
    "mshab_sac": "geohat_data.sim.experts.mshab:expert_from_spec",
    "sb3_ppo": "geohat_data.sim.experts.sb3:expert_from_spec",
    "sb3_sac": "geohat_data.sim.experts.sb3:expert_from_spec",
    "random": "geohat_data.sim.experts.random_walk:expert_from_spec",
}


def make_expert(spec: dict[str, Any], *, device: str | None = None) -> Expert:
    """Build the expert a task declares (`spec["type"]` picks the factory). `device` (the sim's,
    e.g. "cuda:0" for the GPU sim) is where networks run; factories without one ignore it."""
    kind = spec.get("type")
    if kind not in EXPERT_FACTORIES:
        raise ValueError(f"unknown expert type '{kind}' (known: {sorted(EXPERT_FACTORIES)})")
    module, _, func = EXPERT_FACTORIES[kind].partition(":")
    if device is not None and "device" not in spec:
        spec = {**spec, "device": device}
    return getattr(import_module(module), func)(spec)


def parse_expert_settings(items: list[str]) -> dict[str, Any]:
    """Expert spec overrides from command-line 'KEY=V[,V...]' items (values read as YAML; a
    comma makes a list), e.g. ["base_controller=polar", "standoff_noise=0.02,0.02,0.0"]."""
    import yaml

    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"expert setting '{item}' is not KEY=VALUE")
        values = [yaml.safe_load(v) for v in value.split(",")]
        out[key] = values if len(values) > 1 else values[0]
    return out
