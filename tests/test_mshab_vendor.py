"""The MS-HAB path checked against MS-HAB's own code (main at 07602db, vendored in
../shared/vendor/mshab-07602db or $GEOHAT_MSHAB_SRC): env construction and kwargs, generator
constants, wrappers, agents, labels, and collect / evaluate on MS-HAB's real envs built over a
synthetic scene. No ReplicaCAD / YCB assets are needed.

`mshab.envs.make`, `mshab.utils.gen.gen_data` and `mshab.evaluate` do not import with gymnasium
>= 1 (and need omegaconf / wandb): their constants are read with `ast`.
"""

from __future__ import annotations

import ast
import inspect
import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from tests.helpers.mshab_vendor import REPO, mshab_importable, vendor_missing_reason, vendor_path

MSHAB = vendor_path()
pytestmark = pytest.mark.skipif(
    vendor_missing_reason() is not None, reason=vendor_missing_reason() or ""
)


@pytest.fixture(scope="module", autouse=True)
def mshab_on_path() -> Iterator[None]:
    """MS-HAB importable for this module only (tests/helpers/mshab_vendor.py)."""
    with mshab_importable():
        yield


def _tree(rel: str) -> ast.Module:
    return ast.parse((MSHAB / "mshab" / rel).read_text())


def _assign(tree: ast.Module, name: str) -> Any:
    """The literal value of a module-level `name = ...` (dict(...) calls included)."""
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(
            isinstance(t, ast.Name) and t.id == name for t in node.targets
        ):
            return _literal(node.value)
    raise KeyError(name)


def _literal(node: ast.AST) -> Any:
    if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "dict":
        return {kw.arg: _literal(kw.value) for kw in node.keywords}
    return ast.literal_eval(node)


def _calls(tree: ast.AST, func: str) -> list[ast.Call]:
    return [
        n
        for n in ast.walk(tree)
        if isinstance(n, ast.Call)
        and (
            (isinstance(n.func, ast.Name) and n.func.id == func)
            or (isinstance(n.func, ast.Attribute) and n.func.attr == func)
        )
    ]


def _kwargs(call: ast.Call) -> dict[str, ast.AST]:
    return {kw.arg: kw.value for kw in call.keywords if kw.arg}


def _path_pattern(node: ast.AST, names: dict[str, str]) -> str:
    """`ASSET_DIR / f"...{task}..." / subtask / "x.pt"` as "{asset_dir}/...{task}.../{subtask}/x.pt"
    (MS-HAB's variable names mapped to ours by `names`)."""
    if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Div):
        return _path_pattern(node.left, names) + "/" + _path_pattern(node.right, names)
    if isinstance(node, ast.Constant):
        return str(node.value)
    if isinstance(node, ast.Name):
        return "{" + names.get(node.id, node.id) + "}"
    if isinstance(node, ast.JoinedStr):
        out = ""
        for part in node.values:
            if isinstance(part, ast.Constant):
                out += str(part.value)
            else:
                assert isinstance(part, ast.FormattedValue) and isinstance(part.value, ast.Name)
                out += "{" + names.get(part.value.id, part.value.id) + "}"
        return out
    raise AssertionError(f"unexpected path expression {ast.dump(node)}")


def _mshab_tasks() -> list[Any]:
    from geohat_data.sim.tasks import load_tasks

    return [t for t in load_tasks().values() if t.kind == "mshab"]


NAMES = {"ASSET_DIR": "asset_dir", "obj_name": "target", "mshab_ckpt_dir": "checkpoint_root"}
NAMES_CKPT = {**NAMES, "subtask_name": "subtask"}


# ----------------------------------------------------------------- gen_data / make / evaluate
def test_generator_constants_match_the_task_files() -> None:
    gen = _tree("utils/gen/gen_data.py")
    labels = _assign(gen, "SUBTASK_TO_EPISODE_LABELS")
    tasks = _mshab_tasks()
    assert tasks
    for task in tasks:
        assert task.num_envs("gpu") == _assign(gen, "NUM_ENVS") == 252
        assert task.seed == _assign(gen, "SEED") == 2024
        assert task.trajectories == _assign(gen, "MAX_TRAJECTORIES") == 1000
        accept = labels[task.subtask]
        if isinstance(accept, dict):
            accept = accept[task.target]
        assert task.episode_filter == {"type": "mshab_label", "accept": accept}, task.name
    (env_cfg,) = [c for c in _calls(gen, "EnvConfig")]
    kw = _kwargs(env_cfg)
    declared = {k: _literal(v) for k, v in _kwargs(kw["env_kwargs"]).items()}  # type: ignore[arg-type]
    for task in tasks:
        env_kwargs = task.env_kwargs
        assert {k: env_kwargs[k] for k in declared} == declared, task.name
        assert env_kwargs["obs_mode"] == _literal(kw["obs_mode"])
        # max_episode_steps=500 if subtask == "navigate" else 200
        ifexp = kw["max_episode_steps"]
        assert isinstance(ifexp, ast.IfExp)
        assert task.max_steps == _literal(ifexp.orelse)
        wrappers = task.wrappers
        for key in ("continuous_task", "cat_state", "cat_pixels"):
            assert wrappers[key] == _literal(kw[key]), key
        mshab = task.mshab
        assert mshab is not None
        assert mshab["task_plan"] == _path_pattern(kw["task_plan_fp"], NAMES)
        assert mshab["spawn_data"] == _path_pattern(kw["spawn_data_fp"], NAMES)
    # split = "train" if SAVE_TRAJECTORIES or SAVE_GRASP_POSE else "val"; SAVE_TRAJECTORIES True
    assert _assign(gen, "SAVE_TRAJECTORIES") is True
    assert {t.split for t in tasks} == {"train"}
    # Checkpoints: mshab_ckpt_dir / "rl" / task / subtask_name / obj_name / "policy.pt"
    paths = {
        _path_pattern(n, NAMES_CKPT)
        for n in ast.walk(gen)
        if isinstance(n, ast.BinOp)
        and isinstance(n.right, ast.Constant)
        and n.right.value in ("policy.pt", "config.yml")
    }
    for task in tasks:
        assert {task.spec["expert"]["checkpoint"], task.spec["expert"]["config"]} == paths


