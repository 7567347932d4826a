"""Task definitions: what to collect, in which env, with which expert, kept as data.

Every task is declared in a YAML file under `pipelines/tasks/` (or in a folder named on
`$GEOHAT_TASKS_PATH`, `os.pathsep`-separated) and validated against `schemas/task.schema.json`.
Adding a task is adding a file or an entry, never code.

A file is either a task family or a single task:

- family: `family`, optional `inherit` (another family whose `defaults` / `subtask_defaults` this
  one starts from), `defaults`, `subtask_defaults` (per subtask: pick, place, open, close),
  `tasks` (entries) and `pools` (pooled sets of task names, e.g. the paper's Pick All). Every entry
  is `defaults`, then `subtask_defaults[<entry's subtask>]`, then the entry itself, merged key by
  key (mappings merge recursively, everything else is replaced); the merged entry must be a
  complete task.
- single task: a mapping with `name` (and every other required key) and no `tasks`; its family
  defaults to the file's stem. A mapping with `pool` is a single pool.

Errors name the file and the key, e.g. `pipelines/tasks/mshab_set_table.yaml: tasks/pick_apple:
does not match schema 'task': at expert/type: ...`.

Path patterns (`mshab.task_plan`, `mshab.spawn_data`, `expert.checkpoint`, `expert.config`) use
`{asset_dir}` (ManiSkill's asset folder: `$MS_ASSET_DIR/data`, default `~/.maniskill/data`),
`{checkpoint_root}` (`$GEOHAT_MSHAB_CHECKPOINTS`, else MS-HAB's own choice: `{asset_dir}/
mshab_checkpoints`, then `./mshab_checkpoints`), `{name}`, `{subtask}`, `{target}` and, for MS-HAB
tasks, `{task}` and `{split}`; `resolve_paths` fills them in.
"""

from __future__ import annotations

import copy
import difflib
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import jsonschema
from referencing import Registry, Resource

from geohat_data.config import (
    ConfigError,
    deep_merge,
    key_path,
    load_file,
    load_schema,
    validate_against,
)
from geohat_data.embodiment import Embodiment, state_names
from geohat_data.resources import pipelines_dir

SCHEMA = "task"
TASKS_PATH_ENV = "GEOHAT_TASKS_PATH"
ASSET_DIR_ENV = "MS_ASSET_DIR"
CHECKPOINTS_ENV = "GEOHAT_MSHAB_CHECKPOINTS"
TASK_FILE_SUFFIXES = (".yaml", ".yml", ".json")

_COMMON_PLACEHOLDERS = ("asset_dir", "checkpoint_root", "name", "subtask", "target")
_MSHAB_PLACEHOLDERS = ("task", "split")
_PATTERN_KEYS = (
    ("mshab", "task_plan"),
    ("mshab", "spawn_data"),
    ("expert", "checkpoint"),
    ("expert", "config"),
)


# --------------------------------------------------------------------------------- helpers
def _repo_relative(path: Path) -> str:
    """`path` relative to the repository (or installed package) root when inside it."""
    root = pipelines_dir().parent
    try:
        return str(path.resolve().relative_to(root.resolve()))
    except ValueError:
        return str(path)


def _did_you_mean(name: str, known: Iterable[str]) -> str:
    close = difflib.get_close_matches(name, list(known), n=3, cutoff=0.6)
    return f" (did you mean {', '.join(repr(c) for c in close)}?)" if close else ""


def _validate_def(instance: Any, definition: str, source: str) -> None:
    """Validate against `$defs/<definition>` of the task schema; ConfigError names `source`
    and the failing key, in the same form as `config.validate_against`."""
    schema = load_schema(SCHEMA)
    registry = Registry().with_resource(schema["$id"], Resource.from_contents(schema))
    ref = {"$ref": f"{schema['$id']}#/$defs/{definition}"}
    validator = jsonschema.Draft202012Validator(ref, registry=registry)
    errors = sorted(validator.iter_errors(instance), key=lambda e: list(e.absolute_path))
    if errors:
        lines = [f"{source}: does not match schema '{SCHEMA}' ($defs/{definition}):"]
        lines += [f"  at {key_path(err)}: {err.message}" for err in errors[:10]]
        if len(errors) > 10:
            lines.append(f"  ... and {len(errors) - 10} more")
        raise ConfigError("\n".join(lines))


