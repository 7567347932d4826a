"""Task definitions (pipelines/tasks, schemas/task.schema.json) and the MS-HAB requirement checks."""

from __future__ import annotations

import json
import shutil
import socket
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml

from geohat_data.config import ConfigError, load_schema
from geohat_data.embodiment import PRIVILEGED_EXTRA_DIMS, STATE_TERM_PREFIX
from geohat_data.sim import tasks as tasks_mod
from geohat_data.sim.mshab_env import (
    MSHABRequirementsError,
    check_mshab_requirements,
    mshab_event_label_filter,
    require_mshab,
)
from geohat_data.sim.tasks import (
    TaskSpec,
    format_task_table,
    get_task,
    installed_mshab_targets,
    load_catalog,
    load_pools,
    load_tasks,
    resolve_paths,
)

REPO = Path(__file__).resolve().parent.parent
FIXTURES = REPO.parent / "shared" / "fixtures" / "mshab"

SET_TABLE = {
    # name: (env id, subtask, target, expert)
    "pick_apple": ("PickSubtaskTrain-v0", "pick", "013_apple", "mshab_sac"),
    "place_apple": ("PlaceSubtaskTrain-v0", "place", "013_apple", "mshab_sac"),
    "open_fridge": ("OpenSubtaskTrain-v0", "open", "fridge", "mshab_ppo"),
    "pick_bowl": ("PickSubtaskTrain-v0", "pick", "024_bowl", "mshab_sac"),
    "place_bowl": ("PlaceSubtaskTrain-v0", "place", "024_bowl", "mshab_sac"),
    "open_drawer": ("OpenSubtaskTrain-v0", "open", "kitchen_counter", "mshab_ppo"),
    "close_drawer": ("CloseSubtaskTrain-v0", "close", "kitchen_counter", "mshab_ppo"),
    "close_fridge": ("CloseSubtaskTrain-v0", "close", "fridge", "mshab_ppo"),
}
# MS-HAB's per-object RL checkpoints (mshab/evaluate.py, POLICY_TYPE_TASK_SUBTASK_TO_TARG_IDS).
YCB_TARGETS = [
    "002_master_chef_can",
    "003_cracker_box",
    "004_sugar_box",
    "005_tomato_soup_can",
    "007_tuna_fish_can",
    "008_pudding_box",
    "009_gelatin_box",
    "010_potted_meat_can",
    "024_bowl",
]
ACCEPT = {
    "pick": ["straightforward_success"],
    "place": ["placed_in_goal_success"],
    "open": ["open_success"],
    "close": ["closed_success"],
}


@pytest.fixture(autouse=True)
def _no_extra_task_path(monkeypatch: pytest.MonkeyPatch) -> None:
    """Tests see only the repository's tasks unless they set GEOHAT_TASKS_PATH themselves."""
    monkeypatch.delenv(tasks_mod.TASKS_PATH_ENV, raising=False)
    monkeypatch.delenv(tasks_mod.CHECKPOINTS_ENV, raising=False)


@pytest.fixture
def no_network(monkeypatch: pytest.MonkeyPatch) -> None:
    """Any attempt to open a connection fails the test."""

    def refuse(*args: Any, **kwargs: Any) -> None:
        raise AssertionError(f"network access attempted: {args}")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)


def _write(folder: Path, name: str, data: Any) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / name
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


# ------------------------------------------------------------------------- declarations
def test_every_declared_task_validates_and_names_are_unique() -> None:
    catalog = load_catalog()
    assert catalog.tasks and catalog.pools
    assert not set(catalog.tasks) & set(catalog.pools)
    for task in catalog.tasks.values():
        again = TaskSpec.from_dict(task.to_dict(), task.source)  # re-validates
        assert again.state_names == task.state_names
        assert task.source.startswith("pipelines/tasks/")
        assert task.trajectories >= 1 and task.max_steps >= 1


def test_families_and_counts() -> None:
    by_family: dict[str, list[str]] = {}
    for task in load_tasks().values():
        by_family.setdefault(task.family, []).append(task.name)
    assert {f: len(n) for f, n in by_family.items()} == {
        "mshab_set_table": 8,
        "mshab_tidy_house": 18,
        "mshab_prepare_groceries": 18,
        "builtin": 5,
    }
    assert sorted(load_pools()) == [
        "builtin_drawer",
        "prepare_groceries_pick_all",
        "prepare_groceries_place_all",
        "tidy_house_pick_all",
        "tidy_house_place_all",
    ]