def test_make_env_defaults_and_wrapper_order() -> None:
    from geohat_data.sim.mshab_env import MSHAB_WRAPPER_ORDER

    make = _tree("envs/make.py")
    (cls,) = [n for n in make.body if isinstance(n, ast.ClassDef) and n.name == "EnvConfig"]
    defaults = {
        n.target.id: _literal(n.value)
        for n in cls.body
        if isinstance(n, ast.AnnAssign)
        and isinstance(n.target, ast.Name)
        and n.value is not None
        and not isinstance(n.value, ast.Call)
    }
    (make_env,) = [n for n in make.body if isinstance(n, ast.FunctionDef) and n.name == "make_env"]
    (gym_make,) = _calls(make_env, "make")
    constants = {k: v.value for k, v in _kwargs(gym_make).items() if isinstance(v, ast.Constant)}
    for task in _mshab_tasks():
        kwargs, wrappers = task.env_kwargs, task.wrappers
        for key in ("render_mode", "shader_dir", "sim_backend"):
            assert kwargs[key] == defaults[key], key
        for key in ("reward_mode", "control_mode", "robot_uids"):
            assert kwargs[key] == constants[key], key
        for key in ("frame_stack", "stationary_base", "stationary_torso", "stationary_head"):
            assert wrappers[key] == defaults[key], key
        assert task.zero_head_actions == defaults["stationary_head"]
    # The order of `env = Wrapper(env, ...)` in make_env: RecordEpisode comes in through
    # `wrappers` (gen_data.py's recorder) first; video-only wrappers are left out.
    order = ["RecordEpisode"]
    for node in sorted(ast.walk(make_env), key=lambda n: getattr(n, "lineno", 0)):
        if (
            isinstance(node, ast.Assign)
            and isinstance(node.value, ast.Call)
            and isinstance(node.value.func, ast.Name)
            and node.value.func.id[0].isupper()
        ):
            name = node.value.func.id
            if name not in ("DebugVideoGPU", "RecordEpisode", "StackedDictObservationWrapper"):
                order.append(name)
    order = [n for n in order if n != "VectorRecordEpisodeStatistics"]
    assert tuple(order) == MSHAB_WRAPPER_ORDER


def test_evaluate_targets_are_the_declared_tasks() -> None:
    targets = _assign(_tree("evaluate.py"), "POLICY_TYPE_TASK_SUBTASK_TO_TARG_IDS")["rl"]
    declared: dict[tuple[str, str], list[str]] = {}
    for task in _mshab_tasks():
        declared.setdefault((task.mshab_task, task.subtask), []).append(task.target)
    expected = {
        (scene, subtask): [t for t in ids if t != "all"]
        for scene, per_subtask in targets.items()
        for subtask, ids in per_subtask.items()
        if subtask != "navigate"
    }
    assert {k: sorted(v) for k, v in declared.items()} == {
        k: sorted(v) for k, v in expected.items()
    }


# ------------------------------------------------------------------------ env construction
SUBTASK_JSON = {
    "pick": {"type": "pick", "obj_id": "obj"},
    "place": {"type": "place", "obj_id": "obj", "goal_pos": [1.0, 0.0, 0.8]},
    "open": {
        "type": "open",
        "obj_id": "obj",
        "articulation_type": "fridge",
        "articulation_id": "fridge",
        "articulation_handle_link_idx": 1,
        "articulation_handle_active_joint_idx": 0,
        "articulation_relative_handle_pos": [0.0, 0.0, 0.0],
    },
    "close": {
        "type": "close",
        "articulation_type": "kitchen_counter",
        "articulation_id": "kitchen_counter",
        "articulation_handle_link_idx": 1,
        "articulation_handle_active_joint_idx": 0,
        "articulation_relative_handle_pos": [0.0, 0.0, 0.0],
    },
}


class _StopInitError(Exception):
    """Raised by the BaseEnv.__init__ stub once it has bound its arguments."""


@pytest.fixture
def bound_base_init(monkeypatch: pytest.MonkeyPatch) -> dict[str, Any]:
    """ManiSkill's BaseEnv.__init__ replaced by a stub that binds its arguments to the real
    signature (TypeError for an unknown one, as the real call raises) and stops there."""
    from mani_skill.envs.sapien_env import BaseEnv

    real = BaseEnv.__init__
    seen: dict[str, Any] = {}

    def stub(self: Any, *args: Any, **kwargs: Any) -> None:
        bound = inspect.signature(real).bind(self, *args, **kwargs)
        seen["args"] = {k: v for k, v in bound.arguments.items() if k != "self"}
        seen["env"] = self
        raise _StopInitError

    monkeypatch.setattr(BaseEnv, "__init__", stub)
    return seen


def _synthetic_plans(tmp_path: Path, subtask: str) -> Any:
    from mshab.envs.planner import plan_data_from_file

    from tests.helpers.mshab_synthetic import SYNTHETIC_DATASET

    plan = {
        "dataset": SYNTHETIC_DATASET,
        "plans": [
            {
                "build_config_name": "synth_apt_0.scene_instance.json",
                "init_config_name": "synth_apt_0/init_0.json",
                "subtasks": [dict(SUBTASK_JSON[subtask], uid=f"{subtask}_x")],
            }
        ],
    }
    path = tmp_path / f"{subtask}.json"
    path.write_text(json.dumps(plan))
    return plan_data_from_file(str(path))