# ------------------------------------------------------------------------------- the specs
@dataclass(frozen=True)
class TaskSpec:
    """One validated task (its file's defaults merged in). `spec` is the merged mapping as in
    the YAML; use the accessors, or `to_dict()` for a copy (e.g. for episode metadata)."""

    spec: dict[str, Any]
    source: str = "<dict>"
    state_names: tuple[str, ...] = field(default=(), compare=False)

    @classmethod
    def from_dict(cls, spec: Mapping[str, Any], source: str = "<dict>") -> TaskSpec:
        """Validate a complete task mapping (schema, path placeholders, embodiment, state
        terms) and wrap it. Errors start with `<source>: tasks/<name>`."""
        spec = copy.deepcopy(dict(spec))
        where = f"{source}: tasks/{spec.get('name', '?')}"
        validate_against(spec, SCHEMA, where)
        if "pool" in spec:
            raise ConfigError(f"{where}: is a pool, not a task")
        _check_patterns(spec, where)
        names = _state_names(spec, where)
        return cls(spec=spec, source=source, state_names=names)

    def replace(self, **changes: Any) -> TaskSpec:
        """A new task with `changes` merged on top (mappings merge), validated again, e.g.
        `task.replace(trajectories=10)` for a CLI's `--episodes`. An `expert` whose `type`
        differs from the task's replaces the expert entry whole: another kind of expert shares
        none of the old one's keys."""
        base = copy.deepcopy(self.spec)
        new_expert = changes.get("expert")
        if isinstance(new_expert, Mapping) and new_expert.get("type") not in (
            None,
            base.get("expert", {}).get("type"),
        ):
            base.pop("expert", None)
        return TaskSpec.from_dict(deep_merge(base, changes), self.source)

    def with_split(self, split: str | None) -> TaskSpec:
        """The task on MS-HAB's `split` task plans ('train' / 'val'); itself for None. Built-in
        tasks have no splits (ValueError)."""
        if split is None:
            return self
        if self.kind != "mshab":
            raise ValueError(f"--split applies to MS-HAB tasks; '{self.name}' is {self.kind}")
        return self.replace(mshab={"split": split})

    def to_dict(self) -> dict[str, Any]:
        """A deep copy of the merged task (JSON-serializable)."""
        return copy.deepcopy(self.spec)

    # -- identity
    @property
    def name(self) -> str:
        return self.spec["name"]

    @property
    def kind(self) -> str:
        """'mshab' or 'builtin'."""
        return self.spec["kind"]

    @property
    def family(self) -> str:
        return self.spec["family"]

    @property
    def description(self) -> str:
        return self.spec.get("description", "")

    # -- env
    @property
    def env_id(self) -> str:
        return self.spec["env_id"]

    @property
    def env_module(self) -> str:
        """The module whose import registers `env_id`."""
        return self.spec["env_module"]

    @property
    def env_kwargs(self) -> dict[str, Any]:
        """gym.make keyword arguments (a copy) without num_envs / max_episode_steps."""
        return copy.deepcopy(self.spec.get("env_kwargs", {}))

    @property
    def sim_backend(self) -> str:
        return self.spec.get("env_kwargs", {}).get("sim_backend", "auto")

    @property
    def subtask(self) -> str:
        """'pick', 'place', 'open' or 'close'."""
        return self.spec["subtask"]

    @property
    def target(self) -> str:
        return self.spec["target"]

    @property
    def mshab(self) -> dict[str, Any] | None:
        """The MS-HAB section (a copy), None for built-in tasks."""
        section = self.spec.get("mshab")
        return copy.deepcopy(section) if section is not None else None

    @property
    def mshab_task(self) -> str | None:
        """MS-HAB long-horizon task (scene): set_table, tidy_house or prepare_groceries."""
        return self.spec["mshab"]["task"] if "mshab" in self.spec else None

    @property
    def split(self) -> str | None:
        return self.spec["mshab"]["split"] if "mshab" in self.spec else None

    @property
    def wrappers(self) -> dict[str, Any]:
        """MS-HAB wrapper settings (frame_stack, cat_state, ...); {} for built-in tasks."""
        return copy.deepcopy(self.spec.get("mshab", {}).get("wrappers", {}))

    # -- expert and filter
    @property
    def expert(self) -> dict[str, Any]:
        return copy.deepcopy(self.spec["expert"])

    @property
    def expert_type(self) -> str:
        """mshab_ppo, mshab_sac, sb3_ppo, sb3_sac or scripted."""
        return self.spec["expert"]["type"]

    @property
    def episode_filter(self) -> dict[str, Any]:
        return copy.deepcopy(self.spec["episode_filter"])

    # -- amounts
    @property
    def trajectories(self) -> int:
        return int(self.spec["trajectories"])

    @property
    def max_steps(self) -> int:
        return int(self.spec["max_steps"])

    @property
    def truncate_at_success(self) -> bool:
        return bool(self.spec["truncate_at_success"])

    @property
    def seed(self) -> int:
        return int(self.spec.get("seed", 0))

    def num_envs(self, backend: str | None = None) -> int:
        """Parallel envs for `backend` (any ManiSkill name; default: the task's sim_backend)."""
        from geohat_data.sim.runtime import env_count

        try:
            return env_count(self.spec["num_envs"], backend or self.sim_backend)
        except ValueError as exc:
            raise ConfigError(f"{self.source}: tasks/{self.name}: {exc}") from None

    # -- what is recorded
    @property
    def state_terms(self) -> tuple[str, ...]:
        return tuple(self.spec["state"]["terms"])

    @property
    def privileged_extras(self) -> tuple[str, ...]:
        return tuple(self.spec["state"]["privileged_extras"])

    @property
    def state_dim(self) -> int:
        return len(self.state_names)

    @property
    def cameras(self) -> dict[str, str]:
        """Env camera uid -> dataset camera name ('head' / 'wrist')."""
        return dict(self.spec["cameras"])

    @property
    def zero_head_actions(self) -> bool:
        return bool(self.spec["zero_head_actions"])

    @property
    def embodiment(self) -> str:
        return self.spec["embodiment"]


