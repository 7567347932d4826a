"""Load declarative files (YAML/JSON) and validate them against a JSON Schema from `schemas/`.

Errors name the file and the key at fault, so a user editing a task or topic map sees exactly
what to fix.
"""

from __future__ import annotations

import copy
import json
from collections.abc import Mapping
from functools import cache, lru_cache
from pathlib import Path
from typing import Any

import jsonschema
import yaml
from referencing import Registry, Resource

from geohat_data.resources import pipelines_dir, schemas_dir


class ConfigError(ValueError):
    """A declarative file is missing, unparsable or does not match its schema."""


@cache
def load_schema(name: str) -> dict[str, Any]:
    """Load `schemas/<name>.schema.json`."""
    path = schemas_dir() / f"{name}.schema.json"
    with open(path) as f:
        return json.load(f)


def key_path(error: jsonschema.ValidationError) -> str:
    """The failing key as a/b/0/c."""
    parts = [str(p) for p in error.absolute_path]
    return "/".join(parts) if parts else "(top level)"


@lru_cache(maxsize=1)
def _registry() -> Registry:
    """All schemas by their $id, so one schema can $ref another (dataset -> embodiment)."""
    resources = []
    for path in sorted(schemas_dir().glob("*.schema.json")):
        with open(path) as f:
            schema = json.load(f)
        resources.append((schema["$id"], Resource.from_contents(schema)))
    return Registry().with_resources(resources)


def schema_errors(instance: Any, schema_name: str) -> list[jsonschema.ValidationError]:
    """All validation errors of `instance` against `schemas/<schema_name>.schema.json`."""
    validator = jsonschema.Draft202012Validator(load_schema(schema_name), registry=_registry())
    return sorted(validator.iter_errors(instance), key=lambda e: list(e.absolute_path))


def validate_against(instance: Any, schema_name: str, source: str) -> None:
    """Raise ConfigError naming `source` and the first failing key if `instance` is invalid."""
    errors = schema_errors(instance, schema_name)
    if errors:
        lines = [f"{source}: does not match schema '{schema_name}':"]
        for err in errors[:10]:
            lines.append(f"  at {key_path(err)}: {err.message}")
        if len(errors) > 10:
            lines.append(f"  ... and {len(errors) - 10} more")
        raise ConfigError("\n".join(lines))


def load_file(path: str | Path, schema_name: str | None = None) -> dict[str, Any]:
    """Read a YAML or JSON file and validate it against `schemas/<schema_name>.schema.json`."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such file")
    try:
        with open(path) as f:
            data = json.load(f) if path.suffix == ".json" else yaml.safe_load(f)
    except (yaml.YAMLError, json.JSONDecodeError) as exc:
        raise ConfigError(f"{path}: cannot parse: {exc}") from exc
    if schema_name is not None:
        validate_against(data, schema_name, str(path))
    return data


def resolve_pipeline(kind: str, name_or_path: str | Path) -> Path:
    """A file under `pipelines/<kind>/` by bare name (`fetch_mshab`), or a path as given."""
    candidate = Path(name_or_path)
    if candidate.suffix in (".yaml", ".yml", ".json") or candidate.exists():
        return candidate
    folder = pipelines_dir() / kind
    for suffix in (".yaml", ".yml", ".json"):
        path = folder / f"{name_or_path}{suffix}"
        if path.is_file():
            return path
    known = sorted(p.stem for p in folder.glob("*.y*ml")) if folder.is_dir() else []
    raise ConfigError(f"no {kind} definition named '{name_or_path}' in {folder} (known: {known})")


def deep_merge(base: Mapping[str, Any], override: Mapping[str, Any]) -> dict[str, Any]:
    """`base` with `override` on top: mappings merge recursively, anything else is replaced.
    Neither input is modified; the result shares no mutable objects with them."""
    out: dict[str, Any] = copy.deepcopy(dict(base))
    for key, value in override.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def load_with_base(kind: str, path: str | Path, chain: tuple[Path, ...] = ()) -> dict[str, Any]:
    """The raw mapping of one file of `pipelines/<kind>/`; a file naming a `base` (another file of
    that folder by name, or a path) is that file's raw mapping with its own keys merged on top,
    so a variant states only what it changes. Not schema-checked: the caller validates the
    merged result. Errors name the file at fault, and a base chain that loops is refused."""
    path = Path(path)
    data = load_file(path, None)
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping, got {type(data).__name__}")
    if "base" not in data:
        return data
    base_name = data.pop("base")
    if not isinstance(base_name, str) or not base_name:
        raise ConfigError(
            f"{path}: base must be the name or path of a {kind} file, got {base_name!r}"
        )
    try:
        base_path = resolve_pipeline(kind, base_name)
    except ConfigError as exc:
        raise ConfigError(f"{path}: base: {exc}") from exc
    seen = (*chain, path.resolve())
    if base_path.resolve() in seen:
        names = " -> ".join(str(p) for p in (*seen, base_path.resolve()))
        raise ConfigError(f"{path}: its base chain loops: {names}")
    return deep_merge(load_with_base(kind, base_path, seen), data)