@pytest.mark.parametrize("num_envs", [252, 1])
def test_gym_make_of_every_task_binds_to_mshab_and_maniskill(
    num_envs: int, tmp_path: Path, bound_base_init: dict[str, Any]
) -> None:
    import gymnasium as gym

    from geohat_data.sim.mshab_env import mshab_env_kwargs

    gen_kwargs = {
        k: _literal(v)
        for k, v in _kwargs(
            _kwargs(_calls(_tree("utils/gen/gen_data.py"), "EnvConfig")[0])["env_kwargs"]  # type: ignore[arg-type]
        ).items()
    }
    spawn = tmp_path / "spawn_data.pt"
    spawn.write_bytes(b"")
    plans = {s: _synthetic_plans(tmp_path, s) for s in SUBTASK_JSON}
    for task in _mshab_tasks():
        data = plans[task.subtask]
        kwargs = mshab_env_kwargs(
            task,
            num_envs=num_envs,
            sim_backend="gpu",
            task_plans=data.plans,
            scene_builder_cls=data.dataset,
            spawn_data_fp=spawn,
        )
        bound_base_init.clear()
        with pytest.raises(_StopInitError):
            gym.make(task.env_id, **kwargs)
        args, env = bound_base_init["args"], bound_base_init["env"]
        assert args["num_envs"] == num_envs
        assert args["obs_mode"] == "rgbd" and args["control_mode"] == "pd_joint_delta_pos"
        assert args["robot_uids"] == "fetch" and args["sim_backend"] == "gpu"
        assert args["reward_mode"] == "normalized_dense" and args["render_mode"] == "all"
        assert args["reconfiguration_freq"] == (1 if num_envs == 1 else 0)
        # MS-HAB's own settings, made before its super().__init__ (gen_data.py's env_kwargs).
        assert (
            env._require_build_configs_repeated_equally_across_envs
            is (gen_kwargs["require_build_configs_repeated_equally_across_envs"])
        )
        assert env._add_event_tracker_info is gen_kwargs["add_event_tracker_info"]
        assert env.robot_force_mult == gen_kwargs["robot_force_mult"]
        assert env.robot_force_penalty_min == gen_kwargs["robot_force_penalty_min"]
        assert env.target_randomization is gen_kwargs["target_randomization"]
        assert env.spawn_data_fp == spawn
        # One env per process picks a scene per episode instead of always the lowest one.
        assert env._randomize_build_configs_per_env is (num_envs == 1)
        assert (
            env.subtask_cfg.task_id == {"pick": 0, "place": 1, "open": 3, "close": 4}[task.subtask]
        )


@pytest.mark.parametrize("num_envs", [252, 1])
def test_env_kwargs_of_every_task_bind_statically(num_envs: int, tmp_path: Path) -> None:
    """`bind_env_kwargs` (what --check runs) accepts every task's kwargs, and names `cam_dim`,
    which MS-HAB main passes on to ManiSkill's BaseEnv, as the one it rejects."""
    from geohat_data.sim.mshab_env import mshab_env_kwargs
    from geohat_data.sim.runtime import bind_env_kwargs

    for task in _mshab_tasks():
        kwargs = mshab_env_kwargs(
            task,
            num_envs=num_envs,
            sim_backend="gpu",
            task_plans=[],
            scene_builder_cls="x",
            spawn_data_fp=tmp_path / "s.pt",
        )
        binding = bind_env_kwargs(task.env_id, kwargs)
        assert binding.ok, (task.name, binding.describe())
        assert binding.chain == (
            f"{task.subtask.capitalize()}SubtaskTrainEnv",
            "SubtaskTrainEnv",
            "SequentialTaskEnv",
            "SceneManipulationEnv",
            "BaseEnv",
        )
        bad = bind_env_kwargs(task.env_id, {**kwargs, "cam_dim": 128})
        assert bad.unexpected == ("cam_dim",) and "TypeError" in bad.describe()


def test_a_camera_size_argument_is_what_mshab_main_rejects(
    tmp_path: Path, bound_base_init: dict[str, Any]
) -> None:
    """Reproduces the fixed bug: `cam_dim` reaches BaseEnv.__init__ and raises TypeError."""
    import gymnasium as gym

    from geohat_data.sim.mshab_env import mshab_env_kwargs
    from geohat_data.sim.tasks import get_task

    task = get_task("open_fridge")
    data = _synthetic_plans(tmp_path, "open")
    (tmp_path / "s.pt").write_bytes(b"")
    kwargs = mshab_env_kwargs(
        task,
        num_envs=4,
        sim_backend="gpu",
        task_plans=data.plans,
        scene_builder_cls=data.dataset,
        spawn_data_fp=tmp_path / "s.pt",
    )
    with pytest.raises(TypeError, match="cam_dim"):
        gym.make(task.env_id, **{**kwargs, "cam_dim": 128})


