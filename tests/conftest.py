"""Shared pytest fixtures."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

# The files that take longest (serial seconds on the 2-core machine: 465, 292, 178, 102, 98, 96,
# 76), run first: .ci/test's two processes take whole files in collection order
# (--dist loadfile --no-loadscope-reorder), so neither ends the run alone on a long file.
LONGEST_FILES_FIRST = (
    "test_collect.py", "test_ray.py", "test_evaluate.py", "test_mshab_vendor.py",
    "test_training.py", "test_dagger.py", "test_store.py",
)  # fmt: skip


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    rank = {name: i for i, name in enumerate(LONGEST_FILES_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: file order kept


# Episode lengths of the shared ManiSkill recording: one long episode, one short, one medium.
MANISKILL_STEPS_PER_EPISODE = (30, 12, 24)


@pytest.fixture(scope="session")
def maniskill_recording_live(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """A real RecordEpisode recording (Fetch in PickCube-v1, random-walk actions), made once per
    session because the first rendering env costs 10-20 s. Returns {"h5": Path, "tcp_wrt_base":
    {episode: (rows, 7) live `base_link.pose.inv() * tcp.pose`}, "joint_names": [...],
    "cam_pose_wrt_base": {camera uid: {episode: (rows, 4, 4) live camera-to-base, OpenCV}}}."""
    from geohat_data.pose import pose_to_matrix
    from geohat_data.sources.record_demo import record_demo_episodes

    live: dict[int, list[np.ndarray]] = {}
    cams: dict[str, dict[int, list[np.ndarray]]] = {}
    joint_names: list[str] = []

    def on_step(env: Any, episode: int, row: int) -> None:
        agent = env.agent
        if not joint_names:
            joint_names.extend(j.name for j in agent.robot.get_active_joints())
        pose = agent.base_link.pose.inv() * agent.tcp.pose
        live.setdefault(episode, []).append(pose.raw_pose.cpu().numpy()[0].astype(np.float64))
        # Each camera's pose in the base frame, from its OpenGL camera-to-world matrix (x right,
        # y up, z back) turned to OpenCV axes: a route independent of extrinsic_cv.
        base = pose_to_matrix(agent.base_link.pose.raw_pose.cpu().numpy()[0].astype(np.float64))
        for uid, sensor in env.unwrapped.scene.sensors.items():
            gl = sensor.get_params()["cam2world_gl"].cpu().numpy()[0].astype(np.float64)
            cv = gl @ np.diag([1.0, -1.0, -1.0, 1.0])
            cams.setdefault(uid, {}).setdefault(episode, []).append(np.linalg.inv(base) @ cv)

    h5 = record_demo_episodes(
        tmp_path_factory.mktemp("maniskill"),
        num_episodes=len(MANISKILL_STEPS_PER_EPISODE),
        max_steps=max(MANISKILL_STEPS_PER_EPISODE),
        steps_per_episode=MANISKILL_STEPS_PER_EPISODE,
        on_step=on_step,
    )
    return {
        "h5": h5,
        "tcp_wrt_base": {ep: np.stack(rows) for ep, rows in live.items()},
        "joint_names": joint_names,
        "cam_pose_wrt_base": {
            uid: {ep: np.stack(rows) for ep, rows in per.items()} for uid, per in cams.items()
        },
    }


@pytest.fixture(scope="session")
def maniskill_recording(maniskill_recording_live: dict[str, Any]) -> Path:
    """Path of the shared RecordEpisode .h5 (its .json sidecar lies beside it). Read-only:
    copy it before editing."""
    return maniskill_recording_live["h5"]
