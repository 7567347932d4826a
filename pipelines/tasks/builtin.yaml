# Built-in offline scenes (geohat_data.sim.envs, no downloads) with scripted privileged
# experts (geohat_data.sim.experts.scripted). They stand in for the MS-HAB subtasks on a
# machine without MS-HAB, its assets or a GPU. Schema: schemas/task.schema.json.
family: builtin
description: "Offline Fetch scenes: pick / place a cube on a table, open / close a cabinet drawer."

defaults:
  kind: builtin
  env_module: geohat_data.sim.envs
  env_kwargs:
    robot_uids: fetch
    control_mode: pd_joint_delta_pos
    obs_mode: rgbd
    sim_backend: cpu
  # The CLI's --episodes overrides this.
  trajectories: 1000
  # As MS-HAB's subtasks. The scripted experts succeed in 90-146 steps (bench/bench_experts.py);
  # episodes are cut at the first success anyway.
  max_steps: 200
  truncate_at_success: true
  seed: 0
  episode_filter: {type: success}
  state:
    terms: [qpos, qvel, tcp_pose_wrt_base]
    privileged_extras: []
  # One env per process on CPU (lavapipe rendering): one per core, LP_NUM_THREADS=1.
  num_envs: {cpu: 2}
  cameras: {fetch_head: head, fetch_hand: wrist}
  # The scripted experts point the head at the work area: keep their head actions.
  zero_head_actions: false
  embodiment: fetch_mshab

subtask_defaults:
  place:
    # As MS-HAB's place: the goal is not visible, so its position (and the object's pose) join
    # the state: 31 + 7 + 3 = 41 dims.
    state:
      privileged_extras: [obj_pose_wrt_base, goal_pos_wrt_base]

tasks:
  - name: builtin_pick_cube
    env_id: GeoHAT-PickCube-v0
    subtask: pick
    target: cube
    expert: {type: scripted, name: pick_cube}
  # The pick task with a head camera that resolves the cube: ManiSkill's per-camera override
  # narrows fetch_head's field of view from 2 rad (fx 41 px at 128 px; the cube 1.6 px wide at
  # the start) to 1 rad (fx 117 px; 4.4 px); the wrist camera keeps its own. The cube is then in
  # the head view at the start in 50 % of the episodes (2 rad: 70 %) until the expert turns
  # the head to it (docs/learning_experiments.md, section 7).
  - name: builtin_pick_cube_narrow_head
    env_id: GeoHAT-PickCube-v0
    subtask: pick
    target: cube
    env_kwargs:
      sensor_configs: {fetch_head: {fov: 1.0}}
    expert: {type: scripted, name: pick_cube}
  - name: builtin_place_cube
    env_id: GeoHAT-PlaceCube-v0
    subtask: place
    target: cube
    expert: {type: scripted, name: place_cube}
  - name: builtin_open_drawer
    env_id: GeoHAT-OpenDrawer-v0
    subtask: open
    target: drawer
    expert: {type: scripted, name: open_drawer}
  - name: builtin_close_drawer
    env_id: GeoHAT-CloseDrawer-v0
    subtask: close
    target: drawer
    expert: {type: scripted, name: close_drawer}

pools:
  - name: builtin_drawer
    description: "Open and close the drawer: one policy on both tasks' data (one store each)."
    pool: [builtin_open_drawer, builtin_close_drawer]