# ----------------------------------------------------------------------------- wrappers
class _RawEnv:
    """A batched env with MS-HAB's raw observation layout (what RecordEpisode sees), enough for
    MS-HAB's observation wrappers: `_init_raw_obs`, `update_obs_space`, the spaces."""

    def __init__(self, num_envs: int, seed: int = 0) -> None:
        import gymnasium as gym

        self.num_envs = num_envs
        self.gen = torch.Generator().manual_seed(seed)
        self._init_raw_obs = self._obs()
        self.metadata: dict[str, Any] = {}
        self.render_mode = None
        self.action_space = gym.spaces.Box(-1, 1, (num_envs, 13))
        self.single_action_space = gym.spaces.Box(-1, 1, (13,))
        self.update_obs_space(self._init_raw_obs)

    @property
    def unwrapped(self) -> _RawEnv:
        return self

    def _obs(self) -> dict[str, Any]:
        n, g = self.num_envs, self.gen
        depth = lambda: torch.randint(0, 3000, (n, 16, 16, 1), generator=g, dtype=torch.int16)  # noqa: E731
        return {
            "agent": {
                "qpos": torch.randn(n, 12, generator=g),
                "qvel": torch.randn(n, 12, generator=g),
            },
            "extra": {
                "tcp_pose_wrt_base": torch.randn(n, 7, generator=g),
                "obj_pose_wrt_base": torch.randn(n, 7, generator=g),
                "goal_pos_wrt_base": torch.randn(n, 3, generator=g),
                "is_grasped": torch.rand(n, generator=g) > 0.5,
            },
            "sensor_data": {"fetch_head": {"depth": depth()}, "fetch_hand": {"depth": depth()}},
        }

    def update_obs_space(self, obs: Any) -> None:
        from gymnasium.vector.utils import batch_space
        from mani_skill.utils import common, gym_utils

        self._init_raw_obs = obs
        self.single_observation_space = gym_utils.convert_observation_to_space(
            common.to_numpy(obs), unbatched=True
        )
        self.observation_space = batch_space(self.single_observation_space, n=self.num_envs)

    def reset(self, **kwargs: Any) -> tuple[Any, dict]:
        self.last = self._obs()
        return self.last, {}

    def step(self, action: Any) -> tuple[Any, Any, Any, Any, dict]:
        self.last = self._obs()
        z = torch.zeros(self.num_envs)
        return self.last, z, z.bool(), z.bool(), {}


def test_observation_wrappers_equal_the_expert_inputs() -> None:
    """MS-HAB's FetchDepthObservationWrapper + FrameStack(3) (as make_env stacks them) give
    exactly the state and depth stacks the MS-HAB expert builds itself from raw observations,
    over full resets and steps."""
    import gymnasium as gym
    from mshab.envs.wrappers import FetchDepthObservationWrapper, FrameStack

    from geohat_data.sim.experts.mshab import MSHABExpert, build_mshab_agent

    class Env(gym.Env):
        """A gym.Env face of the raw env: its spaces follow update_obs_space, as BaseEnv's."""

        def __init__(self, raw: _RawEnv) -> None:
            self.raw = raw
            self.action_space = raw.action_space

        @property
        def observation_space(self) -> Any:  # type: ignore[override]
            return self.raw.observation_space

        @property
        def unwrapped(self) -> Any:
            return self.raw

        def reset(self, **kwargs: Any) -> Any:
            return self.raw.reset(**kwargs)

        def step(self, action: Any) -> Any:
            return self.raw.step(action)

    raw = _RawEnv(num_envs=3)
    wrapped = FrameStack(
        FetchDepthObservationWrapper(Env(raw), cat_state=True, cat_pixels=False),
        num_stack=3,
        stacking_keys=["fetch_head_depth", "fetch_hand_depth"],
    )
    expert = MSHABExpert(build_mshab_agent({"algo": {"name": "sac"}}), "sac")
    seen: list[tuple[dict[str, torch.Tensor], torch.Tensor]] = []
    expert.forward = lambda pixels, state: seen.append((pixels, state)) or torch.zeros(3, 13)  # type: ignore[method-assign]
    for episode in range(2):
        obs, _ = wrapped.reset()
        expert.reset(None, raw.last, np.arange(3))
        for t in range(5):
            expert.act(None, raw.last)
            pixels, state = seen[-1]
            torch.testing.assert_close(state, obs["state"].float(), rtol=0, atol=0)
            for key in ("fetch_head_depth", "fetch_hand_depth"):
                ours = pixels[key]
                assert ours.shape == (3, 3, 1, 16, 16), (episode, t, ours.shape)
                torch.testing.assert_close(ours, obs["pixels"][key].float(), rtol=0, atol=0)
            obs, *_ = wrapped.step(torch.zeros(3, 13))


def test_head_zeroing_equals_fetch_action_wrapper() -> None:
    from mshab.envs.wrappers import FetchActionWrapper

    from geohat_data.sim.collector import executed_actions, rollout_spec_for_task
    from geohat_data.sim.tasks import get_task

    task = get_task("open_fridge")
    spec = rollout_spec_for_task(task)
    w = task.wrappers
    wrapper = FetchActionWrapper.__new__(FetchActionWrapper)
    wrapper._stationary_base = w["stationary_base"]
    wrapper._stationary_torso = w["stationary_torso"]
    wrapper._stationary_head = w["stationary_head"]
    raw = np.random.default_rng(0).uniform(-0.9, 0.9, (6, 13)).astype(np.float32)
    ours, clipped = executed_actions(raw, spec)
    np.testing.assert_array_equal(ours, wrapper.action(raw.copy()))
    assert (clipped == 2).all()  # the two head dims differ from the expert's output