@pytest.mark.parametrize("name", sorted(SET_TABLE))
def test_set_table_tasks(name: str) -> None:
    task = get_task(name)
    env_id, subtask, target, expert = SET_TABLE[name]
    assert (task.env_id, task.subtask, task.target, task.expert_type) == (
        env_id,
        subtask,
        target,
        expert,
    )
    assert task.kind == "mshab" and task.mshab_task == "set_table" and task.split == "train"
    assert task.env_module == "mshab.envs"
    assert task.trajectories == 1000 and task.max_steps == 200 and task.truncate_at_success
    assert task.num_envs("gpu") == 252 and task.num_envs() == 252
    accept = ACCEPT[subtask] + (
        ["success_then_excessive_collisions"] if name == "close_fridge" else []
    )
    assert task.episode_filter == {"type": "mshab_label", "accept": accept}
    assert "cam_dim" not in task.env_kwargs
    assert task.cameras == {"fetch_head": "head", "fetch_hand": "wrist"}
    assert task.zero_head_actions and task.embodiment == "fetch_mshab"
    kwargs = task.env_kwargs
    assert kwargs["robot_uids"] == "fetch" and kwargs["control_mode"] == "pd_joint_delta_pos"
    assert kwargs["obs_mode"] == "rgbd" and kwargs["sim_backend"] == "gpu"
    assert kwargs["require_build_configs_repeated_equally_across_envs"] is False
    assert task.wrappers["frame_stack"] == 3 and task.wrappers["stationary_head"]


def test_state_dims_pick_31_place_more() -> None:
    for task in load_tasks().values():
        assert task.state_terms == ("qpos", "qvel", "tcp_pose_wrt_base")
        if task.subtask == "place":
            assert task.state_dim > 31
            assert task.privileged_extras == ("obj_pose_wrt_base", "goal_pos_wrt_base")
            assert task.state_dim == 41
        else:
            assert task.state_dim == 31 and task.privileged_extras == ()
    place = get_task("place_apple")
    assert place.state_names[:3] == ("qpos_torso_lift", "qpos_head_pan", "qpos_shoulder_pan")
    assert place.state_names[31:] == tuple(
        [f"obj_pose_wrt_base_{i}" for i in range(7)] + [f"goal_pos_wrt_base_{i}" for i in range(3)]
    )


@pytest.mark.parametrize("scene", ["tidy_house", "prepare_groceries"])
def test_scene_targets_and_pools(scene: str) -> None:
    catalog = load_catalog()
    for subtask, env_id, expert in (
        ("pick", "PickSubtaskTrain-v0", "mshab_sac"),
        ("place", "PlaceSubtaskTrain-v0", "mshab_sac"),
    ):
        pool = catalog.pools[f"{scene}_{subtask}_all"]
        members = catalog.expand(pool.name)
        assert [t.target for t in members] == YCB_TARGETS
        for task in members:
            assert task.mshab_task == scene and task.subtask == subtask
            assert task.env_id == env_id and task.expert_type == expert
            assert task.trajectories == 1000
            assert task.episode_filter["accept"] == ACCEPT[subtask]
        assert sum(t.trajectories for t in members) == 9000


def test_pools_reference_existing_tasks() -> None:
    catalog = load_catalog()
    for pool in catalog.pools.values():
        # MS-HAB's pools: its nine objects; the built-in drawer pool: open and close.
        assert len(pool.members) == (2 if pool.family == "builtin" else 9)
        assert all(m in catalog.tasks for m in pool.members)
        assert len({catalog.tasks[m].state_dim for m in pool.members}) == 1


def test_builtin_tasks() -> None:
    expected = {
        "builtin_pick_cube": ("GeoHAT-PickCube-v0", "pick", "pick_cube"),
        "builtin_place_cube": ("GeoHAT-PlaceCube-v0", "place", "place_cube"),
        "builtin_open_drawer": ("GeoHAT-OpenDrawer-v0", "open", "open_drawer"),
        "builtin_close_drawer": ("GeoHAT-CloseDrawer-v0", "close", "close_drawer"),
    }
    for name, (env_id, subtask, expert_name) in expected.items():
        task = get_task(name)
        assert task.kind == "builtin" and task.env_id == env_id and task.subtask == subtask
        assert task.env_module == "geohat_data.sim.envs"
        assert task.expert == {"type": "scripted", "name": expert_name}
        assert task.num_envs("cpu") == 2 and task.num_envs() == 2 and task.sim_backend == "cpu"
        assert task.mshab is None and task.episode_filter == {"type": "success"}
        assert mshab_event_label_filter(task) is None
        paths = resolve_paths(task)
        assert paths.task_plan is None and paths.checkpoint is None
    assert get_task("builtin_pick_cube").replace(trajectories=7).trajectories == 7


