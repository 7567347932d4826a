"""Record a few Fetch episodes with ManiSkill's own RecordEpisode wrapper (h5 + json).

The recording has exactly the layout `maniskill_h5` converts, so the README demo and the tests
exercise the converter on real files instead of hand-made ones. Actions are a smooth random walk
(no expert), so episodes rarely succeed: convert them with keep_failed=True.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any
from unittest import mock

import numpy as np

CONTROL_MODE = "pd_joint_delta_pos"
SENSOR_SIZE_PX = 128


class _DownloadRefusedError(RuntimeError):
    pass


def _refuse_download(message: str) -> bool:
    # ManiSkill asks on stdin before downloading assets: with no TTY that is an EOFError deep in
    # gym.make, with one it blocks a test run forever. Refuse instead, with a clear reason.
    raise _DownloadRefusedError(
        f"ManiSkill asked to download assets ({message.strip()}); record_demo_episodes only "
        "uses envs whose assets ship with mani-skill (e.g. PickCube-v1 with robot_uids='fetch')"
    )


def record_demo_episodes(
    out_dir: str | Path,
    *,
    env_id: str = "PickCube-v1",
    robot_uids: str = "fetch",
    num_episodes: int = 3,
    max_steps: int = 50,
    seed: int = 0,
    obs_mode: str = "rgb+depth",
    action_scale: float = 0.3,
    steps_per_episode: Sequence[int] | None = None,
    trajectory_name: str = "demo",
    on_step: Callable[[Any, int, int], None] | None = None,
) -> Path:
    """Record `num_episodes` random-walk episodes into `out_dir/<trajectory_name>.h5` (+ .json).

    Each episode runs `max_steps` steps (or `steps_per_episode[i]`, at most `max_steps`), or
    fewer if the env terminates. Actions: a random walk in [-1, 1] per dim, scaled by
    `action_scale`, so the arm and the base move smoothly. `on_step(env, episode, row)` is called
    with the unwrapped env after the reset (row 0) and after every step (row t + 1), i.e. when
    the env holds what observation row `row` records (tests read live poses there).
    Returns the h5 path.
    """
    import gymnasium as gym
    import mani_skill.envs  # noqa: F401  (registers the envs)
    from mani_skill.utils import download_asset
    from mani_skill.utils.wrappers.record import RecordEpisode

    if steps_per_episode is not None and len(steps_per_episode) != num_episodes:
        raise ValueError(
            f"steps_per_episode has {len(steps_per_episode)} entries, not {num_episodes}"
        )
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    from geohat_data.sim.runtime import with_render_backend

    with mock.patch.object(download_asset, "prompt_yes_no", _refuse_download):
        kwargs = {
            "robot_uids": robot_uids,
            "obs_mode": obs_mode,
            "control_mode": CONTROL_MODE,
            "sensor_configs": {"width": SENSOR_SIZE_PX, "height": SENSOR_SIZE_PX},
            "max_episode_steps": max_steps,
            "render_mode": None,
        }
        env = gym.make(env_id, **with_render_backend(kwargs))
        env = RecordEpisode(
            env,
            str(out_dir),
            trajectory_name=trajectory_name,
            save_video=False,
            record_env_state=True,
            source_type="random",
            source_desc=f"smooth random walk actions scaled by {action_scale} (geohat_data)",
        )
        try:
            action_dim = int(np.prod(env.unwrapped.single_action_space.shape))
            for episode in range(num_episodes):
                env.reset(seed=seed + episode)
                if on_step is not None:
                    on_step(env.unwrapped, episode, 0)
                steps = (
                    max_steps
                    if steps_per_episode is None
                    else min(steps_per_episode[episode], max_steps)
                )
                walk = np.zeros(action_dim)
                for step in range(steps):
                    walk = np.clip(walk + 0.25 * rng.standard_normal(action_dim), -1.0, 1.0)
                    _, _, terminated, truncated, _ = env.step(
                        (action_scale * walk).astype(np.float32)
                    )
                    if on_step is not None:
                        on_step(env.unwrapped, episode, step + 1)
                    # ManiSkill returns (1,)-shaped torch tensors even for a single env.
                    if bool(terminated.any()) or bool(truncated.any()):
                        break
        finally:
            # RecordEpisode writes the last trajectory and renumbers traj_<i> on close.
            env.close()
    return out_dir / f"{trajectory_name}.h5"