# -------------------------------------------------------------------------------- agents
@pytest.mark.parametrize("sac_extra", [{}, {"critic_dropout": 0.01, "cnn_padding": 1}])
def test_mshab_agents_load_strictly_and_act_the_same(tmp_path: Path, sac_extra: dict) -> None:
    import yaml
    from gymnasium import spaces
    from mshab.agents.ppo import Agent as PPOAgent
    from mshab.agents.sac.agent import Agent as SACAgent

    from geohat_data.sim.experts.mshab import SAC_DEFAULTS, load_mshab_expert

    torch.manual_seed(1)
    b = 4
    pixels = {
        k: torch.randint(0, 4000, (b, 3, 1, 128, 128)).float()
        for k in ("fetch_head_depth", "fetch_hand_depth")
    }
    state = torch.randn(b, 42)
    ppo = PPOAgent({"pixels": pixels, "state": state}, (13,)).eval()
    box = spaces.Box(0, np.inf, (3, 128, 128), np.float32)
    d = {**SAC_DEFAULTS, **sac_extra}
    sac = SACAgent(
        spaces.Dict({k: box for k in pixels}),
        (42,),
        (13,),
        actor_hidden_dims=d["actor_hidden_dims"],
        critic_hidden_dims=d["critic_hidden_dims"],
        critic_layer_norm=d["critic_layer_norm"],
        critic_dropout=d["critic_dropout"],
        encoder_pixels_feature_dim=d["encoder_pixels_feature_dim"],
        encoder_state_feature_dim=d["encoder_state_feature_dim"],
        cnn_features=d["cnn_features"],
        cnn_filters=d["cnn_filters"],
        cnn_strides=d["cnn_strides"],
        cnn_padding=d["cnn_padding"],
        log_std_min=d["actor_log_std_min"],
        log_std_max=d["actor_log_std_max"],
        device="cpu",
    ).eval()
    with torch.no_grad():
        want = {
            "ppo": ppo.get_action({"pixels": pixels, "state": state}, deterministic=True),
            "sac": sac.actor(pixels, state, compute_pi=False, compute_log_pi=False)[0],
        }
    for algo, agent in (("ppo", ppo), ("sac", sac)):
        folder = tmp_path / algo
        folder.mkdir()
        torch.save({"agent": agent.state_dict()}, folder / "policy.pt")
        extra = sac_extra if algo == "sac" else {}
        (folder / "config.yml").write_text(yaml.safe_dump({"algo": {"name": algo, **extra}}))
        expert = load_mshab_expert(folder)  # strict load
        got = expert.forward(pixels, state)
        torch.testing.assert_close(got, want[algo], rtol=1e-5, atol=1e-5)


# -------------------------------------------------------------------------------- labels
def _task_cfgs() -> dict[str, Any]:
    from mshab.envs import (
        CloseSubtaskTrainEnv,
        OpenSubtaskTrainEnv,
        PickSubtaskTrainEnv,
        PlaceSubtaskTrainEnv,
    )

    return {
        "pick": PickSubtaskTrainEnv.pick_cfg,
        "place": PlaceSubtaskTrainEnv.place_cfg,
        "open": OpenSubtaskTrainEnv.open_cfg,
        "close": CloseSubtaskTrainEnv.close_cfg,
    }


@pytest.mark.parametrize("subtask,type_id", [("pick", 0), ("place", 1), ("open", 3), ("close", 4)])
def test_label_filter_equals_mshab_labels(subtask: str, type_id: int) -> None:
    """Per-step infos of a batch go through the collector's InfoHistory (numpy once per step,
    sliced per env) into the label filter; MS-HAB labels the same slices as its recorder."""
    from types import SimpleNamespace

    from mshab.utils.label_dataset import get_episode_label_and_events

    from geohat_data.sim.collector import InfoHistory, RolloutSpec, _label_judge

    n, steps = 6, 40
    rng = np.random.default_rng(type_id)
    spec = RolloutSpec(
        task="t",
        env_id="x",
        env_kwargs={},
        expert={},
        episode_filter={"type": "mshab_label", "accept": ["straightforward_success"]},
    )
    env = SimpleNamespace(unwrapped=SimpleNamespace(task_cfgs=_task_cfgs()))
    judge = _label_judge(spec, env)
    history = InfoHistory(n)
    history.begin(range(n))
    starts = {i: int(rng.integers(0, 10)) for i in range(n)}
    success_rows, seen = [], []
    for t in range(steps):
        begin = [i for i in range(n) if starts[i] == t]
        history.begin(begin)
        grasp = torch.from_numpy(rng.random(n) < 0.3 + 0.02 * t)
        info = {
            "success": torch.from_numpy(rng.random(n) < 0.02 * t),
            "subtask_type": torch.full((n,), type_id),
            "is_grasped": grasp,
            "robot_target_pairwise_force": torch.from_numpy(rng.random(n) * (rng.random(n) < 0.4)),
            "robot_force": torch.from_numpy(rng.random(n) * 50 * (rng.random(n) < 0.5)),
            "robot_cumulative_force": torch.from_numpy(np.full(n, 300.0 * t)),
            "obj_at_goal": torch.from_numpy(rng.random(n) < 0.5),
            "articulation_open": torch.from_numpy(rng.random(n) < 0.03 * t),
            "articulation_closed": torch.from_numpy(rng.random(n) < 0.03 * t),
            "handle_active_joint_qpos": torch.from_numpy(rng.random(n)),
            "handle_active_joint_qmax": torch.ones(n),
            "handle_active_joint_qmin": torch.zeros(n),
            "elapsed_steps": torch.tensor(t),
        }
        history.append(info)
        success_rows.append(info["success"].numpy())
        seen.append(info)
    for i in range(n):
        ours_success = np.array([r[i] for r in success_rows[starts[i] :]])
        _, label = judge(ours_success, history.episode(i))
        ep_infos = {
            k: np.stack(
                [np.asarray(s[k])[i] if np.asarray(s[k]).ndim else s[k] for s in seen[starts[i] :]]
            )
            for k in seen[0]
        }
        want, _, _ = get_episode_label_and_events(_task_cfgs(), ours_success, ep_infos)
        assert label == want, (i, label, want)