def test_schema_enums_match_code() -> None:
    defs = load_schema("task")["$defs"]
    assert set(defs["state"]["properties"]["terms"]["items"]["enum"]) == set(STATE_TERM_PREFIX)
    extras = defs["state"]["properties"]["privileged_extras"]["items"]["enum"]
    assert set(extras) == set(PRIVILEGED_EXTRA_DIMS)
    from geohat_data.sim.experts import scripted

    expert = defs["expert"]["properties"]
    for key, values in {
        "base_controller": scripted.BASE_CONTROLLERS,
        "grasp_yaw": scripted.GRASP_YAWS,
        "phases": scripted.PHASE_RULES,
        "base_after_approach": scripted.BASE_AFTER_APPROACH,
    }.items():
        assert set(expert[key]["enum"]) == set(values), key


def test_format_task_table_lists_everything() -> None:
    catalog = load_catalog()
    table = format_task_table(catalog.tasks, catalog.pools)
    lines = table.splitlines()
    assert lines[0].split() == [
        "name",
        "kind",
        "env",
        "id",
        "target",
        "expert",
        "trajectories",
        "state",
    ]
    for name in [*catalog.tasks, *catalog.pools]:
        assert any(line.split()[0] == name for line in lines[2:]), name
    row = next(line for line in lines if line.startswith("place_apple "))
    assert row.split()[1:] == [
        "mshab",
        "PlaceSubtaskTrain-v0",
        "013_apple",
        "mshab_sac",
        "1000",
        "41",
    ]
    row = next(line for line in lines if line.startswith("tidy_house_pick_all "))
    assert "9 tasks" in row and row.split()[-2:] == ["9000", "31"]
    assert lines[-1] == f"{len(catalog.tasks)} tasks, {len(catalog.pools)} pools"


# ------------------------------------------------------------------------------- errors
def test_unknown_name_did_you_mean_and_pool_hint() -> None:
    with pytest.raises(ConfigError, match="did you mean 'pick_apple'"):
        get_task("pick_appel")
    with pytest.raises(ConfigError, match="is a pool of 9 tasks"):
        get_task("tidy_house_pick_all")
    assert len(load_catalog().expand("tidy_house_place_all")) == 9


def _family(tasks: list[dict[str, Any]], **extra: Any) -> dict[str, Any]:
    return {
        "family": "extra_test",
        "inherit": "mshab_base",
        "defaults": {"mshab": {"task": "set_table"}},
        "tasks": tasks,
        **extra,
    }


@pytest.mark.parametrize(
    ("entry", "key", "words"),
    [
        (
            {"name": "x_task", "subtask": "pick", "target": "013_apple", "colour": "red"},
            "(top level)",
            "colour",
        ),
        (
            {"name": "x_task", "subtask": "pick", "target": "013_apple", "expert": {"type": "dqn"}},
            "expert/type",
            "dqn",
        ),
        (
            {"name": "x_task", "subtask": "pick", "target": "013_apple", "kind": "isaac"},
            "kind",
            "isaac",
        ),
        (
            {"name": "x_task", "subtask": "pick", "target": "013_apple", "num_envs": {"tpu": 4}},
            "num_envs",
            "tpu",
        ),
        ({"name": "x_task", "subtask": "pick"}, "(top level)", "'target' is a required property"),
        ({"name": "x_task", "subtask": "lift", "target": "cube"}, "subtask", "lift"),
        (
            {"name": "x_task", "subtask": "pick", "target": "c", "env_kwargs": {"num_envs": 3}},
            "env_kwargs",
            "num_envs",
        ),
        (
            {
                "name": "x_task",
                "subtask": "pick",
                "target": "c",
                "state": {"privileged_extras": ["cheat"]},
            },
            "state/privileged_extras/0",
            "cheat",
        ),
    ],
)
def test_bad_entry_names_file_and_key(
    tmp_path: Path, entry: dict[str, Any], key: str, words: str
) -> None:
    path = _write(tmp_path, "bad_tasks.yaml", _family([entry]))
    with pytest.raises(ConfigError) as info:
        load_catalog(extra_dirs=[tmp_path])
    message = str(info.value)
    assert str(path) in message and "tasks/x_task" in message, message
    assert f"at {key}:" in message and words in message, message