@dataclass(frozen=True)
class TaskPool:
    """A pooled set of tasks (collected one by one, trained on together)."""

    name: str
    members: tuple[str, ...]
    description: str = ""
    family: str = ""
    source: str = "<dict>"


@dataclass(frozen=True)
class TaskCatalog:
    """Every declared task and pool, by name."""

    tasks: dict[str, TaskSpec]
    pools: dict[str, TaskPool]

    def get(self, name: str) -> TaskSpec:
        """The task `name`; an error with close names (or the hint that it is a pool)."""
        if name in self.tasks:
            return self.tasks[name]
        if name in self.pools:
            pool = self.pools[name]
            raise ConfigError(
                f"'{name}' is a pool of {len(pool.members)} tasks ({pool.source}), not a task; "
                f"expand it (expand_tasks) or pick one of: {', '.join(pool.members)}"
            )
        raise ConfigError(
            f"no task named '{name}'{_did_you_mean(name, [*self.tasks, *self.pools])}; "
            f"`geohat-data tasks` lists the {len(self.tasks)} tasks and {len(self.pools)} pools"
        )

    def expand(self, name: str) -> list[TaskSpec]:
        """[task] for a task name, the member tasks (in order) for a pool name."""
        if name in self.pools:
            return [self.tasks[m] for m in self.pools[name].members]
        return [self.get(name)]