# ------------------------------------------------------------------ planner and scenes
def test_scene_slots_follow_mshab_and_cover_scenes() -> None:
    from geohat_data.sim.mshab_env import (
        UnevenScenesError,
        batch_size_for_scenes,
        check_scene_coverage,
        envs_per_scene,
        scene_slots,
    )

    # MS-HAB's formula, verbatim: np.repeat(sorted(bcis), ceil(n / N))[:n]
    for n_scenes, n_envs in ((63, 64), (63, 252), (63, 1), (5, 12), (3, 2)):
        want = np.repeat(np.arange(n_scenes), int(np.ceil(n_envs / n_scenes)))[:n_envs].tolist()
        assert scene_slots(n_scenes, n_envs) == want
    counts = envs_per_scene(63, 64)
    assert sum(1 for c in counts if c) == 32  # 64 envs build only 32 of 63 scenes
    assert batch_size_for_scenes(63, 252) == 252 and batch_size_for_scenes(63, 64) == 63
    assert batch_size_for_scenes(63, 40) == 63
    assert check_scene_coverage(63, 252, allow_uneven=False) is None
    assert check_scene_coverage(63, 1, allow_uneven=False) is None
    with pytest.raises(UnevenScenesError, match="32 of the 63 scenes"):
        check_scene_coverage(63, 64, allow_uneven=False)
    assert "never" in str(check_scene_coverage(63, 64, allow_uneven=True))


def _planner_env(num_envs: int) -> Any:
    """The attributes of an MS-HAB env the planner reads, for 3 scenes of 2 plans x 4 spawns."""
    from types import SimpleNamespace

    plans = {
        b: [SimpleNamespace(subtasks=[SimpleNamespace(uid=f"u{b}{k}")]) for k in range(2)]
        for b in range(3)
    }
    spawn = {f"u{b}{k}": {"robot_pos": torch.zeros(4, 3)} for b in range(3) for k in range(2)}
    base = SimpleNamespace(
        num_envs=num_envs,
        build_config_idx_to_task_plans=plans,
        spawn_data=spawn,
        build_config_idxs=[i * 3 // num_envs for i in range(num_envs)],
        scene_builder=SimpleNamespace(build_configs=[f"apt{b}" for b in range(3)]),
    )
    return SimpleNamespace(unwrapped=base)


def test_planner_never_repeats_an_episode_and_rebuilds_it_from_options() -> None:
    from geohat_data.sim.mshab_env import (
        MSHABEpisodeKey,
        MSHABEpisodePlanner,
        MSHABEpisodesExhaustedError,
    )

    env = _planner_env(1)
    done = [MSHABEpisodeKey(0, 0, 0).as_list()]
    planner = MSHABEpisodePlanner(done)
    keys = []
    for seed in range(8):
        opts = planner.reset_options(env, [seed], None)
        assert opts["reconfigure"] is True
        keys.append(
            MSHABEpisodeKey(
                opts["build_config_idxs"][0],
                int(opts["task_plan_idxs"][0]),
                opts["spawn_selection_idxs"][0],
            )
        )
    assert len(set(keys)) == 8 and MSHABEpisodeKey(0, 0, 0) not in keys
    # One env per process: scene by seed, one after another.
    assert [k.build_config_idx for k in keys] == [s % 3 for s in range(8)]
    # The same seed and exclusions choose the same episode (a rerun repeats nothing new).
    again = MSHABEpisodePlanner(done)
    first = again.reset_options(env, [0], None)
    assert first["spawn_selection_idxs"] == [keys[0].spawn_selection_idx]
    # Options rebuild a key exactly.
    opts = MSHABEpisodePlanner.options_for([keys[3]], one_env=True)
    assert opts["build_config_idxs"] == [keys[3].build_config_idx]
    assert opts["task_plan_idxs"].tolist() == [keys[3].task_plan_idx]
    # A batch: scenes come with the slots; only full resets may choose plans.
    batch = _planner_env(6)
    planner = MSHABEpisodePlanner()
    opts = planner.reset_options(batch, list(range(6)), None)
    assert "build_config_idxs" not in opts and len(opts["spawn_selection_idxs"]) == 6
    with pytest.raises(ValueError, match="full resets"):
        planner.reset_options(batch, [1, 2], [1, 2])
    # Slots without work do not use up episodes.
    before = set(planner.done)
    planner.reset_options(batch, [None] * 6, None)
    assert planner.done == before
    # Every episode of a scene used: a clear error, not a repeat.
    full = MSHABEpisodePlanner([[0, t, s] for t in range(2) for s in range(4)])
    with pytest.raises(MSHABEpisodesExhaustedError, match="scene 0"):
        full.reset_options(env, [0], None)


# ------------------------------------------------ collect / evaluate on MS-HAB's real envs
def _env(tmp_path: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), str(MSHAB), env.get("PYTHONPATH", "")])
    env["MS_ASSET_DIR"] = str(tmp_path / "ms")
    if (tmp_path / "tasks").is_dir():
        env["GEOHAT_TASKS_PATH"] = str(tmp_path / "tasks")
    env.setdefault("LP_NUM_THREADS", "1")
    env.setdefault("OMP_NUM_THREADS", "1")
    return env