def test_bad_file_structure_names_file_and_key(tmp_path: Path) -> None:
    path = _write(tmp_path, "bad_family.yaml", {"family": "extra_test", "taks": []})
    with pytest.raises(ConfigError, match=r"(?s)bad_family\.yaml: does not match .*taks"):
        load_catalog(extra_dirs=[tmp_path])
    path.write_text(
        yaml.safe_dump(_family([{"name": "y", "subtask": "pick"}], inherit="mshab_bsae"))
    )
    with pytest.raises(
        ConfigError, match=r"bad_family\.yaml: at inherit: .*did you mean 'mshab_base'"
    ):
        load_catalog(extra_dirs=[tmp_path])


def test_unknown_placeholder_is_an_error(tmp_path: Path) -> None:
    entry = {"name": "x_task", "subtask": "pick", "target": "013_apple"}
    entry["expert"] = {"checkpoint": "{checkpoint_root}/{robot}/policy.pt"}
    path = _write(tmp_path, "bad_pattern.yaml", _family([entry]))
    with pytest.raises(
        ConfigError, match=r"at expert/checkpoint: unknown placeholder \{robot\}"
    ) as info:
        load_catalog(extra_dirs=[tmp_path])
    assert str(path) in str(info.value)


def test_duplicate_name_names_both_files(tmp_path: Path) -> None:
    path = _write(
        tmp_path,
        "dup.yaml",
        _family([{"name": "pick_apple", "subtask": "pick", "target": "013_apple"}]),
    )
    with pytest.raises(ConfigError, match="'pick_apple' is declared twice") as info:
        load_catalog(extra_dirs=[tmp_path])
    assert "pipelines/tasks/mshab_set_table.yaml" in str(info.value) and str(path) in str(
        info.value
    )
    path.write_text(yaml.safe_dump({"family": "mshab_set_table", "tasks": []}))
    with pytest.raises(ConfigError, match="family 'mshab_set_table' is declared twice"):
        load_catalog(extra_dirs=[tmp_path])


def test_bad_pools(tmp_path: Path) -> None:
    _write(
        tmp_path,
        "pools.yaml",
        {"family": "extra_pools", "pools": [{"name": "p1", "pool": ["pick_aple"]}]},
    )
    with pytest.raises(
        ConfigError,
        match=r"(?s)pools\.yaml: pools/p1: at pool/0: no task named .pick_aple..*.pick_apple.",
    ):
        load_catalog(extra_dirs=[tmp_path])
    _write(
        tmp_path,
        "pools.yaml",
        {"family": "extra_pools", "pools": [{"name": "p1", "pool": ["pick_apple", "place_apple"]}]},
    )
    with pytest.raises(ConfigError, match="differ in state"):
        load_catalog(extra_dirs=[tmp_path])
    _write(tmp_path, "pools.yaml", {"family": "extra_pools", "pools": [{"name": "p1", "pool": []}]})
    with pytest.raises(ConfigError, match=r"pools/p1: does not match schema 'task'"):
        load_catalog(extra_dirs=[tmp_path])