# ----------------------------------------------------------------------------- validation
def _placeholders(spec: Mapping[str, Any]) -> tuple[str, ...]:
    extra = _MSHAB_PLACEHOLDERS if spec.get("kind") == "mshab" else ()
    return _COMMON_PLACEHOLDERS + extra


def _check_patterns(spec: Mapping[str, Any], where: str) -> None:
    """Every path pattern may use only the placeholders its kind provides."""
    known = _placeholders(spec)
    dummy = dict.fromkeys(known, "x")
    for section, key in _PATTERN_KEYS:
        pattern = spec.get(section, {}).get(key)
        if pattern is None:
            continue
        try:
            pattern.format(**dummy)
        except KeyError as exc:
            raise ConfigError(
                f"{where}: at {section}/{key}: unknown placeholder {{{exc.args[0]}}} in "
                f"'{pattern}' (known for kind '{spec.get('kind')}': "
                f"{', '.join('{' + k + '}' for k in known)})"
            ) from None
        except (ValueError, IndexError) as exc:
            raise ConfigError(
                f"{where}: at {section}/{key}: bad pattern '{pattern}': {exc}"
            ) from None


@lru_cache(maxsize=32)
def _embodiment(name: str) -> Embodiment:
    return Embodiment.load(name)


def _state_names(spec: Mapping[str, Any], where: str) -> tuple[str, ...]:
    """Names of the state vector: the embodiment's names of each term, then `<extra>_<i>`."""
    try:
        embodiment = _embodiment(spec["embodiment"])
    except ConfigError as exc:
        raise ConfigError(f"{where}: at embodiment: {exc}") from None
    try:
        return tuple(
            state_names(embodiment, spec["state"]["terms"], spec["state"]["privileged_extras"])
        )
    except ValueError as exc:
        raise ConfigError(f"{where}: at state/terms: {exc}") from None


# -------------------------------------------------------------------------------- loading
def task_dirs(extra_dirs: Sequence[str | Path] = ()) -> list[Path]:
    """Folders searched for task files: `pipelines/tasks`, then `extra_dirs`, then the
    folders on `$GEOHAT_TASKS_PATH`. A named folder that does not exist is an error."""
    dirs: list[Path] = [pipelines_dir() / "tasks"]
    named: list[tuple[Path, str]] = [(Path(d), "extra_dirs") for d in extra_dirs]
    env = os.environ.get(TASKS_PATH_ENV, "")
    named += [(Path(p), f"${TASKS_PATH_ENV}") for p in env.split(os.pathsep) if p.strip()]
    for path, origin in named:
        path = path.expanduser()
        if not path.is_dir():
            raise ConfigError(f"{origin} names '{path}', which is not a folder")
        dirs.append(path)
    unique: list[Path] = []
    for d in dirs:
        if all(d.resolve() != u.resolve() for u in unique):
            unique.append(d)
    return unique


@dataclass
class _Family:
    name: str
    path: Path
    source: str
    raw: dict[str, Any]


def _read_files(dirs: Sequence[Path]) -> tuple[list[_Family], list[tuple[str, dict[str, Any]]]]:
    """Family files and single-entry files ((source, mapping)) of all folders."""
    families: list[_Family] = []
    singles: list[tuple[str, dict[str, Any]]] = []
    for folder in dirs:
        for path in sorted(p for p in folder.iterdir() if p.suffix in TASK_FILE_SUFFIXES):
            source = _repo_relative(path)
            raw = load_file(path)
            if not isinstance(raw, dict):
                raise ConfigError(
                    f"{source}: a task file must be a mapping, not {type(raw).__name__}"
                )
            if "name" in raw and not {"tasks", "pools", "defaults", "subtask_defaults"} & set(raw):
                raw.setdefault("family", path.stem)
                singles.append((source, raw))
                continue
            _validate_def(raw, "file", source)
            families.append(_Family(raw["family"], path, source, raw))
    return families, singles