def _cli(root: Path, *args: str, timeout: int = 600) -> subprocess.CompletedProcess:
    """`geohat-data ARGS` in a fresh process that sees MS-HAB and the synthetic tree of `root`."""
    return subprocess.run(
        [sys.executable, "-m", "geohat_data.cli", *args],
        env=_env(root),
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The synthetic asset tree + task file, and a collection of 3 episodes made with
    `geohat-data collect` on it (one env, in process)."""
    from tests.helpers import mshab_synthetic

    root = tmp_path_factory.mktemp("mshab_synthetic")
    paths = mshab_synthetic.write_assets(root / "ms")
    mshab_synthetic.write_task_file(root / "tasks")
    out = root / "synth.zarr"
    args = [
        "collect", "--task", "synth_pick", "--episodes", "3", "--sim-backend", "cpu",
        "--checkpoints", str(paths["checkpoints"]), "-o", str(out), "--workers", "0",
        "--no-progress",
    ]  # fmt: skip
    result = _cli(root, *args, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    return {"root": root, "paths": paths, "out": out, "args": args, "stdout": result.stdout}


def _metas(store: Path) -> list[dict[str, Any]]:
    import zarr

    group = zarr.open_group(str(store), mode="r")
    return [json.loads(str(s)) for s in group["meta/episodes"][:]]


def test_collect_on_mshab_env_records_provenance_and_full_episodes(synthetic: dict) -> None:
    import zarr

    from geohat_data.store.validate import validate_store

    assert validate_store(synthetic["out"]).ok
    metas = _metas(synthetic["out"])
    assert len(metas) == 3
    keys = {
        (
            m["mshab"]["build_config_idx"],
            m["mshab"]["task_plan_idx"],
            m["mshab"]["spawn_selection_idx"],
        )
        for m in metas
    }
    assert len(keys) == 3
    for m in metas:
        # MS-HAB's episodes run all max_steps (12 here) steps; none succeeded, none was cut.
        assert m["attempt_steps"] == 12 and m["success_step"] is None
        assert m["mshab_label"] and m["mshab"]["build_config_name"].startswith("synth_apt_")
        assert m["mshab"]["init_config_idx"] == m["mshab"]["build_config_idx"]
        assert m["mshab"]["build_config_idx"] == m["seed"] % 3
        assert m["env_kwargs"]["sim_backend"] == "cpu"
    collection = zarr.open_group(str(synthetic["out"]), mode="r").attrs["collection"]
    assert sum(collection["episodes_per_scene"].values()) == 3
    assert "episodes per scene (3 scenes)" in synthetic["stdout"]


def test_collect_on_mshab_env_resumes_without_repeating_an_episode(synthetic: dict) -> None:
    import shutil

    root = synthetic["root"]
    out = root / "resumed.zarr"
    shutil.copytree(synthetic["out"], out)
    args = list(synthetic["args"])
    args[args.index("--episodes") + 1] = "5"
    args[args.index("-o") + 1] = str(out)
    result = _cli(root, *args, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    metas = _metas(out)
    assert len(metas) == 5 and metas[:3] == _metas(synthetic["out"])
    keys = [
        (
            m["mshab"]["build_config_idx"],
            m["mshab"]["task_plan_idx"],
            m["mshab"]["spawn_selection_idx"],
        )
        for m in metas
    ]
    assert len(set(keys)) == 5 and len({m["seed"] for m in metas}) == 5


def test_stored_indices_rebuild_the_episode(
    synthetic: dict, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Reset options made from an episode's metadata rebuild it: the same first state, and the
    stored actions replayed give the stored states."""
    from geohat_data.sim.collector import rollout_spec_for_task
    from geohat_data.sim.mshab_env import MSHABEpisodeKey, MSHABEpisodePlanner
    from geohat_data.sim.recorder import state_from_obs
    from geohat_data.sim.runtime import make_env
    from geohat_data.sim.tasks import get_task
    from geohat_data.store.reader import open_store

    monkeypatch.setenv("MS_ASSET_DIR", str(synthetic["root"] / "ms"))
    monkeypatch.setenv("GEOHAT_TASKS_PATH", str(synthetic["root"] / "tasks"))
    task = get_task("synth_pick")
    spec = rollout_spec_for_task(task, asset_dir=synthetic["paths"]["asset_dir"], sim_backend="cpu")
    env = make_env(spec, 1)
    store = open_store(synthetic["out"])
    try:
        for index in (2, 0):
            ep = store.load_episode(index)
            key = MSHABEpisodeKey.from_meta(ep.meta)
            assert key is not None
            obs, _ = env.reset(
                seed=ep.meta["seed"], options=MSHABEpisodePlanner.options_for([key], one_env=True)
            )
            assert (
                MSHABEpisodePlanner.episode_meta(env, 0)["spawn_selection_idx"]
                == key.spawn_selection_idx
            )
            terms, extras = list(spec.state_terms), list(spec.privileged_extras)
            states = [state_from_obs(obs, terms, extras)[0]]
            for action in ep.action[:-1]:
                obs, *_ = env.step(action)
                states.append(state_from_obs(obs, terms, extras)[0])
            np.testing.assert_allclose(np.stack(states), ep.state, atol=1e-4)
    finally:
        env.close()


def test_check_prints_a_ready_plan_on_the_synthetic_assets(synthetic: dict) -> None:
    root = synthetic["root"]
    args = [
        "collect", "--task", "synth_pick", "--check", "--sim-backend", "cpu",
        "--checkpoints", str(synthetic["paths"]["checkpoints"]), "-o", str(root / "x.zarr"),
    ]  # fmt: skip
    result = _cli(root, *args, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    out = result.stdout
    assert "scenes: 3 in" in out and "(6 task plans)" in out
    assert "every keyword argument is accepted by PickSubtaskTrainEnv -> SubtaskTrainEnv" in out
    assert "randomize_build_configs_per_env" in out and "ready" in out
    assert not (root / "x.zarr").exists()
    # A GPU batch that covers the 3 scenes unevenly is refused before anything is built.
    result = _cli(root, *args[:-4], "--sim-backend", "gpu", "--num-envs", "4", timeout=300)
    assert result.returncode == 2
    assert "4 envs over the task plan's 3 scenes" in result.stdout
    assert "--allow-uneven-scenes" in result.stdout


def test_check_of_every_mshab_task_binds_against_mshab(tmp_path: Path) -> None:
    """Without assets: the plan still binds the kwargs against MS-HAB's and ManiSkill's
    signatures and lists what is missing with the commands to get it."""
    from geohat_data.sim.runtime import plan_run

    for task in _mshab_tasks():
        plan = plan_run(
            task, episodes=10, asset_dir=tmp_path / "data", checkpoint_root=tmp_path / "ck"
        )
        assert plan.binding_ok is True, (task.name, plan.binding)
        assert not plan.ok and {m.key for m in plan.missing} >= {"ycb", "checkpoint"}
        assert plan.workers == 0 and plan.num_envs == 252
    result = _cli(
        tmp_path, "collect", "--task", "open_fridge", "--check", "--asset-dir",
        str(tmp_path / "data"), timeout=300,
    )  # fmt: skip
    assert result.returncode == 2, result.stderr
    assert (
        "kwargs check: every keyword argument is accepted by OpenSubtaskTrainEnv" in result.stdout
    )
    assert "download_asset ReplicaCAD" in result.stdout and "NOT ready" in result.stdout
    assert not (tmp_path / "data").exists()


@pytest.fixture(scope="module")
def trained(synthetic: dict, tmp_path_factory: pytest.TempPathFactory) -> Any:
    """A tiny GeoHAT trained a few steps on the MS-HAB collection."""
    from geohat_data.training import train

    return train(
        synthetic["out"],
        "geohat_cpu_tiny",
        tmp_path_factory.mktemp("run"),
        max_steps=2,
        batch_size=4,
        num_workers=0,
        progress=False,
        limit_val_batches=1,
        overrides={"training.val_every_steps": 2, "training.checkpoint_every_steps": 2},
    )


def test_evaluate_on_mshab_env_runs_synchronized_full_episodes(
    synthetic: dict, trained: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    """MS-HAB tasks evaluate as MS-HAB does: every episode runs max_steps steps (full-batch
    resets), success is success at some step, and each episode says which task plan, scene and
    spawn it was; `split="val"` reads the val task plans. No expert checkpoint is needed."""
    import mani_skill

    from geohat_data.sim.tasks import get_task
    from geohat_data.training import evaluate
    from tests.helpers import mshab_synthetic

    root = synthetic["root"]
    val = mshab_synthetic.write_assets(root / "ms", split="val")
    monkeypatch.setenv("MS_ASSET_DIR", str(root / "ms"))
    monkeypatch.setattr(mani_skill, "ASSET_DIR", root / "ms" / "data")
    monkeypatch.setenv("GEOHAT_TASKS_PATH", str(root / "tasks"))
    monkeypatch.setenv("GEOHAT_MSHAB_CHECKPOINTS", str(root / "nowhere"))  # never looked at
    task = get_task("synth_pick")
    kw = {"episodes": 2, "runs": 1, "workers": 0, "sim_backend": "cpu", "progress": False}
    report = evaluate(trained.checkpoint, task, split="val", **kw)
    assert [r.steps for r in report.results] == [12, 12]
    assert report.split == "val" and "on MS-HAB's val task plans" in report.summary()
    keys = {
        (r.mshab["build_config_idx"], r.mshab["task_plan_idx"], r.mshab["spawn_selection_idx"])
        for r in report.results
    }  # type: ignore[index]
    assert len(keys) == 2
    for r in report.results:
        assert r.success == (r.success_step is not None)
    # The val plans were read: a broken val file is what the run trips on.
    val["task_plan"].write_text("{}")
    with pytest.raises(Exception, match="plans"):
        evaluate(trained.checkpoint, task, split="val", **kw)


def test_gpu_batch_fits_the_scene_count(synthetic: dict, monkeypatch: pytest.MonkeyPatch) -> None:
    from geohat_data.sim.collector import rollout_spec_for_task
    from geohat_data.sim.mshab_env import UnevenScenesError, fit_batch_to_scenes
    from geohat_data.sim.tasks import get_task

    monkeypatch.setenv("GEOHAT_TASKS_PATH", str(synthetic["root"] / "tasks"))
    spec = rollout_spec_for_task(get_task("synth_pick"), asset_dir=synthetic["paths"]["asset_dir"])
    # Defaulted: the largest multiple of the 3 scenes up to the task's cap (7 -> 6).
    assert fit_batch_to_scenes(spec, 7, requested=False, allow_uneven=False) == (6, None)
    with pytest.raises(UnevenScenesError, match="4 envs over the task plan's 3 scenes"):
        fit_batch_to_scenes(spec, 4, requested=True, allow_uneven=False)
    n, warning = fit_batch_to_scenes(spec, 4, requested=True, allow_uneven=True)
    assert n == 4 and warning and "2 of the 3 scenes are built" in warning


def test_check_uses_the_expert_checkpoint_the_run_loads(synthetic: dict, tmp_path: Path) -> None:
    """--expert-checkpoint X: X is what is checked, not the task's default checkpoint."""
    root = synthetic["root"]
    folder = synthetic["paths"]["checkpoints"] / "rl/set_table/pick/synth_cube"
    base = ["collect", "--task", "synth_pick", "--check", "--sim-backend", "cpu",
            "--checkpoints", str(tmp_path / "empty")]  # fmt: skip
    missing = _cli(root, *base, timeout=300)
    assert missing.returncode == 2 and "expert checkpoint (mshab_sac)" in missing.stdout
    given = _cli(root, *base, "--expert-checkpoint", str(folder), timeout=300)
    assert given.returncode == 0, given.stdout + given.stderr