def test_missing_tasks_path_folder_is_an_error(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv(tasks_mod.TASKS_PATH_ENV, str(tmp_path / "nope"))
    with pytest.raises(ConfigError, match=r"\$GEOHAT_TASKS_PATH names .*nope"):
        load_tasks()


# ------------------------------------------------------------- adding a task is a file
def test_task_added_as_a_file_on_geohat_tasks_path(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # A family file: close the drawer with a permissive label filter, under another name.
    family = _family(
        [
            {
                "name": "close_drawer_any_success",
                "subtask": "close",
                "target": "kitchen_counter",
                "episode_filter": {
                    "type": "mshab_label",
                    "accept": ["closed_success", "success_then_excessive_collisions"],
                },
            }
        ],
        family="extra_set_table",
        pools=[{"name": "set_table_doors", "pool": ["open_fridge"]}],
    )
    _write(tmp_path / "a", "extra_set_table.yaml", family)
    # A single-task file: a full task mapping, no family around it.
    single = get_task("builtin_pick_cube").to_dict()
    single.update(name="builtin_pick_cube_small", trajectories=10)
    del single["family"]
    _write(tmp_path / "b", "builtin_pick_cube_small.yaml", single)
    monkeypatch.setenv(tasks_mod.TASKS_PATH_ENV, f"{tmp_path / 'a'}:{tmp_path / 'b'}")

    catalog = load_catalog()
    fridge = catalog.get("close_drawer_any_success")
    assert fridge.env_id == "CloseSubtaskTrain-v0" and fridge.expert_type == "mshab_ppo"
    assert fridge.family == "extra_set_table" and fridge.source == str(
        tmp_path / "a" / "extra_set_table.yaml"
    )
    assert mshab_event_label_filter(fridge).accept == (
        "closed_success",
        "success_then_excessive_collisions",
    )
    small = catalog.get("builtin_pick_cube_small")
    assert small.trajectories == 10 and small.family == "builtin_pick_cube_small"
    assert catalog.pools["set_table_doors"].members == ("open_fridge",)
    table = format_task_table(catalog.tasks, catalog.pools)
    assert (
        "close_drawer_any_success" in table
        and "builtin_pick_cube_small" in table
        and "set_table_doors" in table
    )
    monkeypatch.delenv(tasks_mod.TASKS_PATH_ENV)
    assert "close_drawer_any_success" not in load_tasks()


# -------------------------------------------------------------------------------- paths
def test_resolve_paths(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    task = get_task("place_bowl")
    paths = resolve_paths(task, asset_dir=tmp_path / "data", checkpoint_root=tmp_path / "ck")
    rearrange = tmp_path / "data/scene_datasets/replica_cad_dataset/rearrange"
    assert paths.task_plan == rearrange / "task_plans/set_table/place/train/024_bowl.json"
    assert paths.spawn_data == rearrange / "spawn_data/set_table/place/train/spawn_data.pt"
    assert paths.checkpoint == tmp_path / "ck/rl/set_table/place/024_bowl/policy.pt"
    assert paths.checkpoint_config == tmp_path / "ck/rl/set_table/place/024_bowl/config.yml"
    monkeypatch.setenv("MS_ASSET_DIR", str(tmp_path / "ms"))
    assert resolve_paths(task).asset_dir == tmp_path / "ms" / "data"
    assert resolve_paths(task).checkpoint_root == tmp_path / "ms" / "data" / "mshab_checkpoints"
    monkeypatch.setenv(tasks_mod.CHECKPOINTS_ENV, str(tmp_path / "env_ck"))
    assert (
        resolve_paths(task).checkpoint == tmp_path / "env_ck/rl/set_table/place/024_bowl/policy.pt"
    )


def test_installed_targets_from_task_plans(tmp_path: Path) -> None:
    assets = tmp_path / "data"
    assert installed_mshab_targets("tidy_house", "pick", "train", assets) == []
    folder = (
        assets / "scene_datasets/replica_cad_dataset/rearrange/task_plans/tidy_house/pick/train"
    )
    folder.mkdir(parents=True)
    for name in ["all", *YCB_TARGETS]:
        (folder / f"{name}.json").write_text("{}")
    assert installed_mshab_targets("tidy_house", "pick", "train", assets) == YCB_TARGETS
    declared = [t.target for t in load_catalog().expand("tidy_house_pick_all")]
    assert declared == installed_mshab_targets("tidy_house", "pick", "train", assets)


# ------------------------------------------------------------------ MS-HAB requirements
def test_requirements_without_anything(tmp_path: Path, no_network: None) -> None:
    task = get_task("pick_apple")
    assets = tmp_path / "ms" / "data"
    missing = check_mshab_requirements(task, asset_dir=assets, checkpoint_root=tmp_path / "ck")
    keys = [m.key for m in missing]
    for key in ("mshab", "ycb", "replica_cad", "replica_cad_rearrange", "checkpoint"):
        assert key in keys, keys
    with pytest.raises(MSHABRequirementsError) as info:
        require_mshab(task, asset_dir=assets, checkpoint_root=tmp_path / "ck")
    message = str(info.value)
    root = tmp_path / "ms"
    for command in (
        "git clone https://github.com/arth-shukla/mshab",
        "pip install -e ./mshab",
        f"MS_ASSET_DIR={root} python -m mani_skill.utils.download_asset ycb -y",
        f"MS_ASSET_DIR={root} python -m mani_skill.utils.download_asset ReplicaCAD -y",
        f"MS_ASSET_DIR={root} python -m mani_skill.utils.download_asset ReplicaCADRearrange -y",
        f"hf download arth-shukla/mshab_checkpoints --include 'rl/set_table/pick/013_apple/*' "
        f"--local-dir {tmp_path / 'ck'}",
    ):
        assert command in message, message
    assert "cannot run 'pick_apple'" in message and "Nothing was downloaded" in message
    assert str(assets / "scene_datasets/replica_cad_dataset") in message
    assert message.index("download_asset ReplicaCAD -y") < message.index("ReplicaCADRearrange -y")
    assert not tmp_path.joinpath("ms").exists() and not tmp_path.joinpath("ck").exists()
    assert "mshab" not in sys.modules


def _fake_assets(root: Path, task: TaskSpec) -> Path:
    """A tree with the files the checks look for (contents are placeholders)."""
    assets = root / "data"
    (assets / "assets/mani_skill2_ycb/models").mkdir(parents=True)
    (assets / "scene_datasets/replica_cad_dataset/configs/scenes").mkdir(parents=True)
    paths = resolve_paths(task, asset_dir=assets)
    for path in (paths.task_plan, paths.spawn_data):
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({"dataset": "ReplicaCAD", "plans": []}))
    return assets


@pytest.fixture
def maniskill_reads(monkeypatch: pytest.MonkeyPatch) -> Any:
    """Point ManiSkill's asset folder (env var and, if imported, mani_skill.ASSET_DIR) at a root."""

    def point(root: Path) -> None:
        monkeypatch.setenv("MS_ASSET_DIR", str(root))
        if "mani_skill" in sys.modules:
            monkeypatch.setattr(sys.modules["mani_skill"], "ASSET_DIR", root / "data")

    return point


@pytest.mark.skipif(not FIXTURES.is_dir(), reason="shared MS-HAB fixtures absent")
@pytest.mark.parametrize("name", ["pick_apple", "open_fridge"])
def test_requirements_with_assets_and_fixture_checkpoints(
    name: str, tmp_path: Path, no_network: None, maniskill_reads: Any
) -> None:
    task = get_task(name)
    assets = _fake_assets(tmp_path / "ms", task)
    maniskill_reads(tmp_path / "ms")
    missing = check_mshab_requirements(task, asset_dir=assets, checkpoint_root=FIXTURES)
    keys = {m.key for m in missing}
    assert "mshab" in keys and keys <= {"mshab", "gpu"}, [m.what for m in missing]
    with_cpu = check_mshab_requirements(
        task, asset_dir=assets, checkpoint_root=FIXTURES, sim_backend="cpu"
    )
    assert {m.key for m in with_cpu} == {"mshab"}


@pytest.mark.skipif(not FIXTURES.is_dir(), reason="shared MS-HAB fixtures absent")
def test_requirements_report_wrong_places(tmp_path: Path, maniskill_reads: Any) -> None:
    task = get_task("open_fridge")
    assets = _fake_assets(tmp_path / "ms", task)
    # ManiSkill reads another folder than the one given.
    maniskill_reads(tmp_path / "elsewhere")
    missing = {
        m.key: m for m in check_mshab_requirements(task, asset_dir=assets, checkpoint_root=FIXTURES)
    }
    assert f"export MS_ASSET_DIR={tmp_path / 'ms'}" in missing["asset_dir"].commands
    maniskill_reads(tmp_path / "ms")
    # A SAC config where the task expects PPO.
    ckpt = tmp_path / "ck/rl/set_table/open/fridge"
    ckpt.mkdir(parents=True)
    shutil.copy(FIXTURES / "rl/set_table/pick/013_apple/config.yml", ckpt / "config.yml")
    shutil.copy(FIXTURES / "rl/set_table/pick/013_apple/policy.pt", ckpt / "policy.pt")
    missing = {
        m.key: m
        for m in check_mshab_requirements(task, asset_dir=assets, checkpoint_root=tmp_path / "ck")
    }
    assert "checkpoint_algo" in missing and "'sac'" in missing["checkpoint_algo"].what
    # A target without a task plan: the message lists what is installed.
    other = task.replace(target="dishwasher")
    missing = {
        m.key: m
        for m in check_mshab_requirements(other, asset_dir=assets, checkpoint_root=FIXTURES)
    }
    assert "installed targets for set_table/open/train: fridge" in missing["task_plan"].what


def test_requirements_only_for_mshab_tasks() -> None:
    with pytest.raises(ValueError, match="builtin task"):
        check_mshab_requirements(get_task("builtin_open_drawer"))


def test_event_label_filter() -> None:
    for name, (_, subtask, _, _) in SET_TABLE.items():
        f = mshab_event_label_filter(get_task(name))
        assert f is not None and f.accept[: len(ACCEPT[subtask])] == tuple(ACCEPT[subtask])
        assert f.keep(ACCEPT[subtask][0]) and not f.keep("failure")