def _effective_defaults(
    family: _Family, by_name: Mapping[str, _Family], chain: tuple[str, ...] = ()
) -> tuple[dict[str, Any], dict[str, dict[str, Any]]]:
    """(defaults, subtask_defaults) of `family` with its `inherit` chain applied."""
    if family.name in chain:
        cycle = " -> ".join([*chain, family.name])
        raise ConfigError(f"{family.source}: at inherit: cycle {cycle}")
    defaults: dict[str, Any] = {}
    per_subtask: dict[str, dict[str, Any]] = {}
    parent_name = family.raw.get("inherit")
    if parent_name is not None:
        if parent_name not in by_name:
            raise ConfigError(
                f"{family.source}: at inherit: no task family '{parent_name}'"
                f"{_did_you_mean(parent_name, by_name)} (known: {sorted(by_name)})"
            )
        defaults, per_subtask = _effective_defaults(
            by_name[parent_name], by_name, (*chain, family.name)
        )
    defaults = deep_merge(defaults, family.raw.get("defaults", {}))
    for subtask, values in family.raw.get("subtask_defaults", {}).items():
        per_subtask[subtask] = deep_merge(per_subtask.get(subtask, {}), values)
    return defaults, per_subtask


def load_catalog(extra_dirs: Sequence[str | Path] = ()) -> TaskCatalog:
    """Load, merge and validate every task and pool (see the module docstring).

    Raises ConfigError naming the file and key for a malformed file or entry, a name declared
    twice (both files named), an unknown `inherit`, or a pool naming an unknown task or mixing
    state compositions."""
    families, singles = _read_files(task_dirs(extra_dirs))
    by_name: dict[str, _Family] = {}
    for fam in families:
        if fam.name in by_name:
            raise ConfigError(
                f"task family '{fam.name}' is declared twice: {by_name[fam.name].source} and "
                f"{fam.source}"
            )
        by_name[fam.name] = fam

    declared: dict[str, str] = {}  # name -> source, for duplicate detection across kinds

    def claim(name: str, where: str) -> None:
        if name in declared:
            raise ConfigError(f"'{name}' is declared twice: {declared[name]} and {where}")
        declared[name] = where

    tasks: dict[str, TaskSpec] = {}
    raw_pools: list[tuple[str, str, dict[str, Any]]] = []  # (source, where, pool)
    for fam in families:
        defaults, per_subtask = _effective_defaults(fam, by_name)
        for entry in fam.raw.get("tasks", []):
            subtask = entry.get("subtask", defaults.get("subtask"))
            merged = deep_merge(defaults, per_subtask.get(subtask, {}))
            merged = deep_merge(merged, entry)
            merged.setdefault("family", fam.name)
            claim(entry["name"], f"{fam.source}: tasks/{entry['name']}")
            tasks[entry["name"]] = TaskSpec.from_dict(merged, fam.source)
        for pool in fam.raw.get("pools", []):
            entry = {"family": fam.name, **pool}
            raw_pools.append((fam.source, f"{fam.source}: pools/{pool['name']}", entry))
    for source, raw in singles:
        if "pool" in raw:
            raw_pools.append((source, f"{source}: pools/{raw['name']}", raw))
            continue
        claim(raw["name"], f"{source}: tasks/{raw['name']}")
        tasks[raw["name"]] = TaskSpec.from_dict(raw, source)

    pools: dict[str, TaskPool] = {}
    for source, where, raw in raw_pools:
        validate_against(raw, SCHEMA, where)
        claim(raw["name"], where)
        members = tuple(raw["pool"])
        for i, member in enumerate(members):
            if member not in tasks:
                hint = " (pools cannot contain pools)" if member in declared else ""
                raise ConfigError(
                    f"{where}: at pool/{i}: no task named '{member}'"
                    f"{_did_you_mean(member, tasks)}{hint}"
                )
        first = tasks[members[0]]
        for member in members[1:]:
            task = tasks[member]
            for what, a, b in (
                ("state", first.state_names, task.state_names),
                ("embodiment", first.embodiment, task.embodiment),
                ("cameras", first.cameras, task.cameras),
            ):
                if a != b:
                    raise ConfigError(
                        f"{where}: '{member}' and '{first.name}' differ in {what}; a pool is "
                        "trained as one dataset, so its tasks must record the same vectors"
                    )
        pools[raw["name"]] = TaskPool(
            name=raw["name"],
            members=members,
            description=raw.get("description", ""),
            family=raw.get("family", ""),
            source=source,
        )
    return TaskCatalog(tasks=tasks, pools=pools)


