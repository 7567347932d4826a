"""A synthetic MS-HAB asset tree that MS-HAB's real envs run on, on the CPU, without ReplicaCAD.

Importing this module imports MS-HAB's envs (put the vendored source on the path first, see
tests/helpers/mshab_vendor.py) and registers `SYNTHETIC_DATASET`, a scene builder of a few "apartments" (a ground, a kinematic
table whose position differs per apartment and a cube), so `PickSubtaskTrain-v0` builds, resets
(with MS-HAB's own task-plan, spawn and scene logic) and steps with MS-HAB's own success and
event-tracker infos. `write_assets(root)` writes what the requirement checks and the env read:
`data/assets/mani_skill2_ycb/`, a non-empty ReplicaCAD folder, a task plan file naming the
synthetic dataset, premade spawns, and an MS-HAB SAC checkpoint (random weights) in the released
layout. Used by tests/test_mshab_vendor.py and the collect/evaluate tests on MS-HAB tasks.
"""

from __future__ import annotations

import json
from pathlib import Path

SYNTHETIC_DATASET = "GeoHATSyntheticApartment"
NUM_APARTMENTS = 3
PLANS_PER_APARTMENT = 2
SPAWNS_PER_PLAN = 4
TASK = "set_table"
SUBTASK = "pick"
TARGET = "synth_cube"

# MS-HAB must be importable here already (tests.helpers.mshab_vendor.mshab_importable in this
# process, PYTHONPATH in a subprocess).
import mshab.envs  # noqa: E402,F401  (registers the *SubtaskTrain-v0 envs)
import sapien  # noqa: E402
from mani_skill.utils.building.ground import build_ground  # noqa: E402
from mani_skill.utils.scene_builder import SceneBuilder  # noqa: E402
from mani_skill.utils.scene_builder.registration import (  # noqa: E402
    REGISTERED_SCENE_BUILDERS,
    register_scene_builder,
)


def apartment(i: int) -> str:
    return f"synth_apt_{i}.scene_instance.json"


class SyntheticApartmentBuilder(SceneBuilder):
    """Build configs = apartments (the table sits 0.1 m further per apartment index); one cube,
    the pick target, as `env-<slot>_<obj>` like ReplicaCAD's movable objects."""

    build_configs = [apartment(i) for i in range(NUM_APARTMENTS)]
    init_configs = [f"synth_apt_{i}/init_0.json" for i in range(NUM_APARTMENTS)]

    def build(self, build_config_idxs: list[int], init_config_names: object = None) -> None:
        self.ground = build_ground(self.scene)
        self.scene_objects, self.movable_objects, self.articulations = {}, {}, {}
        for slot, bci in enumerate(build_config_idxs):
            table = self.scene.create_actor_builder()
            table.add_box_collision(half_size=[0.3, 0.3, 0.4])
            table.add_box_visual(half_size=[0.3, 0.3, 0.4])
            table.set_scene_idxs([slot])
            table.initial_pose = sapien.Pose(p=[1.1 + 0.1 * bci, 0.0, 0.4])
            self.scene_objects[f"env-{slot}_table"] = table.build_kinematic(f"env-{slot}_table")
            cube = self.scene.create_actor_builder()
            cube.add_box_collision(half_size=[0.02] * 3)
            cube.add_box_visual(half_size=[0.02] * 3)
            cube.set_scene_idxs([slot])
            cube.initial_pose = sapien.Pose(p=[0.9, 0.0, 0.82])
            self.movable_objects[f"env-{slot}_{TARGET}"] = cube.build(f"env-{slot}_{TARGET}")

    def initialize(self, env_idx: object, init_config_idxs: object = None) -> None:
        """Nothing: the subtask env places robot and object from its premade spawns."""


if SYNTHETIC_DATASET not in REGISTERED_SCENE_BUILDERS:
    register_scene_builder(SYNTHETIC_DATASET)(SyntheticApartmentBuilder)


def plan_uid(apt: int, k: int) -> str:
    return f"pick_s{apt}{k}"