def load_tasks(extra_dirs: Sequence[str | Path] = ()) -> dict[str, TaskSpec]:
    """Every declared task by name (pools: `load_pools`)."""
    return load_catalog(extra_dirs).tasks


def load_pools(extra_dirs: Sequence[str | Path] = ()) -> dict[str, TaskPool]:
    """Every declared pool by name."""
    return load_catalog(extra_dirs).pools


def get_task(name: str, extra_dirs: Sequence[str | Path] = ()) -> TaskSpec:
    """The task `name`; ConfigError with close names if there is none."""
    return load_catalog(extra_dirs).get(name)


def expand_tasks(name: str, extra_dirs: Sequence[str | Path] = ()) -> list[TaskSpec]:
    """The tasks a task or pool name stands for."""
    return load_catalog(extra_dirs).expand(name)


# -------------------------------------------------------------------------------- listing
def _expert_label(task: TaskSpec) -> str:
    expert = task.spec["expert"]
    return f"scripted:{expert['name']}" if expert["type"] == "scripted" else expert["type"]


def format_task_table(
    tasks: Mapping[str, TaskSpec] | Iterable[TaskSpec],
    pools: Mapping[str, TaskPool] | Iterable[TaskPool] = (),
) -> str:
    """The `geohat-data tasks` listing: one row per task (name, kind, env id, target, expert,
    trajectories, state dims), then one per pool (its members' summary)."""
    task_list = list(tasks.values()) if isinstance(tasks, Mapping) else list(tasks)
    pool_list = list(pools.values()) if isinstance(pools, Mapping) else list(pools)
    by_name = {t.name: t for t in task_list}
    header = ("name", "kind", "env id", "target", "expert", "trajectories", "state")
    rows = [
        (
            t.name,
            t.kind,
            t.env_id,
            t.target,
            _expert_label(t),
            str(t.trajectories),
            str(t.state_dim),
        )
        for t in task_list
    ]
    for p in pool_list:
        members = [by_name[m] for m in p.members if m in by_name]
        kinds = sorted({m.kind for m in members}) or ["?"]
        envs = sorted({m.env_id for m in members}) or ["?"]
        experts = sorted({_expert_label(m) for m in members}) or ["?"]
        dims = sorted({m.state_dim for m in members})
        rows.append(
            (
                p.name,
                "pool:" + "/".join(kinds),
                "/".join(envs),
                f"{len(p.members)} tasks",
                "/".join(experts),
                str(sum(m.trajectories for m in members)),
                "/".join(str(d) for d in dims) or "?",
            )
        )
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    right = {5, 6}

    def line(row: Sequence[str]) -> str:
        cells = [
            cell.rjust(w) if i in right else cell.ljust(w)
            for i, (cell, w) in enumerate(zip(row, widths, strict=True))
        ]
        return "  ".join(cells).rstrip()

    out = [line(header), line(["-" * w for w in widths])]
    out += [line(r) for r in rows]
    out.append(f"{len(task_list)} tasks, {len(pool_list)} pools")
    return "\n".join(out)


# ---------------------------------------------------------------------------------- paths
def default_asset_dir() -> Path:
    """ManiSkill's asset folder, as `mani_skill.ASSET_DIR` computes it: `$MS_ASSET_DIR/data`,
    default `~/.maniskill/data`."""
    root = os.environ.get(ASSET_DIR_ENV) or os.path.join(os.path.expanduser("~"), ".maniskill")
    return Path(root).expanduser() / "data"


def default_checkpoint_root(asset_dir: str | Path | None = None) -> Path:
    """`$GEOHAT_MSHAB_CHECKPOINTS`; else where MS-HAB's own scripts look: `{asset_dir}/
    mshab_checkpoints` if it exists, else `./mshab_checkpoints` if that exists, else the first."""
    env = os.environ.get(CHECKPOINTS_ENV)
    if env:
        return Path(env).expanduser()
    asset_dir = Path(asset_dir).expanduser() if asset_dir is not None else default_asset_dir()
    in_assets = asset_dir / "mshab_checkpoints"
    if not in_assets.is_dir() and Path("mshab_checkpoints").is_dir():
        return Path("mshab_checkpoints").resolve()
    return in_assets


@dataclass(frozen=True)
class TaskPaths:
    """A task's path patterns filled in (None where the task has no such file)."""

    asset_dir: Path
    checkpoint_root: Path
    task_plan: Path | None
    spawn_data: Path | None
    checkpoint: Path | None
    checkpoint_config: Path | None


def resolve_paths(
    task: TaskSpec,
    *,
    asset_dir: str | Path | None = None,
    checkpoint_root: str | Path | None = None,
) -> TaskPaths:
    """Fill the task's path patterns. `asset_dir` defaults to `default_asset_dir()`,
    `checkpoint_root` (e.g. a CLI's `--checkpoints`) to `default_checkpoint_root(asset_dir)`.
    Nothing is checked or created here (see `mshab_env.check_mshab_requirements`)."""
    assets = Path(asset_dir).expanduser() if asset_dir is not None else default_asset_dir()
    ckpts = (
        Path(checkpoint_root).expanduser()
        if checkpoint_root is not None
        else default_checkpoint_root(assets)
    )
    values = {
        "asset_dir": str(assets),
        "checkpoint_root": str(ckpts),
        "name": task.name,
        "subtask": task.subtask,
        "target": task.target,
    }
    mshab = task.spec.get("mshab")
    if mshab is not None:
        values.update(task=mshab["task"], split=mshab["split"])

    def fill(section: Mapping[str, Any] | None, key: str) -> Path | None:
        pattern = (section or {}).get(key)
        return Path(pattern.format(**values)) if pattern is not None else None

    return TaskPaths(
        asset_dir=assets,
        checkpoint_root=ckpts,
        task_plan=fill(mshab, "task_plan"),
        spawn_data=fill(mshab, "spawn_data"),
        checkpoint=fill(task.spec["expert"], "checkpoint"),
        checkpoint_config=fill(task.spec["expert"], "config"),
    )


def rearrange_dir(asset_dir: str | Path | None = None) -> Path:
    """`{asset_dir}/scene_datasets/replica_cad_dataset/rearrange` (ReplicaCADRearrange)."""
    assets = Path(asset_dir).expanduser() if asset_dir is not None else default_asset_dir()
    return assets / "scene_datasets" / "replica_cad_dataset" / "rearrange"


def installed_mshab_targets(
    task: str, subtask: str, split: str = "train", asset_dir: str | Path | None = None
) -> list[str]:
    """Targets with a task plan on disk (`task_plans/{task}/{subtask}/{split}/<target>.json`,
    without MS-HAB's pooled `all`); [] when ReplicaCADRearrange is not installed. Compare with
    the declared tasks to find targets a task file lacks."""
    folder = rearrange_dir(asset_dir) / "task_plans" / task / subtask / split
    if not folder.is_dir():
        return []
    return sorted(p.stem for p in folder.glob("*.json") if p.stem != "all")