def write_assets(root: Path, *, split: str = "train") -> dict[str, Path]:
    """The asset tree under `root` (= $MS_ASSET_DIR) and a checkpoint root beside it. Returns
    {"asset_dir", "checkpoints", "task_plan", "spawn_data"}."""
    import torch
    import yaml

    from geohat_data.sim.experts.mshab import build_mshab_agent

    assets = root / "data"
    (assets / "assets/mani_skill2_ycb/models").mkdir(parents=True, exist_ok=True)
    (assets / "scene_datasets/replica_cad_dataset/configs/scenes").mkdir(
        parents=True, exist_ok=True
    )
    rearrange = assets / "scene_datasets/replica_cad_dataset/rearrange"
    plan_file = rearrange / f"task_plans/{TASK}/{SUBTASK}/{split}/{TARGET}.json"
    spawn_file = rearrange / f"spawn_data/{TASK}/{SUBTASK}/{split}/spawn_data.pt"
    plan_file.parent.mkdir(parents=True, exist_ok=True)
    spawn_file.parent.mkdir(parents=True, exist_ok=True)
    plans = []
    for apt in range(NUM_APARTMENTS):
        for k in range(PLANS_PER_APARTMENT):
            plans.append(
                {
                    "build_config_name": apartment(apt),
                    "init_config_name": f"synth_apt_{apt}/init_0.json",
                    "subtasks": [{"type": "pick", "uid": plan_uid(apt, k), "obj_id": TARGET}],
                }
            )
    plan_file.write_text(json.dumps({"dataset": SYNTHETIC_DATASET, "plans": plans}))

    from mani_skill.agents.robots import Fetch

    rest = torch.tensor(Fetch.keyframes["rest"].qpos, dtype=torch.float32)
    gen = torch.Generator().manual_seed(0)
    spawns = {}
    for apt in range(NUM_APARTMENTS):
        for k in range(PLANS_PER_APARTMENT):
            n = SPAWNS_PER_PLAN
            robot_pos = torch.zeros(n, 3)
            robot_pos[:, :2] = 0.15 * torch.rand(n, 2, generator=gen) - 0.075
            obj = torch.tensor([0.9, 0.0, 0.82, 1.0, 0.0, 0.0, 0.0]).repeat(n, 1)
            obj[:, 1] = 0.2 * torch.rand(n, generator=gen) - 0.1
            spawns[plan_uid(apt, k)] = {
                "robot_pos": robot_pos,
                "robot_qpos": rest.repeat(n, 1),
                "obj_raw_pose": obj,
            }
    torch.save(spawns, spawn_file)

    checkpoints = root / "mshab_checkpoints"
    folder = checkpoints / f"rl/{TASK}/{SUBTASK}/{TARGET}"
    folder.mkdir(parents=True, exist_ok=True)
    config = {"seed": 0, "algo": {"name": "sac"}, "env": {"frame_stack": 3}}
    (folder / "config.yml").write_text(yaml.safe_dump(config))
    torch.manual_seed(0)
    agent = build_mshab_agent(config)
    torch.save({"agent": agent.state_dict()}, folder / "policy.pt")
    return {
        "asset_dir": assets,
        "checkpoints": checkpoints,
        "task_plan": plan_file,
        "spawn_data": spawn_file,
    }


# A task family on top of MS-HAB's defaults (pipelines/tasks/mshab_base.yaml) that runs the
# synthetic scene: short episodes, every pick label accepted (an untrained expert never
# succeeds, so its episodes are kept whole).
TASK_FAMILY = {
    "family": "test_mshab_synthetic",
    "inherit": "mshab_base",
    "description": "MS-HAB's PickSubtaskTrain-v0 on a synthetic scene (tests only).",
    "defaults": {
        "env_module": "tests.helpers.mshab_synthetic",
        "mshab": {"task": TASK},
        "max_steps": 12,
        "num_envs": {"gpu": 6, "cpu": 1},
    },
    "tasks": [
        {
            "name": "synth_pick",
            "subtask": SUBTASK,
            "target": TARGET,
            "episode_filter": {
                "type": "mshab_label",
                "accept": [
                    "straightforward_success",
                    "winding_success",
                    "success_then_drop",
                    "success_then_excessive_collisions",
                    "excessive_collision_failure",
                    "mobility_failure",
                    "cant_grasp_failure",
                    "drop_failure",
                    "too_slow_failure",
                ],
            },
        }
    ],
}


def write_task_file(folder: Path) -> Path:
    """The synthetic task family as a YAML file in `folder` (put it on $GEOHAT_TASKS_PATH)."""
    import yaml

    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "test_mshab_synthetic.yaml"
    path.write_text(yaml.safe_dump(TASK_FAMILY, sort_keys=False))
    return path
